"""`mwov-hil protocol`: message table, bus load, JSON, and one-line errors with status 2."""

from __future__ import annotations

import argparse
import json

import pytest

from mwov_hil.cli import protocol_cmd
from mwov_hil.protocol.dbc import PROTOCOL_VERSION


def _run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="mwov-hil")
    protocol_cmd.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["protocol", *argv])
    assert args.run is protocol_cmd.run
    return protocol_cmd.run(args)


def test_table_lists_every_message_and_the_load_totals(capsys: pytest.CaptureFixture[str]) -> None:
    assert _run([]) == 0
    out = capsys.readouterr().out
    assert f"version 0x{PROTOCOL_VERSION:04X}" in out
    for line in ("WheelTorqueCmd   0x100   8  HOST      1000 Hz", "WheelFeedback3   0x203   7  DRIVER3   1000 Hz",
                 "DriverStatus4    0x704   8  DRIVER4     10 Hz", "HostCommand      0x010   3  HOST        event"):
        assert line in out
    assert "Torque1          bits  0..12 int13   scale 0.0078125    N.m    range -32..31.9922" in out
    total = [ln for ln in out.splitlines() if ln.startswith("total")]
    assert len(total) == 1 and total[0].split()[-2:] == ["53.85", "65.39"]


def test_json_and_other_rates(capsys: pytest.CaptureFixture[str]) -> None:
    assert _run(["--json", "--rate", "500", "-b", "500000"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["rate_hz"] == 500 and d["bitrate"] == 500_000
    assert d["bus_load"]["load_worst_pct"] == pytest.approx(2 * (317_500 + 18_900) / 1e4)
    torque = next(m for m in d["messages"] if m["name"] == "WheelTorqueCmd")
    assert torque["rate_hz"] == 500 and [s["name"] for s in torque["signals"]][-2:] == ["Counter", "CRC"]


@pytest.mark.parametrize("argv, fragment", [
    (["--rate", "0"], "--rate must be"), (["--rate", "-5"], "--rate must be"), (["--rate", "nan"], "--rate must be"),
    (["-b", "0"], "--bitrate must be"), (["--bitrate", "-1"], "--bitrate must be"),
])
def test_bad_values_print_one_error_line_and_return_2(argv: list[str], fragment: str,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    assert _run(argv) == 2
    cap = capsys.readouterr()
    assert cap.out == ""
    lines = cap.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("mwov-hil protocol: error: ") and fragment in lines[0]
