"""`mwov-hil replay LOG --onto BUS`: a log's frames transmitted with their timing, open loop
(bus/playback.py). Correctness here (every frame, in order, never early); the timing error is a
benchmark figure (docs/logging.md), never asserted."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading

import can
import pytest

from mwov_hil.bus.playback import play

PY = sys.executable


def test_play_sends_every_frame_in_order_never_before_its_time():
    base = tempfile.mkdtemp(prefix="pb-")
    try:
        tx = can.Bus(interface="loopback", channel="pb", base_dir=base)
        rx = can.Bus(interface="loopback", channel="pb", base_dir=base)
        rx.recv(0)
        frames = [can.Message(timestamp=100.0 + k * 0.0005, arbitration_id=0x100 + k % 7, data=bytes([k % 256]),
                              is_extended_id=False) for k in range(400)]
        frames[10] = can.Message(timestamp=frames[10].timestamp, arbitration_id=0x001, is_remote_frame=True, dlc=8,
                                 is_extended_id=False)
        rep = play(tx, frames, rate=2.0)
        got = []
        m = rx.recv(1.0)
        while m is not None:
            got.append(m)
            m = rx.recv(0.2)
        tx.shutdown()
        rx.shutdown()
    finally:
        shutil.rmtree(base, ignore_errors=True)
    assert rep.frames == 400 and rep.send_errors == 0 and len(rep.errors_us) == 400
    assert min(rep.errors_us) >= 0  # a frame goes when its deadline has come, not before
    assert abs(rep.span_s - 399 * 0.0005 / 2.0) < 1e-9
    assert [(g.arbitration_id, g.is_remote_frame, bytes(g.data)) for g in got] == \
        [(f.arbitration_id, f.is_remote_frame, bytes(f.data)) for f in frames]
    with pytest.raises(ValueError):
        play(tx, frames, rate=0)


def test_replay_onto_a_bus_plays_a_run_log(tmp_path):
    r = subprocess.run([PY, "-m", "mwov_hil", "run", "-i", "virtual", "--lockstep", "--duration", "0.2", "-q",
                        "--log-dir", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    log = next(tmp_path.glob("*.mcap"))
    base = tempfile.mkdtemp(prefix="pb-")
    env = dict(os.environ, MWOV_CAN_DIR=base)
    try:
        got: list[can.Message] = []
        listener = can.Bus(interface="loopback", channel="onto", base_dir=base)
        listener.recv(0)
        stop = threading.Event()

        def read() -> None:
            while not stop.is_set():
                got.extend(listener.recv_batch(0.05))

        th = threading.Thread(target=read)
        th.start()
        p = subprocess.run([PY, "-m", "mwov_hil", "replay", str(log), "--onto", "loopback:onto", "--frames", "tx",
                            "--json"], capture_output=True, text=True, env=env, timeout=300)
        stop.set()
        th.join()
        got.extend(listener.recv_batch(0.5))
        listener.shutdown()
    finally:
        shutil.rmtree(base, ignore_errors=True)
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout)
    from mwov_hil.log.mcap_read import read_summary, topic_counts

    n_tx = topic_counts(read_summary(log))["/can/tx"]
    assert res["frames"] == n_tx == len(got) > 0 and set(res["timing_error_us"]) == {"p50_us", "p99_us", "max_us"}
    from inproc import cli  # a refusal before any bus opens: the entry point in this process

    bad = cli("replay", str(log), "--onto", "nocolon")
    assert bad.returncode == 2 and "INTERFACE:CHANNEL" in bad.stderr
