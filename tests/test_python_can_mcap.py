"""`.mcap` as a python-can log format (mwov_hil/log/python_can_io.py, found through python-can's entry
points): can.Logger / can.LogReader keep every bit of a frame, read our run logs, and python-can's
own tools (can.logconvert, can.logger, can.player) use it as a separate process would."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import can
import pytest
from inproc import cli
from proc_guard import python_m_with_sigint

from mwov_hil.log.python_can_io import McapReader, McapWriter

PY = sys.executable


def kinds() -> list[can.Message]:
    t = 1_700_000_000.0
    return [
        can.Message(timestamp=t, arbitration_id=0x123, data=b"\xde\xad", is_extended_id=False, channel="can0"),
        can.Message(timestamp=t + 0.001, arbitration_id=0x1ABCDE01, data=b"\x01", is_extended_id=True, channel="can0",
                    is_rx=False),
        can.Message(timestamp=t + 0.002, arbitration_id=0x001, is_remote_frame=True, dlc=8, is_extended_id=False,
                    channel="can1"),
        can.Message(timestamp=t + 0.003, arbitration_id=0x055, data=bytes(range(64)), is_fd=True, bitrate_switch=True,
                    error_state_indicator=True, is_extended_id=False, channel="can1"),
        can.Message(timestamp=t + 0.004, arbitration_id=0x004, is_error_frame=True, data=bytes(8), is_extended_id=False,
                    channel="can0"),
    ]


def same(a: can.Message, b: can.Message) -> bool:
    return (a.arbitration_id, a.is_extended_id, a.is_remote_frame, a.is_error_frame, a.is_fd, a.bitrate_switch,
            a.error_state_indicator, a.dlc, bytes(a.data), a.is_rx, a.channel) == \
        (b.arbitration_id, b.is_extended_id, b.is_remote_frame, b.is_error_frame, b.is_fd, b.bitrate_switch,
         b.error_state_indicator, b.dlc, bytes(b.data), b.is_rx, b.channel) and abs(a.timestamp - b.timestamp) < 1e-6


def test_python_can_finds_the_plugin_and_keeps_every_bit(tmp_path):
    p = tmp_path / "x.mcap"
    with can.Logger(str(p)) as w:
        assert isinstance(w, McapWriter)
        for m in kinds():
            w.on_message_received(m)
    r = can.LogReader(str(p))
    assert isinstance(r, McapReader)
    got = list(r)
    assert len(got) == 5 and all(same(a, b) for a, b in zip(kinds(), got))
    # and the file is a run log's CAN channels: mwov-hil's export reads it
    e = cli("export", str(p), "--candump", "-")  # its entry point in this process (tests/inproc.py)
    assert e.returncode == 0 and [x.split()[1:] for x in e.stdout.splitlines()] == [
        ["can0", "123#DEAD"], ["can0", "1ABCDE01#01"], ["can1", "001#R8"],
        ["can1", "055##3" + bytes(range(64)).hex().upper()], ["can0", "20000004#0000000000000000"]]


def test_logconvert_to_and_from_mcap(tmp_path):
    src = tmp_path / "x.mcap"
    with can.Logger(str(src)) as w:
        for m in kinds()[:4]:
            w.on_message_received(m)
    blf, back = tmp_path / "x.blf", tmp_path / "back.mcap"
    for a, b in ((src, blf), (blf, back)):
        c = subprocess.run([PY, "-m", "can.logconvert", str(a), str(b)], capture_output=True, text=True)
        assert c.returncode == 0, c.stderr
    got = list(can.LogReader(str(back)))
    assert [(m.arbitration_id, m.is_remote_frame, m.is_fd, bytes(m.data)) for m in got] == \
        [(m.arbitration_id, m.is_remote_frame, m.is_fd, bytes(m.data)) for m in kinds()[:4]]


def test_a_run_log_reads_as_python_can_messages(tmp_path):
    p = subprocess.run([PY, "-m", "mwov_hil", "run", "-i", "virtual", "--lockstep", "--drives", "odrive", "--duration",
                        "0.3", "-q", "--log-dir", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    log = next(tmp_path.glob("*.mcap"))
    from mwov_hil.log.mcap_read import read_summary, topic_counts

    counts = topic_counts(read_summary(log))
    msgs = list(can.LogReader(str(log)))
    assert len(msgs) == counts["/can/tx"] + counts["/can/rx"] > 0
    assert sum(not m.is_rx for m in msgs) == counts["/can/tx"]
    remote = [m for m in msgs if m.is_remote_frame]
    assert remote and all(m.dlc == 8 and not m.is_rx for m in remote)  # the ODrive heartbeat requests
    assert all(b.timestamp >= a.timestamp - 0.05 for a, b in zip(msgs, msgs[1:]))  # log-time order


def test_the_reader_refuses_a_bad_file_in_one_line(tmp_path):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap")
    with pytest.raises(ValueError, match="not an MCAP file"):
        can.LogReader(str(bad))


@pytest.mark.slow
@pytest.mark.realtime
def test_can_logger_records_a_live_run_and_can_player_plays_it_into_another_bus(tmp_path):
    """python-can's tools as separate processes on a live run's loopback bus: the logger writes every
    frame put on the wire (the bus's own count), the player plays them all into another bus."""
    from mwov_hil.bus.loopback import wire_frames

    base = tempfile.mkdtemp(prefix="pct-")
    env = dict(os.environ, MWOV_CAN_DIR=base, PYTHONUNBUFFERED="1")
    live, again = tmp_path / "live.mcap", tmp_path / "again.mcap"
    procs: list[subprocess.Popen] = []

    def logger(channel: str, out: Path) -> subprocess.Popen:
        # (SIGINT stops it: its default handler, set in the child whatever disposition the child inherits)
        lp = subprocess.Popen(python_m_with_sigint(PY, "can.logger", "-i", "loopback", "-c", channel, "-f", str(out)),
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        procs.append(lp)
        deadline = time.monotonic() + 60
        while not os.path.exists(os.path.join(base, channel, "bus")) and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(1.0)  # it reads from its first recv on
        return lp

    def stop(lp: subprocess.Popen) -> None:
        lp.send_signal(signal.SIGINT)
        lp.wait(60)

    try:
        lg = logger("live", live)
        run = subprocess.run(
            [
                PY,
                "-m",
                "mwov_hil",
                "run",
                "-i",
                "loopback",
                "-c",
                "live",
                "--emulator",
                "--lockstep",
                "--duration",
                "1",
                "-q",
                "--no-log",
            ],
            capture_output=True,
            text=True,
            env=env,
            timeout=300,
        )
        assert run.returncode == 0, run.stderr
        wire = wire_frames("live", base)
        stop(lg)
        n = sum(1 for _ in can.LogReader(str(live)))
        assert n == wire > 4000  # frames seen = frames sent (every member's)
        rec = logger("again", again)
        play = subprocess.run([PY, "-m", "can.player", "-i", "loopback", "-c", "again", str(live)],
                              capture_output=True, text=True, env=env, timeout=300)
        assert play.returncode == 0, play.stderr
        time.sleep(0.5)
        stop(rec)
        assert sum(1 for _ in can.LogReader(str(again))) == n
    finally:
        for lp in procs:
            if lp.poll() is None:
                lp.kill()
                lp.wait()
