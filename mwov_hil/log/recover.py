"""Recover a torn MCAP (writer killed: no summary, no footer, maybe a partial last chunk).

`mcap` has no recovery; its StreamReader yields every complete record (schemas, channels and
messages inside complete chunks, metadata, attachments) and raises at the torn tail. We copy those
records into a new, indexed file, add a "recovery" metadata record, and report what was kept.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from mcap.records import Attachment, Channel, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from mwov_hil.log import metadata as md
from mwov_hil.log.errors import LogError
from mwov_hil.log.mcap_read import MAGIC
from mwov_hil.log.run_file import CHUNK_SIZE, INDEX_TYPES


@dataclass
class RecoverReport:
    source: Path
    output: Path
    messages: int = 0
    per_topic: dict[str, int] = field(default_factory=dict)
    metadata: int = 0
    attachments: int = 0
    intact: bool = False  # the source had a footer: nothing was torn
    stopped_at: int = 0  # byte offset after the last complete record read
    source_bytes: int = 0
    reason: str = ""  # why reading stopped early (the torn tail)
    orphans: int = 0  # messages whose channel record was lost


def recover(src: Path, dst: Path, *, overwrite: bool = False) -> RecoverReport:
    """Copy every complete record of `src` into a new indexed MCAP at `dst`."""
    src, dst = Path(src), Path(dst)
    if not src.exists():
        raise LogError(f"{src}: no such file")
    if src.is_dir():
        raise LogError(f"{src}: is a directory, not an MCAP file")
    with open(src, "rb") as f:
        head = f.read(8)
    if head != MAGIC:
        raise LogError(f"{src}: not an MCAP file (bad magic)" if head else f"{src}: empty file, not an MCAP log")
    same = dst.exists() and os.path.samefile(src, dst)
    if dst.exists() and not overwrite:
        raise LogError(f"{dst}: exists; pass --force to overwrite it" + (" (it is the input file)" if same else ""))
    tmp = dst.with_name(f".{dst.name}.recovering")
    rep = RecoverReport(src, dst, source_bytes=src.stat().st_size)
    schema_map: dict[int, int] = {}
    chan_map: dict[int, tuple[int, str]] = {}
    try:
        with open(src, "rb") as f, open(tmp, "wb") as out:
            w = Writer(out, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD, index_types=INDEX_TYPES)
            started = False
            it = StreamReader(f, skip_magic=False).records
            while True:
                try:
                    rec = next(it)
                except StopIteration:
                    break
                except Exception as e:  # EndOfFile, McapError, struct.error, zstd errors: the torn tail
                    rep.reason = f"{type(e).__name__}: {e}"[:200]
                    break
                rep.stopped_at = f.tell()
                if isinstance(rec, Header):
                    w.start(profile=rec.profile, library=(rec.library + " +mwov-hil-recover").strip())
                    started = True
                    continue
                if not started:
                    w.start()
                    started = True
                if isinstance(rec, Schema):
                    if rec.id not in schema_map:
                        schema_map[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel):
                    if rec.id not in chan_map:
                        sid = schema_map.get(rec.schema_id, 0)
                        chan_map[rec.id] = (w.register_channel(rec.topic, rec.message_encoding, sid, dict(rec.metadata)),
                                            rec.topic)
                elif isinstance(rec, Message):
                    c = chan_map.get(rec.channel_id)
                    if c is None:
                        rep.orphans += 1
                        continue
                    w.add_message(c[0], rec.log_time, rec.data, rec.publish_time, rec.sequence)
                    rep.messages += 1
                    rep.per_topic[c[1]] = rep.per_topic.get(c[1], 0) + 1
                elif isinstance(rec, Metadata):
                    if rec.name != "recovery":
                        w.add_metadata(rec.name, dict(rec.metadata))
                        rep.metadata += 1
                elif isinstance(rec, Attachment):
                    w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
                    rep.attachments += 1
                elif isinstance(rec, (DataEnd, Footer)):
                    rep.intact = True
                    break
            if not started:
                w.start()
            w.add_metadata("recovery", md.encode({
                "source": src.name, "source_bytes": rep.source_bytes, "messages": rep.messages,
                "intact": rep.intact, "stopped_at_byte": rep.stopped_at, "reason": rep.reason,
            }))
            w.finish()
        os.replace(tmp, dst)
    except OSError as e:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise LogError(f"cannot write {dst}: {e.strerror}") from None
    return rep
