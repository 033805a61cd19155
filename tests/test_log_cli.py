"""analyze / view / recover / export: outputs, candump round trip, and one-line errors with exit 2."""

import re

import can
import numpy as np
import pytest
from inproc import cli
from mcap.reader import make_reader
from mcap.writer import Writer

from mwov_hil.log.reader import load_run
from mwov_hil.cli.main import main
from mwov_hil.log import channels as ch
from mwov_hil.log import open_run_log
from mwov_hil.log.mcap_read import read_topics
from mwov_hil.records import CYCLE_FIELDS
from mwov_hil.log.schemas import decode_can
from mwov_hil.log.synthetic import run_synthetic


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    out = {}
    for name, ctrl in (("a", "nnasmc"), ("b", "pid")):
        log = open_run_log(d, "synthetic", ctrl, mode="hil", config={}, attachments={})
        run_synthetic(log, 400, realtime=name == "a")  # real time: flushed in 50 ms chunks, torn below
        log.can(log.now_ns(), 0x1ABCDE01, b"", True)  # an extended, empty frame
        log.set_summary({"frames": {"crc_errors": 2}})
        out[name] = log.close().path
    good = out["a"].read_bytes()
    (d / "torn.mcap").write_bytes(good[: len(good) // 2])
    (d / "text.mcap").write_text("not an mcap\n")
    with open(d / "foreign.mcap", "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x.Y", "jsonschema", b"{}")
        cid = w.register_channel("/other", "json", sid)
        w.add_message(cid, 1, b"{}", 1)
        w.finish()
    out.update(dir=d, torn=d / "torn.mcap", text=d / "text.mcap", foreign=d / "foreign.mcap", missing=d / "nope.mcap")
    return out


def test_candump_export_round_trips_through_python_can(files, tmp_path):
    out = tmp_path / "frames.log"
    # export's entry point in this process (tests/inproc.py); test_capture_import runs it as a real process
    p = cli("export", "--candump", str(out), "--channel", "vcan3", str(files["a"]))
    assert p.returncode == 0, p.stderr
    lines = out.read_text().splitlines()
    assert all(re.fullmatch(r"\(\d{10}\.\d{6}\) vcan3 ([0-9A-F]{3}|[0-9A-F]{8})#([0-9A-F]{2})*", ln) for ln in lines)
    msgs = read_topics(files["a"], [ch.CAN_TX, ch.CAN_RX])
    logged = [(int(t), *decode_can(b)) for t, b in zip(msgs[ch.CAN_TX].log_time, msgs[ch.CAN_TX].data)]
    logged += [(int(t), *decode_can(b)) for t, b in zip(msgs[ch.CAN_RX].log_time, msgs[ch.CAN_RX].data)]
    logged.sort(key=lambda r: r[0])
    back = list(can.LogReader(str(out)))
    assert len(back) == len(logged) == 400 * 5 + 1
    for m, (t_ns, _, cid, ext, _, data) in zip(back, logged):
        assert m.arbitration_id == cid and m.is_extended_id == ext and bytes(m.data) == data and m.channel == "vcan3"
        assert round(m.timestamp * 1e6) == t_ns // 1000  # microseconds, as candump prints them
    assert [m.timestamp for m in back] == sorted(m.timestamp for m in back)  # log-time order
    assert any(m.is_extended_id and m.arbitration_id == 0x1ABCDE01 and m.dlc == 0 for m in back)
    # with direction markers python-can also gets is_rx right
    p = cli("export", "--candump", str(out), "--direction", str(files["a"]))
    back = list(can.LogReader(str(out)))
    assert sum(not m.is_rx for m in back) == 401 and sum(m.is_rx for m in back) == 1600


def test_analyze_table_json_plots_and_exports(files, tmp_path, capsys):
    code = main(["analyze", str(files["a"]), str(files["b"]), "--plot", str(tmp_path / "png"),
                 "--csv", str(tmp_path / "csv"), "--parquet", str(tmp_path / "pq")])
    out = capsys.readouterr().out
    assert code == 0
    assert "RMSE pos m" in out and "loop timing (us)" in out and "/can/tx" in out
    assert "frames.crc_errors=2" in out and files["a"].name in out and files["b"].name in out
    frames_row = [ln.split() for ln in out.splitlines() if ln.startswith(files["a"].name + " ")][-1]
    assert frames_row[1:] == ["401", "1600", str(sum(load_run(files["a"]).counts.values())), "0"]
    pngs = sorted(p.name for p in (tmp_path / "png").glob("*.png"))
    assert pngs == [f"compare_synthetic_{k}.png" for k in ("errors", "internals", "speed", "torques", "tracking",
                                                            "wheels", "xy")]
    import pyarrow.csv as pcsv
    import pyarrow.parquet as pq

    t = pcsv.read_csv(tmp_path / "csv" / f"{files['a'].stem}.csv")
    assert t.num_rows == 400 and t.column_names[1:len(CYCLE_FIELDS) + 1] == list(CYCLE_FIELDS)
    q = pq.read_table(tmp_path / "pq" / f"{files['b'].stem}.parquet")
    run = load_run(files["b"])
    assert np.array_equal(q.column("u3").to_numpy(), run.cycles[:, CYCLE_FIELDS.index("u3")])
    assert q.column("pose_from_truth").to_pylist()[:11] == [True] * 11
    import json

    assert main(["analyze", "--json", str(files["b"])]) == 0
    rep = json.loads(capsys.readouterr().out)[0]
    assert rep["timing"]["lateness_p50_us"] > 0 and rep["frames"]["can_tx_frames"] == 401
    assert rep["frames"]["dropped_log_messages"] == 0 and rep["metrics"]["nn_activity"] is None


def test_recover_refuses_to_overwrite_and_names_its_output(files, tmp_path, capsys):
    torn = tmp_path / "t.mcap"
    torn.write_bytes(files["torn"].read_bytes())
    assert main(["recover", str(torn)]) == 0
    fixed = tmp_path / "t.recovered.mcap"
    with open(fixed, "rb") as f:
        s = make_reader(f).get_summary()
    assert s.statistics.message_count > 100
    capsys.readouterr()
    assert main(["recover", str(torn)]) == 2  # output exists
    assert "exists; pass --force" in capsys.readouterr().err
    assert main(["recover", str(torn), "-o", str(torn)]) == 2  # the input itself
    assert "is the input file" in capsys.readouterr().err
    size = torn.stat().st_size
    # the output rule (mwov_hil/fs.py): no command writes over its input, --force or not
    assert main(["recover", str(torn), "-o", str(torn), "--force"]) == 2
    assert "is the input file" in capsys.readouterr().err and torn.stat().st_size == size
    assert load_run(fixed).cycles.shape[0] == s.statistics.channel_message_counts[
        next(c.id for c in s.channels.values() if c.topic == ch.CONTROL)]
    assert main(["recover", str(files["a"]), "-o", str(tmp_path / "intact.mcap")]) == 0
    assert "intact" in capsys.readouterr().err


CASES = {
    "missing": "no such file",
    "text": "not an MCAP file",
    "torn": "truncated MCAP",
    "foreign": "not a mwov-hil run log",
    "dir": "is a directory",
}


@pytest.mark.parametrize("cmd", ["analyze", "view", "export", "recover"])
@pytest.mark.parametrize("case", list(CASES))
def test_bad_files_give_one_line_and_exit_2(files, cmd, case, tmp_path, capsys):
    f = str(files[case])
    argv = {"analyze": ["analyze", f], "view": ["view", f, "--save", str(tmp_path / "x.rrd")],
            "export": ["export", "--candump", str(tmp_path / "x.log"), f],
            "recover": ["recover", f, "-o", str(tmp_path / "r.mcap")]}[cmd]
    code = main(argv)
    err = capsys.readouterr().err
    if cmd == "recover" and case in ("torn", "foreign"):
        assert code == 0  # recovering those is recover's job
        return
    expect = CASES[case]
    if cmd == "export" and case == "foreign":
        expect = "no /can/tx or /can/rx channel"
    assert code == 2, err
    assert err.startswith(f"mwov-hil {cmd}: error: ") and expect in err and len(err.strip().splitlines()) == 1, err
    if case == "torn":
        assert f"run `mwov-hil recover {f}`" in err
    assert not (tmp_path / "x.log").exists() and not (tmp_path / "x.rrd").exists()


def test_bad_flags_exit_2(files, capsys):
    assert main(["export", "--candump", "-", "--channel", "a b", str(files["a"])]) == 2
    assert "--channel must be one word" in capsys.readouterr().err
    assert main(["view", str(files["a"]), "--max-rows", "0"]) == 2
