"""AngleUnwrapper: the 24-bit wrapped feedback angle becomes a continuous multi-turn angle."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mwov_hil.protocol import codec
from mwov_hil.protocol.messages import FeedbackStatus, WheelFeedback
from mwov_hil.protocol.unwrap import AngleUnwrapper


def _through_the_wire(angle: float) -> float:
    fb = WheelFeedback(1, angle, 0.0, FeedbackStatus(0), 0)
    return codec.decode_wheel_feedback(1, codec.encode_wheel_feedback(fb)).angle_rad


def test_unwraps_across_the_24_bit_boundary_in_both_directions() -> None:
    u = AngleUnwrapper()
    assert u.angle_rad is None
    assert u.update(_through_the_wire(838.0)) == pytest.approx(838.0)
    assert _through_the_wire(839.0) < 0  # the wire value wrapped ...
    assert u.update(_through_the_wire(839.0)) == pytest.approx(839.0)  # ... the unwrapped one did not
    assert u.update(_through_the_wire(0.5)) == pytest.approx(0.5)  # 838.5 rad back in one step: < half range
    assert u.counts == 5000
    # a step of more than half the range (838.86 rad) is ambiguous: it is taken the short way round
    assert u.update(_through_the_wire(0.5 + 840.0)) == pytest.approx(0.5 + 840.0 - 1677.7216)


def test_long_run_at_top_speed_stays_exact() -> None:
    """65 rad/s at 1 kHz for 60 s: 3900 rad = 2.3 wraps; integer counts, so no drift."""
    u = AngleUnwrapper()
    t = np.arange(60_000) * 1e-3
    truth = -5.0 + 65.0 * t
    out = np.array([u.update(_through_the_wire(a)) for a in truth[::7]])  # every 7th frame: lost frames are fine
    assert np.max(np.abs(out - truth[::7])) <= 0.5e-4 + 1e-12 * 4000


@settings(max_examples=100, deadline=None)
@given(st.floats(-800, 800), st.lists(st.floats(-800, 800), min_size=1, max_size=50))
def test_any_path_with_steps_below_half_range_is_recovered(start: float, steps: list[float]) -> None:
    u = AngleUnwrapper()
    angle = start
    u.update(_through_the_wire(angle))
    for s in steps:
        angle += s
        got = u.update(_through_the_wire(angle))
        assert got == pytest.approx(angle, abs=0.5e-4 * (1 + 1e-6) + 1e-12 * abs(angle))


def test_other_encoder_widths_and_reset() -> None:
    u = AngleUnwrapper(bits=13, lsb_rad=2 * math.pi / 8192)  # DJI rotor angle
    u.update_counts(8190)
    assert u.update_counts(2) == pytest.approx(-4 * 2 * math.pi / 8192 + 2 * 2 * math.pi / 8192 * 3)  # 8190 -> 8194
    u.reset()
    assert u.angle_rad is None and u.update_counts(100) == pytest.approx(100 * 2 * math.pi / 8192)
    with pytest.raises(ValueError):
        AngleUnwrapper(bits=1)


def test_peek_predicts_update_without_changing_state():
    from mwov_hil.protocol.unwrap import AngleUnwrapper

    u = AngleUnwrapper()
    for a in (0.0, 800.0, -800.0, 12.3456, 838.8, -838.8, 5.0):
        p = u.peek(a)
        assert u.peek(a) == p  # no side effect
        assert u.update(a) == p
