"""The native drive after a whole-host freeze in real time: the plausibility filter judges the first sample over
the time that passed, not over the one control cycle the count moved (drives/base.py `credit_freeze`).

A freeze after the pacer's wake-up and before the poll stops the cycle count while the plant (the emulator, a real
drive) moves on; judged over 1 ms, a wheel's honest 25 ms of motion was rejected three times and then taken as a
moved position reference (a false re-synchronisation, its jump lost to the odometry). Both receive paths (the
compiled step and the Python reference) are checked, and the control cases: the same jump with no freeze is still
rejected, and lockstep (where a host stall moves no plant time) is judged by cycles as before.
"""

from __future__ import annotations


import pytest

from mwov_hil.drives import native_rx
from mwov_hil.drives.config import DriveConfig, WheelMap
from mwov_hil.drives.native import NativeDrive
from mwov_hil.protocol import WHEEL_FEEDBACK_IDS, FeedbackStatus, WheelFeedback, encode_wheel_feedback
from test_native_rx import ScriptIO  # (the drive's FrameIO reduced to recv_frames, one cycle's frames a call)

SPEED = 20.0  # rad/s: every wheel turning steadily


def _run(fused: bool, lockstep: bool, freeze_s: float) -> tuple[NativeDrive, list[str]]:
    """20 cycles at 1 kHz, then one poll `freeze_s` late (the cycle count one more) whose samples moved as the
    wheel did in that time, then 5 more cycles."""
    if fused and not native_rx.HAVE_COMPILED:
        pytest.skip("numba is not installed")
    io = ScriptIO()
    events: list[str] = []
    cfg = DriveConfig("native", WheelMap(ids=(1, 2, 3, 4), sign=(1, 1, 1, 1)), {"liveness_s": 0.5})
    d = NativeDrive(io, cfg, 0.001, lockstep=lockstep,  # type: ignore[arg-type]
                    on_event=lambda lv, t: events.append(t))
    if not fused:
        d._rx = None
    now = [10.0]
    d.clock = lambda: now[0]
    angle, ctr = 1.0, 0
    for k in range(26):
        dt = freeze_s + 1e-3 if k == 20 else 1e-3
        now[0] += dt
        angle += SPEED * dt
        io.next = [(WHEEL_FEEDBACK_IDS[n], encode_wheel_feedback(WheelFeedback(n + 1, angle, SPEED,
                                                                               FeedbackStatus(1), ctr)))
                   for n in range(4)]
        ctr = (ctr + 1) % 16
        assert d.poll(0.0, k) == 4
    d.rx_state_to_python()
    return d, events


@pytest.mark.parametrize("fused", [True, False], ids=["compiled", "python"])
def test_a_freeze_before_the_poll_is_judged_over_its_time(fused):
    d, events = _run(fused, lockstep=False, freeze_s=0.025)  # 0.52 rad in 26 ms: more than 70 rad/s x 1 ms + margin
    assert [p.rejected for p in d.plausible] == [0] * 4, events
    assert [p.resyncs for p in d.plausible] == [0] * 4, events
    assert d.freeze_credits == 1
    assert abs(d.wheels[0].angle_rad - (1.0 + SPEED * (0.026 + 0.025))) < 1e-3  # (the wheel's whole path, 26 polls)


@pytest.mark.parametrize("fused", [True, False], ids=["compiled", "python"])
def test_the_same_jump_without_the_time_is_still_rejected(fused):
    # lockstep: the host's stall moved no plant time, so the cycle count is the filter's clock, as before
    d, events = _run(fused, lockstep=True, freeze_s=0.025)
    assert [p.rejected for p in d.plausible] == [3] * 4
    assert [p.resyncs for p in d.plausible] == [1] * 4
    assert d.freeze_credits == 0
    assert any("the position jumped" in e for e in events)
