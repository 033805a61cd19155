"""`mwov-hil monitor`: per-ID rows, E2E rejections, error and remote frames and the measured load, from
frames with known stamps (BusMonitor) and through a real loopback bus and the command line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

import can
import pytest

from mwov_hil.monitor.catalog import Catalog
from mwov_hil.monitor.stats import BusMonitor
from mwov_hil.monitor.view import gauge, render, sparkline
from mwov_hil.protocol import codec
from mwov_hil.protocol.busload import bus_load
from mwov_hil.protocol.dbc import WHEEL_FEEDBACK_IDS, WHEEL_TORQUE_CMD_ID
from mwov_hil.protocol.messages import FeedbackStatus, TorqueCommand, WheelFeedback
from mwov_hil.protocol.stuffing import ERROR_FRAME_BITS, frame_bits_seen

ROOT = Path(__file__).resolve().parent.parent


def _native_second(mon: BusMonitor, t0: float, k0: int, n: int, rate: float = 1000.0) -> None:
    for k in range(k0, k0 + n):
        t = t0 + k / rate
        mon.feed(t, WHEEL_TORQUE_CMD_ID, codec.encode_torque_command(TorqueCommand((0.5, -0.5, 0.25, 0.0), k % 16)))
        for node in (1, 2, 3, 4):
            fb = WheelFeedback(node, 0.01 * k, 2.0, FeedbackStatus(0), k % 16)
            mon.feed(t + 2e-4, WHEEL_FEEDBACK_IDS[node - 1], codec.encode_wheel_feedback(fb))


def test_rows_rates_names_decoding_and_e2e_for_the_native_drives():
    cat = Catalog.from_drives("native", 1000.0, 1_000_000)
    mon = BusMonitor(cat)
    _native_second(mon, 100.0, 0, 2000)
    bad = bytearray(codec.encode_torque_command(TorqueCommand((0.0,) * 4, 3)))
    bad[-1] ^= 0xFF  # a broken CRC
    mon.feed(102.0005, WHEEL_TORQUE_CMD_ID, bytes(bad))
    mon.feed(102.0006, 0x7FF, b"", remote=True, dlc=2)
    mon.feed(102.0007, 0, b"", error=True)
    snap = mon.snapshot(102.001)
    rows = {r["id"]: r for r in snap["rows"]}
    cmd = rows[WHEEL_TORQUE_CMD_ID]
    assert cmd["name"] == "WheelTorqueCmd" and cmd["count"] == 2001 and cmd["expected_hz"] == 1000.0
    assert cmd["rate_hz"] == pytest.approx(1000.0, rel=0.01) and cmd["jitter_ms"] < 0.05
    assert cmd["e2e_checked"] == 2001 and cmd["e2e_rejected"] == 1 and snap["e2e_rejected"] == 1
    assert cmd["e2e_counter"] == 0 and cmd["e2e_missed"] == 0
    assert rows[0x201]["decoded"]["Velocity"] == pytest.approx(2.0, abs=0.01)  # decoded with the DBC
    assert rows[0x201]["decoded"]["Angle"] == pytest.approx(19.99, abs=0.01)
    assert rows[0x7FF]["remote"] == 1 and rows[0x7FF]["name"] == ""
    bus = snap["buses"]["can0"]
    assert bus["error_frames"] == 1 and bus["remote_frames"] == 1
    # the driver status and ground truth frames were never sent: said so
    assert {m["name"] for m in snap["missing"]} >= {"DriverStatus1", "GroundTruthPose"}


def test_frames_a_listener_missed_are_not_corruption():
    mon = BusMonitor(Catalog.from_drives("native", 1000.0, 1_000_000))
    sent = 0
    for k in range(200):
        if k % 20 in (5, 6, 7) or 100 <= k < 111:  # 3 frames missed now and then, and one gap of 11
            continue
        mon.feed(k / 1000, WHEEL_TORQUE_CMD_ID, codec.encode_torque_command(TorqueCommand((0.0,) * 4, k % 16)))
        sent += 1
    r = mon.snapshot(0.2)["rows"][0]
    assert r["e2e_rejected"] == 0 and r["count"] == sent
    assert r["e2e_missed"] + r["e2e_counter"] > 0 and r["e2e_missed"] >= 3 * 9


def test_stale_rows_and_the_measured_load_against_the_prediction():
    cat = Catalog.from_drives("native", 1000.0, 1_000_000)
    mon = BusMonitor(cat)
    _native_second(mon, 0.0, 0, 3000)
    snap = mon.snapshot(3.0005)
    assert not any(r["stale"] for r in snap["rows"])
    ld = snap["buses"]["can0"]["load"]
    assert ld["windows"] == 3
    # 1000 torque + 4000 feedback frames per second: the load of exactly those frames' bits
    pred = bus_load(1000.0, 1_000_000, [m for m in _sched("native") if m.per_cycle])
    assert pred.load_nominal_pct <= ld["mean_pct"] <= pred.load_worst_pct
    assert ld["predicted"]["nominal_pct"] == pytest.approx(cat.predicted.load_nominal_pct, abs=1e-3)
    later = mon.snapshot(3.5)  # nothing for 0.5 s: every row is stale, the open window nearly idle
    assert all(r["stale"] for r in later["rows"])


def _sched(kind):
    from mwov_hil.drives import build_config, get_drive_class

    return get_drive_class(kind).schedule(build_config(kind), 1000.0)


def test_a_batch_of_messages_counts_as_one_by_one():
    cat = Catalog.from_drives("native", 1000.0, 1_000_000)
    msgs = []
    for k in range(3000):
        t = 50.0 + k / 1000
        msgs.append(
            can.Message(
                timestamp=t,
                arbitration_id=WHEEL_TORQUE_CMD_ID,
                is_extended_id=False,
                channel="b",
                data=codec.encode_torque_command(TorqueCommand((0.1 * (k % 7), 0.0, 0.0, 0.0), k % 16)),
            )
        )
        if k % 100 == 0:
            msgs.append(
                can.Message(timestamp=t, arbitration_id=0x1ABCDE, is_extended_id=True, channel="b", data=b"\x01\x02")
            )
            msgs.append(can.Message(timestamp=t, arbitration_id=0x55, is_extended_id=False, is_remote_frame=True, dlc=3,
                                    channel="b"))
    one, many = BusMonitor(cat), BusMonitor(cat.__class__.from_drives("native", 1000.0, 1_000_000))
    for m in msgs:
        one.feed_message(m)
    for lo in range(0, len(msgs), 700):
        many.feed_messages(msgs[lo:lo + 700])
    a, b = one.snapshot(53.0), many.snapshot(53.0)
    assert a == b and a["buses"]["b"]["load"]["windows"] == 3 and a["buses"]["b"]["remote_frames"] == 30


def test_the_view_renders_and_its_pieces():
    from rich.console import Console

    mon = BusMonitor(Catalog.from_drives("native", 1000.0, 1_000_000))
    _native_second(mon, 0.0, 0, 1500)
    con = Console(width=160, record=True, file=open(os.devnull, "w"))
    con.print(render(mon.snapshot(1.5), "test"))
    text = con.export_text()
    assert "WheelTorqueCmd" in text and "predicted" in text and "E2E bad CRC/DLC" in text
    assert sparkline([0, 50, 100]) == " ▄█"
    g = gauge(50.0, {"b": 70.0}, width=10)
    assert g.count("█") == 5 and g[6] == "b"


def test_a_dbc_catalog_names_and_rates(tmp_path):
    from mwov_hil.protocol.dbc import DBC_PATH

    cat = Catalog.from_dbc(DBC_PATH, 1_000_000)
    assert cat.name(WHEEL_TORQUE_CMD_ID) == "WheelTorqueCmd"
    assert cat.expected[WHEEL_TORQUE_CMD_ID].rate_hz == pytest.approx(1000.0)
    bad = tmp_path / "x.dbc"
    bad.write_text("not a dbc")
    with pytest.raises(ValueError, match="cannot read DBC"):
        Catalog.from_dbc(bad, 1_000_000)


def _monitor(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mwov_hil", "monitor", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def test_bad_input_is_one_line_and_exit_2():
    from inproc import cli

    # the first as a real `python -m mwov_hil monitor`, the rest through its entry point in this process
    # (tests/inproc.py; all are refused before a bus is opened)
    for k, args in enumerate((["--duration", "-1", "--json"], ["--rate", "0", "--json"],
                              ["--drives", "nosuch", "--json"], ["--dbc", "/no/such.dbc", "--json"])):
        r = _monitor(*args) if k == 0 else cli("monitor", *args, cwd=ROOT)
        assert r.returncode == 2, (args, r.stderr)
        assert r.stderr.count("\n") == 1 and r.stderr.startswith("mwov-hil monitor: error:"), r.stderr


def test_a_monitor_in_this_process_counts_every_frame_of_a_loopback_channel():
    """The library object the command runs (monitor/session.py): once `open()` has joined the channel,
    every frame sent on it is counted, and the outcome carries the snapshot the command prints."""
    from mwov_hil.bus.factory import BusSpec
    from mwov_hil.monitor.session import Monitor, MonitorRequest

    spec = BusSpec("loopback", f"mon-{uuid.uuid4().hex[:8]}")
    watch = Monitor(MonitorRequest(spec, drives="native"))
    bus = None
    n = 200
    try:
        watch.open().start()
        bus = can.Bus(interface="loopback", channel=spec.channel)
        for k in range(n):
            data = codec.encode_torque_command(TorqueCommand((0.1, 0.2, 0.3, 0.4), k % 16))
            bus.send(can.Message(arbitration_id=WHEEL_TORQUE_CMD_ID, data=data, is_extended_id=False))
            bus.recv(0)  # a member reads now and then (it learns of members that join)
        end = time.monotonic() + 30  # a bound for a stuck reader, not a timing assertion
        while time.monotonic() < end and watch.error is None:
            rows = {r["id"]: r for r in watch.snapshot()["rows"]}
            if rows.get(WHEEL_TORQUE_CMD_ID, {}).get("count", 0) >= n:
                break
            time.sleep(0.05)
    finally:
        watch.close()
        if bus is not None:
            bus.shutdown()
    out = watch.outcome()
    assert out.exit_code == 0 and out.error is None
    rows = {r["id"]: r for r in out.snapshot["rows"]}
    assert rows[WHEEL_TORQUE_CMD_ID]["count"] == n and rows[WHEEL_TORQUE_CMD_ID]["e2e_rejected"] == 0
    assert out.snapshot["bus_spec"] == spec.describe() and out.snapshot["duration_s"] is None


def test_the_command_counts_every_frame_of_a_real_bus():
    """A sender on a loopback channel; `monitor --json` joined to it counts every frame and its bits."""
    ch = f"mon-{uuid.uuid4().hex[:8]}"
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "mwov_hil",
            "monitor",
            "-i",
            "loopback",
            "-c",
            ch,
            "--drives",
            "native",
            "--json",
            "--duration",
            "6",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    bus = None
    try:
        # wait until the monitor has joined the channel (its socket file appears)
        from mwov_hil.bus.loopback import default_base_dir

        d = default_base_dir() / ch
        end = time.monotonic() + 30
        while time.monotonic() < end and not (d.is_dir() and any(d.iterdir())):
            time.sleep(0.05)
        bus = can.Bus(interface="loopback", channel=ch)
        sent_bits, n = 0, 0
        for k in range(300):
            data = codec.encode_torque_command(TorqueCommand((0.1, 0.2, 0.3, 0.4), k % 16))
            bus.send(can.Message(arbitration_id=WHEEL_TORQUE_CMD_ID, data=data, is_extended_id=False))
            sent_bits += frame_bits_seen(WHEEL_TORQUE_CMD_ID, data)
            n += 1
            if k % 50 == 0:
                bus.send(can.Message(arbitration_id=0x123, is_remote_frame=True, dlc=4, is_extended_id=False))
                bus.send(can.Message(is_error_frame=True))
                sent_bits += frame_bits_seen(0x123, remote=True, dlc=4) + ERROR_FRAME_BITS
            time.sleep(0.002)
            bus.recv(0)  # a member reads now and then (it learns of members that join)
        out, err = p.communicate(timeout=60)
    finally:
        if bus is not None:
            bus.shutdown()
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0, err
    snap = json.loads(out)
    rows = {r["id"]: r for r in snap["rows"]}
    assert rows[WHEEL_TORQUE_CMD_ID]["count"] == n and rows[WHEEL_TORQUE_CMD_ID]["e2e_rejected"] == 0
    assert rows[0x123]["remote"] == 6
    b = snap["buses"][ch]
    assert b["error_frames"] == 6 and b["remote_frames"] == 6
    assert b["load"]["bits"] == sent_bits
