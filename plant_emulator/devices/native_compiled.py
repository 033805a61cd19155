"""The native twin's 1 kHz period compiled (numba): the drivers' torque, the plant step and the four feedback frames.

`NativeDevices` (devices/native.py) keeps its drivers' state in two small arrays (`NativeDriver`'s fields are
views of them), so these kernels read and write it in place, with no per-driver Python:
- `period_step`: what `PlantEmulator.advance(1)` does for the native twin: each driver's applied torque
  (`NativeDriver.applied_torque`: zero unless enabled, clamped to the driver limit, the limited flag), the wheel
  sign, the plant's saturation (`Plant.saturate`) and its RK4 (`plant_compiled.rk4`, the same kernel), in the
  same operations in the same order, so the same state bit for bit;
- `feedback_encode`: what `NativeDevices.send_feedback` and `feedback_encoder` do for the four wheels: the
  status bits, the counter, the wrapped angle, the clamped velocity, the CRC-8 (protocol/crc.py), into one
  28-byte buffer, with the clamp and NaN counts handed back for `ClampStats`;
- `torque_rx`: what `FrameDecoder.decode` and `NativeDevices.handle_frame` do with a WheelTorqueCmd frame:
  length, CRC, then the rolling counter (protocol/e2e.py: stale, out of order, re-sync, skipped), then the
  torques of the enabled drivers; a result code per frame, the same counts as the decoder's;
- `period_native`: the three in one call, for the real-time period whose one frame is a torque command.

Rounding is Python's `round` (half to even): `np.rint` is that for every float the int64 holds; an angle of
2**62 counts or more (never a real wheel) is handed back to the Python encoder. The kernels are compiled once
into numba's on-disk cache beside this file (`warm()` says whether that is done), like the compiled plant.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from mwov_hil.model.plant_compiled import HAVE_COMPILED, rk4

if HAVE_COMPILED:  # pragma: no branch - depends on the environment
    import numba

    _njit: Any = numba.njit(cache=True, error_model="numpy", nogil=True)
else:  # pragma: no cover

    def _njit(fn: Any) -> Any:
        return fn


# the int64 driver array's columns (NativeDriver's fields)
STATE, FAULTS, LIMITED, RX_ERRORS = 0, 1, 2, 3
# feedback_encode's result array: the all-zero torque flag of period_step lives elsewhere (its return value)
RES_FALLBACK = 0  # an angle too large for int64 counts: nothing encoded, no counter moved
RES_CLAMPED_V = 1  # 4 entries: the velocity clamped (ClampStats.clamped[WheelFeedbackN.Velocity])
RES_NONFINITE_A = 5  # 4 entries: a NaN/inf angle sent as 0 (ClampStats.non_finite[...Angle])
RES_NONFINITE_V = 9  # 4 entries: a NaN velocity sent as 0 (ClampStats.non_finite[...Velocity])
RES_SIZE = 13
# torque_rx's result codes (FrameDecoder's counters)
RX_OK, RX_WRONG_DLC, RX_BAD_CRC, RX_STALE, RX_OUT_OF_ORDER = 0, 1, 2, 3, 4
# torque_rx's E2E state array: [last accepted counter or -1, last rejected out-of-order counter or -1, frames this
# one's counter jump says were lost]
E2E_LAST, E2E_REJECTED, E2E_SKIPPED = 0, 1, 2

_ANGLE_LIMIT = 2.0 ** 62  # |angle / LSB| from here on: the Python encoder (its ints have no width)


@_njit
def period_step(c: np.ndarray, s: np.ndarray, ua: np.ndarray, env: np.ndarray, n: int, h: float, plant_lim: float,
                drv: np.ndarray, cmd: np.ndarray, sign: np.ndarray, drv_lim: float) -> int:
    """One plant period of the native twin in place: drivers' torques -> saturate -> RK4 on s (11 floats).
    Returns 1 when the four drivers' torques are all zero (the emulator's zero-torque clock), else 0."""
    zero = 1
    for i in range(4):
        if drv[i, STATE] == 1:  # DriverState.ENABLED
            t = cmd[i]
            drv[i, LIMITED] = 1 if abs(t) > drv_lim else 0
            m = t if t < drv_lim else drv_lim  # Python's min(lim, t) and max(-lim, .), NaN included
            t = m if m > -drv_lim else -drv_lim
        else:
            drv[i, LIMITED] = 0
            t = 0.0
        u = sign[i] * t
        if u != 0.0:
            zero = 0
        if not np.isfinite(u):  # Plant.saturate
            u = 0.0
        ua[i] = plant_lim if u > plant_lim else (-plant_lim if u < -plant_lim else u)
    rk4(c, s, ua, env, n, h)
    return zero


@_njit
def _crc(tbl: np.ndarray, state: int, v: int, nbytes: int) -> int:
    crc = state
    for k in range(nbytes):
        crc = tbl[crc ^ ((v >> (8 * k)) & 0xFF)]
    return crc ^ 0xFF


@_njit
def feedback_encode(s: np.ndarray, drv: np.ndarray, counters: np.ndarray, sign: np.ndarray, pf: np.ndarray,
                    pi: np.ndarray, id_state: np.ndarray, tbl: np.ndarray, out: np.ndarray, res: np.ndarray) -> int:
    """The four WheelFeedback payloads (7 bytes each, wheel order) of state s into out (28 bytes).
    pf = (angle LSB, velocity LSB, velocity low, velocity high); pi = (angle shift, angle mask, velocity shift,
    velocity mask, raw low, raw high, status shift, status mask, counter shift); id_state: the CRC register after
    each frame's ID (protocol/crc.py `_ID_STATE`). Returns 0; 1: an angle for the Python encoder (nothing
    encoded, no counter moved); 2: clamp or NaN counts in res."""
    ka, kv, lov, hiv = pf[0], pf[1], pf[2], pf[3]
    sa, mska, sv, mskv, rlov, rhiv, ss, msks, cs = pi[0], pi[1], pi[2], pi[3], pi[4], pi[5], pi[6], pi[7], pi[8]
    for k in range(RES_SIZE):
        res[k] = 0
    for i in range(4):
        q = (sign[i] * s[i]) / ka
        if np.isfinite(q) and abs(q) >= _ANGLE_LIMIT:
            res[RES_FALLBACK] = 1
            return 1
    for i in range(4):
        st = 0  # NativeDriver.feedback_status
        state = drv[i, STATE]
        if state == 1:
            st = 1
        elif state == 2:
            st = 2
        if drv[i, LIMITED]:
            st |= 4
        if drv[i, FAULTS] & 1:  # DriverFault.COMMAND_TIMEOUT -> FeedbackStatus.CMD_TIMEOUT
            st |= 8
        v = (counters[i] & 0xF) << cs
        q = (sign[i] * s[i]) / ka
        if not np.isfinite(q):
            res[RES_NONFINITE_A + i] += 1
            raw = 0
        else:
            raw = int(np.rint(q))
        v |= (raw & mska) << sa
        x = sign[i] * s[4 + i]
        if x > hiv:
            res[RES_CLAMPED_V + i] += 1
            raw = rhiv
        elif x < lov:
            res[RES_CLAMPED_V + i] += 1
            raw = rlov
        elif x != x:
            res[RES_NONFINITE_V + i] += 1
            raw = 0
        else:
            raw = int(np.rint(x / kv))
        v |= (raw & mskv) << sv
        v |= (st & msks) << ss
        crc = _crc(tbl, id_state[i], v, 6)
        for k in range(6):
            out[7 * i + k] = (v >> (8 * k)) & 0xFF
        out[7 * i + 6] = crc
        counters[i] = (counters[i] + 1) % 16
    for k in range(RES_CLAMPED_V, RES_SIZE):
        if res[k]:
            return 2
    return 0


@_njit
def torque_rx(data: bytes, dlc: int, id_state: int, tbl: np.ndarray, e2e: np.ndarray, tp: np.ndarray,
              scale: float, drv: np.ndarray, nodes: np.ndarray, cmd: np.ndarray) -> int:
    """A WheelTorqueCmd frame's checks and effect: length, CRC, counter (E2EChecker.check_counter on e2e), then
    each enabled driver's torque command. tp = (shift 1..4, mask, sign bit, counter shift). Returns RX_*."""
    if len(data) != dlc:
        return RX_WRONG_DLC
    v = 0
    for k in range(dlc - 1):  # the payload without its CRC byte (56 bits: an int64 holds it)
        v |= int(data[k]) << (8 * k)
    if _crc(tbl, id_state, v, dlc - 1) != data[dlc - 1]:
        return RX_BAD_CRC
    counter = (v >> tp[6]) & 0xF
    e2e[E2E_SKIPPED] = 0
    last = e2e[E2E_LAST]
    if last >= 0:
        jump = (counter - last) % 16
        if jump == 0:
            return RX_STALE
        if jump > 7:  # MAX_DELTA
            prev = e2e[E2E_REJECTED]
            if prev < 0 or (counter - prev) % 16 != 1:
                e2e[E2E_REJECTED] = counter
                return RX_OUT_OF_ORDER
        elif jump > 1:
            e2e[E2E_SKIPPED] += jump - 1
    e2e[E2E_REJECTED] = -1
    e2e[E2E_LAST] = counter
    m, g = tp[4], tp[5]
    for i in range(4):
        if drv[i, STATE] == 1:
            sh = tp[nodes[i] - 1]
            cmd[i] = ((((v >> sh) & m) ^ g) - g) * scale
    return RX_OK


@_njit
def period_native(c: np.ndarray, s: np.ndarray, ua: np.ndarray, env: np.ndarray, n: int, h: float, plant_lim: float,
                  data: bytes, ki: np.ndarray, kf: np.ndarray, tbl: np.ndarray, e2e: np.ndarray, drv: np.ndarray,
                  cmd: np.ndarray, sign: np.ndarray, counters: np.ndarray, out: np.ndarray, res: np.ndarray) -> int:
    """`torque_rx`, `period_step` and `feedback_encode` in one call: the real-time period whose one frame is a torque
    command (nearly every period). ki = (DLC, CRC state of the command's ID, tp (7), nodes (4), pi (9), the feedback
    IDs' CRC states (4)); kf = (torque LSB, driver limit, pf (4)). Returns -RX_* for a frame the checks reject
    (nothing stepped, nothing encoded); else bit 0: the four torques are zero, bit 1: an angle for the Python
    encoder (nothing encoded), bit 2: clamp or NaN counts in res."""
    rx = torque_rx(data, ki[0], ki[1], tbl, e2e, ki[2:9], kf[0], drv, ki[9:13], cmd)
    if rx != RX_OK:
        return -rx
    zero = period_step(c, s, ua, env, n, h, plant_lim, drv, cmd, sign, kf[1])
    return zero | (feedback_encode(s, drv, counters, sign, kf[2:6], ki[13:22], ki[22:26], tbl, out, res) << 1)


def warm() -> bool:
    """Are the kernels in numba's on-disk cache (no compile to pay)? True without numba."""
    if not HAVE_COMPILED:
        return True
    try:
        return all(os.path.exists(k._cache._cache_file._index_path) for k in (period_step, feedback_encode, torque_rx,
                                                                            period_native))
    except AttributeError:  # (numba's cache layout is not public API: assume a compile)
        return False
