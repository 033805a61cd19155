"""The native drive's feedback step compiled (numba): up to four WheelFeedback frames in one call.

`NativeDrive.poll`'s Python path, per WheelFeedback frame: FrameDecoder's checks (ID, DLC, CRC-8 over ID +
payload, the rolling counter), the unpack, the angle unwrap (AngleUnwrapper.peek/update) and the
plausibility filter (Plausibility.check), then the sample into its WheelState. `feedback4` does the
arithmetic of all of that for the frames of a cycle, on state arrays the drive keeps, for the frames it is
sure of: a frame of a known feedback ID, of the DBC's length, with a good CRC, whose counter is the last
accepted one + 1, of a wheel with a previous sample that the filter accepts. It passes over frames of other
IDs (heartbeats, other nodes' frames: the Python path's) and stops at the first feedback frame that is anything
else (a first frame, a gap, a fault of any kind), leaving it and every later frame to the Python path, which
reports it with its reasons, counts and events as always. So the fused step changes no decision: it only takes
the frames whose outcome has no branch the Python path would report.

The same bits: the unpack is codec._builder's integer arithmetic and `raw * scale`; the unwrap is
AngleUnwrapper's integer arithmetic (its `round(raw * scale / lsb)` is `raw` for every 24-bit raw when the
scale is the lsb, which the drive checks and tests/test_native_rx.py proves for all 2^24 values); the filter's
comparisons are Plausibility.check's, in its order; numba fuses no multiply-add (fastmath off).

State, per node slot k = node - 1 (`si` int64, `sf` float64; `layout` below says where): the last accepted
counter and the last out-of-order one (E2EChecker), the unwrapper's last wrapped count and multi-turn total,
the filter's cycle, run and whether it has a sample, its angle and velocity; the outputs (angle, velocity,
status bits, counter) of the frames taken; the layout constants of the DBC and the filter's limits.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from mwov_hil.drives.plausibility import MARGIN_RAD, MARGIN_RAD_S
from mwov_hil.protocol.crc import CRC8_INIT, CRC8_TABLE, CRC8_XOROUT

#: numba is there and not switched off (numba itself is imported by `compiled_step`, not here: the drives'
#: modules are imported by every command)
HAVE_COMPILED = not (os.environ.get("MWOV_HIL_NO_NUMBA")
                     or os.environ.get("MWOV_HIL_NATIVE_RX", "").lower() == "python")
if HAVE_COMPILED:
    import importlib.util

    HAVE_COMPILED = importlib.util.find_spec("numba") is not None

#: CAN ID of node 1's WheelFeedback (nodes 1..4 are 0x201..0x204: checked by the drive against the DBC)
FEEDBACK_BASE = 0x201

# int64 state, per node slot k at 16 * k + ...
I_LAST, I_REJ, I_ULAST, I_UTOTAL, I_PCYCLE, I_PHAS, I_PRUN, I_STATUS, I_COUNTER = range(9)
# ... and the layout, per node (the same for every node of mwov.dbc, kept per node all the same)
I_DLC, I_CSHIFT, I_SA, I_MA, I_GA, I_SW, I_MW = range(9, 16)
# (the velocity sign bit, the status field and the unwrapper's span follow the four slots)
I_GW, I_SS, I_MS, I_SPAN = 64, 68, 72, 76
N_I = 80
# float64 state, per node slot k at 8 * k + ...
F_PANGLE, F_PVEL, F_ANGLE, F_VEL, F_SIGN, F_KA, F_KW, F_LSB = range(8)
# the filter's limits per node at 32 + 4 * k: dt, max speed, max accel
F_DT, F_MAXS, F_MAXA = 32, 33, 34
N_F = 48

def _take(cid: int, d: Any, si: np.ndarray, sf: np.ndarray, cycle: int, table: np.ndarray) -> bool:
    """One frame: True (state updated, outputs written) when it is a frame the fused step is sure of."""
    k = cid - 0x201
    if k < 0 or k > 3:
        return False
    b = 16 * k
    n = len(d)
    if n != si[b + I_DLC]:
        return False
    # CRC-8 J1850 over the ID (2 bytes LE) then the payload without its CRC byte (protocol/crc.py frame_crc)
    crc = table[CRC8_INIT ^ (cid & 0xFF)]
    crc = table[crc ^ ((cid >> 8) & 0xFF)]
    v: Any = 0
    for j in range(n - 1):
        x = d[j]
        crc = table[crc ^ x]
        v |= np.int64(x) << (8 * j)
    if (crc ^ CRC8_XOROUT) != d[n - 1]:
        return False
    v |= np.int64(d[n - 1]) << (8 * (n - 1))
    ctr = (v >> si[b + I_CSHIFT]) & 0xF
    last = si[b + I_LAST]
    if last < 0 or ((ctr - last) & 0xF) != 1:  # a first frame, stale, a gap or out of order: the Python path
        return False
    ga = si[b + I_GA]
    rawa = (((v >> si[b + I_SA]) & si[b + I_MA]) ^ ga) - ga
    gw = si[I_GW + k]
    raww = (((v >> si[b + I_SW]) & si[b + I_MW]) ^ gw) - gw
    f = 8 * k
    velocity = raww * sf[f + F_KW]
    # AngleUnwrapper.peek: counts = round(angle / lsb) & (span - 1), which is raw & (span - 1) here
    ulast = si[b + I_ULAST]
    if ulast < 0 or si[b + I_PHAS] == 0:
        return False
    span = si[I_SPAN + k]
    half = span >> 1
    counts = rawa & (span - 1)
    total = si[b + I_UTOTAL] + ((counts - ulast + half) & (span - 1)) - half
    s = sf[f + F_SIGN]
    angle = s * (total * sf[f + F_LSB])
    velocity = s * velocity
    # Plausibility.check, judged by cycles (the native drive gives no window)
    dc = cycle - si[b + I_PCYCLE]
    e = (dc if dc > 1 else 1) * sf[F_DT + 4 * k]
    if (abs(angle - sf[f + F_PANGLE]) > sf[F_MAXS + 4 * k] * e + MARGIN_RAD
            or abs(velocity - sf[f + F_PVEL]) > sf[F_MAXA + 4 * k] * e + MARGIN_RAD_S):
        return False
    si[b + I_LAST] = ctr
    si[b + I_REJ] = -1
    si[b + I_ULAST] = counts
    si[b + I_UTOTAL] = total
    si[b + I_PCYCLE] = cycle
    si[b + I_PRUN] = 0
    si[b + I_STATUS] = (v >> si[I_SS + k]) & si[I_MS + k]
    si[b + I_COUNTER] = ctr
    sf[f + F_PANGLE] = angle
    sf[f + F_PVEL] = velocity
    sf[f + F_ANGLE] = angle
    sf[f + F_VEL] = velocity
    return True


def feedback4(n: int, a: int, b: int, c: int, d: int, da: Any, db: Any, dc: Any, dd: Any, si: np.ndarray,
              sf: np.ndarray, cycle: int, table: np.ndarray) -> int:
    """The first `n` (<= 4) of the frames (a, da), (b, db), (c, dc), (d, dd). A frame of another ID than the
    feedback's is passed over (the Python path's: a heartbeat, another node's frame); a feedback frame is taken
    when the step is sure of it (module docstring); at the first feedback frame it is not sure of it stops, and
    leaves that frame and every later one to the Python path. One frame a node per call (a second is left too).
    Returns: bit j (0..3) frame j taken; bit 4 + k node k + 1 had one; bit 8 it stopped at a feedback frame."""
    taken = 0
    nodes = 0
    for j in range(n):
        if j == 0:
            cid, x = a, da
        elif j == 1:
            cid, x = b, db
        elif j == 2:
            cid, x = c, dc
        else:
            cid, x = d, dd
        k = cid - FEEDBACK_BASE
        if k < 0 or k > 3:
            continue
        if nodes & (1 << k) or not _take(cid, x, si, sf, cycle, table):
            return taken | nodes << 4 | 256
        nodes |= 1 << k
        taken |= 1 << j
    return taken | nodes << 4


_READY: list[Any] = []


def _dispatcher() -> Any:
    """`feedback4` and `_take` under numba (cached on disk beside this file), made once."""
    if not _READY:
        import numba

        g = globals()
        g["_take"] = numba.njit(cache=True)(_take)  # (feedback4 calls the compiled one)
        _READY.append(numba.njit(cache=True)(feedback4))
    return _READY[0]


def warm() -> bool:
    """Is the compiled step in numba's on-disk cache (no compile to pay)? True without numba."""
    if not HAVE_COMPILED:
        return True
    try:
        return os.path.exists(_dispatcher()._cache._cache_file._index_path)
    except AttributeError:  # (numba's cache layout is not public API: assume a compile)
        return False


def compiled_step() -> Any:
    """`feedback4` compiled (or loaded from the cache) for the argument types the drive passes, with further
    compiles switched off (a call with other types raises TypeError, and the drive takes the Python path);
    None without numba."""
    if not HAVE_COMPILED:
        return None
    k = _dispatcher()
    if not k.signatures:
        si, sf = np.full(N_I, -1, dtype=np.int64), np.zeros(N_F)
        k(0, 0x201, 0x202, 0x203, 0x204, b"", b"", b"", b"", si, sf, 0, TABLE)
        k.disable_compile()
    return k


#: CRC8_TABLE as the kernel reads it
TABLE = np.array(CRC8_TABLE, dtype=np.int64)
