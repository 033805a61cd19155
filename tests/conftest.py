import os
import tempfile

import pytest

os.environ.setdefault("RERUN_ANALYTICS", "0")
# Runs the tests start (sim, run) log to MCAP by default; keep them out of the checkout's logs/. The
# loopback bus's channels (bus/loopback.py) in a private directory of this test session. Each xdist
# worker gets its own (a worker inherits the environment of the process that started it): two workers
# must not meet on a channel name or find each other's logs.
# The channels stay in the temporary directory, not /dev/shm where the bus's own default puts them: tests count
# what a run leaves in /dev/shm, and some give a run a private, empty /dev/shm.
_WORKER = os.environ.get("PYTEST_XDIST_WORKER", "")
_OUR_CAN_DIR: str | None = None
for _var, _prefix in (("MWOV_HIL_LOG_DIR", "mwov-hil-test-logs-"), ("MWOV_CAN_DIR", "mwov-can-test-")):
    _ours = f"_MWOV_TEST_{_var}"  # set when this file made the directory (not a user's own setting)
    if _var not in os.environ or (_WORKER and os.environ.get(_ours) == os.environ[_var]):
        os.environ[_var] = os.environ[_ours] = tempfile.mkdtemp(prefix=_prefix + (f"{_WORKER}-" if _WORKER else ""))
        if _var == "MWOV_CAN_DIR":
            _OUR_CAN_DIR = os.environ[_var]  # removed when the session ends (the logs' directory stays)


# --- hypothesis imported as a library, not assert-rewritten ----------------------------------------------
# pytest rewrites the asserts of every module of a distribution that ships a pytest plugin (hypothesis does,
# by an entry point), which means parsing and recompiling hypothesis's ~90 modules in every test process:
# 2-3 s of CPU in each xdist worker, and every time where bytecode is not written (PYTHONDONTWRITEBYTECODE).
# Its own asserts need no introspection here; our test files are still rewritten. (`_must_rewrite` is
# pytest's set of marked names; where it is missing, nothing changes.)
def _hypothesis_not_rewritten() -> None:
    import sys

    for finder in sys.meta_path:
        marked = getattr(finder, "_must_rewrite", None)
        if isinstance(marked, set) and type(finder).__name__ == "AssertionRewritingHook":
            marked.difference_update({n for n in marked if n == "hypothesis" or n.startswith("_hypothesis")})
            getattr(finder, "_marked_for_rewrite_cache", {}).clear()


_hypothesis_not_rewritten()


# --- the fast lane runs on every core (pytest-xdist: -n auto --dist loadgroup) ----------------------------
# Set here rather than in pyproject's addopts so that a venv without pytest-xdist still runs (in one
# process) instead of refusing `-n`. The other tiers stay in one process: a second worker beside a 1 kHz
# loop or a watchdog timing is the load those tests are kept out of the fast lane for, and the soaks,
# the browser and Dask were measured one at a time. `-n N` on the command line wins; `-p no:xdist` too.
_ONE_PROCESS_TIERS = ("realtime", "slow", "browser", "dask")


def _selects_a_tier(markexpr: str) -> bool:
    """Could this -m expression select a test of one of _ONE_PROCESS_TIERS?"""
    from _pytest.mark.expression import Expression

    if not markexpr:
        return True
    expr = Expression.compile(markexpr)
    return any(expr.evaluate(lambda name, tier=tier: name == tier) for tier in _ONE_PROCESS_TIERS)


@pytest.hookimpl(tryfirst=True)  # before pytest-xdist reads -n (its own hook is tryfirst too; this file's runs first)
def pytest_cmdline_main(config):
    if _WORKER or hasattr(config, "workerinput"):
        return  # an xdist worker runs its share in its own process (it must never start workers of its own)
    if config.pluginmanager.hasplugin("xdist") and getattr(config.option, "numprocesses", 0) is None:
        config.option.numprocesses = "auto"  # -> pytest_xdist_auto_num_workers below
        if config.option.dist == "no":
            config.option.dist = "loadgroup"
    if getattr(config.option, "dist", "no") == "loadgroup":
        # A worker re-reads the command line, not this option: told nothing, it reports no group names and
        # loadgroup schedules test by test (a module's fixture then ran once per worker). See
        # pytest_collection_modifyitems.
        os.environ["_MWOV_TEST_LOADGROUP"] = "1"


@pytest.hookimpl(optionalhook=True)  # (a hook of pytest-xdist)
def pytest_xdist_auto_num_workers(config):
    import sys

    sys.path.insert(0, os.path.dirname(__file__))
    from hil_helpers import in_uml

    if _selects_a_tier(config.getoption("markexpr", "")) or in_uml():
        return 0
    n = len(os.sched_getaffinity(0))
    return n if n > 1 else 0  # one core: a worker process would only add its start-up


# Tests that share what one process computed once (a module-scoped fixture: a real lockstep run, a log
# written once; an lru_cache of single runs) run in one worker, so it is computed once, not once per
# worker. Groups by module unless listed here (modules that share one cache).
_SHARED_GROUPS = {"test_controllers.py": "sim_cache", "test_new_controllers.py": "sim_cache"}
_CACHED_MODULES = {"test_batch_equivalence.py"}  # functools.lru_cache of single runs across tests


def _xdist_group(item) -> str | None:
    if item.get_closest_marker("vcan") is not None:
        return "vcan0"  # one kernel interface for all of them
    base = os.path.basename(str(item.fspath))
    if base in _SHARED_GROUPS:
        return _SHARED_GROUPS[base]
    if base in _CACHED_MODULES:
        return base
    info = getattr(item, "_fixtureinfo", None)
    for defs in (info.name2fixturedefs.values() if info is not None else ()):
        if any(d.scope in ("module", "class", "package") for d in defs):
            return base
    return None


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """Inside user-mode Linux (.ci/uml/run.sh) the real-time tests skip, saying why; under xdist's
    loadgroup, tests that share a module's fixture or cache get one group (above)."""
    import sys

    if os.environ.get("PYTEST_XDIST_WORKER"):  # (a worker's own `dist` option says "no")
        if os.environ.get("_MWOV_TEST_LOADGROUP") == "1":
            config.option.loadgroup = True  # (xdist's worker sends the group names only when this is set)
        for item in items:
            if item.get_closest_marker("xdist_group") is None and (group := _xdist_group(item)):
                item.add_marker(pytest.mark.xdist_group(group))

    sys.path.insert(0, os.path.dirname(__file__))
    from hil_helpers import UML_WHY, in_uml

    if not in_uml():
        return
    realtime_files = {"test_hil_realtime.py", "test_faults.py", "test_realtime_loop.py"}
    for item in items:
        if os.path.basename(str(item.fspath)) in realtime_files and "lockstep" not in item.name:
            item.add_marker(pytest.mark.skip(reason=UML_WHY))


# --- no test leaves a process behind (tests/proc_guard.py) ----------------------------------------------
_GUARD = None


def pytest_sessionstart(session):
    global _GUARD
    import sys

    sys.path.insert(0, os.path.dirname(__file__))
    from proc_guard import ProcessGuard

    _GUARD = ProcessGuard()
    _count_compiles()


# --- each numba kernel compiled once per session, not once per xdist worker ---------------------------------
# numba caches a compiled kernel on disk (cache=True), but two processes that first call a kernel at the same
# time both compile it (10-60 s of a core each, ~30 kernels cold after a fresh clone or an edit). So under
# xdist a worker takes a lock per kernel (a file in a directory the controlling process made) around numba's
# compile: the second worker to need a kernel waits for the first, then loads what it cached. The lock is
# taken only where numba compiles for a new signature in this process (its dispatch path never gets here
# once it has one), outermost first: a process-wide lock, then the kernel's, then numba's own.
_OUR_LOCKS = ""  # made here (removed at the end of the session)
if not _WORKER and "_MWOV_TEST_NUMBA_LOCKS" not in os.environ:
    os.environ["_MWOV_TEST_NUMBA_LOCKS"] = _OUR_LOCKS = tempfile.mkdtemp(prefix="mwov-numba-locks-")


def _one_compile_per_kernel() -> None:
    locks = os.environ.get("_MWOV_TEST_NUMBA_LOCKS")
    if not (_WORKER and locks and os.path.isdir(locks)):
        return
    try:
        from numba.core.dispatcher import Dispatcher
    except ImportError:
        return
    import fcntl
    import functools
    import hashlib
    import threading

    if getattr(Dispatcher.compile, "_mwov_locked", False):
        return
    compile_ = Dispatcher.compile
    here = threading.RLock()

    @functools.wraps(compile_)
    def compile(self, sig):
        fn = self.py_func
        key = f"{fn.__module__}.{fn.__qualname__}@{fn.__code__.co_filename}"
        with here, open(os.path.join(locks, hashlib.sha1(key.encode()).hexdigest()), "a") as f:
            fcntl.flock(f, fcntl.LOCK_EX)
            return compile_(self, sig)  # (closing the file releases the lock)

    compile._mwov_locked = True
    Dispatcher.compile = compile


_one_compile_per_kernel()


# Each process counts what numba really compiled (a cache miss; a kernel loaded from the cache is no compile),
# outermost compiles only, and the session's summary says so: after the warm-up above the workers compile
# nothing of the kernels (the check that the cache is hit).
_COMPILES: list[tuple[str, float]] = []


def _count_compiles() -> None:
    if hasattr(pytest, "_mwov_compile_listener"):
        return
    try:
        from numba.core import event
    except ImportError:
        return
    import time

    class _Outermost(event.Listener):
        depth, t0, name = 0, 0.0, ""

        def on_start(self, ev):
            if self.depth == 0:
                self.t0 = time.thread_time()  # CPU: the machine may be busy
                disp = (ev.data or {}).get("dispatcher")
                fn = getattr(disp, "py_func", None)
                self.name = f"{getattr(fn, '__module__', '?')}.{getattr(fn, '__qualname__', '?')}"
            self.depth += 1

        def on_end(self, ev):
            self.depth -= 1
            if self.depth == 0:
                _COMPILES.append((self.name, time.thread_time() - self.t0))

    listener = _Outermost()
    event.register("numba:compile", listener)
    pytest._mwov_compile_listener = listener  # type: ignore[attr-defined]


def _compile_summary(compiles) -> str:
    if not compiles:
        return "numba compiles during the tests: none (every kernel loaded from the cache)"
    total = sum(s for _, s in compiles)
    top = sorted(compiles, key=lambda c: -c[1])[:5]
    import re

    def short(name: str) -> str:  # module's last part (a generated engine's without its digest) and function
        mod, _, fn = name.rpartition(".")
        return f"{re.sub(r'_[0-9a-f]{16}$', '', mod.rpartition('.')[2])}.{fn}"

    return (f"numba compiles during the tests: {len(compiles)}, {total:.1f} s of CPU; longest: "
            + ", ".join(f"{short(n)} {s:.1f} s" for n, s in top))


def pytest_runtest_logfinish(nodeid, location):
    if _GUARD is not None:
        _GUARD.after_test(nodeid)


_WORKER_LEFTOVERS: list[str] = []  # under xdist: what the workers' guards found, reported by this process


@pytest.hookimpl(optionalhook=True)  # (a hook of pytest-xdist)
def pytest_testnodedown(node, error):
    _WORKER_LEFTOVERS.extend(getattr(node, "workeroutput", {}).get("mwov_leftovers", []))
    _WORKER_COMPILES.extend(tuple(c) for c in getattr(node, "workeroutput", {}).get("mwov_compiles", []))


_WORKER_COMPILES: list[tuple[str, float]] = []


def pytest_terminal_summary(terminalreporter):
    if hasattr(terminalreporter.config, "workerinput"):
        return
    terminalreporter.write_line(_compile_summary(_COMPILES + _WORKER_COMPILES))


def pytest_sessionfinish(session, exitstatus):
    import shutil

    for ours in (_OUR_LOCKS, _OUR_CAN_DIR):
        if ours:
            shutil.rmtree(ours, ignore_errors=True)
    if _GUARD is None:
        return
    found = [f"  pid {pid}, first seen after {nodeid}: {cmd[:200]}" for pid, nodeid, cmd in _GUARD.leftovers()]
    if hasattr(session.config, "workeroutput"):  # an xdist worker: its terminal is not shown; the controller reports
        session.config.workeroutput["mwov_leftovers"] = found
        session.config.workeroutput["mwov_compiles"] = [list(c) for c in _COMPILES]
    found += _WORKER_LEFTOVERS
    if not found:
        return
    tr = session.config.pluginmanager.get_plugin("terminalreporter")
    lines = [f"{len(found)} process(es) left running by the tests (killed now):", *found]
    if tr is not None:
        tr.write("\n")
        tr.write_line("\n".join(lines), red=True)
    else:
        print("\n".join(lines))
    session.exitstatus = 1


# --- a loopback bus directory with a short path ----------------------------------------------------------
@pytest.fixture
def can_dir():
    """A private directory for the loopback bus's channels ($MWOV_CAN_DIR), removed afterwards. Not under
    tmp_path: a member's Unix socket path must fit AF_UNIX's 107 bytes, and an xdist worker's tmp_path
    (.../pytest-N/popen-gwK/<test name>/) leaves a two-bus run's channel too little of them."""
    import shutil

    d = tempfile.mkdtemp(prefix="can-")
    try:
        yield d
    finally:
        shutil.rmtree(d, ignore_errors=True)


# --- a HIL run in this process, asserted on its RunOutcome (runtime/run.py), not on its printout ---------
@pytest.fixture
def hil_run(tmp_path):
    """`hil_run(**fields)` -> RunOutcome: a `RunRequest` with these fields (sections as objects, e.g.
    bus=BusSection(BusSpec("virtual"))) executed by `HilRun` in this process; the log goes to
    tmp_path/logs unless `log` says otherwise, and the run's lines are in `outcome.events`."""
    from mwov_hil.runtime.request import LogSection, RunRequest
    from mwov_hil.runtime.run import HilRun

    def run(**fields):
        fields.setdefault("log", LogSection(directory=tmp_path / "logs"))
        fields.setdefault("argv", ["mwov-hil", "run"])
        return HilRun(RunRequest(**fields)).execute()

    return run


# --- a simulation study in this process, asserted on its SimOutcome (sim/study.py), not on its table -------
@pytest.fixture
def sim_study(tmp_path):
    """`sim_study(**fields)` -> SimOutcome: a `SimRequest` with these fields (e.g. scenarios=["case2"],
    controllers=["pid"], duration_s=2) resolved and executed by `SimStudy` in this process. No logs unless
    `log=True` (then into tmp_path/sim-logs unless `log_dir` says otherwise): each test its own directory."""
    from mwov_hil.sim.study import SimRequest, SimStudy

    def run(**fields):
        fields.setdefault("log", False)
        fields.setdefault("log_dir", tmp_path / "sim-logs")
        fields.setdefault("argv", ["sim"])
        return SimStudy(SimRequest(**fields)).execute()

    return run


# --- a replay in this process, asserted on its ReplayOutcome (mwov_hil/replay/), not on its printout --------
@pytest.fixture
def replay():
    """`replay(log, controller=None)` -> ReplayOutcome: `Replay(ReplayRequest(...)).execute()` in this
    process (it only reads `log`)."""
    from mwov_hil.replay import Replay, ReplayRequest

    def run(log, controller=None):
        return Replay(ReplayRequest(log, controller)).execute()

    return run


# --- a drive check in this process, asserted on its DriveCheckOutcome (runtime/bring_up.py) ----------------
@pytest.fixture
def check_drives():
    """`check_drives(**fields)` -> DriveCheckOutcome: a `DriveCheckRequest` with these fields (e.g.
    drives=DriveChoice("odrive"), emulator=EmulatorSection(factory_defaults=True)) executed by `DriveCheck`
    in this process, against the plant emulator as a child process on a private loopback channel unless
    `bus` says otherwise; the certificate is `outcome.certificate`, the lines `outcome.events`."""
    from mwov_hil.runtime.bring_up import DriveCheck, DriveCheckRequest

    def run(**fields):
        return DriveCheck(DriveCheckRequest(**fields)).execute()

    return run


# --- `analyze` in this process, asserted on its AnalyzeOutcome (analysis/analyze.py), not on its table -----
@pytest.fixture
def analyze_logs():
    """`analyze_logs(*paths, **fields)` -> AnalyzeOutcome: `analyze(AnalyzeRequest([...], **fields))` in this
    process; `outcome.reports` are the run reports `analyze --json` prints, `outcome.entries` with captures."""
    from pathlib import Path

    from mwov_hil.analysis.analyze import AnalyzeRequest, analyze

    def run(*paths, **fields):
        return analyze(AnalyzeRequest([Path(p) for p in paths], **fields))

    return run
