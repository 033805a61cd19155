"""Fast encode/decode of the protocol frames with plain integer arithmetic.

``encode_*`` take a message dataclass and return the frame payload (``bytes`` of the DBC length)
with the rolling counter (taken modulo 16 from the message) and the CRC-8 byte filled in. Physical
quantities outside the DBC range are *clamped* to it and NaN is sent as 0, both counted in a
:class:`~mwov_hil.protocol.clamp.ClampStats` (cantools would raise instead). The bytes equal what
cantools produces for the clamped values (tested bit-exact with hypothesis), except that cantools
does not fill the CRC.

Rounding is Python's ``round`` (half to even), exactly as cantools does, so that Python and cantools
agree bit for bit. Generated C (``--use-round``) uses C ``round`` (half away from zero): the two
differ only for values exactly half an LSB between two codes; both are within 0.5 LSB.

``decode_*`` / :func:`decode_message` are *unchecked*: they turn well-formed bytes into a message
without looking at CRC or counter. Use :class:`~mwov_hil.protocol.decoder.FrameDecoder` for frames
received from a bus: it checks length, CRC and counter, and never raises.
"""

from __future__ import annotations

import functools
import math
import operator
from collections.abc import Callable, Sequence

from .clamp import DEFAULT_CLAMP_STATS, ClampStats
from .crc import frame_crc
from .dbc import DRIVER_STATUS_IDS, GROUND_TRUTH_POSE_ID, HOST_COMMAND_ID, WHEEL_FEEDBACK_IDS, WHEEL_TORQUE_CMD_ID
from .layout import FrameLayout, layout_by_id, layouts
from .messages import (
    Command,
    DriverFault,
    DriverState,
    DriverStatus,
    FeedbackStatus,
    GroundTruthPose,
    HostCommand,
    Message,
    TorqueCommand,
    WheelFeedback,
)

__all__ = [
    "encode_host_command",
    "encode_torque_command",
    "encode_wheel_feedback",
    "encode_driver_status",
    "encode_ground_truth_pose",
    "encode_values",
    "feedback_encoder",
    "torque_command_encoder",
    "pack_raw",
    "decode_message",
    "decode_torque_command",
    "decode_wheel_feedback",
    "decode_driver_status",
    "decode_host_command",
    "decode_ground_truth_pose",
    "frame_builders",
    "MESSAGE_SIGNALS",
]

# Signal names, in the order the encode_* functions pass values; checked against the DBC order of
# each layout on first use so that a reordered DBC fails loudly instead of swapping fields.
MESSAGE_SIGNALS: dict[str, tuple[str, ...]] = {
    "HostCommand": ("Command", "NodeMask"),
    "WheelTorqueCmd": ("Torque1", "Torque2", "Torque3", "Torque4"),
    "WheelFeedback": ("Angle", "Velocity", "Status"),
    "DriverStatus": ("State", "Faults", "Temperature", "BusVoltage", "ProtocolVersion", "RxErrors"),
    "GroundTruthPose": ("X", "Y", "Phi"),
}

_BYTE: tuple[bytes, ...] = tuple(bytes((i,)) for i in range(256))
_STATUS_FLAGS: tuple[FeedbackStatus, ...] = tuple(FeedbackStatus(i) for i in range(16))


def _kind(name: str) -> str:
    return name.rstrip("0123456789")


@functools.cache
@functools.cache  # (checked once per name, as layouts() is compiled once: every frame sent asks for its layout)
def _layout(name: str) -> FrameLayout:
    fl = layouts()[name]
    expected = MESSAGE_SIGNALS[_kind(name)]
    got = tuple(s.name for s in fl.values)
    if got != expected:
        raise RuntimeError(f"DBC signal order of {name} is {got}, codec expects {expected}")
    return fl


def encode_values(
    fl: FrameLayout, values: Sequence[float | int], counter: int, stats: ClampStats | None = None
) -> bytes:
    """Encode the non-counter/CRC signals of ``fl`` (DBC order) plus counter and CRC into bytes.

    Per signal mode (see layout.py): ``clamp`` saturates at the DBC limits (counted) and sends NaN
    as 0 (counted); ``wrap`` takes the count modulo 2^length (NaN/inf -> 0, counted); ``exact``
    requires an integer in range (else ValueError/TypeError).
    """
    plan = fl.encode_plan
    if len(values) != len(plan):
        raise ValueError(f"{fl.name} needs {len(plan)} values, got {len(values)}")
    st = DEFAULT_CLAMP_STATS if stats is None else stats
    v = (operator.index(counter) & 0xF) << fl.counter_shift
    for (mode, shift, mask, lo, hi, raw_lo, raw_hi, scale, key), x in zip(plan, values):
        if mode == "clamp":
            if type(x) is not float:
                x = float(x)  # numpy scalars, ints, bools: compare and divide as float64
            if x > hi:
                st.clamped[key] += 1
                raw = raw_hi
            elif x < lo:
                st.clamped[key] += 1
                raw = raw_lo
            elif x != x:  # NaN: no nearest representable value; 0 is the safe torque
                st.non_finite[key] += 1
                raw = 0
            else:
                # Division, not multiplication by 1/scale: that is what cantools does -> same bytes.
                raw = round(x / scale)
        elif mode == "wrap":
            q = float(x) / scale
            if q != q or q in (math.inf, -math.inf):  # NaN, ±inf, or so huge that x/scale overflows
                st.non_finite[key] += 1
                raw = 0
            else:
                raw = round(q)  # masked below: modulo 2^length, like an encoder register
        else:  # exact
            try:
                raw = operator.index(x)  # type: ignore[arg-type]  # a float is refused here, on purpose
            except TypeError:
                raise TypeError(f"{key} must be an integer, got {x!r}") from None
            if not raw_lo <= raw <= raw_hi:
                raise ValueError(f"{key} = {raw} outside {raw_lo}..{raw_hi}")
        v |= (raw & mask) << shift
    payload = v.to_bytes(fl.dlc - 1, "little")
    return payload + _BYTE[frame_crc(fl.frame_id, payload)]


def pack_raw(fl: FrameLayout, raw: dict[str, int], fill_crc: bool = True) -> bytes:
    """Pack raw integer signal values (by name; missing = 0) into bytes; CRC computed if asked.

    No range handling: each raw value is masked to its width (two's complement). For vectors,
    tests and tools, not the hot path.
    """
    v = 0
    for sig in fl.signals:
        if sig.mode == "crc":
            continue
        v |= (operator.index(raw.get(sig.name, 0)) & sig.mask) << sig.start
    payload = v.to_bytes(fl.dlc - 1, "little")
    crc = frame_crc(fl.frame_id, payload) if fill_crc else operator.index(raw.get("CRC", 0)) & 0xFF
    return payload + _BYTE[crc]


# ---- encode, one function per message --------------------------------------------------------


# ---- specialised encoders for the 1 kHz frames -----------------------------------------------
# encode_values walks a layout's plan signal by signal (a loop, a tuple unpack and three mode tests per
# signal); the emulator sends four WheelFeedback frames and the host one WheelTorqueCmd every period, so
# these two take the plan's constants once and do encode_values' arithmetic written out: the same
# operations in the same order (same rounding, clamping, NaN/inf handling and counting), so the same
# bytes (tests/test_codec_specialised.py checks them against encode_values, clamps and NaN included).

FeedbackEncoder = Callable[[float, float, int, int], bytes]
TorqueEncoder = Callable[[float, float, float, float, int], bytes]


def feedback_encoder(node: int, stats: ClampStats | None = None) -> FeedbackEncoder:
    """``encode(angle_rad, velocity_rad_s, status, counter) -> bytes``: `encode_wheel_feedback` for one
    node (the same bytes and counts in ``stats``), without building a WheelFeedback."""
    fl = _layout(f"WheelFeedback{node}") if 1 <= node <= 4 else _bad_node(node)
    (ma, sa, mska, _, _, _, _, ka, keya), (mv, sv, mskv, lov, hiv, rlov, rhiv, kv, keyv), \
        (ms, ss, msks, _, _, rlos, rhis, _, keys) = fl.encode_plan
    if (ma, mv, ms) != ("wrap", "clamp", "exact"):
        raise RuntimeError(f"{fl.name}: signal modes {(ma, mv, ms)}, the specialised encoder wants wrap, clamp, exact")
    st = DEFAULT_CLAMP_STATS if stats is None else stats
    cs, fid, n, byte, crc, inf, ninf = fl.counter_shift, fl.frame_id, fl.dlc - 1, _BYTE, frame_crc, math.inf, -math.inf
    index = operator.index

    def encode(angle_rad: float, velocity_rad_s: float, status: int, counter: int) -> bytes:
        v = (index(counter) & 0xF) << cs
        q = float(angle_rad) / ka
        if q != q or q in (inf, ninf):
            st.non_finite[keya] += 1
            raw = 0
        else:
            raw = round(q)
        v |= (raw & mska) << sa
        x = velocity_rad_s
        if type(x) is not float:
            x = float(x)
        if x > hiv:
            st.clamped[keyv] += 1
            raw = rhiv
        elif x < lov:
            st.clamped[keyv] += 1
            raw = rlov
        elif x != x:
            st.non_finite[keyv] += 1
            raw = 0
        else:
            raw = round(x / kv)
        v |= (raw & mskv) << sv
        try:
            raw = index(status)
        except TypeError:
            raise TypeError(f"{keys} must be an integer, got {status!r}") from None
        if not rlos <= raw <= rhis:
            raise ValueError(f"{keys} = {raw} outside {rlos}..{rhis}")
        v |= (raw & msks) << ss
        payload = v.to_bytes(n, "little")
        return payload + byte[crc(fid, payload)]

    return encode


def torque_command_encoder(stats: ClampStats | None = None) -> TorqueEncoder:
    """``encode(t1, t2, t3, t4, counter) -> bytes``: `encode_torque_command` (the same bytes and counts in
    ``stats``), without building a TorqueCommand."""
    fl = _layout("WheelTorqueCmd")
    plan = fl.encode_plan
    if tuple(p[0] for p in plan) != ("clamp",) * 4 or len({(p[2], p[3], p[4], p[5], p[6], p[7]) for p in plan}) != 1:
        raise RuntimeError(f"{fl.name}: the specialised encoder expects four like clamped signals")
    _, _, mask, lo, hi, rlo, rhi, k, _ = plan[0]
    shifts = tuple(p[1] for p in plan)
    keys = tuple(p[8] for p in plan)
    st = DEFAULT_CLAMP_STATS if stats is None else stats
    cs, fid, n, byte, crc, index = fl.counter_shift, fl.frame_id, fl.dlc - 1, _BYTE, frame_crc, operator.index

    def one(x: float, i: int) -> int:  # (the rare path: a clamp or NaN, counted)
        if x > hi:
            st.clamped[keys[i]] += 1
            return rhi
        if x < lo:
            st.clamped[keys[i]] += 1
            return rlo
        st.non_finite[keys[i]] += 1
        return 0

    s1, s2, s3, s4 = shifts

    def encode(t1: float, t2: float, t3: float, t4: float, counter: int) -> bytes:
        v = (index(counter) & 0xF) << cs
        if type(t1) is not float:
            t1 = float(t1)
        if type(t2) is not float:
            t2 = float(t2)
        if type(t3) is not float:
            t3 = float(t3)
        if type(t4) is not float:
            t4 = float(t4)
        # in range (NaN fails both tests): encode_values' round(x / scale); else its clamp/NaN branch, in order
        r1 = round(t1 / k) if lo <= t1 <= hi else one(t1, 0)
        r2 = round(t2 / k) if lo <= t2 <= hi else one(t2, 1)
        r3 = round(t3 / k) if lo <= t3 <= hi else one(t3, 2)
        r4 = round(t4 / k) if lo <= t4 <= hi else one(t4, 3)
        v |= (r1 & mask) << s1 | (r2 & mask) << s2 | (r3 & mask) << s3 | (r4 & mask) << s4
        payload = v.to_bytes(n, "little")
        return payload + byte[crc(fid, payload)]

    return encode


def encode_host_command(msg: HostCommand, stats: ClampStats | None = None) -> bytes:
    """HostCommand (0x010, DLC 3). Command and NodeMask must be valid (else ValueError)."""
    return encode_values(_layout("HostCommand"), (int(msg.command), msg.node_mask), msg.counter, stats)


def encode_torque_command(msg: TorqueCommand, stats: ClampStats | None = None) -> bytes:
    """WheelTorqueCmd (0x100, DLC 8): torques in N·m clamped to [-32, 31.9921875], LSB 1/128 N·m."""
    t = msg.torques_nm
    if len(t) != 4:
        raise ValueError(f"TorqueCommand needs 4 torques, got {len(t)}")
    return encode_values(_layout("WheelTorqueCmd"), t, msg.counter, stats)


def encode_wheel_feedback(msg: WheelFeedback, stats: ClampStats | None = None) -> bytes:
    """WheelFeedback<node> (0x200+node, DLC 7).

    ``angle_rad`` may be multi-turn: it is sent modulo 2^24 counts of 1e-4 rad, like an encoder.
    ``velocity_rad_s`` is clamped to [-65.536, 65.534] rad/s.
    """
    fl = _layout(f"WheelFeedback{msg.node}") if 1 <= msg.node <= 4 else _bad_node(msg.node)
    return encode_values(fl, (msg.angle_rad, msg.velocity_rad_s, int(msg.status)), msg.counter, stats)


def encode_driver_status(msg: DriverStatus, stats: ClampStats | None = None) -> bytes:
    """DriverStatus<node> (0x700+node, DLC 8). Temperature (°C), bus voltage (V) and RxErrors saturate."""
    fl = _layout(f"DriverStatus{msg.node}") if 1 <= msg.node <= 4 else _bad_node(msg.node)
    values = (
        int(msg.state),
        int(msg.faults),
        msg.temperature_c,
        msg.bus_voltage_v,
        msg.protocol_version,
        msg.rx_errors,
    )
    return encode_values(fl, values, msg.counter, stats)


def encode_ground_truth_pose(msg: GroundTruthPose, stats: ClampStats | None = None) -> bytes:
    """GroundTruthPose (0x300, DLC 8): x, y (m, clamped to ±262 m), heading wrapped to [-π, π)."""
    return encode_values(_layout("GroundTruthPose"), (msg.x_m, msg.y_m, msg.phi_rad), msg.counter, stats)


def _bad_node(node: int) -> FrameLayout:
    raise ValueError(f"node must be 1..4, got {node!r}")


# ---- decode (unchecked) ----------------------------------------------------------------------

Builder = Callable[[int], Message]


def _enum_or_int(enum_cls: type, value: int):  # a CRC-valid frame may still carry an undefined code
    try:
        return enum_cls(value)
    except ValueError:
        return value


def _field(fl: FrameLayout, name: str) -> tuple[int, int, int]:
    """(shift, mask, sign) of a signal; raw = (((v >> shift) & mask) ^ sign) - sign sign-extends."""
    s = fl.signal(name)
    return s.start, s.mask, s.sign_bit


def _builder(fl: FrameLayout) -> Builder:
    """A function: little-endian payload integer -> message, one per message kind.

    Unpacking is written out per kind (closure constants from the DBC layout) rather than looping
    over signals: it halves the decode time, and decoding runs 4 kHz on the host. The scaling is
    ``raw * scale`` exactly as cantools computes it (tested bit-exact).
    """
    kind = _kind(fl.name)
    c0 = fl.counter_shift
    if kind == "WheelTorqueCmd":
        (s1, m1, g1), (s2, m2, g2), (s3, m3, g3), (s4, m4, g4) = (_field(fl, n) for n in MESSAGE_SIGNALS[kind])
        k1, k2, k3, k4 = (fl.signal(n).scale for n in MESSAGE_SIGNALS[kind])

        def torque(v: int) -> TorqueCommand:
            return TorqueCommand(
                (
                    ((((v >> s1) & m1) ^ g1) - g1) * k1,
                    ((((v >> s2) & m2) ^ g2) - g2) * k2,
                    ((((v >> s3) & m3) ^ g3) - g3) * k3,
                    ((((v >> s4) & m4) ^ g4) - g4) * k4,
                ),
                (v >> c0) & 0xF,
            )

        return torque
    if kind == "WheelFeedback":
        node = fl.frame_id - 0x200
        (sa, ma, ga), (sw, mw, gw), (ss, ms, _) = (_field(fl, n) for n in MESSAGE_SIGNALS[kind])
        ka, kw = fl.signal("Angle").scale, fl.signal("Velocity").scale
        flags = _STATUS_FLAGS

        def feedback(v: int) -> WheelFeedback:
            return WheelFeedback(
                node,
                ((((v >> sa) & ma) ^ ga) - ga) * ka,
                ((((v >> sw) & mw) ^ gw) - gw) * kw,
                flags[(v >> ss) & ms],
                (v >> c0) & 0xF,
            )

        return feedback
    # The 10 Hz / 100 Hz / event frames: the generic unpack is fast enough and simpler.
    i = {s.name: k for k, s in enumerate(fl.signals)}
    unpack = fl.unpack_physical
    if kind == "DriverStatus":
        node = fl.frame_id - 0x700
        st, f, t, bv, pv, rx = (i[n] for n in MESSAGE_SIGNALS["DriverStatus"])
        c = i["Counter"]

        def status(v: int) -> DriverStatus:
            p = unpack(v)
            # scale-1 signals are ints (layout.unpack_physical); int() says so to the type checker (40 Hz)
            return DriverStatus(node, _enum_or_int(DriverState, int(p[st])), DriverFault(int(p[f])), int(p[t]), p[bv],
                                int(p[pv]), int(p[rx]), int(p[c]))

        return status
    if kind == "HostCommand":
        cm, nm, c = i["Command"], i["NodeMask"], i["Counter"]

        def host(v: int) -> HostCommand:
            p = unpack(v)
            return HostCommand(_enum_or_int(Command, int(p[cm])), int(p[nm]), int(p[c]))

        return host
    if kind == "GroundTruthPose":
        x, y, ph, c = i["X"], i["Y"], i["Phi"], i["Counter"]

        def pose(v: int) -> GroundTruthPose:
            p = unpack(v)
            return GroundTruthPose(p[x], p[y], p[ph], int(p[c]))

        return pose
    raise RuntimeError(f"no message class for {fl.name}")


@functools.cache
def frame_builders() -> dict[int, tuple[FrameLayout, Builder]]:
    """CAN ID -> (layout, builder: payload int -> message) for every DBC message (used by FrameDecoder)."""
    for name in layouts():
        _layout(name)  # validates signal order once
    return {fid: (fl, _builder(fl)) for fid, fl in layout_by_id().items()}


def decode_message(can_id: int, data: bytes | bytearray) -> Message:
    """Bytes -> message, *without* CRC/counter checks. Raises KeyError (unknown ID) or ValueError (DLC)."""
    fl, build = frame_builders()[can_id]
    if len(data) != fl.dlc:
        raise ValueError(f"{fl.name} has DLC {fl.dlc}, got {len(data)} bytes")
    return build(int.from_bytes(data, "little"))


def decode_torque_command(data: bytes) -> TorqueCommand:
    """Unchecked decode of WheelTorqueCmd."""
    msg = decode_message(WHEEL_TORQUE_CMD_ID, data)
    assert isinstance(msg, TorqueCommand)
    return msg


def decode_wheel_feedback(node: int, data: bytes) -> WheelFeedback:
    """Unchecked decode of WheelFeedback<node>."""
    msg = decode_message(WHEEL_FEEDBACK_IDS[node - 1], data)
    assert isinstance(msg, WheelFeedback)
    return msg


def decode_driver_status(node: int, data: bytes) -> DriverStatus:
    """Unchecked decode of DriverStatus<node>."""
    msg = decode_message(DRIVER_STATUS_IDS[node - 1], data)
    assert isinstance(msg, DriverStatus)
    return msg


def decode_host_command(data: bytes) -> HostCommand:
    """Unchecked decode of HostCommand."""
    msg = decode_message(HOST_COMMAND_ID, data)
    assert isinstance(msg, HostCommand)
    return msg


def decode_ground_truth_pose(data: bytes) -> GroundTruthPose:
    """Unchecked decode of GroundTruthPose."""
    msg = decode_message(GROUND_TRUTH_POSE_ID, data)
    assert isinstance(msg, GroundTruthPose)
    return msg
