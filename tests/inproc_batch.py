"""Many command cases in ONE interpreter of their own: `python tests/inproc_batch.py CWD` reads a JSON list of
[case id, argv] on stdin and prints one JSON line per case, [case id, exit code, stdout, stderr], as soon as the
case ends (tests/inproc.py's run_inprocess: the command's entry point, output captured at the descriptors).

For cases that name a FIFO or a device (test_adversarial): a command that opened one could block or read for
ever, so they must not run in the test process; one process for all of them instead of one each saves an
interpreter's start-up per case. Each case gets SIGALRM after PER_CASE_S (a blocking open or read is
interrupted: the case answers exit code None, "hung", and the next one runs), and the address space is
capped, so that reading /dev/zero into memory ends in a MemoryError, not in the machine's swap.
"""

from __future__ import annotations

import json
import os
import resource
import signal
import sys

PER_CASE_S = 20.0
MAX_ADDRESS_SPACE = 6 << 30


class _Hung(BaseException):  # not an Exception: a command's own `except Exception` must not swallow it
    pass


def _alarm(signum, frame):
    raise _Hung


def main() -> int:
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from inproc import run_inprocess

    cwd = sys.argv[1]
    cases = json.load(sys.stdin)
    resource.setrlimit(resource.RLIMIT_AS, (MAX_ADDRESS_SPACE, MAX_ADDRESS_SPACE))
    signal.signal(signal.SIGALRM, _alarm)
    out = sys.stdout
    for cid, argv in cases:
        signal.setitimer(signal.ITIMER_REAL, PER_CASE_S)
        try:
            p = run_inprocess(argv, cwd)
            row = [cid, p.returncode, p.stdout, p.stderr]
        except _Hung:
            row = [cid, None, "", f"hung: no answer within {PER_CASE_S} s"]
        except Exception as e:  # (run_inprocess itself failed: the case's test shows it)
            row = [cid, None, "", f"the batch runner could not run the case: {e!r}"]
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
        out.write(json.dumps(row) + "\n")
        out.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
