"""Reading MCAP files fast and failing clearly: file checks, summary, and per-topic message extraction.

`mcap`'s own readers parse every record of a chunk into Python objects (~3 us each); a 10-minute 1 kHz
log holds ~5 M messages, most of them CAN frames an analysis does not need. `read_topics` instead
decompresses each chunk and walks its records with one `struct.unpack_from` per record (~0.3 us),
keeping only the wanted channels. Files without a summary or chunk index fall back to
`make_reader(...).iter_messages(topics, log_time_order=False)`.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader, make_reader
from mcap.records import Chunk
from mcap.summary import Summary

from mwov_hil.log.errors import LogError

MAGIC = b"\x89MCAP0\r\n"
_REC = struct.Struct("<BQH")  # opcode, record length, channel id (the first field of a Message)
_TIMES = struct.Struct("<QQ")  # log_time, publish_time (after the 4-byte sequence)
_MSG = int(Opcode.MESSAGE)


@dataclass
class TopicMessages:
    """Messages of one topic in file order (our writer writes in arrival order)."""

    topic: str
    log_time: np.ndarray  # uint64 ns
    publish_time: np.ndarray  # uint64 ns
    data: list[bytes] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.data)


def truncated_message(path: Path) -> str:
    return f"{path}: truncated MCAP (no footer/summary: the writer was killed?); run `mwov-hil recover {path}`"


def check_file(path: Path) -> None:
    """Raise LogError with one line for a missing, empty, non-MCAP or truncated file."""
    path = Path(path)
    if not path.exists():
        raise LogError(f"{path}: no such file")
    if path.is_dir():
        raise LogError(f"{path}: is a directory, not an MCAP file")
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(8)
            if size >= 16:
                f.seek(-8, os.SEEK_END)
            tail = f.read(8)
    except OSError as e:
        raise LogError(f"{path}: cannot read: {e.strerror}") from None
    if size == 0:
        raise LogError(f"{path}: empty file, not an MCAP log")
    if head != MAGIC:
        raise LogError(f"{path}: not an MCAP file (bad magic)")
    if size < 16 or tail != MAGIC:
        raise LogError(truncated_message(path))


def read_summary(path: Path) -> Summary | None:
    """The summary section (None if the writer wrote none); LogError if the footer is unreadable."""
    check_file(path)
    try:
        with open(path, "rb") as f:
            return SeekingReader(f).get_summary()
    except Exception:  # torn or corrupt footer/summary: mcap raises several types (or struct.error)
        raise LogError(truncated_message(Path(path))) from None


def topic_counts(summary: Summary | None) -> dict[str, int]:
    """Messages per topic from the Statistics record (no message is read); every channel listed."""
    if summary is None:
        return {}
    out: dict[str, int] = {c.topic: 0 for c in summary.channels.values()}
    if summary.statistics is not None:
        for cid, n in summary.statistics.channel_message_counts.items():
            ch = summary.channels.get(cid)
            if ch is not None:
                out[ch.topic] = out.get(ch.topic, 0) + n
    return out


def read_topics(path: Path, topics: Iterable[str], summary: Summary | None = None) -> dict[str, TopicMessages]:
    """All messages of `topics` (missing topics give empty results)."""
    path = Path(path)
    topics = list(topics)
    if summary is None:
        summary = read_summary(path)
    if summary is None or not summary.chunk_indexes:
        return _read_slow(path, topics)
    ids: dict[int, str] = {c.id: c.topic for c in summary.channels.values() if c.topic in topics}
    lt: dict[str, list[int]] = {t: [] for t in topics}
    pt: dict[str, list[int]] = {t: [] for t in topics}
    data: dict[str, list[bytes]] = {t: [] for t in topics}
    unpack, times = _REC.unpack_from, _TIMES.unpack_from
    try:
        with open(path, "rb") as f:
            for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
                if ci.message_index_offsets and not (set(ci.message_index_offsets) & set(ids)):
                    continue  # indexed chunk without any wanted channel
                f.seek(ci.chunk_start_offset + 9)
                buf = _chunk_bytes(Chunk.read(ReadDataStream(f)))
                off, end = 0, len(buf)
                while off < end:
                    op, n, cid = unpack(buf, off)
                    if op == _MSG and cid in ids:
                        t = ids[cid]
                        a, b = times(buf, off + 15)
                        lt[t].append(a)
                        pt[t].append(b)
                        data[t].append(buf[off + 31:off + 9 + n])
                    off += 9 + n
    except LogError:
        raise
    except Exception as e:
        raise LogError(f"{path}: corrupt chunk ({type(e).__name__}); run `mwov-hil recover {path}`") from None
    return {t: TopicMessages(t, np.array(lt[t], dtype=np.uint64), np.array(pt[t], dtype=np.uint64), data[t])
            for t in topics}


def _chunk_bytes(chunk: Chunk) -> bytes:
    if chunk.compression == "zstd":
        import zstandard

        return zstandard.decompress(chunk.data, chunk.uncompressed_size)
    if chunk.compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(chunk.data)
    if chunk.compression == "":
        return chunk.data
    raise LogError(f"unsupported chunk compression {chunk.compression!r}")


def _read_slow(path: Path, topics: list[str]) -> dict[str, TopicMessages]:
    lt: dict[str, list[int]] = {t: [] for t in topics}
    pt: dict[str, list[int]] = {t: [] for t in topics}
    data: dict[str, list[bytes]] = {t: [] for t in topics}
    try:
        with open(path, "rb") as f:
            for _, ch, m in make_reader(f).iter_messages(topics=topics, log_time_order=False):
                lt[ch.topic].append(m.log_time)
                pt[ch.topic].append(m.publish_time)
                data[ch.topic].append(m.data)
    except Exception as e:
        raise LogError(f"{path}: unreadable MCAP ({type(e).__name__}); run `mwov-hil recover {path}`") from None
    return {t: TopicMessages(t, np.array(lt[t], dtype=np.uint64), np.array(pt[t], dtype=np.uint64), data[t])
            for t in topics}


def read_metadata(path: Path) -> dict[str, dict[str, str]]:
    try:
        with open(path, "rb") as f:
            return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    except Exception:
        raise LogError(truncated_message(Path(path))) from None


def attachment_names(summary: Summary | None) -> list[str]:
    return [a.name for a in summary.attachment_indexes] if summary is not None else []


def read_attachment(path: Path, name: str) -> bytes | None:
    with open(path, "rb") as f:
        for a in make_reader(f).iter_attachments():
            if a.name == name:
                return a.data
    return None


__all__ = ["TopicMessages", "check_file", "read_summary", "read_topics", "read_metadata", "topic_counts",
           "attachment_names", "read_attachment", "truncated_message"]
