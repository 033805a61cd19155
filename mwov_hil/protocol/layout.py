"""Bit layouts of the protocol frames, compiled once from the DBC for integer-arithmetic codecs.

All signals are Intel (little-endian), so a signal with DBC start bit ``s`` and length ``n`` is simply
bits ``s .. s+n-1`` of ``int.from_bytes(data, "little")``. That is the whole trick of the fast path:
one ``from_bytes``/``to_bytes`` plus shifts and masks per signal, instead of cantools' generic
bitstruct machinery (see ``bench/bench_protocol.py`` for the measured difference).

How a physical value becomes a raw value depends on what the signal means (kept here, next to the
layout, because the DBC cannot express it):

- ``wrap``: the encoder angle and the heading are *periodic*: they are sent modulo 2^n counts, like a
  real encoder register, and never clamped.
- ``exact``: enumerations, bit sets and the protocol version are not quantities; a value that does not
  fit is a programming error and raises ``ValueError`` at encode time.
- ``counter`` / ``crc``: filled by the codec (rolling counter modulo 16, CRC-8 over ID + payload).
- ``clamp``: every physical quantity; out-of-range values saturate at the DBC limit and are counted.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Literal

from cantools.database.can import Message

from .dbc import load_database

__all__ = ["SignalLayout", "FrameLayout", "layouts", "layout_by_id", "WRAPPED_SIGNALS", "EXACT_SIGNALS"]

Mode = Literal["clamp", "wrap", "exact", "counter", "crc"]

#: Periodic signals, sent modulo 2^length counts (the host unwraps the wheel angle, see unwrap.py).
WRAPPED_SIGNALS: frozenset[str] = frozenset({"Angle", "Phi"})
#: Non-quantities: must be an integer in the DBC range, else encode raises ValueError.
EXACT_SIGNALS: frozenset[str] = frozenset({"Command", "NodeMask", "Status", "State", "Faults", "ProtocolVersion"})


@dataclass(frozen=True, slots=True)
class SignalLayout:
    """One signal: bits ``start .. start+length-1`` of the little-endian payload integer."""

    name: str
    start: int
    length: int
    signed: bool
    scale: float | int
    minimum: float | int  # physical, from the DBC
    maximum: float | int  # physical, from the DBC
    raw_min: int
    raw_max: int
    unit: str
    mode: Mode

    @property
    def mask(self) -> int:
        """``2**length - 1``."""
        return (1 << self.length) - 1

    @property
    def sign_bit(self) -> int:
        """``2**(length-1)`` for signed signals, 0 for unsigned (no sign extension)."""
        return 1 << (self.length - 1) if self.signed else 0


@dataclass(frozen=True, slots=True)
class FrameLayout:
    """One message: its ID, DLC and signals, plus precomputed tuples for the hot loops."""

    name: str
    frame_id: int
    dlc: int
    signals: tuple[SignalLayout, ...]  # DBC order, including Counter and CRC
    values: tuple[SignalLayout, ...]  # signals other than Counter and CRC, DBC order
    counter_shift: int
    senders: tuple[str, ...]
    cycle_time_ms: int | None
    comment: str
    # (shift, mask, sign_bit, scale_or_None) per signal of ``signals``: what unpack needs.
    unpack_plan: tuple[tuple[int, int, int, float | None], ...]
    # (mode, shift, mask, minimum, maximum, raw_min, raw_max, scale, key) per signal of ``values``:
    # what the encoder loop needs, flattened so the 1 kHz path does no attribute lookups.
    encode_plan: tuple[tuple[Mode, int, int, float, float, int, int, float | int, str], ...]

    def signal(self, name: str) -> SignalLayout:
        """The signal called ``name`` (KeyError if absent)."""
        for s in self.signals:
            if s.name == name:
                return s
        raise KeyError(f"{self.name} has no signal {name!r}")

    def unpack_raw(self, payload_int: int) -> tuple[int, ...]:
        """Raw (integer, sign-extended) values of all signals, DBC order, from the payload integer."""
        out = []
        for shift, mask, sign, _ in self.unpack_plan:
            r = (payload_int >> shift) & mask
            if r & sign:
                r -= mask + 1
            out.append(r)
        return tuple(out)

    def unpack_physical(self, payload_int: int) -> tuple[float | int, ...]:
        """Physical values (``raw * scale``, as cantools computes them) of all signals, DBC order.

        Signals with scale 1 stay ``int`` (cantools' IdentityConversion does the same).
        """
        out: list[float | int] = []
        for shift, mask, sign, scale in self.unpack_plan:
            r = (payload_int >> shift) & mask
            if r & sign:
                r -= mask + 1
            out.append(r if scale is None else r * scale)
        return tuple(out)


def _mode_of(name: str) -> Mode:
    if name == "Counter":
        return "counter"
    if name == "CRC":
        return "crc"
    if name in WRAPPED_SIGNALS:
        return "wrap"
    if name in EXACT_SIGNALS:
        return "exact"
    return "clamp"


def _compile(msg: Message) -> FrameLayout:
    # The fast path relies on these DBC conventions; fail loudly at first use if someone edits the
    # DBC into something the integer codec does not handle, rather than encode wrong bytes.
    if msg.is_extended_frame or msg.is_fd or msg.length > 8:
        raise ValueError(f"{msg.name}: only classic CAN 2.0A frames are supported")
    sigs = []
    for s in msg.signals:
        if s.byte_order != "little_endian" or s.is_float or s.is_multiplexer or s.multiplexer_ids:
            raise ValueError(f"{msg.name}.{s.name}: only plain Intel integer signals are supported")
        if s.offset != 0 or s.scale <= 0:
            raise ValueError(f"{msg.name}.{s.name}: offset must be 0 and scale > 0")
        lo_bits = -(1 << (s.length - 1)) if s.is_signed else 0
        hi_bits = (1 << (s.length - 1)) - 1 if s.is_signed else (1 << s.length) - 1
        minimum = s.minimum if s.minimum is not None else lo_bits * s.scale
        maximum = s.maximum if s.maximum is not None else hi_bits * s.scale
        raw_min, raw_max = round(minimum / s.scale), round(maximum / s.scale)
        if not lo_bits <= raw_min <= raw_max <= hi_bits:
            raise ValueError(f"{msg.name}.{s.name}: DBC range does not fit {s.length} bits")
        mode = _mode_of(s.name)
        if mode == "wrap" and (raw_min, raw_max) != (lo_bits, hi_bits):
            raise ValueError(f"{msg.name}.{s.name}: a wrapping signal must use its full bit range")
        sigs.append(
            SignalLayout(
                name=s.name, start=s.start, length=s.length, signed=s.is_signed, scale=s.scale,
                minimum=minimum, maximum=maximum, raw_min=raw_min, raw_max=raw_max,
                unit=s.unit or "", mode=mode,
            )
        )
    by_name = {s.name: s for s in sigs}
    crc = by_name.get("CRC")
    counter = by_name.get("Counter")
    if crc is None or crc.start != 8 * (msg.length - 1) or crc.length != 8:
        raise ValueError(f"{msg.name}: CRC must be the 8-bit last byte")
    if counter is None or counter.length != 4:
        raise ValueError(f"{msg.name}: needs a 4-bit Counter")
    plan = tuple(
        (s.start, s.mask, s.sign_bit, None if (isinstance(s.scale, int) and s.scale == 1) else s.scale)
        for s in sigs
    )
    return FrameLayout(
        name=msg.name,
        frame_id=msg.frame_id,
        dlc=msg.length,
        signals=tuple(sigs),
        values=tuple(s for s in sigs if s.mode not in ("counter", "crc")),
        counter_shift=counter.start,
        senders=tuple(msg.senders),
        cycle_time_ms=msg.cycle_time,
        comment=msg.comment or "",
        unpack_plan=plan,
        encode_plan=tuple(
            (s.mode, s.start, s.mask, s.minimum, s.maximum, s.raw_min, s.raw_max, s.scale, f"{msg.name}.{s.name}")
            for s in sigs
            if s.mode not in ("counter", "crc")
        ),
    )


@functools.cache
def layouts() -> dict[str, FrameLayout]:
    """All frame layouts by message name, compiled from the DBC on first call."""
    return {m.name: _compile(m) for m in load_database().messages}


@functools.cache
def layout_by_id() -> dict[int, FrameLayout]:
    """All frame layouts by CAN ID."""
    return {fl.frame_id: fl for fl in layouts().values()}
