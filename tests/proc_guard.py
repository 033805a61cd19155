"""The session's process guard: no test may leave a process running.

The test session becomes a child subreaper (Linux PR_SET_CHILD_SUBREAPER), so a grandchild whose
parent died (an emulator under a `run` that a test killed) is re-parented to this process instead of
init and stays visible. After each test the live children are listed and each new one is remembered
with the test that was running when it first appeared; at the end of the session any that is still
alive fails the run, is named with that test, and is killed. A process a module fixture keeps across
tests is not a leak as long as the fixture ends it.
"""

from __future__ import annotations

import ctypes
import os
import signal
import time

PR_SET_CHILD_SUBREAPER = 36
# session-lifetime helpers of the standard library, not started by a test's code
# and pytest-xdist's workers (execnet's bootstrap), which the session that started them ends itself
_HELPERS = ("multiprocessing.resource_tracker", "multiprocessing.forkserver", "exec(eval(sys.stdin.readline()))")


def become_subreaper() -> bool:
    try:
        return ctypes.CDLL(None, use_errno=True).prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _children(pid: int) -> set[int]:
    out: set[int] = set()
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tasks:
        try:
            with open(f"/proc/{pid}/task/{tid}/children") as f:
                out.update(int(c) for c in f.read().split())
        except OSError:
            pass
    return out


def _alive(pid: int) -> bool:
    """Running (not a zombie that nobody reaped yet)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except (OSError, IndexError):
        return False


def cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return "?"


class ProcessGuard:
    def __init__(self) -> None:
        self.me = os.getpid()
        self.subreaper = become_subreaper()
        self.first_seen: dict[int, tuple[str, str]] = {}  # pid -> (test nodeid, command line)

    def live_children(self) -> set[int]:
        return {p for p in _children(self.me) if _alive(p) and not any(h in cmdline(p) for h in _HELPERS)}

    def after_test(self, nodeid: str) -> None:
        """Remember every live descendant (a grandchild too: it is re-parented here if its parent dies)."""
        todo, seen = list(_children(self.me)), set()
        while todo:
            p = todo.pop()
            if p in seen:
                continue
            seen.add(p)
            todo.extend(_children(p))
            if p not in self.first_seen and _alive(p):
                self.first_seen[p] = (nodeid, cmdline(p))

    def leftovers(self, grace_s: float = 3.0) -> list[tuple[int, str, str]]:
        """Children still alive after `grace_s` (a process told to stop at the last teardown may still
        be on its way out); each is killed after it has been named."""
        deadline = time.monotonic() + grace_s
        while (live := self.live_children()) and time.monotonic() < deadline:
            time.sleep(0.1)
        out = []
        for p in sorted(live):
            nodeid, cmd = self.first_seen.get(p, ("(after the last test)", cmdline(p)))
            out.append((p, nodeid, cmd))
            try:
                os.kill(p, signal.SIGKILL)
                os.waitpid(p, 0)
            except OSError:
                pass
        return out


# `python -c WITH_SIGINT MODULE ARGS...` runs `python -m MODULE ARGS...` with SIGINT's default handler set
# in the child. A tool that stops on KeyboardInterrupt only (python-can's can.logger) never stops on SIGINT
# when it inherits SIGINT ignored, as every child of a non-interactive shell's background job does, and
# Python then installs no handler of its own.
WITH_SIGINT = ("import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
               "sys.argv = sys.argv[1:]; runpy.run_module(sys.argv[0], run_name='__main__', alter_sys=True)")


def python_m_with_sigint(python: str, module: str, *args: str) -> list[str]:
    """The argv of `python -m module args...` that stops on SIGINT whatever disposition it inherits."""
    return [python, "-c", WITH_SIGINT, module, *args]
