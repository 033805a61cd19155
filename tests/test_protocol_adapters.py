"""Driver profiles behind one interface: native mwov, ODrive CANSimple, DJI C620."""

from __future__ import annotations

import math
import struct

import pytest

from mwov_hil.protocol import codec
from mwov_hil.protocol.adapters import DriverProfile, get_profile
from mwov_hil.protocol.adapters.dji_c620 import DjiC620Profile
from mwov_hil.protocol.adapters.odrive import OdriveProfile
from mwov_hil.protocol.decoder import FrameDecoder
from mwov_hil.protocol.messages import DriverFault, DriverState, DriverStatus, FeedbackStatus, WheelFeedback


def test_profiles_are_found_by_name() -> None:
    for name in ("mwov", "odrive", "dji_c620"):
        p = get_profile(name)
        assert isinstance(p, DriverProfile) and p.name == name
    assert get_profile("mwov").has_e2e and not get_profile("odrive").has_e2e and not get_profile("dji_c620").has_e2e
    with pytest.raises(ValueError, match="unknown driver profile"):
        get_profile("socketcan")


# ---- native ------------------------------------------------------------------------------------


def test_mwov_profile_sends_one_frame_with_rolling_counter_and_clamps() -> None:
    p = get_profile("mwov")
    rx = FrameDecoder()
    for k in range(18):
        frames = p.encode_torques([1.0, -2.0, 40.0, 0.5])
        assert [fid for fid, _ in frames] == [0x100]
        msg = rx.decode(*frames[0])
        assert msg is not None and msg.counter == k % 16 and msg.torques_nm == (1.0, -2.0, 31.9921875, 0.5)
    assert p.clamp_stats.clamped == {"WheelTorqueCmd.Torque3": 18}
    assert rx.counters.accepted == 18 and rx.counters.skipped == 0


def test_mwov_profile_unwraps_feedback_and_keeps_status() -> None:
    p = get_profile("mwov")
    out = []
    for k, angle in enumerate((837.0, 838.5, 839.9, 841.0)):  # crosses the 24-bit wrap at 838.86 rad
        fb = WheelFeedback(3, angle, 20.0, FeedbackStatus.ENABLED, k)
        out.append(p.decode(0x203, codec.encode_wheel_feedback(fb)))
    assert [m.wheel for m in out] == [3] * 4
    assert [m.angle_rad for m in out] == pytest.approx([837.0, 838.5, 839.9, 841.0])
    assert out[-1].velocity_rad_s == pytest.approx(20.0) and out[-1].status == FeedbackStatus.ENABLED
    st = DriverStatus(3, DriverState.FAULT, DriverFault.OVER_TEMPERATURE, 90, 24.0, 0x1234, 2, 0)
    assert p.decode(0x703, codec.encode_driver_status(st)) is None
    assert p.last_status[3].faults == DriverFault.OVER_TEMPERATURE
    assert p.decode(0x203, b"\x00" * 7) is None and p.decoder.counters.bad_crc == 1


# ---- ODrive ------------------------------------------------------------------------------------


def test_odrive_torque_frames() -> None:
    p = OdriveProfile(node_ids=(10, 11, 12, 13), gear_ratio=2.0, torque_limit_nm=20.0)
    frames = p.encode_torques([1.0, -3.0, math.nan, 50.0])
    assert [fid for fid, _ in frames] == [10 << 5 | 0x0E, 11 << 5 | 0x0E, 12 << 5 | 0x0E, 13 << 5 | 0x0E]
    assert [struct.unpack("<f", d)[0] for _, d in frames] == [0.5, -1.5, 0.0, 10.0]  # motor side = wheel / 2
    assert p.clamp_stats.non_finite == {"odrive.torque3": 1} and p.clamp_stats.clamped == {"odrive.torque4": 1}
    assert p.feedback_ids() == tuple(n << 5 | 0x009 for n in (10, 11, 12, 13))


def test_odrive_encoder_estimates_and_heartbeat() -> None:
    p = OdriveProfile(gear_ratio=2.0)
    m = p.decode(2 << 5 | 0x009, struct.pack("<ff", 3.0, -0.5))  # node 2 = wheel 2
    assert m is not None and m.wheel == 2 and m.status is None
    assert m.angle_rad == pytest.approx(3.0 * 2 * math.pi / 2) and m.velocity_rad_s == pytest.approx(-0.5 * math.pi)
    assert p.decode(2 << 5 | 0x001, struct.pack("<IBBBB", 0, 8, 0, 0, 0)) is None  # closed loop, no error
    assert p.decode(2 << 5 | 0x009, struct.pack("<ff", 3.0, 0.0)).status == FeedbackStatus.ENABLED
    p.decode(2 << 5 | 0x001, struct.pack("<IBBBB", 0x40, 1, 0, 0, 0))  # error, idle
    assert p.decode(2 << 5 | 0x009, struct.pack("<ff", 3.0, 0.0)).status == FeedbackStatus.FAULT
    junk = [(9 << 5 | 0x009, bytes(8)), (2 << 5 | 0x003, bytes(8)), (2 << 5 | 0x009, bytes(4)),
            (2 << 5 | 0x009, struct.pack("<ff", math.nan, 0.0)), ("x", bytes(8)), (2 << 5 | 0x009, 8)]
    assert all(p.decode(i, d) is None for i, d in junk)
    c = p.counters
    assert (c.received, c.accepted, c.heartbeats, c.ignored, c.malformed) == (11, 3, 2, 3, 3)
    assert c.received == c.accepted + c.heartbeats + c.ignored + c.malformed
    with pytest.raises(ValueError):
        OdriveProfile(node_ids=(1, 1, 2, 3))


# ---- DJI C620 ----------------------------------------------------------------------------------


def test_dji_current_frame_big_endian_with_clamping() -> None:
    p = DjiC620Profile()  # M3508: 0.3 N·m/A at the output, 16384 = 20 A
    (fid, data), = p.encode_torques([0.3, -0.3, 100.0, math.nan])
    assert fid == 0x200 and len(data) == 8
    assert struct.unpack(">4h", data) == (819, -819, 16384, 0)  # 1 A = 819.2 raw
    assert data[:2] == bytes([0x03, 0x33])  # big-endian
    assert p.clamp_stats.clamped == {"dji_c620.current3": 1} and p.clamp_stats.non_finite == {"dji_c620.current4": 1}


def test_dji_feedback_unwraps_rotor_angle_through_the_gearbox() -> None:
    p = DjiC620Profile(gear_ratio=19.0, torque_constant_nm_per_a=0.3)

    def fb(angle: int, rpm: int = 0, current: int = 0, temp: int = 40) -> bytes:
        return struct.pack(">HhhBx", angle, rpm, current, temp)

    m0 = p.decode(0x201, fb(8000))
    m1 = p.decode(0x201, fb(100, rpm=1900, current=8192, temp=41))  # 8000 -> 8192+100: +292 counts
    assert m0 is not None and m1 is not None and m1.wheel == 1
    assert m1.angle_rad - m0.angle_rad == pytest.approx(292 / 8192 * 2 * math.pi / 19.0)
    assert m1.velocity_rad_s == pytest.approx(1900 * 2 * math.pi / 60 / 19.0)
    assert m1.torque_nm == pytest.approx(10.0 * 0.3) and m1.temperature_c == 41.0
    assert p.decode(0x201, fb(8192)) is None and p.decode(0x205, fb(0)) is None and p.decode(0x202, b"\x00") is None
    c = p.counters
    assert (c.received, c.accepted, c.ignored, c.malformed) == (5, 2, 1, 2)
