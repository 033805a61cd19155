"""`mwov-hil` entry point. Subcommands are modules with `add_parser(subparsers)` and `run(args) -> int`."""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys

from mwov_hil import __version__
from mwov_hil.cli.common import EXIT_USAGE
from mwov_hil.errors import EXIT_ERROR, MwovHilError, first_line

# (module, command) — a new command is a new module plus one line here
COMMANDS = [
    ("mwov_hil.cli.sim_cmd", "sim"),
    ("mwov_hil.cli.run_cmd", "run"),
    ("mwov_hil.cli.drive_check_cmd", "drive-check"),
    ("mwov_hil.cli.bus_cmd", "bus"),
    ("mwov_hil.cli.protocol_cmd", "protocol"),
    ("mwov_hil.cli.monitor_cmd", "monitor"),
    ("mwov_hil.cli.analyze_cmd", "analyze"),
    ("mwov_hil.cli.view_cmd", "view"),
    ("mwov_hil.cli.report_cmd", "report"),
    ("mwov_hil.cli.recover_cmd", "recover"),
    ("mwov_hil.cli.export_cmd", "export"),
    ("mwov_hil.cli.import_cmd", "import"),
    ("mwov_hil.cli.replay_cmd", "replay"),
    ("mwov_hil.cli.sweep_cmd", "sweep"),
    ("mwov_hil.cli.compile_cmd", "compile"),
]


class _Parser(argparse.ArgumentParser):
    """argparse exits 2 on bad flags already; keep its message to one line."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser of every command; given the command line, only its command's module is imported
    when its first word names one (importing all fourteen costs ~0.6 s of CPU, more than a short
    `sweep` or `sim` computes). `--help`, no command or an unknown one: every command, as before."""
    parser = _Parser(
        prog="mwov-hil", description="HIL CAN bridge, controllers and logger for a four-Mecanum-wheel vehicle."
    )
    parser.add_argument("--version", action="version", version=f"mwov-hil {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    first = argv[0] if argv else None
    wanted = [m for m, name in COMMANDS if name == first] or [m for m, _ in COMMANDS]
    for module in wanted:
        importlib.import_module(module).add_parser(sub)
    return parser


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, delivered like Ctrl-C so that every command unwinds (temporary outputs
    removed, logs closed); `run` installs its own handlers that stop the robot first."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def _terminate(signum: int, frame: object) -> None:
    raise Terminated(signum)


def main(argv: list[str] | None = None) -> int:
    # Rerun's CLI/SDK turn analytics on at first use; this project keeps them off everywhere.
    os.environ.setdefault("RERUN_ANALYTICS", "0")
    for sig in (signal.SIGTERM, signal.SIGHUP):
        try:
            signal.signal(sig, _terminate)
        except (ValueError, OSError):  # not the main thread (tests call main() from threads)
            pass
    try:
        words = sys.argv[1:] if argv is None else argv
        parser = build_parser(words)  # imports the command's module: a signal can arrive in here
        args = parser.parse_args(words)
    except KeyboardInterrupt as e:
        signum = e.signum if isinstance(e, Terminated) else signal.SIGINT
        print(f"mwov-hil: interrupted ({signal.Signals(signum).name})", file=sys.stderr)
        return 128 + signum
    if not getattr(args, "command", None):
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    try:
        return int(args.run(args) or 0)
    except MwovHilError as e:
        for note in _notes(e):
            print(f"mwov-hil {args.command}: {note}", file=sys.stderr)
        print(f"mwov-hil {args.command}: error: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt as e:
        signum = e.signum if isinstance(e, Terminated) else signal.SIGINT
        print(f"mwov-hil {args.command}: interrupted ({signal.Signals(signum).name})", file=sys.stderr)
        return 128 + signum
    except BrokenPipeError:
        return _broken_pipe()
    except Exception as e:  # a bug, or the machine out of memory: one line, never a traceback
        return _internal_error(args.command, e)


EXIT_SIGPIPE = 128 + 13


def _notes(e: BaseException) -> list[str]:
    """The notes of an error and of the errors it was raised from (a command that re-raises a LogError
    as its CliError `from None` keeps the LogError as its context): what was skipped before it failed."""
    out: list[str] = []
    seen: set[int] = set()
    x: BaseException | None = e
    while x is not None and id(x) not in seen:
        seen.add(id(x))
        out += [n for n in getattr(x, "notes", ()) if n not in out]
        x = x.__cause__ or x.__context__
    return out


def _broken_pipe() -> int:
    """`mwov-hil export --candump - | head`: the reader left. Exit as a C tool killed by SIGPIPE would,
    quietly (and with stdout pointed at /dev/null so the interpreter's final flush cannot fail too)."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass
    return EXIT_SIGPIPE


def _internal_error(command: str, e: BaseException) -> int:
    """Everything that is not a MwovHilError is a bug (or MemoryError): name it in one line; the full
    traceback only with MWOV_HIL_DEBUG=1. `run` has already stopped the robot and closed its log by
    the time the exception gets here (cli/run_cmd.py)."""
    if os.environ.get("MWOV_HIL_DEBUG"):
        import traceback

        traceback.print_exception(e)
    text = first_line(e) if str(e).strip() else ""
    print(f"mwov-hil {command}: internal error: {type(e).__name__}{': ' + text if text else ''} "
          "(a bug; MWOV_HIL_DEBUG=1 shows the traceback)", file=sys.stderr)
    return EXIT_ERROR


if __name__ == "__main__":
    sys.exit(main())
