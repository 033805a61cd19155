"""`mwov-hil import CAPTURE -o RUN.mcap`: candump -L, asc, blf and trc captures become run logs; every
bit of a frame survives log -> export -> import -> export. The round trip runs the real `python -m mwov_hil`
processes; the other cases call the same entry point in this process (tests/inproc.py)."""

from __future__ import annotations

import json
import subprocess
import sys

import can
import pytest
from inproc import cli

from mwov_hil.analysis.export import can_records
from mwov_hil.log.mcap_read import read_metadata, read_summary, read_topics

PY = sys.executable


def sh(*a: str) -> subprocess.CompletedProcess:
    return subprocess.run([PY, "-m", "mwov_hil", *a], capture_output=True, text=True, timeout=300)


def test_log_export_import_export_is_unchanged_with_fd_and_error_frames(tmp_path):
    from tests.test_frame_bits import _log_kinds

    log = _log_kinds(tmp_path)
    for direction in ([], ["--direction"]):
        a, b, imp = tmp_path / "a.log", tmp_path / "b.log", tmp_path / "imp.mcap"
        imp.unlink(missing_ok=True)
        assert sh("export", str(log), "--candump", str(a), *direction).returncode == 0
        text = a.read_text()
        assert "##3" in text and "#2000" not in text and " 20000004#" in text and "#R8" in text  # FD, error, remote
        p = sh("import", str(a), "-o", str(imp))
        assert p.returncode == 0, p.stderr
        assert sh("export", str(imp), "--candump", str(b), *direction).returncode == 0
        assert b.read_text() == text
    recs = [r for _, r in can_records(imp)]
    assert [r.tx for r in recs] == [k % 2 == 0 for k in range(len(recs))]  # ` T` / ` R` read back


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".trc"])
def test_python_can_formats_import_with_their_flags(tmp_path, suffix):
    cap = tmp_path / f"cap{suffix}"
    t = 1_700_000_000.0
    sent = [can.Message(timestamp=t, arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False, channel=1),
            can.Message(timestamp=t + 0.001, arbitration_id=0x1ABCDE01, data=b"\x03", is_extended_id=True, channel=1)]
    if suffix != ".trc":  # python-can's TRC writer writes neither remote nor FD frames (its own limit)
        sent.append(can.Message(timestamp=t + 0.002, arbitration_id=0x001, is_remote_frame=True, dlc=8,
                                is_extended_id=False, channel=1))
        sent.append(can.Message(timestamp=t + 0.003, arbitration_id=0x55, data=bytes(range(12)), is_fd=True,
                                bitrate_switch=True, is_extended_id=False, channel=1))
    with can.Logger(str(cap)) as w:
        for m in sent:
            w.on_message_received(m)
    out = tmp_path / "imp.mcap"
    p = cli("import", str(cap), "-o", str(out))
    assert p.returncode == 0, p.stderr
    recs = [r for _, r in can_records(out)]
    assert [(r.id, r.extended, r.remote, r.fd, r.brs, r.data, r.dlc) for r in recs] == \
        [(m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_fd, m.bitrate_switch,
          b"" if m.is_remote_frame else bytes(m.data), m.dlc) for m in sent]


def test_a_dbc_decodes_signals_and_unknown_ids_are_counted(tmp_path):
    import cantools

    from mwov_hil.protocol.dbc import DBC_PATH

    db = cantools.database.load_file(str(DBC_PATH))
    known = db.messages[0]
    data = known.encode({s.name: 0 for s in known.signals}, strict=False)
    cap = tmp_path / "c.log"
    cap.write_text(f"(1700000000.000000) can0 {known.frame_id:03X}#{data.hex().upper()}\n"
                   "(1700000000.000100) can0 7AB#0102\n(1700000000.000200) can0 7AB#0304\n")
    out = tmp_path / "imp.mcap"
    p = cli("import", str(cap), "-o", str(out), "--drives", "native")
    assert p.returncode == 0, p.stderr
    assert "decoded 1 with mwov.dbc; 2 not decoded, by ID: 0x7AB (2)" in p.stderr
    sig = read_topics(out, ["/signals"])["/signals"]
    assert len(sig) == 1 and json.loads(sig.data[0])["name"] == known.name
    meta = read_metadata(out)["import"]
    assert json.loads(meta["undecoded_ids"]) == {"0x7AB": 2} and json.loads(meta["frames"]) == 3
    assert sum(1 for c in read_summary(out).channels.values() if c.topic.startswith("/can/")) == 2


def test_bad_captures_are_one_line_and_exit_2(tmp_path):
    bad = tmp_path / "bad.log"
    bad.write_text("(1.0) can0 123#00\nthis is not candump\n")
    p = cli("import", str(bad), "-o", str(tmp_path / "x.mcap"))
    assert p.returncode == 2 and "bad.log:2:" in p.stderr and len(p.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x.mcap").exists()  # nothing half-written
    other = tmp_path / "x.pcap"
    other.write_bytes(b"\x00")
    p = cli("import", str(other), "-o", str(tmp_path / "y.mcap"))
    assert p.returncode == 2 and "unknown capture format" in p.stderr
    p = cli("import", str(bad), "-o", str(tmp_path / "z.mcap"), "--drives", "dji-c620")
    assert p.returncode == 2 and "--dbc" in p.stderr


@pytest.mark.slow
def test_an_odrive_capture_decodes_with_the_shipped_official_dbc(tmp_path):
    """`--drives odrive` decodes with ODrive's own DBC (shipped, MIT): every encoder estimate, heartbeat and
    torque command of a real ODrive run; remote requests and the 0.6-only Get_Version are counted, not lost."""
    from mwov_hil.drives import get_drive_class

    dbc = get_drive_class("odrive").dbc_path
    assert dbc is not None and open(dbc).read().startswith("// Source: github.com/odriverobotics/ODrive")
    p = sh("run", "-i", "virtual", "--lockstep", "--drives", "odrive", "--duration", "0.2", "-q", "--log-dir",
           str(tmp_path))
    assert p.returncode == 0, p.stderr
    log = next(tmp_path.glob("*.mcap"))
    cap, imp = tmp_path / "od.log", tmp_path / "imp.mcap"
    assert sh("export", str(log), "--candump", str(cap), "--direction").returncode == 0
    p = cli("import", str(cap), "-o", str(imp), "--drives", "odrive")
    assert p.returncode == 0, p.stderr
    assert "with odrive-cansimple.dbc" in p.stderr
    names: dict[str, int] = {}
    for raw in read_topics(imp, ["/signals"])["/signals"].data:
        d = json.loads(raw)
        names[d["name"]] = names.get(d["name"], 0) + 1
    frames = cap.read_text().splitlines()
    for node in range(4):
        est = sum(1 for x in frames if x.split()[2].startswith(f"{node << 5 | 0x09:03X}#") and "#R" not in x)
        assert est > 0 and names.get(f"Axis{node}_Get_Encoder_Estimates") == est
        assert names.get(f"Axis{node}_Set_Input_Torque", 0) > 0
        assert names.get(f"Axis{node}_Heartbeat", 0) > 0
    meta = {k: json.loads(v) for k, v in read_metadata(imp)["import"].items()}
    assert meta["dbc"] == "odrive-cansimple.dbc"
    undecoded = sum(meta["undecoded_ids"].values())
    remote = sum(1 for x in frames if "#R" in x)
    assert remote > 0 and undecoded >= remote  # requests carry no signals: counted
    assert meta["decoded"] == sum(names.values()) and meta["decoded"] + undecoded == len(frames)
