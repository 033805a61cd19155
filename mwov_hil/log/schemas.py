"""Protobuf schemas of the run log, built in code (no protoc), and fast fixed-layout codecs for them.

The `hil.*` messages are declared with `descriptor_pb2` so the MCAP schema record is a real
FileDescriptorSet that Foxglove, `rerun mcap convert` and `mcap_protobuf` decode by reflection.

Why hand-written encoders: the writer thread serialises ~8,000 messages a second at 1 kHz. Every
`hil.*` message here has a fixed byte layout (all fields always written, repeated fields packed with
a fixed count), so encoding is one `struct.pack` (plus a byte permutation that puts the field tags
in place) and decoding many messages is one numpy gather. Writing every field, zeros included, is
valid protobuf (proto3 parsers accept explicitly encoded defaults); tests check that the generated
classes parse these bytes to the same values.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from mwov_hil.records import CYCLE_FIELDS

FDP = descriptor_pb2.FieldDescriptorProto
PACKAGE = "hil"
PROTO_FILE = "mwov_hil/hil_log.proto"

#: an MCAP Message record's head: opcode 0x05, record length, channel id, sequence, log time, publish time
MCAP_MESSAGE_HEAD = "<BQHIQQ"
MCAP_MESSAGE_HEAD_SIZE = struct.calcsize(MCAP_MESSAGE_HEAD)  # 31

# kind -> (struct code, size in bytes, protobuf type, wire type of a scalar, numpy dtype)
_KINDS: dict[str, tuple[str, int, int, int, str]] = {
    "double": ("d", 8, FDP.TYPE_DOUBLE, 1, "<f8"),
    "fixed64": ("Q", 8, FDP.TYPE_FIXED64, 1, "<u8"),
    "fixed32": ("I", 4, FDP.TYPE_FIXED32, 5, "<u4"),
    "sfixed32": ("i", 4, FDP.TYPE_SFIXED32, 5, "<i4"),
    "bool": ("?", 1, FDP.TYPE_BOOL, 0, "u1"),
}


def _varint(v: int) -> bytes:
    out = bytearray()
    while True:
        b = v & 0x7F
        v >>= 7
        if v:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


@dataclass(frozen=True)
class Field:
    name: str
    kind: str  # a key of _KINDS
    count: int = 0  # 0: scalar; n: packed repeated field that always holds n values
    comment: str = ""


class FixedLayout:
    """A protobuf message whose fields are all fixed-size and always present.

    `encode(flat)` takes the field values flattened in field order (scalars as one value, repeated
    fields as `count` values) and returns the protobuf bytes; `decode_rows(u8)` turns a (k, size)
    uint8 matrix of k such messages into one array per field.
    """

    def __init__(self, name: str, fields: Sequence[Field]) -> None:
        self.name = name
        self.full_name = f"{PACKAGE}.{name}"
        self.fields = tuple(fields)
        codes, tags = "<", b""
        tag_pos: list[int] = []
        val_pos: list[int] = []  # byte positions in the message of the packed value bytes, in order
        # name -> (first value byte, n bytes, dtype, count)
        self.field_slices: dict[str, tuple[int, int, str, int]] = {}
        pos = 0
        nval = 0
        for number, f in enumerate(self.fields, start=1):
            code, size, _, wire, _ = _KINDS[f.kind]
            if f.count:
                t = _varint(number << 3 | 2) + _varint(size * f.count)
                codes += f"{f.count}{code}"
                nbytes = size * f.count
            else:
                t = _varint(number << 3 | wire)
                codes += code
                nbytes = size
            tag_pos += range(pos, pos + len(t))
            tags += t
            pos += len(t)
            self.field_slices[f.name] = (len(val_pos), nbytes, _KINDS[f.kind][4], f.count)
            val_pos += range(pos, pos + nbytes)
            pos += nbytes
            nval += f.count or 1
        self.size = pos
        self.n_values = nval
        self.values_struct = struct.Struct(codes)
        self.tag_bytes = tags
        self.tag_pos = np.array(tag_pos, dtype=np.intp)
        self.val_pos = np.array(val_pos, dtype=np.intp)
        self._tag_arr = np.frombuffer(tags, dtype=np.uint8)
        # encode: message byte j comes from (packed values + tags)[perm[j]]
        perm = np.empty(self.size, dtype=np.intp)
        perm[self.val_pos] = np.arange(len(val_pos))
        perm[self.tag_pos] = len(val_pos) + np.arange(len(tags))
        self._perm = perm
        self._pack = self.values_struct.pack
        # the message as one struct: pad bytes where the tags go, each value at its offset (record_encoder)
        padded, tag_set, at = [], set(tag_pos), 0
        for c in _expand(re.findall(r"\d*[dQIi?]", self.values_struct.format)):
            while at in tag_set:
                padded.append("x")
                at += 1
            padded.append(c)
            at += struct.calcsize("<" + c)
        padded += ["x"] * (self.size - at)
        self._padded_codes = "".join(padded)
        tag_image = bytearray(self.size)
        for p, b in zip(tag_pos, tags):
            tag_image[p] = b
        self._tag_int = int.from_bytes(tag_image, "little")
        assert struct.calcsize("<" + self._padded_codes) == self.size
        # one row = one message: the tag bytes (gathered) and every value at its byte offset
        vdts = _struct_codes_to_dtypes(self.values_struct.format)
        names, formats, offsets = [], [], []
        vi = 0
        for f in self.fields:
            start = self.field_slices[f.name][0]
            for j in range(f.count or 1):
                names.append(f"v{vi}")
                formats.append(vdts[vi])
                offsets.append(int(self.val_pos[start]) + j * np.dtype(vdts[vi]).itemsize)
                vi += 1
        ntag = len(self.tag_bytes)
        self._row_dtype = np.dtype({"names": names + [f"t{j}" for j in range(ntag)],
                                    "formats": formats + [np.uint8] * ntag,
                                    "offsets": offsets + [int(p) for p in self.tag_pos], "itemsize": self.size})

    def encode(self, flat: Sequence[Any]) -> bytes:
        return np.frombuffer(self._pack(*flat) + self.tag_bytes, dtype=np.uint8)[self._perm].tobytes()

    def record_encoder(self, channel_id: int) -> Callable[..., bytes]:
        """``enc(log_time, publish_time, *flat) -> bytes``: the whole MCAP Message record (opcode, length,
        `channel_id`, sequence 0, both times) holding `encode(flat)`, in one `struct.pack`.

        The tag bytes sit in the struct as pad bytes (zeros) and are OR'ed in as one integer: `encode`'s
        numpy permutation and the record head's second pack and write were most of a message's cost in the
        log writer (ControlCycle 3.9 -> 2.8 us, WheelFeedback 2.8 -> 1.5 us, the head included). The same
        bytes and the same errors for a malformed `flat` (the same value codes): tests compare them."""
        st = struct.Struct(MCAP_MESSAGE_HEAD + self._padded_codes)
        tags, size, length, pack = self._tag_int << (8 * MCAP_MESSAGE_HEAD_SIZE), st.size, 22 + self.size, st.pack
        from_bytes = int.from_bytes

        def enc(log_time: int, publish_time: int, *flat: Any) -> bytes:
            return (from_bytes(pack(5, length, channel_id, 0, log_time, publish_time, *flat), "little")
                    | tags).to_bytes(size, "little")

        return enc

    def payload_rows(self, values: np.ndarray) -> np.ndarray:
        """`encode` of k messages at once from their value bytes: `values` (k, n) uint8, each row the values
        packed little-endian in field order with the codes of `values_struct` (what `values_struct.pack` gives);
        returns the (k, size) uint8 matrix of the messages (the tags in place)."""
        k = len(values)
        out = np.empty((k, self.size), dtype=np.uint8)
        out[:, self.tag_pos] = self._tag_arr
        out[:, self.val_pos] = values
        return out

    def records(self, channel_id: int, log_times: np.ndarray, values: np.ndarray) -> list[bytes]:
        """`record_encoder(channel_id)(t, t, *flat)` of k messages at once (log and publish time both
        `log_times`, int64 (k,)), from their value bytes as `payload_rows` takes them: the same bytes."""
        k = len(values)
        h = MCAP_MESSAGE_HEAD_SIZE
        m = np.zeros((k, h + self.size), dtype=np.uint8)
        m[:, 0] = 5
        m[:, 1:9] = np.frombuffer(struct.pack("<Q", 22 + self.size), dtype=np.uint8)
        m[:, 9:11] = np.frombuffer(struct.pack("<H", channel_id), dtype=np.uint8)
        lt = np.ascontiguousarray(log_times, dtype="<i8").view(np.uint8).reshape(k, 8)
        m[:, 15:23] = lt
        m[:, 23:31] = lt
        m[:, h:] = self.payload_rows(values)
        blob = m.tobytes()
        s = h + self.size
        return [blob[i:i + s] for i in range(0, k * s, s)]

    def encode_rows(self, columns: Sequence[np.ndarray]) -> list[bytes]:
        """Vectorised encode of many messages: one array per *value* (len n_values), each (k,)."""
        k = len(columns[0]) if columns else 0
        rows = np.zeros(k, dtype=self._row_dtype)
        for j, b in enumerate(self.tag_bytes):
            rows[f"t{j}"] = b
        for i, col in enumerate(columns):
            rows[f"v{i}"] = col
        blob = rows.tobytes()
        s = self.size
        return [blob[i * s:(i + 1) * s] for i in range(k)]

    def rows_ok(self, u8: np.ndarray) -> bool:
        """True if every row of the (k, size) matrix carries exactly this layout's tags."""
        return u8.ndim == 2 and u8.shape[1] == self.size and bool((u8[:, self.tag_pos] == self._tag_arr).all())

    def decode_rows(self, u8: np.ndarray) -> dict[str, np.ndarray]:
        vals = u8[:, self.val_pos]
        out: dict[str, np.ndarray] = {}
        for name, (start, nbytes, dt, count) in self.field_slices.items():
            a = np.ascontiguousarray(vals[:, start:start + nbytes]).view(dt)
            out[name] = a.reshape(len(u8), count) if count else a.reshape(len(u8))
        return out

    def descriptor(self) -> descriptor_pb2.DescriptorProto:
        m = descriptor_pb2.DescriptorProto(name=self.name)
        for number, f in enumerate(self.fields, start=1):
            m.field.add(name=f.name, number=number, type=_KINDS[f.kind][2],
                        label=FDP.LABEL_REPEATED if f.count else FDP.LABEL_OPTIONAL)
        return m


def _expand(codes: Sequence[str]) -> list[str]:
    """["3d", "I"] -> ["d", "d", "d", "I"]."""
    out: list[str] = []
    for c in codes:
        out += [c[-1]] * int(c[:-1] or 1)
    return out


def _struct_codes_to_dtypes(fmt: str) -> list[str]:
    m = {"d": "<f8", "Q": "<u8", "I": "<u4", "i": "<i4", "?": "u1"}
    out: list[str] = []
    for n, c in re.findall(r"(\d*)([dQIi?])", fmt):
        out += [m[c]] * int(n or 1)
    return out


def _cycle_fields() -> list[Field]:
    """Group CYCLE_FIELDS into repeated fields: name1..name4 -> name[4], name_x/_y/_phi -> name[3]."""
    out: list[Field] = []
    names = list(CYCLE_FIELDS)
    i = 0
    while i < len(names):
        n = names[i]
        if n.endswith("1") and names[i:i + 4] == [n[:-1] + str(k) for k in range(1, 5)]:
            out.append(Field(n[:-1], "double", 4))
            i += 4
        elif n.endswith("_x") and names[i:i + 3] == [n[:-2] + a for a in ("_x", "_y", "_phi")]:
            out.append(Field(n[:-2], "double", 3))
            i += 3
        else:
            out.append(Field(n, "double"))
            i += 1
    return out


CONTROL = FixedLayout("ControlCycle", _cycle_fields())
WHEEL_COMMAND = FixedLayout("WheelCommand", [
    Field("torque_nm", "double", 4, "commanded torque per wheel 1..4 after the guard, N m"),
    Field("counter", "fixed32", 0, "rolling counter of the command frame"),
])
WHEEL_FEEDBACK = FixedLayout("WheelFeedback", [
    Field("angle_rad", "double", 4),
    Field("velocity_rad_s", "double", 4),
    Field("counter", "fixed32", 4, "rolling counter of each wheel's last feedback frame"),
    Field("status", "fixed32", 4, "driver status word per wheel"),
    Field("age_cycles", "sfixed32", 4, "control cycles since each wheel's last fresh frame (-1: none yet)"),
])
assert CONTROL.n_values == len(CYCLE_FIELDS)

# CanFrame, schema version 2. Every bit of the frame: the flags of Linux's can_frame/canfd_frame, the DLC
# (a remote frame has one and no data), the bus it was on, and both stamps. Version 1 (fields 1-5 only)
# files still read: a missing field is its proto3 default, and `decode_frame` takes a v1 DLC from the data.
CAN_SCHEMA_VERSION = 2
#: field number -> (name, protobuf type, comment); docs/logging.md lists them for users
CAN_FIELDS: tuple[tuple[int, str, int, str], ...] = (
    (1, "bus_t_ns", FDP.TYPE_FIXED64, "the bus's (kernel's) stamp, unix epoch ns; our own when the bus gave none"),
    (2, "id", FDP.TYPE_FIXED32, "arbitration ID (11 or 29 bits); an error frame's error class bits"),
    (3, "extended", FDP.TYPE_BOOL, "29-bit ID"),
    (4, "tx", FDP.TYPE_BOOL, "sent by this host (false: received)"),
    (5, "data", FDP.TYPE_BYTES, "payload: 0-8 bytes, 0-64 for CAN FD, none for a remote frame"),
    (6, "remote", FDP.TYPE_BOOL, "remote transmission request (RTR): a DLC and no data"),
    (7, "error", FDP.TYPE_BOOL, "error frame (SocketCAN's CAN_ERR_FLAG; data per linux/can/error.h)"),
    (8, "fd", FDP.TYPE_BOOL, "CAN FD frame"),
    (9, "brs", FDP.TYPE_BOOL, "CAN FD bit rate switch"),
    (10, "esi", FDP.TYPE_BOOL, "CAN FD error state indicator (the sender is error passive)"),
    (11, "dlc", FDP.TYPE_FIXED32, "data length code as python-can gives it: 0-15 classic, the byte count for FD"),
    (12, "bus", FDP.TYPE_STRING, "the bus/channel the frame was on (python-can's Message.channel)"),
    (13, "host_t_ns", FDP.TYPE_FIXED64, "our own wall-clock stamp: when we sent it, or read it from the bus"),
    (14, "bus_stamped", FDP.TYPE_BOOL, "bus_t_ns is the bus's receive stamp (false: a copy of host_t_ns)"),
)

# v1: a fixed 20-byte head then the data bytes: 1 bus_t_ns | 2 id | 3 extended | 4 tx | 5 data
_CAN_HEAD = struct.Struct("<BQBIBBBBB")
CAN_HEAD_SIZE = _CAN_HEAD.size + 1  # + one-byte length of data (CAN FD's 64 bytes still fit)
# v2: the fixed-size fields first (tags as constants), then 12 bus and 5 data, each length-prefixed
_CAN2_HEAD = struct.Struct("<BQBI" + "B" * 15 + "IBQBB")
_CAN2_TAGS = (0x09, 0x15, 0x18, 0x20, 0x30, 0x38, 0x40, 0x48, 0x50, 0x5D, 0x69, 0x70)
_CAN2_TAG_POS = (0, 9, 14, 16, 18, 20, 22, 24, 26, 28, 33, 42)
CAN2_HEAD_SIZE = _CAN2_HEAD.size  # 44

#: flag bits of `encode_frame`/`CanRecord.flags` (and of the run-log ring's CAN record)
F_EXT, F_RTR, F_ERR, F_FD, F_BRS, F_ESI = 1, 2, 4, 8, 16, 32


class CanRecord(NamedTuple):
    """One decoded hil.CanFrame (every version)."""

    bus_t_ns: int
    id: int
    extended: bool
    tx: bool
    data: bytes
    remote: bool = False
    error: bool = False
    fd: bool = False
    brs: bool = False
    esi: bool = False
    dlc: int = 0
    bus: str = ""
    host_t_ns: int = 0
    bus_stamped: bool = False

    @property
    def flags(self) -> int:
        return (F_EXT * self.extended | F_RTR * self.remote | F_ERR * self.error | F_FD * self.fd
                | F_BRS * self.brs | F_ESI * self.esi)


_HEAD_A = struct.Struct("<BQBI")  # bytes 0-13: tag, bus_t_ns, tag, id
_HEAD_B = struct.Struct("<BIBQBB")  # bytes 28-43: tag, dlc, tag, host_t_ns, tag, bus_stamped
#: bytes 14-27 (the six flag bools and tx with their tags), by (flags & 63) | tx << 6: one lookup per frame
_FLAG_BYTES = [bytes((0x18, f & 1, 0x20, t, 0x30, (f >> 1) & 1, 0x38, (f >> 2) & 1, 0x40, (f >> 3) & 1,
                      0x48, (f >> 4) & 1, 0x50, (f >> 5) & 1)) for t in (0, 1) for f in range(64)]
_BUS_FIELD: dict[str, bytes] = {}  # bus name -> its encoded field 12 (a run has one or two names)


def encode_frame(bus_t_ns: int, can_id: int, tx: bool, data: bytes, flags: int = 0, dlc: int | None = None,
                 bus: str = "", host_t_ns: int | None = None, bus_stamped: bool = False) -> bytes:
    """A version-2 hil.CanFrame. `flags`: F_EXT | F_RTR | F_ERR | F_FD | F_BRS | F_ESI; `dlc` defaults
    to len(data); `host_t_ns` to bus_t_ns."""
    n = len(data)
    bf = _BUS_FIELD.get(bus)
    if bf is None:
        name = bus.encode()
        bf = b"\x62" + _varint(len(name)) + name
        if len(_BUS_FIELD) < 256:
            _BUS_FIELD[bus] = bf
    return b"".join((_HEAD_A.pack(0x09, bus_t_ns, 0x15, can_id), _FLAG_BYTES[(flags & 63) | (64 if tx else 0)],
                     _HEAD_B.pack(0x5D, n if dlc is None else dlc, 0x69, bus_t_ns if host_t_ns is None else host_t_ns,
                                  0x70, bool(bus_stamped)),
                     bf, b"\x2A", bytes((n,)) if n < 128 else _varint(n), data))


#: (bus name, data length) -> (the pack of a whole MCAP Message record of that CanFrame, its length, its tail)
_FRAME_RECORDS: dict[tuple[str, int], tuple[Callable[..., bytes], int, bytes]] = {}


def frame_record(channel_id: int, log_time: int, bus_t_ns: int, can_id: int, tx: bool, data: bytes, flags: int = 0,
                 dlc: int | None = None, bus: str = "", host_t_ns: int | None = None,
                 bus_stamped: bool = False) -> bytes:
    """The MCAP Message record (opcode, length, `channel_id`, sequence 0, `log_time`, publish time =
    `bus_t_ns`) holding ``encode_frame(bus_t_ns, can_id, tx, data, ...)``: the same bytes in one
    `struct.pack` (the head, the frame's fixed fields, its bus field and its data) and no join. `data` is
    bytes (a frame's 0-64)."""
    n = len(data)
    plan = _FRAME_RECORDS.get((bus, n))
    if plan is None:
        name = bus.encode()
        tail = b"\x62" + _varint(len(name)) + name + b"\x2A" + _varint(n)
        st = struct.Struct(f"{MCAP_MESSAGE_HEAD}BQBI14sBIBQBB{len(tail)}s{n}s")
        plan = (st.pack, st.size - MCAP_MESSAGE_HEAD_SIZE + 22, tail)
        if len(_FRAME_RECORDS) < 1024:
            _FRAME_RECORDS[(bus, n)] = plan
    pack, length, tail = plan
    return pack(5, length, channel_id, 0, log_time, bus_t_ns, 0x09, bus_t_ns, 0x15, can_id,
                _FLAG_BYTES[(flags & 63) | (64 if tx else 0)], 0x5D, n if dlc is None else dlc, 0x69,
                bus_t_ns if host_t_ns is None else host_t_ns, 0x70, bool(bus_stamped), tail, data)


_FLAG_TABLE = np.frombuffer(b"".join(_FLAG_BYTES), dtype=np.uint8).reshape(128, 14)
#: (bus name, data length) -> the numpy record of `frame_record`'s bytes (frame_records)
_FRAME_DTYPES: dict[tuple[str, int], tuple[np.dtype, np.ndarray]] = {}


def frame_records(channel_ids: np.ndarray, log_times: np.ndarray, bus_t_ns: np.ndarray, can_ids: np.ndarray,
                  tx: np.ndarray, data: np.ndarray, flags: np.ndarray, dlc: np.ndarray, bus: str,
                  host_t_ns: np.ndarray, bus_stamped: np.ndarray) -> list[bytes]:
    """`frame_record` of k frames of one bus and one data length n at once (numpy, no struct per frame): arrays of
    k (`data` (k, n) uint8, `dlc` the field's value, `flags` known), the same bytes per frame. The caller checks
    the ranges the struct would (stamps and IDs unsigned, the DLC a u32): out of range, numpy wraps instead of
    raising."""
    k, n = data.shape
    plan = _FRAME_DTYPES.get((bus, n))
    if plan is None:
        name = bus.encode()
        tail = b"\x62" + _varint(len(name)) + name + b"\x2A" + _varint(n)
        names = ["op", "len", "ch", "seq", "lt", "pub", "t1", "bt", "t2", "id", "fl", "t3", "dlc", "t4", "host", "t5",
                 "st", "tail", "data"]
        formats = ["u1", "<u8", "<u2", "<u4", "<u8", "<u8", "u1", "<u8", "u1", "<u4", ("u1", 14), "u1", "<u4", "u1",
                   "<u8", "u1", "u1", ("u1", len(tail)), ("u1", n)]
        offs, at = [], 0
        for f in formats:
            offs.append(at)
            at += np.dtype(f).itemsize  # type: ignore[call-overload]
        dt = np.dtype({"names": names, "formats": formats, "offsets": offs, "itemsize": at})
        assert at == MCAP_MESSAGE_HEAD_SIZE + CAN2_HEAD_SIZE + len(tail) + n
        plan = (dt, np.frombuffer(tail, dtype=np.uint8))
        if len(_FRAME_DTYPES) < 1024:
            _FRAME_DTYPES[(bus, n)] = plan
    dt, tail_arr = plan
    r = np.empty(k, dtype=dt)
    r["op"], r["len"], r["ch"], r["seq"] = 5, dt.itemsize - MCAP_MESSAGE_HEAD_SIZE + 22, channel_ids, 0
    r["lt"], r["pub"], r["bt"] = log_times, bus_t_ns, bus_t_ns
    r["t1"], r["t2"], r["t3"], r["t4"], r["t5"] = 0x09, 0x15, 0x5D, 0x69, 0x70
    r["id"] = can_ids
    r["fl"] = _FLAG_TABLE[(flags & 63) | np.where(tx, 64, 0)]
    r["dlc"], r["host"], r["st"], r["tail"] = dlc, host_t_ns, bus_stamped, tail_arr
    if n:
        r["data"] = data
    blob, size = r.tobytes(), dt.itemsize
    return [blob[i:i + size] for i in range(0, k * size, size)]


def encode_can(bus_t_ns: int, can_id: int, extended: bool, tx: bool, data: bytes) -> bytes:
    """A version-1 hil.CanFrame (fields 1-5): kept for tests of old logs and tools that wrote them."""
    n = len(data)
    if n < 128:
        return _CAN_HEAD.pack(0x09, bus_t_ns, 0x15, can_id, 0x18, extended, 0x20, tx, 0x2A) + bytes((n,)) + data
    return _CAN_HEAD.pack(0x09, bus_t_ns, 0x15, can_id, 0x18, extended, 0x20, tx, 0x2A) + _varint(n) + data


def decode_frame(b: bytes) -> CanRecord:
    """Every field of a hil.CanFrame of any version (the fast layouts of `encode_frame` and `encode_can`,
    else by protobuf). A version-1 frame gets dlc = len(data) and host_t_ns = bus_t_ns."""
    nb = len(b)
    if nb >= CAN2_HEAD_SIZE + 4 and b[42] == 0x70 and b[44] == 0x62 and b[0] == 0x09 and b[28] == 0x5D \
            and b[45] < 128:
        ln = b[45]
        p = 46 + ln
        if nb > p + 1 and b[p] == 0x2A and b[p + 1] < 128 and nb == p + 2 + b[p + 1] \
                and all(b[i] == t for i, t in zip(_CAN2_TAG_POS, _CAN2_TAGS)):
            v = _CAN2_HEAD.unpack_from(b)
            return CanRecord(v[1], v[3], bool(v[5]), bool(v[7]), b[p + 2:], bool(v[9]), bool(v[11]), bool(v[13]),
                             bool(v[15]), bool(v[17]), v[19], b[46:p].decode("utf-8", "replace"), v[21], bool(v[23]))
    if nb >= CAN_HEAD_SIZE and b[0] == 0x09 and b[9] == 0x15 and b[14] == 0x18 and b[16] == 0x20 and b[18] == 0x2A \
            and b[19] < 128 and nb == CAN_HEAD_SIZE + b[19]:
        _, t, _, cid, _, ext, _, tx, _ = _CAN_HEAD.unpack_from(b)
        data = b[CAN_HEAD_SIZE:]
        return CanRecord(t, cid, bool(ext), bool(tx), data, dlc=len(data), host_t_ns=t)
    m = CLASSES["CanFrame"].FromString(b)
    data = bytes(m.data)
    v2 = m.host_t_ns != 0 or m.dlc != 0 or m.remote or m.bus != ""
    return CanRecord(m.bus_t_ns, m.id, m.extended, m.tx, data, m.remote, m.error, m.fd, m.brs, m.esi,
                     m.dlc if v2 else len(data), m.bus, m.host_t_ns if v2 else m.bus_t_ns, m.bus_stamped)


def decode_can(b: bytes) -> tuple[int, int, bool, bool, bytes]:
    """(bus_t_ns, id, extended, tx, data) of a hil.CanFrame of any version (`decode_frame` has every field)."""
    r = decode_frame(b)
    return r.bus_t_ns, r.id, r.extended, r.tx, r.data


def _can_descriptor() -> descriptor_pb2.DescriptorProto:
    m = descriptor_pb2.DescriptorProto(name="CanFrame")
    for number, name, typ, _ in CAN_FIELDS:
        m.field.add(name=name, number=number, type=typ, label=FDP.LABEL_OPTIONAL)
    return m


def _file() -> descriptor_pb2.FileDescriptorProto:
    fdp = descriptor_pb2.FileDescriptorProto(name=PROTO_FILE, package=PACKAGE, syntax="proto3")
    fdp.message_type.append(_can_descriptor())
    for lay in (CONTROL, WHEEL_COMMAND, WHEEL_FEEDBACK):
        fdp.message_type.append(lay.descriptor())
    return fdp


FILE_PROTO = _file()
#: serialised FileDescriptorSet: the schema data of every hil.* channel
HIL_SCHEMA_DATA: bytes = descriptor_pb2.FileDescriptorSet(file=[FILE_PROTO]).SerializeToString()
_POOL = descriptor_pool.DescriptorPool()
_POOL.Add(FILE_PROTO)
#: generated message classes (for decoding in tests and as the slow fallback)
CLASSES: dict[str, Any] = {
    m.name: message_factory.GetMessageClass(_POOL.FindMessageTypeByName(f"{PACKAGE}.{m.name}"))
    for m in FILE_PROTO.message_type
}


def foxglove_schema_data(message_class: Any) -> bytes:
    """FileDescriptorSet (with dependencies) of a foxglove_schemas_protobuf message class."""
    from mcap_protobuf.schema import build_file_descriptor_set

    return build_file_descriptor_set(message_class).SerializeToString()


def proto_text() -> str:
    """The hil.* schemas as .proto text (for docs/logging.md and humans)."""
    names = {v[2]: k for k, v in _KINDS.items()}
    names[FDP.TYPE_BYTES] = "bytes"
    names[FDP.TYPE_STRING] = "string"
    lines = ['syntax = "proto3";', f"package {PACKAGE};", ""]
    for m in FILE_PROTO.message_type:
        lines.append(f"message {m.name} {{")
        for f in m.field:
            rep = "repeated " if f.label == FDP.LABEL_REPEATED else ""
            lines.append(f"  {rep}{names[f.type]} {f.name} = {f.number};")
        lines.append("}")
    return "\n".join(lines)
