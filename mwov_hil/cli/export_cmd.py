"""`mwov-hil export`: the CAN frames of a run log as a can-utils candump log."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mwov_hil.cli.common import CliError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export",
        help="export a run log's CAN frames (candump -L format, readable by can-utils and python-can)",
        description="Write every /can/tx and /can/rx frame of FILE.mcap, in log-time order, as "
        "`(1700000000.123456) can0 123#DEADBEEF` lines.",
    )
    p.add_argument("file", type=Path, metavar="FILE.mcap")
    p.add_argument("--candump", type=Path, required=True, metavar="OUT.log", help="output file ('-': stdout)")
    p.add_argument("--channel", default="can0", help="interface name written on every line (default can0)")
    p.add_argument("--direction", action="store_true",
                   help="append python-can's T/R direction marker to each line (can-utils ignores it)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from mwov_hil.analysis.export import export_candump
    from mwov_hil.log.errors import LogError
    from mwov_hil.log.mcap_read import check_file

    if not args.channel or any(c.isspace() for c in args.channel):
        raise CliError(f"--channel must be one word, got {args.channel!r}")
    try:
        check_file(args.file)  # fail before creating the output
        if str(args.candump) == "-":
            n = export_candump(args.file, sys.stdout, args.channel, args.direction)
        else:
            tmp = args.candump.with_name(f".{args.candump.name}.part")
            try:
                with open(tmp, "w") as out:
                    n = export_candump(args.file, out, args.channel, args.direction)
                tmp.replace(args.candump)
            except OSError as e:
                raise CliError(f"cannot write {args.candump}: {e.strerror}") from None
            finally:
                if tmp.exists():
                    tmp.unlink()
    except LogError as e:
        raise CliError(str(e)) from None
    print(f"wrote {n} frames to {args.candump}", file=sys.stderr)
    return 0
