"""The plant emulator's native drivers (plant_emulator/devices/native.py) in-process on python-can's virtual
bus: real frames, no mocks."""

import uuid

import can
import pytest

from mwov_hil.protocol import (
    DRIVER_STATUS_IDS,
    HOST_COMMAND_ID,
    WHEEL_FEEDBACK_IDS,
    WHEEL_TORQUE_CMD_ID,
    Command,
    DriverFault,
    DriverState,
    FeedbackStatus,
    FrameDecoder,
    HostCommand,
    TorqueCommand,
    encode_host_command,
    encode_torque_command,
)
from mwov_hil.scenarios import load_scenario
from plant_emulator import EmulatorConfig, PlantEmulator


@pytest.fixture
def pair():
    ch = f"emu-{uuid.uuid4().hex}"
    eb, hb = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    emu = PlantEmulator(eb, load_scenario("case2"), EmulatorConfig())
    yield emu, hb
    eb.shutdown()
    hb.shutdown()


def host(bus, cmd, counter):
    bus.send(
        can.Message(
            arbitration_id=HOST_COMMAND_ID,
            data=encode_host_command(HostCommand(cmd, 0xF, counter)),
            is_extended_id=False,
        )
    )


def torque(bus, t, counter):
    bus.send(
        can.Message(
            arbitration_id=WHEEL_TORQUE_CMD_ID,
            data=encode_torque_command(TorqueCommand(t, counter)),
            is_extended_id=False,
        )
    )


def test_enable_torque_disable_cycle(pair):
    emu, hb = pair
    host(hb, Command.ENABLE, 0)
    emu.drain(now=0.0)
    assert all(d.state == DriverState.ENABLED for d in emu.devices.drivers) and emu.running
    torque(hb, (1.0, -2.0, 40.0, 0.5), 0)  # 40 N m is clamped by the codec to the protocol's +32
    emu.drain(now=0.001)
    # driver limit 30
    assert [d.applied_torque(emu.devices.limits.torque_limit_nm) for d in emu.devices.drivers] == [1.0, -2.0, 30.0, 0.5]
    assert emu.devices.drivers[2].limited
    host(hb, Command.DISABLE, 1)
    emu.drain(now=0.002)
    assert all(d.state == DriverState.DISABLED for d in emu.devices.drivers)
    assert [d.applied_torque(emu.devices.limits.torque_limit_nm) for d in emu.devices.drivers] == [0.0] * 4


def test_watchdog_trips_after_the_timeout_and_latches(pair):
    emu, hb = pair
    host(hb, Command.ENABLE, 0)
    emu.drain(now=10.0)
    torque(hb, (5.0, 5.0, 5.0, 5.0), 0)
    emu.drain(now=10.001)
    emu.devices.tick(10.001 + 0.0199, 0)
    assert emu.devices.watchdog_trips == 0
    emu.devices.tick(10.001 + 0.0201, 0)
    assert emu.devices.watchdog_trips == 1
    assert all(d.state == DriverState.FAULT and d.faults & DriverFault.COMMAND_TIMEOUT for d in emu.devices.drivers)
    assert [d.applied_torque(emu.devices.limits.torque_limit_nm) for d in emu.devices.drivers] == [0.0] * 4
    assert all(d.feedback_status() & FeedbackStatus.CMD_TIMEOUT for d in emu.devices.drivers)
    torque(hb, (5.0, 5.0, 5.0, 5.0), 1)  # a late command does not re-enable a faulted driver
    emu.drain(now=10.03)
    assert [d.applied_torque(emu.devices.limits.torque_limit_nm) for d in emu.devices.drivers] == [0.0] * 4
    host(hb, Command.CLEAR_FAULTS, 1)
    host(hb, Command.ENABLE, 2)
    emu.drain(now=10.04)
    assert all(d.state == DriverState.ENABLED and not d.faults for d in emu.devices.drivers)


def test_estop_is_a_latched_fault(pair):
    emu, hb = pair
    host(hb, Command.ENABLE, 0)
    host(hb, Command.EMERGENCY_STOP, 1)
    emu.drain(now=0.0)
    assert all(d.state == DriverState.FAULT and d.faults & DriverFault.ESTOP for d in emu.devices.drivers)
    host(hb, Command.ENABLE, 2)
    emu.drain(now=0.01)
    assert all(d.state == DriverState.FAULT for d in emu.devices.drivers)


def test_feedback_status_and_truth_frames_are_valid_protocol(pair):
    emu, hb = pair
    host(hb, Command.ENABLE, 0)
    emu.drain(now=0.0)
    for k in range(10):
        torque(hb, (2.0, 2.0, 2.0, 2.0), k + 1)
        emu.drain(now=0.001 * (k + 1))
        emu.advance(1)
        emu.send_feedback()
    dec = FrameDecoder()
    got = {}
    m = hb.recv(0.1)
    while m is not None:
        msg = dec.decode(m.arbitration_id, bytes(m.data))
        assert msg is not None, hex(m.arbitration_id)
        got.setdefault(m.arbitration_id, []).append(msg)
        m = hb.recv(0.0)
    assert all(len(got[i]) == 10 for i in WHEEL_FEEDBACK_IDS)
    assert len(got[0x300]) == 1  # ground truth every 10 plant steps
    assert all(i in got for i in DRIVER_STATUS_IDS)  # the state change was announced at once
    fb = got[WHEEL_FEEDBACK_IDS[0]][-1]
    assert fb.angle_rad == pytest.approx(emu.plant.state[0], abs=1e-4)
    assert fb.velocity_rad_s == pytest.approx(emu.plant.state[4], abs=2e-3)
    assert fb.status & FeedbackStatus.ENABLED
    assert dec.counters.rejected == 0


def test_garbage_frames_are_counted_not_raised(pair):
    emu, hb = pair
    for i in range(50):
        hb.send(can.Message(arbitration_id=WHEEL_TORQUE_CMD_ID, data=bytes([i] * 8), is_extended_id=False))
        hb.send(can.Message(arbitration_id=0x7FF, data=b"\x01", is_extended_id=False))
    emu.drain(now=0.0)
    c = emu.devices.decoder.counters
    assert c.received == 100 and c.accepted + c.rejected == 100 and c.unknown_id == 50


def test_the_truth_codec_is_ready_before_the_loop_for_every_drive_kind():
    # A fresh interpreter, as the emulator process is: the native DBC (cantools, ~10 ms to parse) used
    # to load at the first ground-truth frame, inside the real-time loop, when the drives are not
    # native: a 12 ms gap in the feedback that the host held as stale at t = 10 ms in every such run.
    import subprocess
    import sys

    code = (
        "import uuid, can\n"
        "from mwov_hil.drives.registry import build_config\n"
        "from mwov_hil.protocol.dbc import load_database\n"
        "from mwov_hil.scenarios import load_scenario\n"
        "from plant_emulator import EmulatorConfig, PlantEmulator\n"
        "bus = can.Bus(interface='virtual', channel=uuid.uuid4().hex)\n"
        "PlantEmulator(bus, load_scenario('case2'), EmulatorConfig(drives=build_config('odrive')))\n"
        "print(load_database.cache_info().currsize)\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.split() == ["1"], "the DBC is not loaded when the emulator is built"


def test_a_periods_feedback_goes_out_in_one_batch_on_the_loopback_bus():
    """On the loopback bus the four feedback frames (and the four heartbeats) of a period go out together:
    the host is woken once for them (one doorbell), and reads them in order; on other buses one by one."""
    import shutil
    import tempfile

    base = tempfile.mkdtemp(prefix="lbe-")  # short: AF_UNIX paths are limited to 107 bytes
    eb = can.Bus(interface="loopback", channel="e", base_dir=base)
    hb = can.Bus(interface="loopback", channel="e", base_dir=base, backlog=100)
    try:
        emu = PlantEmulator(eb, load_scenario("case2"), EmulatorConfig())
        assert hb.recv_batch(0.0) == []  # (reading: the emulator rings our doorbell from now on)

        def doorbells() -> int:
            n = 0
            try:
                while True:
                    hb._sock.recv(64)
                    n += 1
            except BlockingIOError:
                return n

        doorbells()
        emu.devices.send_status()
        emu.send_feedback()
        assert doorbells() == 2  # one for the four heartbeats, one for the four feedback frames
        got = hb.recv_batch(0.0)
        assert [m.arbitration_id for m in got] == [*DRIVER_STATUS_IDS, *WHEEL_FEEDBACK_IDS]
        dec = FrameDecoder(set(WHEEL_FEEDBACK_IDS) | set(DRIVER_STATUS_IDS))
        assert all(dec.decode(m.arbitration_id, bytes(m.data)) is not None for m in got)
        assert emu.frames_sent == 8 and emu.send_errors == 0
        # the period's frames go out without a can.Message each (send_classic_batch), the same frames
        sent: list = []
        real = eb.send_classic_batch
        emu._send_classic = lambda frames: (sent.append(list(frames)), real(frames))
        emu.send_feedback()
        assert [[i for i, _ in b] for b in sent] == [list(WHEEL_FEEDBACK_IDS)]
        assert [(m.arbitration_id, bytes(m.data)) for m in hb.recv_batch(0.5)] == sent[0]
    finally:
        eb.shutdown()
        hb.shutdown()
        shutil.rmtree(base, ignore_errors=True)


def test_the_loopback_drain_without_messages_takes_every_frame_as_the_message_drain_does():
    """On the loopback bus the emulator's drain takes plain classic frames as (stamp, ID, data), with no Message:
    over the same frames (enable, commands, a bad CRC, a short frame, an unknown ID, extended, remote and error
    frames, a disable) it counts, rejects, steps and answers exactly as the Message drain (recv_batch) does."""
    import shutil
    import tempfile

    good = encode_torque_command(TorqueCommand((0.5, -0.25, 0.125, 1.0), 1))
    script = [
        can.Message(arbitration_id=HOST_COMMAND_ID, data=encode_host_command(HostCommand(Command.ENABLE, 0xF, 0)),
                    is_extended_id=False),
        can.Message(arbitration_id=WHEEL_TORQUE_CMD_ID, data=good, is_extended_id=False),
        can.Message(arbitration_id=WHEEL_TORQUE_CMD_ID, data=good[:-1] + bytes([good[-1] ^ 0xFF]),
                    is_extended_id=False),  # bad CRC
        can.Message(arbitration_id=WHEEL_TORQUE_CMD_ID, data=good[:5], is_extended_id=False),  # short
        can.Message(arbitration_id=0x555, data=b"\x01\x02", is_extended_id=False),  # not the drivers'
        can.Message(arbitration_id=WHEEL_TORQUE_CMD_ID, data=good, is_extended_id=True),
        can.Message(arbitration_id=WHEEL_TORQUE_CMD_ID, is_remote_frame=True, dlc=8, is_extended_id=False),
        can.Message(arbitration_id=0x4, is_error_frame=True, data=bytes(8), is_extended_id=False),
        can.Message(arbitration_id=WHEEL_TORQUE_CMD_ID, data=encode_torque_command(TorqueCommand((2.0, 0, 0, 0), 2)),
                    is_extended_id=False),
        can.Message(arbitration_id=HOST_COMMAND_ID, data=encode_host_command(HostCommand(Command.DISABLE, 0x2, 1)),
                    is_extended_id=False),
    ]
    runs = []
    for message_path in (False, True):
        base = tempfile.mkdtemp(prefix="lbd-")
        eb = can.Bus(interface="loopback", channel="d", base_dir=base)
        hb = can.Bus(interface="loopback", channel="d", base_dir=base, backlog=1000)
        try:
            emu = PlantEmulator(eb, load_scenario("case2"), EmulatorConfig())
            assert emu._recv_frames is not None
            if message_path:
                emu._recv_frames = None  # the drain as it was: recv_batch's Messages, through handle()
            hb.recv_batch(0.0)
            out = []
            for k, msg in enumerate(script):
                hb.send(msg)
                done = emu.drain(1.0 + k * 1e-3)
                emu.advance(1)
                emu.send_feedback()
                out.append((done, [(m.arbitration_id, bytes(m.data)) for m in hb.recv_batch(0.0)]))
            d = emu.devices
            runs.append((out, emu.frames_rx, emu.other_frames, d.rx_rejected, emu.steps, list(emu.plant.state),
                         [(x.state, x.faults, x.torque_cmd_nm, x.rx_errors) for x in d.drivers], d.last_cmd_wall))
        finally:
            eb.shutdown()
            hb.shutdown()
            shutil.rmtree(base, ignore_errors=True)
    assert runs[0] == runs[1]
    out, rx, other, rejected, steps = runs[0][:5]
    assert rx == len(script) and other == 3 and rejected == 3 and steps > 0
    assert [done for done, _ in out] == [0, 1, 0, 0, 0, 0, 0, 0, 1, 0]
