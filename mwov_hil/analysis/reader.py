"""`load_run`: a run log (MCAP) back into arrays, metadata and events, reading only what analysis needs.

Frame and message counts come from the MCAP Statistics record, so the CAN channels (most of the
file) are never decoded here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mwov_hil.analysis.metrics import Series, compute_metrics
from mwov_hil.analysis.series import series_from_arrays
from mwov_hil.log import channels as ch
from mwov_hil.log import metadata as md
from mwov_hil.log import schemas
from mwov_hil.log.errors import LogError
from mwov_hil.log.mcap_read import attachment_names, read_metadata, read_summary, read_topics, topic_counts
from mwov_hil.log.records import CYCLE_FIELDS, CYCLE_INDEX


@dataclass
class Event:
    t_ns: int
    level: str
    message: str
    fields: dict[str, Any] = field(default_factory=dict)


@dataclass
class RunData:
    path: Path
    cycles: np.ndarray  # (N, len(CYCLE_FIELDS)), CYCLE_FIELDS order
    cycle_log_ns: np.ndarray  # (N,) uint64 log time of each cycle
    truth: np.ndarray | None  # (M, 4): t_s, x, y, phi (phi unwrapped); None without /pose/truth messages
    metadata: dict[str, dict[str, Any]]  # "run", "config", "versions", "git", "summary", ... (decoded JSON)
    counts: dict[str, int]  # messages per topic (MCAP Statistics)
    events: list[Event]
    attachments: list[str]

    @property
    def run(self) -> dict[str, Any]:
        return self.metadata.get("run", {})

    @property
    def summary(self) -> dict[str, Any]:
        return self.metadata.get("summary", {})

    @property
    def config(self) -> dict[str, Any]:
        return self.metadata.get("config", {})

    @property
    def has_nn(self) -> bool:
        if "has_nn" in self.run:
            return bool(self.run["has_nn"])
        return str(self.run.get("controller", "")).startswith("nnasmc")

    @property
    def diverged(self) -> bool:
        if "diverged" in self.summary:
            return bool(self.summary["diverged"])
        return any(e.message == "diverged" for e in self.events)

    @property
    def label(self) -> str:
        return self.path.name

    def series(self) -> Series:
        return series_from_arrays(self.cycles, self.truth, has_nn=self.has_nn, diverged=self.diverged)

    def metrics(self) -> dict[str, Any]:
        if len(self.cycles) == 0:
            raise LogError(f"{self.path}: no control cycles logged")
        return compute_metrics(self.series())


def decode_cycles(data: list[bytes]) -> np.ndarray:
    """ControlCycle payloads -> (N, len(CYCLE_FIELDS)). Fast path: our fixed layout, one numpy gather."""
    lay = schemas.CONTROL
    if not data:
        return np.zeros((0, len(CYCLE_FIELDS)))
    if all(len(b) == lay.size for b in data):
        u8 = np.frombuffer(b"".join(data), dtype=np.uint8).reshape(len(data), lay.size)
        if lay.rows_ok(u8):
            return np.ascontiguousarray(u8[:, lay.val_pos]).view("<f8").reshape(len(data), len(CYCLE_FIELDS))
    # another encoder (zeros omitted, other field order, an older schema): parse each message
    cls = schemas.CLASSES["ControlCycle"]
    out = np.zeros((len(data), len(CYCLE_FIELDS)))
    for i, b in enumerate(data):
        m = cls.FromString(b)
        j = 0
        for f in lay.fields:
            if f.count:
                v = list(getattr(m, f.name))[:f.count]
                out[i, j:j + len(v)] = v
                j += f.count
            else:
                out[i, j] = getattr(m, f.name)
                j += 1
    return out


def decode_poses(data: list[bytes]) -> np.ndarray:
    """foxglove.PoseInFrame payloads -> (N, 3) x, y, phi (phi from the z-axis quaternion, in (-pi, pi])."""
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

    out = np.empty((len(data), 3))
    parse = PoseInFrame.FromString
    atan2 = math.atan2
    for i, b in enumerate(data):
        p = parse(b).pose
        o = p.orientation
        out[i, 0] = p.position.x
        out[i, 1] = p.position.y
        out[i, 2] = 2.0 * atan2(o.z, o.w)
    return out


def decode_events(msgs: Any) -> list[Event]:
    from foxglove_schemas_protobuf.Log_pb2 import Log

    import json

    out = []
    for t, b in zip(msgs.log_time.tolist(), msgs.data):
        m = Log.FromString(b)
        text, fields = m.message, {}
        head, sep, tail = text.rpartition(" | ")
        if sep and tail.startswith("{"):
            try:
                fields = json.loads(tail)
                text = head
            except ValueError:
                pass
        out.append(Event(int(t), ch.LEVEL_NAMES.get(m.level, "unknown"), text, fields))
    return out


def _truth(msgs: Any, cycles: np.ndarray) -> np.ndarray | None:
    if len(msgs) == 0:
        return None
    xyphi = decode_poses(msgs.data)
    t = msgs.publish_time.astype(np.float64) / 1e9  # publish_time = controller time in ns
    order = np.argsort(t, kind="stable")
    tr = np.column_stack([t[order], xyphi[order]])
    tr[:, 3] = np.unwrap(tr[:, 3])
    if len(cycles):  # the quaternion lost whole turns: put the first heading next to the estimate's
        k = int(np.argmin(np.abs(cycles[:, CYCLE_INDEX["t_s"]] - tr[0, 0])))
        turns = np.round((cycles[k, CYCLE_INDEX["est_phi"]] - tr[0, 3]) / (2 * math.pi))
        tr[:, 3] += 2 * math.pi * turns
    return tr


def load_run(path: Path, *, events: bool = True) -> RunData:
    """Read a run log. One-line LogError for a missing, non-MCAP, truncated or foreign file."""
    path = Path(path)
    summary = read_summary(path)
    if summary is None:
        raise LogError(f"{path}: MCAP without a summary section; run `mwov-hil recover {path}` to index it")
    topics = {c.topic: summary.schemas.get(c.schema_id) for c in summary.channels.values()}
    sch = topics.get(ch.CONTROL)
    if sch is None or sch.name != ch.CHANNELS[ch.CONTROL]:
        shown = ", ".join(sorted(topics)[:6]) or "none"
        raise LogError(f"{path}: not a mwov-hil run log (no {ch.CONTROL} channel of {ch.CHANNELS[ch.CONTROL]}; "
                       f"topics: {shown})")
    wanted = [ch.CONTROL, ch.POSE_TRUTH] + ([ch.EVENTS] if events else [])
    msgs = read_topics(path, wanted, summary)
    cycles = decode_cycles(msgs[ch.CONTROL].data)
    truth = _truth(msgs[ch.POSE_TRUTH], cycles)
    meta = {name: md.decode(d) for name, d in read_metadata(path).items()}
    return RunData(
        path=path,
        cycles=cycles,
        cycle_log_ns=msgs[ch.CONTROL].log_time,
        truth=truth,
        metadata=meta,
        counts=topic_counts(summary),
        events=decode_events(msgs[ch.EVENTS]) if events else [],
        attachments=attachment_names(summary),
    )
