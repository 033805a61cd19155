"""The import rules between rooms (README, "Layout"), enforced: every import statement of the shipped code,
function-local ones included, read with the AST.

Each room lists the rooms it may import. A new room must be added here with its rules (the test
fails for an unknown room), and the room graph must have no cycle. Two rules get their own tests
because they are the ones that matter most: mwov_hil never imports plant_emulator (the CLI injects
the emulator through an entry point), and importing the plant emulator never loads the controllers,
the runtime or the CLI. Two more keep the log room whole: analysis reads logs through log/reader.py
only, and no room the 1 kHz loop (runtime) can reach imports analysis.
"""

from __future__ import annotations

import ast
import functools
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("mwov_hil", "plant_emulator", "firmware_proto")

# room -> rooms it may import (besides itself, the stdlib and third-party packages)
ALLOWED: dict[str, set[str]] = {
    "mwov_hil": set(),  # the package root: __version__ only
    "mwov_hil.__main__": {"mwov_hil.cli"},
    "mwov_hil.errors": set(),
    # elementwise exp, log, sin, cos, atan2 with libm's bits (numpy's own SIMD ones differ on some CPUs)
    "mwov_hil.libm": set(),
    # the cycle record layout (CYCLE_FIELDS): the contract between the loop, the log and the metrics
    "mwov_hil.records": set(),
    # the file-system rules every command shares: regular input files, safe outputs, anonymous shared memory
    "mwov_hil.fs": {"mwov_hil.errors"},
    "mwov_hil.model": {"mwov_hil.errors", "mwov_hil.libm"},
    "mwov_hil.trajectories": {"mwov_hil.errors", "mwov_hil.fs", "mwov_hil.libm"},
    "mwov_hil.realtime": {"mwov_hil.errors", "mwov_hil.fs"},
    "mwov_hil.control": {"mwov_hil.model", "mwov_hil.trajectories", "mwov_hil.errors", "mwov_hil.libm"},
    "mwov_hil.protocol": {"firmware_proto"},
    "mwov_hil.drives": {"mwov_hil.protocol", "mwov_hil.model", "mwov_hil.errors", "mwov_hil.fs"},
    "mwov_hil.bus": {"mwov_hil.errors"},
    # logs written, read, recovered and split (one room); log -> protocol: the measured bus load of the frames
    # it writes (protocol/measured_load.py); log -> metrics: the streaming reader computes every cycle's metrics
    "mwov_hil.log": {
        "mwov_hil",
        "mwov_hil.errors",
        "mwov_hil.fs",
        "mwov_hil.protocol",
        "mwov_hil.records",
        "mwov_hil.metrics",
    },
    # a run's metrics, one incremental path for the loop and for the log readers (never the log, runtime or analysis)
    "mwov_hil.metrics": {"mwov_hil.records"},
    # analysis reads logs through log/reader.py only (test_analysis_reads_logs_through_the_reader)
    "mwov_hil.analysis": {
        "mwov_hil.log",
        "mwov_hil.metrics",
        "mwov_hil.records",
        "mwov_hil.model",
        "mwov_hil.errors",
        "mwov_hil.fs",
    },
    # scenarios are data; scenarios/build.py composes a ControlStack from one (never imported by the emulator)
    "mwov_hil.scenarios": {
        "mwov_hil.model",
        "mwov_hil.trajectories",
        "mwov_hil.control",
        "mwov_hil.errors",
        "mwov_hil.fs",
    },
    # sim/batch: the references' parameters for the compiled kernels; sim/study.py (the study as a library
    # object) senses through a drive kind's wire (drives) and writes one MCAP per run (log; log never imports sim)
    "mwov_hil.sim": {
        "mwov_hil.libm",
        "mwov_hil.model",
        "mwov_hil.scenarios",
        "mwov_hil.control",
        "mwov_hil.errors",
        "mwov_hil.trajectories",
        "mwov_hil.metrics",
        "mwov_hil.records",
        "mwov_hil.drives",
        "mwov_hil.log",
    },
    # a logged run again, offline: its cycles (log) into a fresh controller built from its scenario (scenarios)
    "mwov_hil.replay": {"mwov_hil.log", "mwov_hil.scenarios", "mwov_hil.records", "mwov_hil.errors"},
    # sweeps: specs of scenarios and controllers, run through the batched simulator, metrics to Parquet
    "mwov_hil.sweep": {
        "mwov_hil",
        "mwov_hil.libm",
        "mwov_hil.scenarios",
        "mwov_hil.control",
        "mwov_hil.sim",
        "mwov_hil.errors",
        "mwov_hil.fs",
        "mwov_hil.metrics",
        "mwov_hil.records",
    },
    # `mwov-hil monitor`: frames of any bus against what a DBC or a drive kind expects (never the runtime);
    # monitor/session.py opens the bus it watches (bus)
    "mwov_hil.monitor": {"mwov_hil.protocol", "mwov_hil.drives", "mwov_hil.errors", "mwov_hil.bus"},
    # runtime/run.py (HilRun) attaches the DBC to the run's log and checks the drives' bus load (protocol)
    "mwov_hil.runtime": {
        "mwov_hil.control",
        "mwov_hil.drives",
        "mwov_hil.realtime",
        "mwov_hil.log",
        "mwov_hil.bus",
        "mwov_hil.scenarios",
        "mwov_hil.metrics",
        "mwov_hil.model",
        "mwov_hil.errors",
        "mwov_hil.fs",
        "mwov_hil.protocol",
        "mwov_hil.records",
    },  # never analysis: the loop's metrics are mwov_hil.metrics
    "mwov_hil.cli": {
        "mwov_hil",
        "mwov_hil.errors",
        "mwov_hil.model",
        "mwov_hil.trajectories",
        "mwov_hil.control",
        "mwov_hil.protocol",
        "mwov_hil.drives",
        "mwov_hil.bus",
        "mwov_hil.log",
        "mwov_hil.analysis",
        "mwov_hil.metrics",
        "mwov_hil.scenarios",
        "mwov_hil.sim",
        "mwov_hil.runtime",
        "mwov_hil.realtime",
        "mwov_hil.sweep",
        "mwov_hil.fs",
        "mwov_hil.monitor",
        "mwov_hil.records",
        "mwov_hil.replay",
    },
    # plant_emulator -> log: `plant-emulator --foxglove` serves its truth on the run log's channels
    # (plant_emulator/live.py)
    "plant_emulator": {
        "mwov_hil.model",
        "mwov_hil.protocol",
        "mwov_hil.bus",
        "mwov_hil.realtime",
        "mwov_hil.scenarios",
        "mwov_hil.drives",
        "mwov_hil.errors",
        "mwov_hil.fs",
        "mwov_hil.log",
        "mwov_hil.records",
    },
    "firmware_proto": set(),  # the DBC and its path: data
    "firmware_proto.generate": {"firmware_proto", "mwov_hil.protocol"},  # the C generator, a build tool
}


def room_of(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] == "mwov_hil":
        return "mwov_hil" if len(parts) == 1 else f"mwov_hil.{parts[1]}"
    if parts[0] == "firmware_proto":
        return "firmware_proto.generate" if parts[1:2] == ["generate"] else "firmware_proto"
    if parts[0] == "plant_emulator":
        return "plant_emulator"
    return None


@functools.cache  # read once per process: six tests walk the same ~270 files (the callers only read it)
def edges() -> dict[str, dict[str, list[str]]]:
    """room -> imported room -> [file: module] (every import statement, lazy ones too)."""
    out: dict[str, dict[str, list[str]]] = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            mod = ".".join(f.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
            src = room_of(mod)
            assert src is not None
            for node in ast.walk(ast.parse(f.read_text())):
                if isinstance(node, ast.Import):
                    mods = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    mods = [node.module]
                else:
                    continue
                for m in mods:
                    dst = room_of(m)
                    if dst is not None and dst != src:
                        out.setdefault(src, {}).setdefault(dst, []).append(f"{f.relative_to(ROOT)}: {m}")
    return out


def test_every_room_is_declared():
    rooms = set()
    for pkg in PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            rooms.add(room_of(".".join(f.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")))
    unknown = sorted(r for r in rooms if r not in ALLOWED)
    assert unknown == [], f"new room(s) {unknown}: declare what they may import in tests/test_rooms.py"


def test_imports_follow_the_room_rules():
    bad = [f"{src} -> {dst} ({', '.join(where[:3])})"
           for src, dsts in edges().items() for dst, where in dsts.items() if dst not in ALLOWED.get(src, set())]
    assert bad == []


def test_the_room_graph_has_no_cycle():
    g = {src: set(d) for src, d in edges().items()}
    state: dict[str, int] = {}
    cycle: list[str] = []

    def visit(n: str, path: list[str]) -> bool:
        state[n] = 1
        for m in g.get(n, ()):
            if state.get(m) == 1:
                cycle.extend(path + [n, m])
                return True
            if state.get(m) is None and visit(m, path + [n]):
                return True
        state[n] = 2
        return False

    for n in list(g):
        if state.get(n) is None and visit(n, []):
            break
    assert cycle == [], " -> ".join(cycle)


def test_mwov_hil_never_imports_the_plant_emulator():
    e = edges()
    offenders = [w for src, d in e.items() if src.startswith("mwov_hil") for w in d.get("plant_emulator", [])]
    assert offenders == []


def test_importing_the_emulator_loads_no_controller_runtime_or_cli():
    code = ("import sys, plant_emulator.cli, plant_emulator.inprocess, plant_emulator.devices; "
            "import plant_emulator.devices as d; [d.get_device_class(n) for n in d.device_names()]; "
            "print(sorted({m.split('.')[1] for m in sys.modules if m.startswith('mwov_hil.')}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT).stdout
    loaded = set(eval(out))
    assert loaded.isdisjoint({"control", "runtime", "cli", "log", "analysis", "sim"}), loaded


#: the log modules analysis may import: the reader API, and what is not reading (topic names, the error, the
#: bus-load meter the writer uses, the candump line format, the Rerun layout and launcher shared with the
#: live view, file-name rules)
ANALYSIS_FROM_LOG = {"mwov_hil.log", "mwov_hil.log.reader", "mwov_hil.log.channels", "mwov_hil.log.errors",
                     "mwov_hil.log.bus_load", "mwov_hil.log.candump", "mwov_hil.log.rerun_layout",
                     "mwov_hil.log.rerun_live", "mwov_hil.log.run_file"}


def test_analysis_reads_logs_through_the_reader():
    e = edges()
    bypass = [w for w in e.get("mwov_hil.analysis", {}).get("mwov_hil.log", [])
              if w.split(": ")[1] not in ANALYSIS_FROM_LOG]
    assert bypass == [], "read logs through mwov_hil.log.reader"


def test_the_loop_reaches_no_analysis():
    g = {src: set(d) for src, d in edges().items()}
    seen, todo = set(), ["mwov_hil.runtime"]
    while todo:
        n = todo.pop()
        if n not in seen:
            seen.add(n)
            todo.extend(g.get(n, ()))
    assert "mwov_hil.runtime" in seen and "mwov_hil.log" in seen  # the walk did follow the edges
    assert "mwov_hil.analysis" not in seen, sorted(seen)
