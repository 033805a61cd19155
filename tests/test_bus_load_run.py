"""The measured bus load of a run: the log writer measures every frame it writes, the summary and the
log hold it, and `analyze` and the report measure the file again to the same figures, beside the
prediction the run recorded."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from mwov_hil.log import open_run_log
from mwov_hil.log.bus_load import format_load, measure_file
from mwov_hil.records import CYCLE_FIELDS, CYCLE_INDEX
from mwov_hil.protocol.stuffing import frame_bits_seen

ROOT = Path(__file__).resolve().parent.parent
PRED = {"nominal_pct": 53.9, "worst_pct": 65.4, "rate_hz": 1000.0, "bitrate": 1_000_000, "source": "test"}


def _write(tmp_path, n=2500, rate=1000.0):
    log = open_run_log(tmp_path, "s", "c", mode="hil", config={"bitrate": 500_000, "bus_load_predicted": PRED},
                       attachments={})
    t0 = 1_700_000_000_000_000_000
    bits = 0
    for k in range(n):
        data = bytes([k & 0xFF, k >> 8, 1, 2, 3, 4, 5, k % 16])
        t = t0 + int(k * 1e9 / rate)
        row = [0.0] * len(CYCLE_FIELDS)
        row[CYCLE_INDEX["cycle"]], row[CYCLE_INDEX["t_s"]] = k, k / rate
        log.cycle(t, tuple(row))
        log.can(t, 0x100, data, True, t)
        log.can(t + 200_000, 0x201, data[:7], False, t + 200_000, bus="drive")
        bits += frame_bits_seen(0x100, data)
    return log.close(), bits


def test_the_writer_measures_and_the_file_reads_back_the_same(tmp_path):
    res, bits_100 = _write(tmp_path)
    bl = res.bus_load
    assert bl is not None and bl["bitrate"] == 500_000 and bl["predicted"] == PRED
    b0 = bl["buses"]["can0"]
    assert b0["windows"] == 2 and b0["frames"] == 2500 and b0["bits"] == bits_100
    # 1000 frames a second of 0x100 in each full window, at 500 kbit/s
    assert b0["mean_pct"] == pytest.approx(100 * bits_100 / 2500 * 1000 / 500_000, rel=0.01)
    assert set(bl["buses"]) == {"can0", "drive"}
    again = measure_file([res.path], {"bitrate": 500_000, "bus_load_predicted": PRED})
    assert again == bl
    from mcap.reader import make_reader

    with open(res.path, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert json.loads(meta["summary"]["bus_load"]) == json.loads(json.dumps(bl))
    line = format_load(bl)[0]
    assert "mean" in line and "predicted 53.9 % nominal" in line


def test_analyze_and_the_report_show_measured_against_predicted(tmp_path):
    """`analyze` and `report` through their entry point in this process (tests/inproc.py; they only read the
    file): the slow test beside this one runs them as real processes after a real run."""
    from inproc import cli

    res, _ = _write(tmp_path)
    r = cli("analyze", "--json", str(res.path), cwd=ROOT)
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)[0]
    assert rep["bus_load"] == json.loads(json.dumps(res.bus_load))
    text = cli("analyze", str(res.path), cwd=ROOT).stdout
    assert "bus load" in text and "pred nominal" in text
    out = tmp_path / "r.html"
    r = cli("report", str(res.path), "-o", str(out), cwd=ROOT)
    assert r.returncode == 0, r.stderr
    html = out.read_text()
    assert "Bus load: measured against predicted" in html and "bus load per second" in html


@pytest.mark.slow
def test_a_run_summary_and_analyze_agree_on_the_measured_load(tmp_path):
    r = subprocess.run([sys.executable, "-m", "mwov_hil", "run", "--lockstep", "--duration", "2.5", "--json",
                        "--log-dir", str(tmp_path), "-q"], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    bl = summary["bus_load"]
    assert bl["predicted"]["source"] == "protocol --drives native --rate 1000"
    (bus,) = bl["buses"]
    assert bl["buses"][bus]["frames"] > 0
    log = next(tmp_path.glob("*.mcap"))
    a = subprocess.run(
        [sys.executable, "-m", "mwov_hil", "analyze", "--json", str(log)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert json.loads(a.stdout)[0]["bus_load"] == bl


def test_the_batched_count_equals_the_frame_by_frame_meter():
    """RunLoadMeter counts batches with numpy (stuffing.frame_bits_many, BusLoadMeter.add_batch): the same
    windows and figures as BusLoadMeter.add frame by frame, gaps, late stamps and remote/error frames included."""
    import random

    from mwov_hil.log import schemas
    from mwov_hil.log.bus_load import BATCH, RunLoadMeter
    from mwov_hil.protocol.measured_load import BusLoadMeter

    r = random.Random(7)
    batched = RunLoadMeter({"bitrate": 250_000})
    ref = BusLoadMeter(250_000)
    t = 1_000.0
    for k in range(3 * BATCH + 17):
        t += r.choice((0.0002, 0.0005, 0.001, 0.3 if k % 997 == 0 else 0.0001))
        ts = t - (0.5 if k % 1301 == 5 else 0.0)  # now and then a stamp from behind
        ext, rtr, err = r.random() < 0.2, r.random() < 0.05, r.random() < 0.01
        cid = r.randrange(1 << 29) if ext else r.randrange(0x800)
        data = b"" if rtr or err else bytes(r.randrange(256) for _ in range(r.randrange(9)))
        dlc = r.randrange(9) if rtr else -1
        flags = schemas.F_EXT * ext | schemas.F_RTR * rtr | schemas.F_ERR * err
        batched.can(int(ts * 1e9), cid, data, False, int(ts * 1e9), flags, dlc)
        ref.add(int(ts * 1e9) / 1e9, cid, data, extended=ext, remote=rtr, error=err, dlc=dlc if rtr else None)
    ref.close()
    got = batched.summary()["buses"]["can0"]
    want = ref.stats("can0").to_dict()
    assert got == want and got["windows"] >= 5 and got["late_frames"] > 0 and got["error_frames"] > 0


def test_a_batch_of_eight_byte_classic_frames_counts_as_frame_by_frame():
    """The usual batch (every frame classic, 8 data bytes, bytes) is joined in one call: the same figures as
    BusLoadMeter.add frame by frame; a batch with one 7-byte frame goes the general way, the same again."""
    import random

    from mwov_hil.log.bus_load import BATCH, RunLoadMeter
    from mwov_hil.protocol.measured_load import BusLoadMeter

    for odd in (None, 3 * BATCH // 2):
        r = random.Random(11)
        batched = RunLoadMeter({"bitrate": 1_000_000})
        ref = BusLoadMeter(1_000_000)
        t = 1_000.0
        for k in range(3 * BATCH + 5):
            t += r.choice((0.0001, 0.0002, 0.001))
            cid = r.randrange(0x800)
            data = bytes(r.randrange(256) for _ in range(7 if k == odd else 8))
            batched.can(int(t * 1e9), cid, data, k % 2 == 0, int(t * 1e9), 0, len(data), "can1")
            ref.add(int(t * 1e9) / 1e9, cid, data, bus="can1")
        ref.close()
        got = batched.summary()["buses"]["can1"]
        assert got == ref.stats("can1").to_dict() and got["windows"] >= 1
