"""Readers check a channel's schema name and encodings before they decode: an MCAP written by another
tool under our topic names is named channel by channel and skipped, never an internal error
(analyze, view, replay, export, report, recover, and analyze after recover). `view` runs as a real
`python -m mwov_hil` process (the Rerun SDK's recording is per process); the other commands read files only
and call the same entry point in this process (tests/inproc.py: no interpreter start-up per call)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from inproc import cli
from mcap.reader import make_reader
from mcap.writer import Writer

from mwov_hil.log import channels as ch

PY = sys.executable


def sh(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    if args[0] != "view":
        return cli(*args, cwd=cwd)
    return subprocess.run([PY, "-m", "mwov_hil", *args], capture_output=True, text=True, timeout=300, cwd=cwd)


def _foreign(path: Path) -> None:
    """Another tool's file: our topic names, JSON messages."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="other-tool")
        sid = w.register_schema("other.Thing", "jsonschema", b'{"type":"object"}')
        for topic in ch.CHANNELS:
            c = w.register_channel(topic, "json", sid)
            for k in range(10):
                t = 1_700_000_000_000_000_000 + k * 1_000_000
                w.add_message(c, t, json.dumps({"k": k}).encode(), t)
        w.finish()


def _with_foreign(src: Path, dst: Path, topics: set[str]) -> None:
    """`src` rewritten with `topics` carried by a JSON channel of another schema (the rest unchanged)."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        r = make_reader(f)
        w = Writer(g)
        w.start(profile=ch.PROFILE, library="test")
        for name, values in ((m.name, m.metadata) for m in r.iter_metadata()):
            w.add_metadata(name, dict(values))
        for a in r.iter_attachments():
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        other = w.register_schema("other.Thing", "jsonschema", b"{}")
        sids: dict[int, int] = {}
        cids: dict[int, int] = {}
        for sch, chan, msg in r.iter_messages(log_time_order=False):
            if chan.id not in cids:
                if chan.topic in topics:
                    cids[chan.id] = w.register_channel(chan.topic, "json", other)
                else:
                    if sch.id not in sids:
                        sids[sch.id] = w.register_schema(sch.name, sch.encoding, sch.data)
                    cids[chan.id] = w.register_channel(
                        chan.topic, chan.message_encoding, sids[sch.id], dict(chan.metadata)
                    )
            data = b'{"x": 1}' if chan.topic in topics else msg.data
            w.add_message(cids[chan.id], msg.log_time, data, msg.publish_time)
        w.finish()


def _lines(p: subprocess.CompletedProcess) -> list[str]:
    return [x for x in p.stderr.splitlines() if x.strip()]


@pytest.fixture(scope="module")
def foreign(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("foreign") / "other.mcap"
    _foreign(p)
    return p


@pytest.mark.parametrize("command,extra,topics", [
    ("analyze", [], [ch.CONTROL, ch.POSE_TRUTH, ch.EVENTS]),
    ("report", ["-o", "{tmp}/r.html"], [ch.CONTROL, ch.POSE_TRUTH, ch.EVENTS]),
    ("view", ["--save", "{tmp}/r.rrd"], [ch.CONTROL, ch.POSE_TRUTH, ch.EVENTS]),
    ("replay", [], [ch.CONTROL]),
    ("export", ["--candump", "-"], [ch.CAN_TX, ch.CAN_RX]),
])
def test_a_foreign_file_is_named_channel_by_channel_then_refused(foreign, tmp_path, command, extra, topics):
    p = sh(command, str(foreign), *[x.format(tmp=tmp_path) for x in extra])
    lines = _lines(p)
    assert p.returncode == 2, p.stderr
    assert "internal error" not in p.stderr and "Traceback" not in p.stderr
    skipped = [x for x in lines if " skipped: " in x]
    assert [x.split("channel ")[1].split(" ")[0] for x in skipped] == topics  # one line per skipped channel
    assert all("schema 'other.Thing' (jsonschema), messages json" in x for x in skipped)
    assert lines[-1].startswith(f"mwov-hil {command}: error: ") and len(lines) == len(topics) + 1


def test_recover_keeps_and_names_foreign_channels_and_analyze_then_refuses_them(foreign, tmp_path):
    out = tmp_path / "rec.mcap"
    p = sh("recover", str(foreign), "-o", str(out))
    assert p.returncode == 0, p.stderr
    kept = [x for x in _lines(p) if "kept as written" in x]
    assert len(kept) == len(ch.CHANNELS)  # nothing dropped: every channel copied, each named
    a = sh("analyze", str(out))
    assert a.returncode == 2 and "internal error" not in a.stderr
    assert len([x for x in _lines(a) if " skipped: " in x]) == 3


@pytest.fixture(scope="module")
def mixed(tmp_path_factory) -> tuple[Path, Path]:
    """A real run log, and the same log with its /events and /can/rx channels from another tool."""
    d = tmp_path_factory.mktemp("mixed")
    p = sh("run", "-i", "virtual", "--lockstep", "--scenario", "case2", "--duration", "0.5", "-q", "--log-dir", str(d))
    assert p.returncode == 0, p.stderr
    log = next(d.glob("*.mcap"))
    mixed = d / "mixed.mcap"
    _with_foreign(log, mixed, {ch.EVENTS, ch.CAN_RX})
    return log, mixed


def test_a_log_with_one_foreign_channel_is_read_without_it(mixed):
    log, mix = mixed
    a, b = sh("analyze", str(log), "--json"), sh("analyze", str(mix), "--json")
    assert a.returncode == 0 and b.returncode == 0, b.stderr
    assert [x for x in _lines(b) if "skipped" in x] == [
        f"{mix}: warning: {mix}: channel /events skipped: schema 'other.Thing' (jsonschema), messages json; "
        "mwov-hil writes foxglove.Log (protobuf) there"]
    ra, rb = json.loads(a.stdout)[0], json.loads(b.stdout)[0]
    assert ra["metrics"] == rb["metrics"]  # the cycles are the same: the metrics are too
    r = sh("replay", str(mix), "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["identical"], r.stderr
    e = sh("export", str(mix), "--candump", "-")
    assert e.returncode == 0
    assert [x for x in _lines(e) if "skipped" in x] == [
        f"mwov-hil export: {mix}: channel /can/rx skipped: schema 'other.Thing' (jsonschema), messages json; "
        "mwov-hil writes hil.CanFrame (protobuf) there"]
    ea = sh("export", str(log), "--candump", "-", "--direction")
    assert len(e.stdout.splitlines()) == sum(1 for x in ea.stdout.splitlines() if x.endswith(" T")) > 0
