"""One run's MCAP file: naming, schemas and channels, metadata, attachments, and synchronous writes.

`RunFile` is not thread-safe and does no queueing: `RunLogger` (writer.py) calls it from its writer
thread, `log_sim_result` (sim_log.py) calls it directly after an offline run.

Time stamps (docs/logging.md, "Time"): every message's MCAP log_time is nanoseconds since the Unix
epoch of the instant it describes, on the run's clock:
  - messages derived from a control cycle or stamped with one (/control, /pose/*, /tf, /pose/truth,
    /wheels/feedback) get t0 + t_s, where t0 is the epoch time of cycle 0 (the first cycle's stamp
    minus its t_s) and t_s the controller time the message itself carries (ControlCycle.t_s);
  - the others (/can/*, /wheels/command, /events) get their wall-clock stamp. In real time the run's
    clock is the wall clock. In lockstep the run's clock is the controller's (a 5 s run taking 12 s of
    wall time still spans 5 s): a wall stamp is placed after the latest cycle, within one period.
publish_time is the same instant, except on /can/* where it is wall time: the bus's own receive stamp,
or the wall clock when the frame was sent (CanFrame.bus_t_ns holds the same).
Truth that arrives after the last cycle was written (the drivers coasting during shutdown) belongs to
no cycle: it is held back and, unless another cycle follows, not logged (counted as truth_after_end).

Crash behaviour: the file is written through an unbuffered file descriptor (no Python buffer to
lose), in zstd chunks that `flush()` closes; the caller flushes every `flush_interval_s`, so a
SIGKILL loses at most the messages of the unfinished chunk (and the writer's queue).
"""

from __future__ import annotations

import itertools
import json
import math
import os
import re
import struct
import time
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import CompressionType, IndexType, Writer

from mwov_hil.log import channels as ch
from mwov_hil.log import metadata as md
from mwov_hil.log import schemas
from mwov_hil.log.channel_defs import channel_defs
from mwov_hil.log.errors import LogError
from mwov_hil.log.foxglove_msgs import FoxgloveEncoder
from mwov_hil.records import CYCLE_INDEX

_T, _RX, _RY, _RP = CYCLE_INDEX["t_s"], CYCLE_INDEX["ref_x"], CYCLE_INDEX["ref_y"], CYCLE_INDEX["ref_phi"]
_EX, _EY, _EP = CYCLE_INDEX["est_x"], CYCLE_INDEX["est_y"], CYCLE_INDEX["est_phi"]

#: chunks are closed by time (flush), not size; the size limit only bounds a backlog burst
CHUNK_SIZE = 4 << 20
#: all indexes, including the per-chunk MessageIndex records, although those are ~16 B per message
#: uncompressed (about a third of the file): `rerun mcap convert --recover` drops every chunk of a
#: torn file that is not followed by its message indexes (it takes them as the sign of a complete chunk)
INDEX_TYPES = IndexType.ALL

_MEDIA_TYPES = {".dbc": "text/plain", ".toml": "application/toml", ".json": "application/json",
                ".txt": "text/plain", ".csv": "text/csv", ".yaml": "application/yaml", ".yml": "application/yaml"}


class Unbuffered:
    """A file object for mcap.Writer that writes straight to the fd.

    A plain `open()` keeps up to 8 KiB in Python's BufferedWriter, which a SIGKILL loses (even the
    header); `open(buffering=0)` does not help because mcap re-wraps raw files in a BufferedWriter.
    """

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.pos = 0

    def write(self, b: bytes) -> int:
        view = memoryview(b)
        while view:
            n = os.write(self.fd, view)
            view = view[n:]
            self.pos += n
        return len(b)

    def tell(self) -> int:
        return self.pos

    def flush(self) -> None:
        pass

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


def sanitise(name: str, limit: int = 60) -> str:
    s = re.sub(r"\.{2,}", ".", re.sub(r"[^A-Za-z0-9._-]+", "-", str(name))).strip("-.")
    return s[:limit] or "unnamed"


def utc_stamp(t_ns: int) -> str:
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(t_ns / 1e9))


def create_log_path(log_dir: Path, scenario: str, controller: str, t_ns: int) -> tuple[Path, int]:
    """Create `<UTC>_<scenario>_<controller>[-n].mcap` exclusively (O_EXCL: never overwrite, no race)."""
    log_dir = Path(log_dir)
    try:
        log_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise LogError(f"cannot create log directory {log_dir}: {e.strerror}") from None
    stem = f"{utc_stamp(t_ns)}_{sanitise(scenario)}_{sanitise(controller)}"
    for n in range(10000):
        p = log_dir / (f"{stem}.mcap" if n == 0 else f"{stem}-{n}.mcap")
        try:
            return p, os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            continue
        except OSError as e:
            raise LogError(f"cannot create log file {p}: {e.strerror}") from None
    raise LogError(f"cannot create a log file in {log_dir}: 10000 files named {stem}*")


def event_text(message: str, fields: Mapping[str, Any]) -> str:
    """foxglove.Log has no key/value fields: append them as ` | {json}` (readers split on the last ` | `)."""
    if not fields:
        return message
    return f"{message} | {json.dumps(md._jsonable(dict(fields)), sort_keys=True)}"


#: the mcap release `fast_add_message` was written against (it reproduces that Writer's bytes exactly)
FAST_PATH_MCAP = "1.6.0"
_MSG_HEAD = struct.Struct("<BQHIQQ")  # Message record: opcode 0x05, length, channel, sequence, log, publish time


class _PackedMessageIndex(MessageIndex):
    """mcap's MessageIndex with its (log time, offset) pairs packed in one struct.pack: the same record bytes.
    mcap 1.6.0 writes each pair with two `write8` calls (two packs, two writes) when a chunk closes: ~1 us per
    message, every message of the run. A batch of pairs (`_fast_add_records`) is kept as two uint64 arrays in
    `batches` (no tuple per message) and written as they are; `records` holds those added one at a time, and
    takes the batches first where the two meet (`flat`), so the pairs keep their order."""

    def __init__(self, channel_id: int, records: list[tuple[int, int]]) -> None:
        super().__init__(channel_id=channel_id, records=records)
        self.batches: list[tuple[Any, Any]] = []

    def flat(self) -> list[tuple[int, int]]:
        """`records` with the batches' pairs moved into it, in order."""
        if self.batches:
            head = [p for t, o in self.batches for p in zip(t.tolist(), o.tolist())]
            self.records[:0] = head  # (batches only come before one-at-a-time pairs: add_many flattens first)
            self.batches = []
        return self.records

    def write(self, stream: Any) -> None:
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write2(self.channel_id)
        if self.batches and not self.records:
            import numpy as np

            pairs = np.empty((sum(len(t) for t, _ in self.batches), 2), dtype="<u8")
            at = 0
            for t, o in self.batches:
                pairs[at:at + len(t), 0] = t
                pairs[at:at + len(t), 1] = o
                at += len(t)
            stream.write4(len(pairs) * 16)
            stream.write(pairs.tobytes())
        else:
            recs = self.flat()
            stream.write4(len(recs) * 16)
            stream.write(struct.pack(f"<{2 * len(recs)}Q", *itertools.chain.from_iterable(recs)))
        stream.finish_record()


def _fast_add_record(w: Writer, chunk_size: int) -> Callable[[int, int, bytes], None] | None:
    """``add(channel_id, log_time, record)``: a whole Message record (head included) into the open chunk with
    mcap 1.6.0's bookkeeping (chunk buffer, message index, chunk and file statistics, size-triggered chunk
    close), reaching into the Writer's private state; None with any other mcap version."""
    try:
        version = importlib_metadata.version("mcap")
        cb = w._Writer__chunk_builder  # type: ignore[attr-defined]
        st = w._Writer__statistics  # type: ignore[attr-defined]
        finalize = w._Writer__finalize_chunk  # type: ignore[attr-defined]
        rw = cb.record_writer
        _ = rw._buffer
    except Exception:
        return None
    if version != FAST_PATH_MCAP:
        return None
    indices, counts = cb.message_indices, st.channel_message_counts

    def add(channel_id: int, log_time: int, record: bytes) -> None:
        buf = rw._buffer  # replaced by a new BytesIO whenever a chunk is closed
        off = buf.tell()
        buf.write(record)
        mi = indices.get(channel_id)
        if mi is None:
            mi = indices[channel_id] = _PackedMessageIndex(channel_id=channel_id, records=[])
        mi.flat().append((log_time, off))
        if cb.num_messages == 0 or log_time < cb.message_start_time:
            cb.message_start_time = log_time
        if log_time > cb.message_end_time:
            cb.message_end_time = log_time
        cb.num_messages += 1
        if st.message_count == 0 or log_time < st.message_start_time:
            st.message_start_time = log_time
        if log_time > st.message_end_time:
            st.message_end_time = log_time
        counts[channel_id] += 1
        st.message_count += 1
        if off + len(record) > chunk_size:
            finalize()

    return add


def fast_add_message(w: Writer, chunk_size: int) -> Callable[[int, int, bytes, int], None]:
    """`w.add_message` without its per-message Message object and field-by-field writes.

    mcap 1.6.0's add_message costs ~3.3 us per message, the largest part of the writer thread's
    time at 1 kHz; this closure does the same bookkeeping (`_fast_add_record`) with one struct.pack of
    the record's head, ~1.8 us. It reaches into the Writer's private state, so it is used only with
    FAST_PATH_MCAP; tests check that it writes the same bytes as add_message. Any other mcap version gets
    the public add_message.
    """
    add_record = _fast_add_record(w, chunk_size)
    if add_record is None:
        return w.add_message
    pack = _MSG_HEAD.pack

    def add(channel_id: int, log_time: int, data: bytes, publish_time: int) -> None:
        add_record(channel_id, log_time, pack(5, 22 + len(data), channel_id, 0, log_time, publish_time) + data)

    return add


#: Message records held by `fast_put_record` before they go into the chunk together (a log writer drain's are
#: ~160; the bound keeps an offline writer that never flushes from holding more than ~100 kB)
PUT_BATCH = 1024


def _fast_add_records(w: Writer, chunk_size: int) -> Callable[[list[int], list[int], list[bytes]], None] | None:
    """``add_many(channel_ids, log_times, records)``: `_fast_add_record` of each, in order, with the bookkeeping
    done once for the batch by numpy: one write of the joined records, their offsets from the lengths, each
    channel's (log time, offset) pairs, the chunk's and the file's time range and counts. The same records,
    offsets, index and statistics; a chunk past `chunk_size` closes after the batch, not inside it. None with
    another mcap."""
    if _fast_add_record(w, chunk_size) is None:  # (the same private state, the same version)
        return None
    cb = w._Writer__chunk_builder  # type: ignore[attr-defined]
    st = w._Writer__statistics  # type: ignore[attr-defined]
    finalize = w._Writer__finalize_chunk  # type: ignore[attr-defined]
    rw, indices, counts = cb.record_writer, cb.message_indices, st.channel_message_counts

    def add_many(cids: list[int], lts: list[int], recs: list[bytes]) -> None:
        import numpy as np

        n = len(recs)
        if not n:
            return
        buf = rw._buffer
        off0 = buf.tell()
        buf.write(b"".join(recs))
        offs = np.empty(n, dtype=np.uint64)
        offs[0] = off0
        if n > 1:
            np.cumsum(np.fromiter(map(len, recs[:-1]), np.uint64, n - 1), out=offs[1:])
            offs[1:] += off0
        c = np.fromiter(cids, np.int64, n)
        t = np.fromiter(lts, np.uint64, n)
        first = int(c[0])
        if bool((c == first).all()):
            groups = [first]
        else:  # (in the order of their first message: the chunk writes its indexes in the order it met them)
            u, at = np.unique(c, return_index=True)
            groups = u[np.argsort(at)].tolist()
        for cid in groups:  # each channel's index in the file's order
            if len(groups) == 1:
                tc, oc = t, offs
            else:
                sel = c == cid
                tc, oc = t[sel], offs[sel]
            mi = indices.get(cid)
            if mi is None:
                mi = indices[cid] = _PackedMessageIndex(channel_id=cid, records=[])
            if mi.records:  # (after pairs added one at a time: in order, as tuples)
                mi.records.extend(zip(tc.tolist(), oc.tolist()))
            else:
                mi.batches.append((tc, oc))
            counts[cid] += len(tc)
        lo, hi = int(t.min()), int(t.max())
        if cb.num_messages == 0 or lo < cb.message_start_time:
            cb.message_start_time = lo
        if hi > cb.message_end_time:
            cb.message_end_time = hi
        cb.num_messages += n
        if st.message_count == 0 or lo < st.message_start_time:
            st.message_start_time = lo
        if hi > st.message_end_time:
            st.message_end_time = hi
        st.message_count += n
        if buf.tell() > chunk_size:
            finalize()

    return add_many


def fast_put_record(w: Writer, chunk_size: int,
                    rf: "RunFile") -> tuple[Callable[[str, int, bytes], None], Callable[[int, int, bytes], None],
                                            Callable[[], None]] | None:
    """``(put, commit)``: `RunFile._put` of a Message record packed whole by the caller (schemas.frame_record,
    FixedLayout.record_encoder): ``put(topic, log_time, record)`` tees and counts it at once and holds it;
    ``hold(channel_id, log_time, record)`` only holds it (RunFile's other messages, their record built by
    `fast_add_message`'s head); ``commit()`` hands what is held to the chunk (`_fast_add_records`), which it does
    itself every PUT_BATCH records. The RunFile commits before anything else reaches the writer (metadata, a
    flush, the footer), so the file's order is the order of the calls. None where `fast_add_message` would fall back to
    mcap's public add_message."""
    add_many = _fast_add_records(w, chunk_size)
    if add_many is None:
        return None
    cids, topic_counts, head = rf.cid, rf.counts, schemas.MCAP_MESSAGE_HEAD_SIZE
    held_c: list[int] = []
    held_t: list[int] = []
    held_r: list[bytes] = []

    def commit() -> None:
        if held_r:
            c, t, r = held_c[:], held_t[:], held_r[:]
            del held_c[:], held_t[:], held_r[:]
            add_many(c, t, r)

    def hold(channel_id: int, log_time: int, record: bytes) -> None:
        held_c.append(channel_id)
        held_t.append(log_time)
        held_r.append(record)
        if len(held_r) >= PUT_BATCH:
            commit()

    def put(topic: str, log_time: int, record: bytes) -> None:
        held_c.append(cids[topic])
        held_t.append(log_time)
        held_r.append(record)
        if rf.tee is not None:
            rf.tee(topic, log_time, record[head:])
        topic_counts[topic] += 1
        rf.messages_written += 1
        rf.part_messages += 1
        if len(held_r) >= PUT_BATCH:
            commit()

    return put, hold, commit


#: the time base of the logs written by this version (run metadata "stamps"); logs without it put the
#: controller time t_s in ns in publish_time and the wall clock in log_time
STAMPS = "epoch-run-v2"
CLOCKS = ("wall", "lockstep", "run")


class RunFile:
    """The MCAP writer of one run with all channels registered.

    clock: "wall" (real-time HIL: wall stamps are the run's clock), "lockstep" (wall stamps are mapped
    onto the controller's clock, after the latest cycle) or "run" (the caller passes run-clock stamps
    already: the simulation).
    """

    def __init__(self, path: Path, fd: int, *, start_ns: int, fast: bool = True, clock: str = "wall",
                 ros2: bool = False) -> None:
        self.path = Path(path)
        self.start_ns = start_ns
        self._fast = fast
        #: also write the ROS 2 channels (ros2_live.py): CDR beside the protobuf channels
        self.ros2 = bool(ros2)
        self._r2: Any = _ros2() if self.ros2 else None
        self._stream = Unbuffered(fd)
        self._w, self.cid = self._open_writer(self._stream, self.ros2)
        self.counts: dict[str, int] = dict.fromkeys(ch.CHANNELS, 0)
        if self.ros2:
            self.counts.update(dict.fromkeys(_ros2().TOPICS, 0))
        #: CAN FD frames not put on the ROS 2 frame topics (can_msgs/Frame holds 8 bytes and no FD flag)
        self.ros2_fd_skipped = 0
        self._odom_prev: tuple[int, float, float, float] | None = None  # the last /odom pose, for its twist
        self.messages_written = 0
        # split runs (roll()): this part's messages and bytes, and the parts already closed
        self.part_messages = 0
        self.part_first_t_s: float | None = None
        self.closed_parts: list[dict[str, Any]] = []
        #: what every part of a split run starts with (writer.start_run_file sets them)
        self.header_metadata: dict[str, Mapping[str, Any]] = {}
        self.header_attachments: dict[str, bytes] = {}
        self._enc = FoxgloveEncoder()  # the same encoder serves the emulator's live view
        self._pose_bucket = -1  # 100 Hz decimation of poses derived from cycles, by controller time
        self._tf_bucket = -1
        self._truth_seen = False
        if clock not in CLOCKS:
            raise LogError(f"unknown log clock {clock!r}; choose from {', '.join(CLOCKS)}")
        self.clock = clock
        self.t0_ns: int | None = None  # epoch ns of t_s = 0, from the first cycle
        self._last_t_s: float | None = None  # t_s of the latest cycle written
        self._last_wall = 0  # that cycle's wall stamp, and its run-clock stamp
        self._last_run = 0
        self._period_ns = 1_000_000
        self._mapped = 0  # latest mapped stamp (lockstep): mapped stamps never go backwards
        self._fb_due = False  # the next /wheels/feedback belongs to the cycle just written
        self._truth_held: list[tuple[int, float, float, float, float]] = []
        self.truth_after_end = 0
        self._wire()
        self._rec_cycle = schemas.CONTROL.record_encoder(self.cid[ch.CONTROL])
        self._rec_cmd = schemas.WHEEL_COMMAND.record_encoder(self.cid[ch.WHEELS_COMMAND])
        self._rec_fb = schemas.WHEEL_FEEDBACK.record_encoder(self.cid[ch.WHEELS_FEEDBACK])
        head = struct.Struct(schemas.MCAP_MESSAGE_HEAD).pack
        fb_len, fb_cid = 22 + schemas.WHEEL_FEEDBACK.size, self.cid[ch.WHEELS_FEEDBACK]
        #: the head of a WheelFeedback message's record (log time, publish time): feedback_built
        self._fb_head: Callable[[int, int], bytes] = lambda lt, pt: head(5, fb_len, fb_cid, 0, lt, pt)
        self._finished = False
        #: called with (topic, log_time_ns, payload) of every message written: the live Foxglove view
        #: (foxglove_live.FoxgloveLive.put, which never raises)
        self.tee: Callable[[str, int, bytes], None] | None = None

    @staticmethod
    def _open_writer(stream: Unbuffered, ros2: bool = False) -> tuple[Writer, dict[str, int]]:
        """A started mcap Writer on `stream` with every schema and channel registered (the same ids in
        every part of a split run: they are registered in the same order)."""
        w = Writer(stream, chunk_size=CHUNK_SIZE,  # type: ignore[arg-type]  # write/tell/flush is all it uses
                   compression=CompressionType.ZSTD, index_types=INDEX_TYPES)
        w.start(profile=ch.PROFILE, library="mwov-hil")
        defs = channel_defs()  # the one list the live Foxglove server advertises too
        sids: dict[str, int] = {}
        for d in defs:  # every schema first, then every channel
            if d.schema_name not in sids:
                sids[d.schema_name] = w.register_schema(
                    name=d.schema_name, encoding=d.schema_encoding, data=d.schema_data
                )
        cid = {d.topic: w.register_channel(d.topic, d.message_encoding, sids[d.schema_name], d.metadata) for d in defs}
        if ros2:
            cid.update(_ros2().register(w.register_schema, w.register_channel))
        return w, cid

    def _wire(self) -> None:
        """The message writers of the current mcap Writer: `_add` (a message given as its data) and `_put_rec` (the
        per-cycle messages packed with their record head in one go; None: encode, then _put). With mcap 1.6.0 both
        hold their records, in the calls' order, until `commit` (fast_put_record)."""
        self._put_rec: Callable[[str, int, bytes], None] | None = None
        self.commit: Callable[[], None] = _nothing
        add = fast_add_message(self._w, CHUNK_SIZE) if self._fast else self._w.add_message
        self._add = add
        pr = fast_put_record(self._w, CHUNK_SIZE, self) if self._fast else None
        if pr is not None:
            self._put_rec, hold, self.commit = pr
            pack = _MSG_HEAD.pack

            def add_held(channel_id: int, log_time: int, data: bytes, publish_time: int) -> None:
                hold(channel_id, log_time, pack(5, 22 + len(data), channel_id, 0, log_time, publish_time) + data)

            self._add = add_held

    @property
    def last_t_s(self) -> float | None:
        """Controller time of the latest cycle written."""
        return self._last_t_s

    @property
    def period_s(self) -> float:
        """The control period, from the latest two cycles (1 ms until there are two)."""
        return self._period_ns / 1e9

    @property
    def part_bytes(self) -> int:
        """Bytes of the current part handed to the OS so far (chunks close at every flush)."""
        return self._stream.pos

    def roll(self, path: Path, fd: int, metadata: Mapping[str, Mapping[str, Any]],
             attachments: Mapping[str, bytes] | None = None) -> dict[str, Any]:
        """Close this part (summary section and footer: a valid indexed MCAP) and go on in a new file
        `path` (opened as `fd`) with the same channels, `metadata` and `attachments` written first.

        Call it at a cycle boundary (after a cycle's /wheels/feedback). The run's clock, the pose
        decimation and truth held back for the next cycle carry over, so the parts read as one run.
        Returns what the closed part holds ({"file", "messages", "bytes", "first_t_s", "last_t_s"})."""
        self.commit()
        self._w.finish()
        self._stream.close()
        done = {"file": self.path.name, "messages": self.part_messages, "bytes": self._stream.pos,
                "first_t_s": self.part_first_t_s, "last_t_s": self._last_t_s}
        self.closed_parts.append(done)
        self.path = Path(path)
        self._stream = Unbuffered(fd)
        self._w, cid = self._open_writer(self._stream, self.ros2)
        assert cid == self.cid, "channel ids differ between parts"
        self._wire()
        self.part_messages = 0
        self.part_first_t_s = None
        for name, values in metadata.items():
            self.write_metadata(name, values)
        for name, data in (attachments or {}).items():
            self.write_attachment(name, data, self.start_ns)
        return done

    # --- records written once -------------------------------------------------------------------
    def write_metadata(self, name: str, values: Mapping[str, Any]) -> None:
        self.commit()
        self._w.add_metadata(name, md.encode(values))

    def write_attachment(self, name: str, data: bytes, t_ns: int) -> None:
        media = _MEDIA_TYPES.get(Path(name).suffix.lower(), "application/octet-stream")
        self.commit()
        self._w.add_attachment(create_time=t_ns, log_time=t_ns, name=name, media_type=media, data=bytes(data))

    # --- messages ---------------------------------------------------------------------------------
    def _put(self, topic: str, t_ns: int, data: bytes, pub_ns: int) -> None:
        self._add(self.cid[topic], t_ns, data, pub_ns)
        if self.tee is not None:
            self.tee(topic, t_ns, data)
        self.counts[topic] += 1
        self.messages_written += 1
        self.part_messages += 1

    def _put_ros(self, topic: str, t_ns: int, data: bytes, pub_ns: int) -> None:
        """A ROS 2 message (not teed: the live Foxglove view serves the protobuf channels)."""
        self._add(self.cid[topic], t_ns, data, pub_ns)
        self.counts[topic] += 1
        self.messages_written += 1
        self.part_messages += 1

    def extra_channel(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                      message_encoding: str) -> int:
        """Register one more channel (an imported capture's decoded signals) in this part; returns its id
        for `put_extra`. Not carried into the next part of a split run."""
        self.commit()
        sid = self._w.register_schema(name=schema_name, encoding=schema_encoding, data=schema_data)
        return self._w.register_channel(topic, message_encoding, sid)

    def put_extra(self, channel_id: int, t_ns: int, data: bytes) -> None:
        self._add(channel_id, int(t_ns), data, int(t_ns))
        self.messages_written += 1
        self.part_messages += 1

    # --- the run's clock ----------------------------------------------------------------------------
    def run_ns(self, t_ns: int) -> int:
        """A wall-clock stamp on the run's clock (see the module docstring)."""
        if self.clock != "lockstep" or self._last_t_s is None:
            return int(t_ns)
        v = self._last_run + min(max(int(t_ns) - self._last_wall, 0), self._period_ns - 1)
        if v < self._mapped:
            v = self._mapped
        self._mapped = v
        return v

    def cycle_ns(self, t_s: float) -> int:
        """Epoch ns of controller time t_s (t0 + t_s); before the first cycle, t_s itself in ns."""
        return (self.t0_ns or 0) + _ns(t_s)

    # --- messages ---------------------------------------------------------------------------------
    def can(self, t_ns: int, can_id: int, data: bytes, tx: bool, bus_t_ns: int | None = None, flags: int = -1,
            dlc: int = -1, bus: str = "") -> None:
        """One frame. `flags`: schemas.F_* bits (-1: unknown, as from a caller that predates them: a 29-bit ID
        is inferred from its value); `dlc` -1: len(data); `bus` the channel it was on; `bus_t_ns` the bus's
        receive stamp (None: it gave none, and the frame holds our own stamp `t_ns` in its place)."""
        lt = self.run_ns(t_ns)
        # the frame itself keeps wall time (the bus's stamp, else the wall clock when it was handed over):
        # in lockstep log_time is the controller's clock, and the real bus timing would be lost
        b = bus_t_ns if bus_t_ns is not None else int(t_ns)
        if flags < 0:
            flags = schemas.F_EXT if can_id > 0x7FF else 0
        if self._put_rec is not None:
            topic = ch.CAN_TX if tx else ch.CAN_RX
            self._put_rec(topic, lt, schemas.frame_record(self.cid[topic], lt, b, can_id, bool(tx), bytes(data), flags,
                                                          None if dlc < 0 else dlc, bus, int(t_ns),
                                                          bus_t_ns is not None))
        else:
            self._put(ch.CAN_TX if tx else ch.CAN_RX, lt,
                      schemas.encode_frame(b, can_id, bool(tx), bytes(data), flags, None if dlc < 0 else dlc, bus,
                                           int(t_ns), bus_t_ns is not None), b)
        r2 = self._r2
        if r2 is not None:
            if flags & schemas.F_FD:
                self.ros2_fd_skipped += 1
                return
            # stamped with the bus's time, as the frame itself (log time: the run's clock, as /can/*)
            self._put_ros("/to_can_bus" if tx else "/from_can_bus", lt, r2.encode_frame(
                b, bus, can_id, bool(flags & schemas.F_RTR), bool(flags & schemas.F_EXT), bool(flags & schemas.F_ERR),
                len(data) if dlc < 0 else dlc, bytes(data)), b)

    def can_records(self, t_ns: Any, can_ids: Any, tx: Any, data: Any, bus_t_ns: Any, flags: Any, dlc: Any,
                    bus: str) -> tuple[list[str], list[int], list[bytes]] | None:
        """`can` of k frames of one bus and one data length at once, encoded by numpy (schemas.frame_records) but
        not written: (topics, log times, records), each to go to `put_record` in the run's order. Arrays of k as
        `can` takes them (`data` (k, n) uint8, `bus_t_ns` -1 where none, `flags` and `dlc` -1 where unknown). None
        where `can` one by one must do it: a lockstep clock (its stamps depend on the cycles between the frames),
        the ROS 2 channels, mcap's public path, or values the struct would refuse."""
        import numpy as np

        if self._put_rec is None or self._r2 is not None or self.clock == "lockstep":
            return None
        t = np.asarray(t_ns, dtype=np.int64)
        bt = np.asarray(bus_t_ns, dtype=np.int64)
        ids = np.asarray(can_ids, dtype=np.int64)
        fl = np.asarray(flags, dtype=np.int64)
        dl = np.asarray(dlc, dtype=np.int64)
        k, n = data.shape
        if not k or (t < 0).any() or (bt < -1).any() or (ids < 0).any() or (ids > 0xFFFFFFFF).any() \
                or (dl > 0xFFFFFFFF).any():
            return None
        fl = np.where(fl < 0, np.where(ids > 0x7FF, schemas.F_EXT, 0), fl)
        txb = np.asarray(tx, dtype=bool)
        stamped = bt >= 0
        b = np.where(stamped, bt, t)
        cid_tx, cid_rx = self.cid[ch.CAN_TX], self.cid[ch.CAN_RX]
        recs = schemas.frame_records(np.where(txb, cid_tx, cid_rx), t, b, ids, txb, data, fl,
                                     np.where(dl < 0, n, dl), bus, t, stamped)
        topics = [ch.CAN_TX if x else ch.CAN_RX for x in txb.tolist()]
        return topics, t.tolist(), recs

    def put_record(self, topic: str, log_time: int, record: bytes) -> None:
        """Write a Message record `can_records` built (only where it gave any), into the current part: a split run
        rolls to a new writer between two calls."""
        self._put_rec(topic, log_time, record)  # type: ignore[misc]  # (set wherever can_records builds)

    def cycle(self, t_ns: int, values: Sequence[float]) -> None:
        # encoded first: a malformed record raises before any state changes
        if self._put_rec is not None:
            t_s = float(values[_T])
            t0 = int(t_ns) - _ns(t_s) if self.t0_ns is None else self.t0_ns
            lt = (t0 or 0) + _ns(t_s)  # cycle_ns(t_s) once t0 is set
            rec: bytes | None = self._rec_cycle(lt, lt, *values)
            self.t0_ns = t0
            self._cycle_written(t_ns, t_s, lt, rec, None, values)
        else:
            data = schemas.CONTROL.encode(values)
            t_s = float(values[_T])
            if self.t0_ns is None:
                self.t0_ns = int(t_ns) - _ns(t_s)
            self._cycle_written(t_ns, t_s, self.cycle_ns(t_s), None, data, values)

    def records_built(self) -> bool:
        """Do `cycle_records`, `command_records` and `feedback_payloads` build here (a wall or run clock, no ROS 2
        channels, mcap's fast path)? Else the records go one by one through cycle, wheel_command and
        wheel_feedback."""
        return self._put_rec is not None and self._r2 is None and self.clock != "lockstep"

    def cycle_records(self, t_ns: Any, values: Any) -> tuple[int, list[int], list[float], list[int],
                                                              list[bytes]] | None:
        """`cycle` of k cycle records at once, encoded by numpy, not written: (t0, wall stamps, t_s, log times,
        records), for `cycle_built` of each in the run's order. `t_ns` (k,) int64, `values` (k, n) float64 (the
        ring's). None where `cycle` one by one must do it: not `records_built`, a t_s that is not finite, or a
        stamp the struct would refuse."""
        import numpy as np

        if not self.records_built():
            return None
        t = np.asarray(t_ns, dtype=np.int64)
        v = np.ascontiguousarray(values, dtype=np.float64)
        t_s = v[:, _T]
        x = t_s * 1e9
        if not len(t) or not np.isfinite(x).all() or (np.abs(x) >= 2.0 ** 62).any():
            return None
        ns = np.maximum(np.rint(x), 0.0).astype(np.int64)  # _ns: round half to even, at least 0
        t0 = int(t[0]) - int(ns[0]) if self.t0_ns is None else self.t0_ns
        if abs(t0) >= 1 << 62:
            return None
        lt = ns + t0
        if (lt < 0).any():
            return None
        recs = schemas.CONTROL.records(self.cid[ch.CONTROL], lt, v.view(np.uint8))
        return t0, t.tolist(), t_s.tolist(), lt.tolist(), recs

    def cycle_built(self, t0: int, t_ns: int, t_s: float, lt: int, record: bytes, values: Any) -> None:
        """`cycle` of one record `cycle_records` built (`values`: its row, for the poses), in the run's order."""
        self.t0_ns = t0
        self._cycle_written(t_ns, t_s, lt, record, None, values)

    def _cycle_written(self, t_ns: int, t_s: float, lt: int, rec: bytes | None, data: bytes | None,
                       values: Any) -> None:
        """A cycle's message (its whole record, or its data) and what follows from it: the run's clock, the poses
        at 100 Hz, truth held for it."""
        if self._last_t_s is not None and lt > self._last_run:
            self._period_ns = lt - self._last_run
        self._last_t_s, self._last_wall, self._last_run = t_s, int(t_ns), lt
        if self.part_first_t_s is None:
            self.part_first_t_s = t_s
        self._mapped = max(self._mapped, lt)
        if rec is not None:
            self._put_rec(ch.CONTROL, lt, rec)  # type: ignore[misc]  # (set whenever rec is)
        else:
            assert data is not None
            self._put(ch.CONTROL, lt, data, lt)
        r2 = self._r2
        if r2 is not None:
            self._put_ros("/joint_states", lt, r2.encode_joint_state(lt, values), lt)
        bucket = _bucket(t_s)
        if bucket != self._pose_bucket:
            self._pose_bucket = bucket
            # (float: a row of the ring's values is numpy's; a float of a float is itself)
            rx, ry, rp = float(values[_RX]), float(values[_RY]), float(values[_RP])
            ex, ey, ep = float(values[_EX]), float(values[_EY]), float(values[_EP])
            self._put(ch.POSE_REFERENCE, lt, self._pose_bytes(lt, rx, ry, rp), lt)
            self._put(ch.POSE_ESTIMATE, lt, self._pose_bytes(lt, ex, ey, ep), lt)
            if r2 is not None:
                self._put_ros("/pose_reference", lt, r2.encode_pose_stamped(lt, *_pose7(rx, ry, rp)), lt)
                tw = r2.twist_from_poses(self._odom_prev, lt, ex, ey, ep)
                self._odom_prev = (lt, ex, ey, ep)
                self._put_ros("/odom", lt, r2.encode_odometry(lt, *_pose7(ex, ey, ep), *tw), lt)
            if not self._truth_seen and bucket != self._tf_bucket:
                self._tf_bucket = bucket
                self._put(ch.TF, lt, self._tf_bytes(lt, ex, ey, ep), lt)
        self._fb_due = True
        if self._truth_held:  # truth stamped with an earlier cycle, and the run went on: it was in the run
            held, self._truth_held = self._truth_held, []
            for item in held:
                self._write_truth(*item[1:])

    def command_records(self, t_ns: Any, values: Any) -> list[bytes] | None:
        """`wheel_command` of k commands at once, not written: their records, for `put_record(WHEELS_COMMAND, t,
        record)` of each (log time: the wall stamp `t_ns`). `values` (k, 36) uint8: the four torques (float64) and
        the counter (uint32), little-endian. None where `records_built` is not, or a stamp the struct refuses."""
        import numpy as np

        t = np.asarray(t_ns, dtype=np.int64)
        if not self.records_built() or not len(t) or (t < 0).any():
            return None
        return schemas.WHEEL_COMMAND.records(self.cid[ch.WHEELS_COMMAND], t, values)

    def feedback_payloads(self, values: Any) -> list[bytes] | None:
        """The WheelFeedback messages of k feedback records at once (their data: the log time is known only in
        the run's order), for `feedback_built` of each. `values` (k, 112) uint8: angles and velocities (float64),
        counters and status (uint32), ages (int32), little-endian. None where `records_built` is not."""
        if not self.records_built() or not len(values):
            return None
        rows = schemas.WHEEL_FEEDBACK.payload_rows(values)
        blob, s = rows.tobytes(), rows.shape[1]
        return [blob[i:i + s] for i in range(0, len(blob), s)]

    def feedback_built(self, t_ns: int, payload: bytes) -> None:
        """`wheel_feedback` of one message `feedback_payloads` built, in the run's order."""
        lt = self._last_run if self._fb_due else self.run_ns(t_ns)
        self._fb_due = False
        self._put_rec(ch.WHEELS_FEEDBACK, lt, self._fb_head(lt, lt) + payload)  # type: ignore[misc]

    def wheel_command(self, t_ns: int, torques_nm: Sequence[float], counter: int) -> None:
        lt = self.run_ns(t_ns)
        if self._put_rec is not None:
            try:  # a counter the struct takes as it is: what the mask would give it
                rec = self._rec_cmd(lt, lt, *torques_nm, counter)
            except struct.error:
                rec = self._rec_cmd(lt, lt, *torques_nm, int(counter) & 0xFFFFFFFF)
            self._put_rec(ch.WHEELS_COMMAND, lt, rec)
            return
        self._put(ch.WHEELS_COMMAND, lt, schemas.WHEEL_COMMAND.encode((*torques_nm, int(counter) & 0xFFFFFFFF)), lt)

    def wheel_feedback(self, t_ns: int, angles_rad: Sequence[float], velocities_rad_s: Sequence[float],
                       counters: Any, status: Any, age_cycles: Any) -> None:
        # the wheel states the latest cycle used (the node logs them right after the cycle record)
        lt = self._last_run if self._fb_due else self.run_ns(t_ns)
        self._fb_due = False
        if self._put_rec is not None:
            rec = None
            if type(counters) is tuple and type(status) is tuple and type(age_cycles) is tuple \
                    and len(counters) == len(status) == len(age_cycles) == 4:
                try:  # (the ring's records): values the struct takes as they are, which the masks would keep
                    rec = self._rec_fb(lt, lt, *angles_rad, *velocities_rad_s, *counters, *status, *age_cycles)
                except struct.error:
                    pass
            if rec is None:
                rec = self._rec_fb(lt, lt, *angles_rad, *velocities_rad_s, *_four_u32(counters), *_four_u32(status),
                                   *_four_i32(age_cycles))
            self._put_rec(ch.WHEELS_FEEDBACK, lt, rec)
            return
        flat = (*angles_rad, *velocities_rad_s, *_four_u32(counters), *_four_u32(status), *_four_i32(age_cycles))
        self._put(ch.WHEELS_FEEDBACK, lt, schemas.WHEEL_FEEDBACK.encode(flat), lt)

    def truth(self, t_ns: int, t_s: float, x: float, y: float, phi: float) -> None:
        """Ground truth valid at controller time t_s (the cycle in which it arrived)."""
        if self._last_t_s is None or t_s <= self._last_t_s:
            # before the first cycle (t0 unknown yet), or stamped with a cycle already written: hold it
            # until another cycle shows the run went on (finish() drops what is still held)
            self._truth_held.append((int(t_ns), float(t_s), x, y, phi))
            return
        self._write_truth(float(t_s), x, y, phi)

    def _write_truth(self, t_s: float, x: float, y: float, phi: float) -> None:
        lt = self.cycle_ns(t_s)
        self._truth_seen = True
        self._put(ch.POSE_TRUTH, lt, self._pose_bytes(lt, x, y, phi), lt)
        if self._r2 is not None:
            self._put_ros("/pose_truth", lt, self._r2.encode_pose_stamped(lt, *_pose7(x, y, phi)), lt)
        bucket = _bucket(t_s)
        if bucket != self._tf_bucket:
            self._tf_bucket = bucket
            self._put(ch.TF, lt, self._tf_bytes(lt, x, y, phi), lt)

    def event(self, t_ns: int, level: str, message: str, fields: Mapping[str, Any] | None = None) -> None:
        lt = self.run_ns(t_ns)
        self._put(ch.EVENTS, lt, self._enc.log(lt, level, event_text(str(message), fields or {})), lt)

    def _pose_bytes(self, t_ns: int, x: float, y: float, phi: float) -> bytes:
        return self._enc.pose(t_ns, x, y, phi)

    def _tf_bytes(self, t_ns: int, x: float, y: float, phi: float) -> bytes:
        return self._enc.tf(t_ns, x, y, phi)

    # --- raw pre-encoded messages (vectorised offline logging) ------------------------------------
    def put_encoded(self, topic: str, t_ns: int, data: bytes, pub_ns: int) -> None:
        self._put(topic, t_ns, data, pub_ns)

    # --- life cycle -------------------------------------------------------------------------------
    def flush(self) -> None:
        """Close the current chunk and hand it to the OS (survives SIGKILL; no fsync: not power loss)."""
        self.commit()
        self._w.flush()

    def drop_held_truth(self) -> int:
        """Truth still held at the end arrived after the last cycle: not logged. Returns how many."""
        n = len(self._truth_held)
        self.truth_after_end += n
        self._truth_held = []
        return n

    def clock_info(self) -> dict[str, Any]:
        return {"clock": self.clock, "t0_ns": self.t0_ns, "truth_after_end": self.truth_after_end}

    def finish(self) -> int:
        """Write the summary section and footer and close the fd; returns the file size in bytes."""
        if self._finished:
            return self._stream.pos
        self.drop_held_truth()
        self._finished = True
        try:
            self.commit()
            self._w.finish()
        finally:
            self._stream.close()
        return self._stream.pos

    def abandon(self) -> None:
        """Close the fd without a footer (after a write error): `mwov-hil recover` can still read it."""
        self._finished = True
        self._stream.close()


def _nothing() -> None:
    pass


def _ros2() -> Any:
    """ros2_live, imported on first use (a run without --ros2 never loads it)."""
    from mwov_hil.log import ros2_live

    return ros2_live


def _pose7(x: float, y: float, phi: float) -> tuple[float, float, float, float, float, float, float]:
    """A planar pose as position xyz and orientation quaternion xyzw (a rotation phi about z)."""
    return (float(x), float(y), 0.0, 0.0, 0.0, math.sin(phi * 0.5), math.cos(phi * 0.5))


def _ns(t_s: float) -> int:
    try:
        return max(0, int(round(t_s * 1e9)))
    except (ValueError, OverflowError):
        return 0


def _bucket(t_s: float) -> int:
    try:
        return int(math.floor(t_s * ch.POSE_RATE_HZ + 1e-6))
    except (ValueError, OverflowError):
        return -2


def _four_u32(v: Any) -> tuple[int, int, int, int]:
    if isinstance(v, (int, float)) or (hasattr(v, "ndim") and v.ndim == 0):
        x = int(v) & 0xFFFFFFFF
        return (x, x, x, x)
    a, b, c, d = v
    return (int(a) & 0xFFFFFFFF, int(b) & 0xFFFFFFFF, int(c) & 0xFFFFFFFF, int(d) & 0xFFFFFFFF)


def _four_i32(v: Any) -> tuple[int, int, int, int]:
    if isinstance(v, (int, float)) or (hasattr(v, "ndim") and v.ndim == 0):
        x = _i32(v)
        return (x, x, x, x)
    a, b, c, d = v
    return (_i32(a), _i32(b), _i32(c), _i32(d))


def _i32(x: Any) -> int:
    return max(-(1 << 31), min((1 << 31) - 1, int(x)))
