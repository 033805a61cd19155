"""The native drive's compiled feedback step (drives/native_rx.py) against its Python path, bit for bit.

Two NativeDrives read the same randomised stream of cycles (good feedback, bad CRC, stale, repeated and
reordered counters, gaps, short and long frames, implausible jumps long enough to re-synchronise, heartbeats,
unknown IDs, bytearray data, a reset E2E check): one with the fused step, one with the Python path alone. After
every poll their returns, wheels, feedback status, decoder counters, E2E, unwrapper and filter state and events
must be equal, and the fused step must have taken most of the good frames (else it would test nothing).
"""

from __future__ import annotations

import dataclasses
import math
import random
import struct
from typing import Any

import numpy as np
import pytest

from mwov_hil.drives import native_rx
from mwov_hil.drives.config import DriveConfig, WheelMap
from mwov_hil.drives.native import NativeDrive
from mwov_hil.protocol import (DRIVER_STATUS_IDS, WHEEL_FEEDBACK_IDS, DriverFault, DriverState, DriverStatus,
                               FeedbackStatus, WheelFeedback, encode_driver_status, encode_wheel_feedback)
from mwov_hil.protocol.codec import _field, frame_builders
from mwov_hil.protocol.unwrap import ANGLE_BITS, ANGLE_LSB_RAD

pytestmark = pytest.mark.skipif(not native_rx.HAVE_COMPILED, reason="numba is not installed")


class ScriptIO:
    """The drive's FrameIO, reduced to what poll reads: each recv_frames call returns the next cycle's frames."""

    def __init__(self) -> None:
        self.next: list[tuple[Any, Any]] = []

    def recv_frames(self, timeout_s: float = 0.0) -> list[tuple[Any, Any]]:
        out, self.next = self.next, []
        return out


def _drive(fused: bool, events: list[tuple[str, str]]) -> tuple[NativeDrive, ScriptIO]:
    io = ScriptIO()
    cfg = DriveConfig("native", WheelMap(ids=(3, 1, 4, 2), sign=(1, -1, -1, 1)),
                      {"check_protocol": True, "liveness_s": 0.5})
    d = NativeDrive(io, cfg, 0.001, on_event=lambda lv, t: events.append((lv, t)))  # type: ignore[arg-type]
    d.clock = lambda: 1.5  # (the stamp is the poll's time: the same for both)
    if not fused:
        d._rx = None
    else:
        assert d._rx is not None
        calls = d.fused_taken = [0]  # type: ignore[attr-defined]
        kernel = d._rx

        def counting(*a: Any) -> int:
            r = kernel(*a)
            calls[0] += bin(r & 15).count("1")  # (bit j: frame j taken)
            return r

        d._rx = counting
    return d, io


def _state(d: NativeDrive) -> tuple[Any, ...]:
    d.rx_state_to_python()
    e = d.decoder.e2e
    return (
        [dataclasses.astuple(w) for w in d.wheels],
        [int(s) for s in d.fb_status],
        d.decoder.counters.as_dict(),
        dict(e._last), dict(e._rejected), dict(e.skipped), e.skipped_total,
        [(u._last, u._total) for u in d.unwrap],
        [dataclasses.astuple(p) for p in d.plausible],
        list(d.status), list(d.heartbeats), list(d.heartbeat_cycle),
    )


def _stream(seed: int, cycles: int) -> list[list[tuple[Any, Any]]]:
    """Frames per cycle: mostly the four nodes' feedback, with every fault the receive path knows."""
    rng = random.Random(seed)
    angle = [rng.uniform(-800, 800) for _ in range(4)]
    vel = [rng.uniform(-60, 60) for _ in range(4)]
    ctr = [rng.randrange(16) for _ in range(4)]
    hb = [0] * 4
    out: list[list[tuple[Any, Any]]] = []
    for k in range(cycles):
        frames: list[tuple[Any, Any]] = []
        nodes = [0, 1, 2, 3]
        if rng.random() < 0.1:
            rng.shuffle(nodes)
        for n in nodes:
            r = rng.random()
            if r < 0.003:
                continue  # a frame lost: the next one's counter jumps
            vel[n] = max(-65.0, min(65.0, vel[n] + rng.uniform(-3, 3)))
            angle[n] += vel[n] * 1e-3
            if rng.random() < 0.0015:
                angle[n] += rng.uniform(1.0, 9.0)  # the position reference moved for good: a re-synchronisation
            a, v = angle[n], vel[n]
            if r < 0.01:
                a += rng.choice((-1, 1)) * rng.uniform(0.2, 5.0)  # implausible jump (the filter rides through)
            elif r < 0.013:
                v = -v  # implausible speed step
            status = FeedbackStatus(rng.choice((1, 1, 1, 1, 5, 3, 9, 0)) if rng.random() < 0.05 else 1)
            data = encode_wheel_feedback(WheelFeedback(n + 1, a, v, status, ctr[n]))
            ctr[n] = (ctr[n] + 1) % 16
            cid = WHEEL_FEEDBACK_IDS[n]
            r2 = rng.random()
            if r2 < 0.004:
                data = data[:-1] + bytes([data[-1] ^ 0x5A])  # bad CRC
            elif r2 < 0.007:
                data = data[:5]  # short frame
            elif r2 < 0.009:
                data = data + b"\x00"  # long frame
            elif r2 < 0.012:
                frames.append((cid, data))  # a repeat (stale)
            elif r2 < 0.014:
                ctr[n] = (ctr[n] + rng.randrange(9, 16)) % 16  # a counter far back: out of order (then re-sync)
            elif r2 < 0.016:
                data = bytearray(data)
            elif r2 < 0.018:
                cid = np.int64(cid)  # a numpy ID (not the kernel's type: the Python path)
            frames.append((cid, data))
        if rng.random() < 0.02 and frames:
            i, j = rng.randrange(len(frames)), rng.randrange(len(frames))
            frames[i], frames[j] = frames[j], frames[i]  # reordered within the cycle
        if k % 100 == 50:
            for n in range(4):
                st = DriverStatus(n + 1, DriverState.ENABLED if rng.random() < 0.9 else DriverState.FAULT,
                                  DriverFault(rng.choice((0, 0, 2, 8))), 30, 24.0, 0x2910, 0, hb[n])
                hb[n] = (hb[n] + 1) % 16
                frames.insert(rng.randrange(len(frames) + 1), (DRIVER_STATUS_IDS[n], encode_driver_status(st)))
        if rng.random() < 0.005:
            frames.append((0x123, b"\x01\x02"))  # unknown ID
        if rng.random() < 0.003:
            frames = frames + frames[:2]  # a burst: more than four frames in one poll
        out.append(frames)
    return out


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_fused_feedback_step_equals_the_python_path(seed: int) -> None:
    ev_f: list[tuple[str, str]] = []
    ev_p: list[tuple[str, str]] = []
    fused, io_f = _drive(True, ev_f)
    python, io_p = _drive(False, ev_p)
    stream = _stream(seed, 6000)
    total = 0
    for k, frames in enumerate(stream):
        if k == 3000:  # a reset E2E check (as after the start-up settle): the next frame of each ID is a first
            for d in (fused, python):
                d.rx_state_to_python()
                d.decoder.e2e.reset()
        io_f.next, io_p.next = list(frames), list(frames)
        n_f, n_p = fused.poll(0.0, k), python.poll(0.0, k)
        assert n_f == n_p, k
        total += len(frames)
        if k % 7 == 0 or k == len(stream) - 1:
            assert _state(fused) == _state(python), k
        assert ev_f == ev_p, k
    c = python.decoder.counters
    # every fault kind happened, and the fused step took most of the frames
    assert min(c.bad_crc, c.stale, c.out_of_order, c.wrong_dlc, c.unknown_id, c.skipped) > 0, c
    assert min(p.rejected for p in python.plausible) > 0 and max(p.resyncs for p in python.plausible) > 0
    assert any(w.health.name != "OK" for w in python.wheels) or ev_p
    assert fused.fused_taken[0] > 0.8 * c.accepted, (fused.fused_taken[0], c.accepted)  # type: ignore[attr-defined]
    assert fused.fused_taken[0] < c.accepted  # the Python path took some: first frames, gaps, re-syncs


def test_the_kernels_unwrap_is_round_of_the_decoded_angle_for_every_24_bit_value() -> None:
    """AngleUnwrapper.peek counts round(raw * scale / lsb) & (span - 1); the kernel takes raw & (span - 1): the
    same for all 2^24 raw values when the DBC's Angle scale is the unwrapper's lsb (the drive checks it)."""
    fl = frame_builders()[WHEEL_FEEDBACK_IDS[0]][0]
    scale = fl.signal("Angle").scale
    assert scale == ANGLE_LSB_RAD and _field(fl, "Angle")[1] == (1 << ANGLE_BITS) - 1
    raw = np.arange(-(1 << (ANGLE_BITS - 1)), 1 << (ANGLE_BITS - 1), dtype=np.int64)
    q = (raw * scale) / ANGLE_LSB_RAD  # float64, as Python's float arithmetic
    assert np.array_equal(np.rint(q).astype(np.int64), raw)
    assert float(np.max(np.abs(q - raw))) < 0.25  # far from a half: every rounding rule gives raw


def test_other_argument_types_take_the_python_path_without_compiling() -> None:
    """The kernel compiles once for the drive's types and then refuses others (TypeError): the drive falls back."""
    k = native_rx.compiled_step()
    si, sf = np.full(native_rx.N_I, -1, dtype=np.int64), np.zeros(native_rx.N_F)
    with pytest.raises(TypeError):
        k(1, 0x201, 0x202, 0x203, 0x204, bytearray(7), b"", b"", b"", si, sf, 0, native_rx.TABLE)
    assert len(k.signatures) == 1
    ev: list[tuple[str, str]] = []
    d, io = _drive(True, ev)
    good = [(WHEEL_FEEDBACK_IDS[n], encode_wheel_feedback(WheelFeedback(n + 1, 0.1, 0.0, FeedbackStatus(1), c)))
            for c in (0, 1) for n in range(4)]
    io.next = good[:4]
    assert d.poll(0.0, 0) == 4  # first frames: the Python path
    io.next = [(cid, bytearray(x)) for cid, x in good[4:]]
    assert d.poll(0.0, 1) == 4 and d.decoder.counters.accepted == 8
    assert d.fused_taken[0] == 0  # type: ignore[attr-defined]
    assert math.isclose(d.wheels[1].angle_rad, -0.1) and struct.calcsize("q") == 8


@pytest.mark.parametrize("seed", [4, 5])
def test_fused_step_equals_the_python_path_over_any_split_into_polls(seed: int) -> None:
    """As in real time: a stream's frames split into polls of any size (none, part of a cycle, a burst after a
    stall), several polls a cycle and cycles skipped (overruns)."""
    rng = random.Random(seed)
    flat = [f for frames in _stream(seed, 3000) for f in frames]
    ev_f: list[tuple[str, str]] = []
    ev_p: list[tuple[str, str]] = []
    fused, io_f = _drive(True, ev_f)
    python, io_p = _drive(False, ev_p)
    at = k = polls = 0
    while at < len(flat):
        m = rng.choice((0, 1, 2, 3, 4, 4, 4, 4, 5, 8, 12, 40))
        io_f.next, io_p.next = flat[at:at + m], flat[at:at + m]
        at += m
        assert fused.poll(0.0, k) == python.poll(0.0, k), polls
        if polls % 5 == 0:
            assert _state(fused) == _state(python), polls
        assert ev_f == ev_p, polls
        k += rng.choice((0, 0, 1, 1, 1, 2, 5))
        polls += 1
    assert _state(fused) == _state(python)
    assert fused.fused_taken[0] > 0.5 * python.decoder.counters.accepted  # type: ignore[attr-defined]
