"""Bad input to every command answers with one line on stderr and exit code 2, never a traceback.

Each case calls the command's entry point (`mwov_hil.cli.main.main`, `plant_emulator.cli.main`) in
this process (tests/inproc.py: output captured at the file descriptors, the case's own working
directory and environment), since none of them gets as far as opening a bus or starting a thread.
A subprocess costs about 0.5 s of interpreter start-up (several seconds on a loaded machine), and
~150 of them were most of the fast lane. One case per command still runs as a real `python -m ...`
subprocess (SUBPROCESS_CASES), so the interpreter's own exit path is covered too. The in-process
and subprocess answers were compared case by case (exit code, stdout, stderr): identical.
None of them opens a CAN bus or a socket except the `bus` case that needs an occupied port and the
log-dir test with its hub, all on 127.0.0.1.
"""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from inproc import run_inprocess
from mcap.reader import make_reader
from mcap.writer import Writer

from mwov_hil.log import open_run_log
from mwov_hil.log.synthetic import run_synthetic

PY = sys.executable

TOMLS = {
    "neg_rate": 'base = "case1"\nrate_hz = -1\n',
    "str_duration": 'base = "case1"\nduration_s = "long"\n',
    "broken": "rate_hz = [\n",
    "bad_fault": 'base = "case1"\n[faults]\ndrop_rate = 3\n',
    "bad_key": 'base = "case1"\nbogus = 1\n',
    "bad_vehicle": 'base = "case1"\n[vehicle]\nmass_kg = -3\n',
    "bad_substeps": 'base = "case1"\n[plant]\nsubsteps = 0\n',
    "bad_csv": '[trajectory]\nkind = "csv"\npath = "nope.csv"\n',
    "bad_ctrl_param": 'base = "case1"\n[controller.smc]\nfoo = 1\n',
    "no_steps": 'base = "case1"\nrate_hz = 1e-300\n',
    "too_long": 'base = "case1"\nduration_s = 1e9\n',
}


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad-input")
    files = {"dir": d, "missing": d / "nope.mcap", "notdir": d / "afile" / "sub"}
    (d / "afile").write_text("a regular file, not a directory\n")
    log = open_run_log(d / "good", "synthetic", "pid", mode="hil", config={}, attachments={})
    run_synthetic(log, 300, realtime=True)
    good = log.close().path
    files["good"] = good
    data = good.read_bytes()
    (d / "torn.mcap").write_bytes(data[: len(data) // 2])
    (d / "text.mcap").write_text("not an mcap\n")
    (d / "empty.mcap").write_bytes(b"")
    (d / "magic.mcap").write_bytes(data[:8])  # the magic and nothing else
    with open(d / "foreign.mcap", "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x.Y", "jsonschema", b"{}")
        w.add_message(w.register_channel("/other", "json", sid), 1, b"{}", 1)
        w.finish()
    for k in ("torn", "text", "empty", "magic", "foreign"):
        files[k] = d / f"{k}.mcap"
    for k, text in TOMLS.items():
        (d / f"{k}.toml").write_text(text)
        files[f"toml_{k}"] = d / f"{k}.toml"
    return files


# (case id, argv after `python -m`, substring the one error line must contain). {name} = env file.
BAD_FILES = {
    "missing": "no such file",
    "text": "not an MCAP file",
    "empty": "empty file",
    "torn": "truncated MCAP",
    "magic": "truncated MCAP",
    "foreign": "not a mwov-hil run log",
    "dir": "is a directory",
}

CASES: list[tuple[str, list[str], str]] = [
    # sim
    ("sim-unknown-flag", ["mwov_hil", "sim", "--bogus"], "unrecognized arguments: --bogus"),
    ("sim-rate-type", ["mwov_hil", "sim", "--rate", "abc"], "argument --rate: invalid float value: 'abc'"),
    ("sim-substeps-type", ["mwov_hil", "sim", "--substeps", "1.5"], "argument --substeps: invalid int value"),
    ("sim-rate-zero", ["mwov_hil", "sim", "--rate", "0"], "--rate must be > 0"),
    ("sim-rate-negative", ["mwov_hil", "sim", "--rate", "-5"], "--rate must be > 0"),
    ("sim-rate-inf", ["mwov_hil", "sim", "--rate", "inf"], "--rate must be > 0 Hz and finite, got inf"),
    ("sim-duration-negative", ["mwov_hil", "sim", "--duration", "-1"], "--duration must be > 0"),
    ("sim-duration-nan", ["mwov_hil", "sim", "--duration", "nan"], "--duration must be > 0"),
    ("sim-duration-inf", ["mwov_hil", "sim", "--duration", "inf"], "--duration must be > 0 s and finite, got inf"),
    ("sim-no-steps", ["mwov_hil", "sim", "--duration", "1e-9"], "less than one control period"),
    ("sim-substeps-zero", ["mwov_hil", "sim", "--substeps", "0"], "--substeps must be >= 1"),
    ("sim-inertia-choice", ["mwov_hil", "sim", "--inertia", "foo"], "argument --inertia: invalid choice: 'foo'"),
    ("sim-unknown-scenario", ["mwov_hil", "sim", "--scenario", "case9"], "unknown scenario 'case9'"),
    ("sim-empty-scenario", ["mwov_hil", "sim", "--scenario", ","], "empty scenario list"),
    ("sim-unknown-controller", ["mwov_hil", "sim", "--controller", "lqr"], "unknown controller 'lqr'"),
    ("sim-unknown-plant", ["mwov_hil", "sim", "--plant", "moon"], "unknown plant 'moon'"),
    ("sim-toml-value", ["mwov_hil", "sim", "-s", "{toml_neg_rate}"], "rate_hz must be > 0"),
    ("sim-toml-type", ["mwov_hil", "sim", "-s", "{toml_str_duration}"], "duration_s must be a number"),
    ("sim-toml-broken", ["mwov_hil", "sim", "-s", "{toml_broken}"], "is not valid TOML"),
    (
        "sim-toml-ctrl-param",
        ["mwov_hil", "sim", "-s", "{toml_bad_ctrl_param}", "-C", "smc"],
        "bad parameters for controller 'smc'",
    ),
    ("sim-toml-no-steps", ["mwov_hil", "sim", "-s", "{toml_no_steps}"], "less than one control period"),
    (
        "sim-log-dir-under-file",
        ["mwov_hil", "sim", "-C", "pid", "--duration", "0.01", "--log-dir", "{notdir}"],
        "cannot create log directory",
    ),
    # run (every one of these fails before a child process or a bus is started)
    ("run-unknown-flag", ["mwov_hil", "run", "--bogus"], "unrecognized arguments: --bogus"),
    ("run-duration-type", ["mwov_hil", "run", "--duration", "x"], "argument --duration: invalid float value"),
    ("run-duration-zero", ["mwov_hil", "run", "--duration", "0"], "--duration must be > 0"),
    ("run-duration-negative", ["mwov_hil", "run", "--duration", "-3"], "--duration must be > 0"),
    ("run-duration-nan", ["mwov_hil", "run", "--duration", "nan"], "--duration must be > 0"),
    ("run-duration-inf", ["mwov_hil", "run", "--duration", "inf"], "--duration must be > 0 s and finite, got inf"),
    ("run-duration-no-steps", ["mwov_hil", "run", "--duration", "1e-9"], "less than one control period"),
    # the log would not fit the disk
    ("run-duration-too-long", ["mwov_hil", "run", "--duration", "1e9"], "GB free"),
    ("run-stale-zero", ["mwov_hil", "run", "--stale-periods", "0"], "--stale-periods must be an integer in 1..100"),
    (
        "run-stale-huge",
        ["mwov_hil", "run", "--stale-periods", "1000000"],
        "--stale-periods must be an integer in 1..100",
    ),
    ("run-drive-unknown", ["mwov_hil", "run", "--drives", "nosuch"], "unknown drive 'nosuch'"),
    ("run-drive-ids", ["mwov_hil", "run", "--drive-ids", "1,1,2,3"], "ids must be 4 distinct"),
    ("run-drive-gear-native", ["mwov_hil", "run", "--gear-ratio", "2"], "gear_ratio must be 1"),
    (
        "run-drive-config-missing",
        ["mwov_hil", "run", "--drive-config", "/nonexistent/robot.toml"],
        "cannot read drive config",
    ),
    ("emu-drive-unknown", ["plant_emulator", "--drives", "nosuch"], "unknown drive 'nosuch'"),
    ("run-stale-type", ["mwov_hil", "run", "--stale-periods", "1.5"], "argument --stale-periods: invalid int value"),
    ("run-startup-zero", ["mwov_hil", "run", "--startup-timeout", "0"], "--startup-timeout must be in (0, 3600] s"),
    (
        "run-startup-negative",
        ["mwov_hil", "run", "--startup-timeout", "-1"],
        "--startup-timeout must be in (0, 3600] s",
    ),
    ("run-rt-type", ["mwov_hil", "run", "--rt", "high"], "argument --rt: invalid int value"),
    ("run-cpu-type", ["mwov_hil", "run", "--cpu", "first"], "argument --cpu: invalid int value"),
    ("run-bitrate-zero", ["mwov_hil", "run", "-b", "0"], "--bitrate must be > 0"),
    ("run-bitrate-type", ["mwov_hil", "run", "-b", "fast"], "argument -b/--bitrate: invalid int value"),
    ("run-bus-opt", ["mwov_hil", "run", "--bus-opt", "novalue"], "--bus-opt expects KEY=VALUE"),
    ("run-fault-format", ["mwov_hil", "run", "--fault", "foo"], "--fault expects KEY=VALUE"),
    ("run-fault-type", ["mwov_hil", "run", "--fault", "drop_rate=x"], "--fault drop_rate: not a number"),
    ("run-fault-range", ["mwov_hil", "run", "--fault", "drop_rate=2"], "must be a probability in [0, 1]"),
    ("run-fault-key", ["mwov_hil", "run", "--fault", "nokey=1"], "unknown fault key(s) nokey"),
    (
        "run-fault-lockstep",
        ["mwov_hil", "run", "--lockstep", "--fault", "drop_rate=0.1"],
        "--fault needs real-time mode",
    ),
    (
        "run-fault-no-emulator",
        ["mwov_hil", "run", "-i", "virtual", "--no-emulator", "--fault", "drop_rate=0.1"],
        "--fault needs the plant emulator",
    ),
    ("run-emulator-flags", ["mwov_hil", "run", "--emulator", "--no-emulator"], "not allowed with argument"),
    ("run-unknown-scenario", ["mwov_hil", "run", "--scenario", "nope"], "unknown scenario 'nope'"),
    ("run-missing-toml", ["mwov_hil", "run", "--scenario", "{dir}/absent.toml"], "cannot read scenario file"),
    ("run-unknown-controller", ["mwov_hil", "run", "--controller", "lqr"], "unknown controller 'lqr'"),
    ("run-plant-choice", ["mwov_hil", "run", "--plant", "moon"], "argument -p/--plant: invalid choice: 'moon'"),
    ("run-rerun-no-log", ["mwov_hil", "run", "--rerun", "--no-log"], "cannot be combined with --no-log"),
    ("run-toml-value", ["mwov_hil", "run", "-s", "{toml_neg_rate}"], "rate_hz must be > 0"),
    ("run-toml-broken", ["mwov_hil", "run", "-s", "{toml_broken}"], "is not valid TOML"),
    ("run-toml-fault", ["mwov_hil", "run", "-s", "{toml_bad_fault}"], "[faults]"),
    ("run-toml-key", ["mwov_hil", "run", "-s", "{toml_bad_key}"], "unknown top-level key(s): bogus"),
    ("run-toml-vehicle", ["mwov_hil", "run", "-s", "{toml_bad_vehicle}"], "mass_kg"),
    ("run-toml-substeps", ["mwov_hil", "run", "-s", "{toml_bad_substeps}"], "substeps"),
    ("run-toml-csv", ["mwov_hil", "run", "-s", "{toml_bad_csv}"], "nope.csv"),
    (
        "run-toml-ctrl-param",
        ["mwov_hil", "run", "-s", "{toml_bad_ctrl_param}", "-C", "smc"],
        "bad parameters for controller 'smc'",
    ),
    ("run-toml-no-steps", ["mwov_hil", "run", "-s", "{toml_no_steps}"], "less than one control period"),
    ("run-toml-too-long", ["mwov_hil", "run", "-s", "{toml_too_long}"], "GB free"),
    ("run-log-dir-under-file", ["mwov_hil", "run", "--log-dir", "{notdir}"], "cannot create log directory"),
    (
        "run-rerun-log-dir-under-file",
        ["mwov_hil", "run", "--rerun", "--log-dir", "{notdir}"],
        "cannot create log directory",
    ),
    # bus
    ("bus-unknown-flag", ["mwov_hil", "bus", "--bogus"], "unrecognized arguments: --bogus"),
    ("bus-port-type", ["mwov_hil", "bus", "--port", "x"], "argument --port: invalid int value"),
    ("bus-port-negative", ["mwov_hil", "bus", "--port", "-1"], "--port must be 0..65535, got -1"),
    ("bus-port-too-big", ["mwov_hil", "bus", "--port", "70000"], "--port must be 0..65535, got 70000"),
    ("bus-non-loopback", ["mwov_hil", "bus", "--host", "10.1.2.3"], "refusing to listen on non-loopback address"),
    ("bus-port-in-use", ["mwov_hil", "bus", "--port", "{busy_port}"], "address already in use"),
    # protocol
    ("protocol-unknown-flag", ["mwov_hil", "protocol", "--bogus"], "unrecognized arguments: --bogus"),
    ("protocol-rate-type", ["mwov_hil", "protocol", "--rate", "x"], "argument --rate: invalid float value"),
    ("protocol-rate-zero", ["mwov_hil", "protocol", "--rate", "0"], "--rate must be a finite number > 0"),
    ("protocol-rate-negative", ["mwov_hil", "protocol", "--rate", "-1"], "--rate must be a finite number > 0"),
    ("protocol-rate-inf", ["mwov_hil", "protocol", "--rate", "inf"], "--rate must be a finite number > 0"),
    ("protocol-bitrate-zero", ["mwov_hil", "protocol", "-b", "0"], "--bitrate must be > 0"),
    ("protocol-bitrate-type", ["mwov_hil", "protocol", "-b", "1.5"], "invalid int value"),
    # analyze / view / recover / export: flags
    ("analyze-unknown-flag", ["mwov_hil", "analyze", "{good}", "--bogus"], "unrecognized arguments: --bogus"),
    ("analyze-no-file", ["mwov_hil", "analyze"], "the following arguments are required: RUN"),
    ("analyze-csv-under-file", ["mwov_hil", "analyze", "{good}", "--csv", "{notdir}"], "cannot write csv"),
    ("analyze-plot-under-file", ["mwov_hil", "analyze", "{good}", "--plot", "{notdir}"], "cannot write figures"),
    ("view-unknown-flag", ["mwov_hil", "view", "{good}", "--bogus"], "unrecognized arguments: --bogus"),
    ("view-max-rows-zero", ["mwov_hil", "view", "{good}", "--max-rows", "0"], "--max-rows must be >= 1"),
    ("view-max-rows-negative", ["mwov_hil", "view", "{good}", "--max-rows", "-3"], "--max-rows must be >= 1"),
    ("view-max-rows-type", ["mwov_hil", "view", "{good}", "--max-rows", "x"], "argument --max-rows: invalid int value"),
    ("view-save-no-dir", ["mwov_hil", "view", "{good}", "--save", "{notdir}/x.rrd"], "no such directory"),
    ("recover-unknown-flag", ["mwov_hil", "recover", "{good}", "--bogus"], "unrecognized arguments: --bogus"),
    ("recover-onto-input", ["mwov_hil", "recover", "{good}", "-o", "{good}"], "is the input file"),
    ("recover-output-under-file", ["mwov_hil", "recover", "{good}", "-o", "{notdir}/r.mcap"], "cannot write"),
    ("export-unknown-flag", ["mwov_hil", "export", "{good}", "--candump", "-", "--bogus"], "unrecognized arguments"),
    ("export-no-candump", ["mwov_hil", "export", "{good}"], "one of the arguments --candump"),
    ("export-trace-not-cia402", ["mwov_hil", "export", "{good}", "--canopen-trace"], "not cia402"),
    (
        "export-channel",
        ["mwov_hil", "export", "{good}", "--candump", "-", "--channel", "a b"],
        "--channel must be one word",
    ),
    ("export-output-under-file", ["mwov_hil", "export", "{good}", "--candump", "{notdir}/x.log"], "cannot write"),
    ("compile-unknown-flag", ["mwov_hil", "compile", "--bogus"], "unrecognized arguments: --bogus"),
    ("compile-jobs-type", ["mwov_hil", "compile", "-j", "two"], "argument -j/--jobs: invalid int value"),
    ("compile-jobs-zero", ["mwov_hil", "compile", "-j", "0"], "--jobs must be >= 1, got 0"),
    # plant-emulator (all fail before a bus is opened, or on `-i virtual`)
    ("emu-unknown-flag", ["plant_emulator", "--bogus"], "unrecognized arguments: --bogus"),
    ("emu-unknown-scenario", ["plant_emulator", "--scenario", "nope"], "unknown scenario 'nope'"),
    ("emu-plant-choice", ["plant_emulator", "--plant", "moon"], "argument -p/--plant: invalid choice: 'moon'"),
    ("emu-timeout-zero", ["plant_emulator", "--cmd-timeout-ms", "0"], "command timeout must be > 0"),
    ("emu-timeout-negative", ["plant_emulator", "--cmd-timeout-ms", "-5"], "command timeout must be > 0"),
    ("emu-timeout-inf", ["plant_emulator", "--cmd-timeout-ms", "inf"], "command timeout must be > 0 s and finite"),
    ("emu-timeout-type", ["plant_emulator", "--cmd-timeout-ms", "x"], "argument --cmd-timeout-ms: invalid float value"),
    ("emu-protocol-type", ["plant_emulator", "--protocol-version", "zz"], "argument --protocol-version: invalid"),
    (
        "emu-protocol-range",
        ["plant_emulator", "--protocol-version", "0x10000"],
        "protocol version must be a 16-bit value",
    ),
    ("emu-duration-zero", ["plant_emulator", "--duration", "0"], "--duration must be a finite number > 0"),
    ("emu-duration-negative", ["plant_emulator", "--duration", "-1"], "--duration must be a finite number > 0"),
    ("emu-duration-nan", ["plant_emulator", "--duration", "nan"], "--duration must be a finite number > 0"),
    ("emu-duration-type", ["plant_emulator", "--duration", "x"], "argument --duration: invalid float value"),
    ("emu-bitrate-zero", ["plant_emulator", "-b", "0"], "--bitrate must be > 0"),
    ("emu-bus-opt", ["plant_emulator", "--bus-opt", "x"], "--bus-opt expects KEY=VALUE"),
    ("emu-fault-format", ["plant_emulator", "--fault", "x"], "--fault expects KEY=VALUE"),
    ("emu-fault-range", ["plant_emulator", "--fault", "drop_rate=5"], "must be a probability in [0, 1]"),
    (
        "emu-fault-lockstep",
        ["plant_emulator", "-i", "virtual", "--lockstep", "--fault", "drop_rate=0.1"],
        "fault injection needs real-time mode",
    ),
    ("emu-unknown-interface", ["plant_emulator", "-i", "nosuchiface"], "cannot open CAN bus (interface=nosuchiface)"),
    ("emu-toml-value", ["plant_emulator", "-s", "{toml_neg_rate}"], "rate_hz must be > 0"),
    ("emu-toml-broken", ["plant_emulator", "-s", "{toml_broken}"], "is not valid TOML"),
    ("emu-toml-no-steps", ["plant_emulator", "-s", "{toml_no_steps}"], "less than one control period"),
]
# every log command against every kind of bad file (recover only where the file is not recoverable)
for _cmd in ("analyze", "view", "recover", "export"):
    for _case, _expect in BAD_FILES.items():
        if _cmd == "recover" and _case in ("torn", "magic", "foreign"):
            continue  # rewriting those is recover's job (test_recover_turns_a_torn_log_into_a_valid_one)
        extra = {"analyze": [], "view": ["--save", "{dir}/out.rrd"], "recover": ["-o", "{dir}/rec.mcap"],
                 "export": ["--candump", "{dir}/out.log"]}[_cmd]
        expect = "no /can/tx or /can/rx channel" if (_cmd, _case) == ("export", "foreign") else _expect
        CASES.append((f"{_cmd}-{_case}-file", ["mwov_hil", _cmd, f"{{{_case}}}", *extra], expect))


# one case per command (and per kind of failure: argparse, a checked value, a bad file) as a real process
SUBPROCESS_CASES = {"sim-unknown-flag", "run-toml-broken", "run-duration-zero", "bus-port-in-use",
                    "protocol-rate-zero", "analyze-torn-file", "view-text-file", "recover-onto-input",
                    "export-empty-file", "emu-unknown-flag", "emu-toml-broken", "emu-unknown-interface"}
_ENV = {"PYTHONUNBUFFERED": "1", "RERUN_ANALYTICS": "0"}
_UNSET = ("DISPLAY", "WAYLAND_DISPLAY")


def _run(argv: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, **_ENV)
    for k in _UNSET:
        env.pop(k, None)
    return subprocess.run([PY, "-m", *argv], capture_output=True, text=True, timeout=60, cwd=cwd, env=env,
                          stdin=subprocess.DEVNULL)


@pytest.fixture(scope="module")
def results(env):
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    subst = {k: str(v) for k, v in env.items()} | {"busy_port": str(busy.getsockname()[1])}
    work = env["dir"] / "cwd"  # nothing may appear here (e.g. a logs/ directory)
    work.mkdir()
    argvs = {cid: [a.format(**subst) for a in argv] for cid, argv, _ in CASES}
    assert SUBPROCESS_CASES <= argvs.keys()
    try:
        with ThreadPoolExecutor(3) as pool:
            futs = {cid: pool.submit(_run, argvs[cid], work) for cid in SUBPROCESS_CASES}
            out = {cid: f.result() for cid, f in futs.items()}
        for cid, argv in argvs.items():
            if cid not in out:
                out[cid] = run_inprocess(argv, work, env=_ENV, unset=_UNSET)
    finally:
        busy.close()
    out["_cwd_listing"] = sorted(p.name for p in work.iterdir())
    return out


@pytest.mark.parametrize("cid, argv, expect", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_on_stderr_and_exit_2(results, cid, argv, expect):
    p = results[cid]
    prog = "plant-emulator" if argv[0] == "plant_emulator" else "mwov-hil"
    assert "Traceback" not in p.stderr, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, p.stderr
    assert p.returncode == 2, (p.returncode, p.stderr)
    # argparse names the top-level program for unknown flags; everything else names the command
    assert re.match(rf"{prog}( {argv[1]})?: error: " if prog == "mwov-hil" else rf"{prog}: error: ", lines[0]), lines[0]
    assert expect in lines[0], lines[0]
    if cid != "analyze-plot-under-file":  # analyze prints its table, then writes the figures
        assert p.stdout == "", p.stdout  # no half-printed table before the error
    else:
        assert p.stdout.startswith("run ")


def test_bad_input_leaves_no_files_behind(results, env):
    assert results["_cwd_listing"] == []  # no logs/ in the working directory, no partial output
    assert not (env["dir"] / "out.rrd").exists() and not (env["dir"] / "out.log").exists()
    assert not (env["dir"] / "rec.mcap").exists()
    assert env["good"].read_bytes()[:8] == b"\x89MCAP0\r\n"  # recover -o onto the input did not touch it


def test_recover_turns_a_torn_log_into_a_valid_one(env, tmp_path):
    out = tmp_path / "rec.mcap"
    p = _run(["mwov_hil", "recover", str(env["torn"]), "-o", str(out)], tmp_path)
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr
    m = re.search(r"recovered (\d+) messages", p.stderr)
    assert m and int(m.group(1)) > 0 and "torn at byte" in p.stderr
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count == int(m.group(1))


def _mcap_summary(path: Path):
    with open(path, "rb") as f:
        return make_reader(f).get_summary()


def test_failed_run_leaves_only_a_valid_indexed_log_and_says_so(tmp_path):
    """The log-dir rule: never a half-written file in logs/ without saying so. A run against a hub
    with no drivers fails (exit 1, no heartbeats) after its log was opened."""
    hub = subprocess.Popen([PY, "-m", "mwov_hil", "bus", "--port", "0"], stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    try:
        line = hub.stdout.readline()
        m = re.search(r"listening on (127\.0\.0\.1):(\d+)", line)
        assert m, line
        logs = tmp_path / "logs"
        p = subprocess.run([PY, "-m", "mwov_hil", "run", "-i", "socketcand", "--bus-opt", "host=127.0.0.1",
                            "--bus-opt", f"port={m.group(2)}", "--no-emulator", "--startup-timeout", "0.5",
                            "--log-dir", str(logs)], capture_output=True, text=True, timeout=60, cwd=tmp_path)
    finally:
        hub.terminate()
        hub.wait(10)
    assert p.returncode == 1, p.stderr
    assert "Traceback" not in p.stderr
    err = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert err[-1].startswith("mwov-hil run: error: no heartbeat from driver(s) 1, 2, 3, 4 within 0.5 s")
    files = sorted(logs.iterdir()) if logs.exists() else []
    for f in files:  # either nothing, or only complete, indexed MCAP files
        s = _mcap_summary(f)
        assert s is not None and s.statistics is not None, f
    if files:
        named = re.findall(r"mwov-hil run: log written to (\S+) \(run did not complete\)", p.stderr)
        assert [Path(n).resolve() for n in named] == [f.resolve() for f in files], p.stderr
        # the log says why it ended: the fatal event is in it
        with open(files[0], "rb") as fh:
            events = [msg.data for _, ch, msg in make_reader(fh).iter_messages(topics=["/events"])]
        assert any(b"no heartbeat" in e for e in events)
    else:
        assert "log written" not in p.stderr
