"""The adversarial classes of input and environment, one test (or one table row) per class of what once
broke, so they stay fixed. Real subprocesses (`python -m mwov_hil ...`, `python -m plant_emulator ...`), real
logs from a real `run`, real FIFOs, symlinks, sockets and signals; nothing is mocked. Cases that
tests/test_bad_input.py already covers are not repeated here (see the comments naming them).

Every case asserts the user-visible contract: the exit code, one error line on stderr (the last
line), and never a "Traceback". The safe-shutdown invariant (part C) injects failures into a real run
with tests/inject_run.py and watches the bus with a passive node (tests/safe_stop.py): zero torque
and DISABLE on the bus, no torque after the stop. No wall-clock bound is asserted anywhere; the
times are printed by bench/safe_shutdown.py.

Real-time runs here are timing-sensitive on a loaded 2-core VM. Where a run needs real time it gets
--cmd-timeout-ms 100 (the emulated drivers' watchdog; default 20 ms), so that a host stall of a few
tens of ms is not taken for the failure under test, and assertions are about order and content
(zero before DISABLE, nothing after the kill), never about how long something took.
"""

from __future__ import annotations

import os
import re
import resource
import shutil
import signal
import socket
import stat
import struct
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from mcap.reader import make_reader

sys.path.insert(0, str(Path(__file__).resolve().parent))
from inproc import run_inprocess  # noqa: E402
from safe_stop import private_shm_available, run_injected  # noqa: E402

PY = sys.executable
ROOT = Path(__file__).resolve().parent.parent
ENV = dict(os.environ, PYTHONUNBUFFERED="1", RERUN_ANALYTICS="0")
ENV.pop("DISPLAY", None)
ENV.pop("WAYLAND_DISPLAY", None)
# a real-time run's drivers' watchdog with room for a host stall (see the module docstring)
RT = ("--cmd-timeout-ms", "100")


def _lines(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.strip()]


def _mcap_records(data: bytes) -> list[tuple[int, int, int, int]]:
    """(opcode, record start, content start, content end) of each top-level MCAP record."""
    out = []
    i = 8
    while i + 9 <= len(data):
        op = data[i]
        (n,) = struct.unpack_from("<Q", data, i + 1)
        if i + 9 + n > len(data):
            break
        out.append((op, i, i + 9, i + 9 + n))
        i += 9 + n
        if op == 0x02:  # footer
            break
    return out


def _chunk_payload(data: bytes, content: int) -> tuple[int, int]:
    """(start, end) of a Chunk record's compressed records (after its times, size, CRC, compression)."""
    j = content + 8 + 8 + 8 + 4
    (sl,) = struct.unpack_from("<I", data, j)
    j += 4 + sl
    (rl,) = struct.unpack_from("<Q", data, j)
    return j + 8, j + 8 + rl


def _flip_past_zstd(data: bytes, content: int) -> bytearray:
    """`data` with one bit flipped in a zstd Chunk's compressed records (at `content`), at the first place from
    their middle on where they still decompress to the chunk's size but to other bytes."""
    import zstandard

    (size,) = struct.unpack_from("<Q", data, content + 16)  # after message_start_time, message_end_time
    a, b = _chunk_payload(data, content)
    whole = zstandard.ZstdDecompressor().decompress(data[a:b], max_output_size=size)
    for i in [*range((a + b) // 2, b), *range(a, (a + b) // 2)]:
        e = bytearray(data)
        e[i] ^= 0x10
        try:
            out = zstandard.ZstdDecompressor().decompress(bytes(e[a:b]), max_output_size=size)
        except zstandard.ZstdError:
            continue
        if len(out) == size and out != whole:
            return e
    raise AssertionError("no place in the chunk where a flipped bit still decompresses")


def _message_count(path: Path) -> int:
    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
    assert s is not None and s.statistics is not None
    return s.statistics.message_count


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A real run's log (1 s, loopback bus, emulator child) and damaged copies of it, FIFOs, a symlink
    to /dev/null (never the real /dev/null itself), scenario files of every bad shape."""
    d = tmp_path_factory.mktemp("adversarial")
    p = subprocess.run(
        [PY, "-m", "mwov_hil", "run", "--duration", "1", "--lockstep", "-q", "--log-dir", str(d / "logs")],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=d,
        env=ENV,
        stdin=subprocess.DEVNULL,
    )
    assert p.returncode in (0, 3), p.stderr  # 3: a fault stop from host load; the log is whole either way
    (good,) = sorted((d / "logs").glob("*.mcap"))
    data = good.read_bytes()
    recs = _mcap_records(data)
    f = {"dir": d, "good": good, "good_messages": _message_count(good)}
    # one bit flipped in the compressed records of the 6th chunk, where they still decompress: the chunk's CRC
    # must catch it (a flip zstd itself rejects is another message; which one a place gives depends on the bytes,
    # and a log's bytes differ from run to run)
    chunk = [r for r in recs if r[0] == 0x06][5]
    e = _flip_past_zstd(data, chunk[2])
    (d / "chunkflip.mcap").write_bytes(bytes(e))
    # one byte flipped in the 'config' Metadata record (the record's framing holds; its text does not)
    meta = [r for r in recs if r[0] == 0x0C]
    cfg = next(r for r in meta if b"config" in data[r[2]:r[2] + 12])
    e = bytearray(data)
    e[cfg[3] - 3] ^= 0x80  # inside the JSON value: no longer UTF-8
    (d / "metaflip.mcap").write_bytes(bytes(e))
    # the 'run' record instead: replay still has the configuration
    run_md = next(r for r in meta if data[r[2] + 4:r[2] + 7] == b"run")
    e = bytearray(data)
    e[run_md[3] - 3] ^= 0x80
    (d / "runmetaflip.mcap").write_bytes(bytes(e))
    (d / "torn.mcap").write_bytes(data[: len(data) // 2])
    (d / "text.mcap").write_text("not an mcap\n")
    (d / "empty.mcap").write_bytes(b"")
    shutil.copy(good, d / "victim.mcap")  # the input that export/view/recover must not overwrite
    (d / "same-a").mkdir()
    (d / "same-b").mkdir()
    shutil.copy(good, d / "same-a" / "run.mcap")
    shutil.copy(good, d / "same-b" / "run.mcap")
    os.mkfifo(d / "fifo")
    (d / "devnull").symlink_to("/dev/null")
    toml = {
        "list_for_string": 'base = ["case1"]\n',
        "number_for_path": '[trajectory]\nkind = "csv"\npath = 3\n',
        "deep": "a = " + "[" * 5000 + "]" * 5000 + "\n",
        "huge": 'base = "case1"\n[vehicle]\nmass_kg = 1e308\n',
        "long_sim": 'base = "case1"\nduration_s = 1e9\n',
        "substeps": 'base = "case1"\n[plant]\nsubsteps = 100000000\n',
        "coriolis": 'base = "case1"\n[plant]\ncoriolis = "no"\n',
        "dotdot": 'base = "case1"\nname = "../../escape"\n',
        "nan_traj": 'base = "case1"\n[trajectory]\nkind = "lemniscate"\nax_m = nan\n',
        "inf_uncert": 'base = "case1"\n[uncertainty]\nkind = "case2"\nstart_s = inf\n',
        "nan_gain": 'base = "case1"\n[controller.smc]\nlam = nan\n',
        "neg_gamma": 'base = "case1"\n[controller.nnasmc]\ngamma = -300\n',
        "nan_fault": 'base = "case1"\n[faults]\ndrop_rate = nan\n',
        "inf_fault": 'base = "case1"\n[faults]\ndelay_ms = inf\n',
        "nan_csv": '[trajectory]\nkind = "csv"\npath = "nan.csv"\n',
        "fifo_csv": '[trajectory]\nkind = "csv"\npath = "fifo.csv"\n',
    }
    for k, text in toml.items():
        (d / f"{k}.toml").write_text(text)
        f[f"toml_{k}"] = d / f"{k}.toml"
    (d / "nonutf8.toml").write_bytes(b'base = "case1"\nname = "caf\xe9"\n')
    (d / "zero.toml").symlink_to("/dev/zero")
    os.mkfifo(d / "fifo.toml")
    (d / "nan.csv").write_text("t,x,y,phi\n0,0,0,0\n1,nan,0,0\n2,1,1,0\n")
    os.mkfifo(d / "fifo.csv")
    for k in ("chunkflip", "metaflip", "runmetaflip", "torn", "text", "empty", "victim"):
        f[k] = d / f"{k}.mcap"
    for k in ("nonutf8", "zero", "fifo"):
        f[f"toml_{k}"] = d / f"{k}.toml"
    f.update({"fifo_out": d / "fifo", "devnull": d / "devnull", "same_a": d / "same-a" / "run.mcap",
              "same_b": d / "same-b" / "run.mcap", "csvdir": d / "csv", "plots": d / "plots"})
    return f


ONE_LINE = "one-line"  # the case's stderr is exactly one error line
LAST_LINE = "last-line"  # the last stderr line is the error (info lines before it)

# (id, argv after `python -m`, expected exit code, substring of the last stderr line, how many lines)
CASES: list[tuple[str, list[str], int, str, str]] = [
    # 4/5. never the input, never a FIFO or a device (a symlink to /dev/null); recover onto its input is
    # tests/test_bad_input.py::...[recover-onto-input]
    (
        "export-onto-input",
        ["mwov_hil", "export", "{victim}", "--candump", "{victim}"],
        2,
        "is the input file",
        ONE_LINE,
    ),
    ("view-save-onto-input", ["mwov_hil", "view", "{victim}", "--save", "{victim}"], 2, "is the input file", ONE_LINE),
    (
        "export-into-fifo",
        ["mwov_hil", "export", "{good}", "--candump", "{fifo_out}"],
        2,
        "is a FIFO; refusing to write over it",
        ONE_LINE,
    ),
    (
        "export-into-devnull-link",
        ["mwov_hil", "export", "{good}", "--candump", "{devnull}"],
        2,
        "is a character device; refusing to write over it",
        ONE_LINE,
    ),
    (
        "recover-force-into-fifo",
        ["mwov_hil", "recover", "{good}", "-o", "{fifo_out}", "--force"],
        2,
        "is a FIFO; refusing to write over it",
        ONE_LINE,
    ),
    (
        "recover-force-into-devnull-link",
        ["mwov_hil", "recover", "{good}", "-o", "{devnull}", "--force"],
        2,
        "is a character device; refusing to write over it",
        ONE_LINE,
    ),
    ("view-save-into-fifo", ["mwov_hil", "view", "{good}", "--save", "{fifo_out}"], 2, "is a FIFO", ONE_LINE),
    (
        "view-save-into-devnull-link",
        ["mwov_hil", "view", "{good}", "--save", "{devnull}"],
        2,
        "is a character device",
        ONE_LINE,
    ),
    (
        "analyze-csv-into-fifo",
        ["mwov_hil", "analyze", "{good}", "--csv", "{fifo_out}"],
        2,
        "cannot write csv",
        ONE_LINE,
    ),
    (
        "analyze-csv-into-devnull-link",
        ["mwov_hil", "analyze", "{good}", "--csv", "{devnull}"],
        2,
        "cannot write csv",
        ONE_LINE,
    ),
    # 6. bit flips inside a compressed chunk: one line, no traceback, no silently altered output
    ("analyze-chunk-flip", ["mwov_hil", "analyze", "{chunkflip}"], 2, "a chunk is damaged (CRC mismatch)", ONE_LINE),
    (
        "export-chunk-flip",
        ["mwov_hil", "export", "{chunkflip}", "--candump", "{dir}/flip.log"],
        2,
        "is damaged (CRC mismatch); run `mwov-hil recover",
        ONE_LINE,
    ),
    ("replay-chunk-flip", ["mwov_hil", "replay", "{chunkflip}"], 2, "a chunk is damaged (CRC mismatch)", ONE_LINE),
    # tracebacks: crafted logs to replay (test_bad_input covers analyze/view/recover/export only)
    ("replay-torn", ["mwov_hil", "replay", "{torn}"], 2, "truncated MCAP", ONE_LINE),
    ("replay-text", ["mwov_hil", "replay", "{text}"], 2, "not an MCAP file", ONE_LINE),
    ("replay-empty", ["mwov_hil", "replay", "{empty}"], 2, "empty file", ONE_LINE),
    (
        "replay-config-damaged",
        ["mwov_hil", "replay", "{metaflip}"],
        2,
        "the log has no scenario configuration",
        ONE_LINE,
    ),
    # tracebacks: TOML shapes the loader did not check
    (
        "toml-list-for-string",
        ["mwov_hil", "sim", "-s", "{toml_list_for_string}", "--no-log"],
        2,
        "unknown base scenario ['case1']",
        ONE_LINE,
    ),
    (
        "toml-number-for-path",
        ["mwov_hil", "sim", "-s", "{toml_number_for_path}", "--no-log"],
        2,
        "[trajectory] path must be a string, got 3",
        ONE_LINE,
    ),
    (
        "toml-non-utf8",
        ["mwov_hil", "sim", "-s", "{toml_nonutf8}", "--no-log"],
        2,
        "is not UTF-8 text (byte 26)",
        ONE_LINE,
    ),
    (
        "toml-deep-nesting",
        ["mwov_hil", "sim", "-s", "{toml_deep}", "--no-log"],
        2,
        "is nested more than 4 levels deep",
        ONE_LINE,
    ),
    (
        "toml-1e308",
        ["mwov_hil", "run", "-s", "{toml_huge}", "--no-log"],
        2,
        "[vehicle] mass_kg = 1e+308 is out of range",
        ONE_LINE,
    ),
    (
        "toml-symlink-to-dev-zero",
        ["mwov_hil", "sim", "-s", "{toml_zero}", "--no-log"],
        2,
        "is a character device, not a regular file",
        ONE_LINE,
    ),
    # tracebacks: --cpu / --rt beyond C long (refused before anything starts, not after ENABLE)
    (
        "run-cpu-beyond-c-long",
        ["mwov_hil", "run", "--cpu", "99999999999999999999", "--no-log"],
        2,
        "--cpu must be a CPU number",
        ONE_LINE,
    ),
    (
        "run-rt-beyond-c-long",
        ["mwov_hil", "run", "--rt", "99999999999999999999", "--no-log"],
        2,
        "--rt must be a SCHED_FIFO priority 1..99",
        ONE_LINE,
    ),
    (
        "run-emulator-cpu-beyond-c-long",
        ["mwov_hil", "run", "--emulator-cpu", "99999999999999999999", "--no-log"],
        2,
        "--emulator-cpu must be a CPU number",
        ONE_LINE,
    ),
    ("emu-rt-beyond-c-long", ["plant_emulator", "--rt", "99999999999999999999"], 2, "--rt must be", ONE_LINE),
    # hangs and exhaustion, refused before a step is simulated (`run` 1e9: test_bad_input run-duration-too-long)
    (
        "sim-duration-1e12",
        ["mwov_hil", "sim", "--duration", "1e12", "--no-log"],
        2,
        "--duration must be at most",
        ONE_LINE,
    ),
    ("sim-rate-1e7", ["mwov_hil", "sim", "--rate", "1e7", "--no-log"], 2, "--rate must be at most 100000 Hz", ONE_LINE),
    (
        "sim-substeps-1e8",
        ["mwov_hil", "sim", "--substeps", "100000000", "--no-log"],
        2,
        "--substeps must be at most",
        ONE_LINE,
    ),
    (
        "sim-toml-substeps-1e8",
        ["mwov_hil", "sim", "-s", "{toml_substeps}", "--no-log"],
        2,
        "[plant] substeps must be <= 1000",
        ONE_LINE,
    ),
    (
        "sim-toml-duration-1e9",
        ["mwov_hil", "sim", "-s", "{toml_long_sim}", "--no-log"],
        2,
        "more than half of this machine's",
        ONE_LINE,
    ),
    # hangs: a FIFO as scenario, CSV, log or --save target (the --save/outputs are above)
    (
        "sim-fifo-scenario",
        ["mwov_hil", "sim", "-s", "{toml_fifo}", "--no-log"],
        2,
        "is a FIFO, not a regular file",
        ONE_LINE,
    ),
    (
        "run-fifo-scenario",
        ["mwov_hil", "run", "-s", "{toml_fifo}", "--no-log"],
        2,
        "is a FIFO, not a regular file",
        ONE_LINE,
    ),
    ("emu-fifo-scenario", ["plant_emulator", "-s", "{toml_fifo}"], 2, "is a FIFO, not a regular file", ONE_LINE),
    (
        "sim-fifo-csv",
        ["mwov_hil", "sim", "-s", "{toml_fifo_csv}", "--no-log"],
        2,
        "fifo.csv is a FIFO, not a regular file",
        ONE_LINE,
    ),
    ("analyze-fifo-log", ["mwov_hil", "analyze", "{fifo_out}"], 2, "is a FIFO, not a regular file", ONE_LINE),
    ("replay-fifo-log", ["mwov_hil", "replay", "{fifo_out}"], 2, "is a FIFO, not a regular file", ONE_LINE),
    (
        "export-fifo-log",
        ["mwov_hil", "export", "{fifo_out}", "--candump", "{dir}/x.log"],
        2,
        "is a FIFO, not a regular file",
        ONE_LINE,
    ),
    (
        "recover-fifo-log",
        ["mwov_hil", "recover", "{fifo_out}", "-o", "{dir}/x.mcap"],
        2,
        "is a FIFO, not a regular file",
        ONE_LINE,
    ),
    (
        "view-fifo-log",
        ["mwov_hil", "view", "{fifo_out}", "--save", "{dir}/x.rrd"],
        2,
        "is a FIFO, not a regular file",
        ONE_LINE,
    ),
    # the bad-input contract: NaN/inf (and a negative gamma) refused in every table that takes numbers
    (
        "nan-trajectory",
        ["mwov_hil", "sim", "-s", "{toml_nan_traj}", "--no-log"],
        2,
        "[trajectory] ax_m must be a finite number, got nan",
        ONE_LINE,
    ),
    (
        "inf-uncertainty",
        ["mwov_hil", "sim", "-s", "{toml_inf_uncert}", "--no-log"],
        2,
        "[uncertainty] start_s must be a finite number, got inf",
        ONE_LINE,
    ),
    (
        "nan-gain",
        ["mwov_hil", "sim", "-s", "{toml_nan_gain}", "--no-log"],
        2,
        "[controller] smc.lam must be a finite number, got nan",
        ONE_LINE,
    ),
    (
        "negative-gamma",
        ["mwov_hil", "sim", "-s", "{toml_neg_gamma}", "--no-log", "-C", "nnasmc"],
        2,
        "parameter gamma must be in 0..1e+09, got -300",
        ONE_LINE,
    ),
    (
        "nan-fault-run",
        ["mwov_hil", "run", "-s", "{toml_nan_fault}", "--no-log"],
        2,
        "[faults] drop_rate must be a finite number, got nan",
        ONE_LINE,
    ),
    ("inf-fault-run", ["mwov_hil", "run", "-s", "{toml_inf_fault}", "--no-log"], 2, "[faults] delay_ms", ONE_LINE),
    ("nan-fault-flag", ["mwov_hil", "run", "--fault", "drop_rate=nan", "--no-log"], 2, "drop_rate", ONE_LINE),
    ("nan-fault-emulator", ["plant_emulator", "--fault", "delay_ms=inf"], 2, "delay_ms", ONE_LINE),
    (
        "nan-csv",
        ["mwov_hil", "sim", "-s", "{toml_nan_csv}", "--no-log"],
        2,
        "line 3: values must be finite numbers",
        ONE_LINE,
    ),
    (
        "coriolis-no",
        ["mwov_hil", "sim", "-s", "{toml_coriolis}", "--no-log"],
        2,
        "[plant] coriolis must be true or false, got 'no'",
        ONE_LINE,
    ),
    (
        "dotdot-name-plot",
        ["mwov_hil", "sim", "-s", "{toml_dotdot}", "--no-log", "--plot", "{plots}"],
        2,
        "name must be 1-64 characters",
        ONE_LINE,
    ),
]


def _run(argv: list[str], cwd: Path, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([PY, "-m", *argv], capture_output=True, text=True, timeout=timeout, cwd=cwd, env=ENV,
                          stdin=subprocess.DEVNULL)


def _here(argv: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """`argv` through the entry point in this process (tests/inproc.py): for commands on regular files only,
    which end by themselves (a FIFO, a pipe or a signal is a subprocess's, see `_run`)."""
    return run_inprocess(argv, cwd, env={"PYTHONUNBUFFERED": "1", "RERUN_ANALYTICS": "0"},
                         unset=("DISPLAY", "WAYLAND_DISPLAY"))


# A case that names a FIFO or a device runs in a process of its own: a command that opened one would block
# (or read for ever), which that process's per-case alarm turns into a failed case instead of a hung suite.
# They share one interpreter (tests/inproc_batch.py: the entry point called once per case, as here), not one
# each. Every other case calls the entry point in this process (tests/inproc.py), as test_bad_input does,
# which also keeps one true `python -m` subprocess per command.
_OWN_PROCESS = ("{fifo_out}", "{toml_fifo}", "{toml_fifo_csv}", "{devnull}", "{toml_zero}")


def _own_process(argv: list[str]) -> bool:
    return any(k in a for a in argv for k in _OWN_PROCESS)


def _in_one_process(cases: list, cwd: Path) -> dict[str, subprocess.CompletedProcess]:
    """`cases` ([id, argv]) run one after another in one interpreter (tests/inproc_batch.py), ended in any case."""
    import json

    from inproc_batch import PER_CASE_S

    p = subprocess.Popen([PY, str(Path(__file__).with_name("inproc_batch.py")), str(cwd)], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd, env=ENV)
    try:
        stdout, stderr = p.communicate(json.dumps(cases), timeout=PER_CASE_S * len(cases) + 120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    out = {}
    for line in stdout.splitlines():
        cid, code, o, e = json.loads(line)
        out[cid] = subprocess.CompletedProcess([cid], code, o, e)
    for cid, argv in cases:  # a runner that died: each case it did not answer fails, saying so
        out.setdefault(cid, subprocess.CompletedProcess(argv, None, "", f"not answered; the runner said: {stderr}"))
    return out


@pytest.fixture(scope="module")
def results(files):
    subst = {k: str(v) for k, v in files.items()}
    work = files["dir"] / "cwd"
    work.mkdir()
    own = [[cid, [a.format(**subst) for a in argv]] for cid, argv, *_ in CASES if _own_process(argv)]
    out = _in_one_process(own, work)
    for cid, argv, *_ in CASES:
        if cid not in out:
            out[cid] = run_inprocess([a.format(**subst) for a in argv], work,
                                     env={"PYTHONUNBUFFERED": "1", "RERUN_ANALYTICS": "0"},
                                     unset=("DISPLAY", "WAYLAND_DISPLAY"))
    return out


@pytest.mark.parametrize("cid, argv, code, expect, lines", CASES, ids=[c[0] for c in CASES])
def test_adversarial_case_is_one_line_and_its_exit_code(results, cid, argv, code, expect, lines):
    p = results[cid]
    assert "Traceback" not in p.stderr, p.stderr
    err = _lines(p.stderr)
    assert p.returncode == code, (p.returncode, p.stderr)
    assert err, p.stdout
    if lines == ONE_LINE:
        assert len(err) == 1, p.stderr
    assert expect in err[-1], err[-1]
    assert "error:" in err[-1]


def test_outputs_left_the_input_the_fifo_and_dev_null_alone(results, files):
    """After the rows above: the inputs are byte for byte as they were, the FIFO is still a FIFO, the
    symlink still points at /dev/null and /dev/null is still the character device."""
    assert files["victim"].read_bytes() == files["good"].read_bytes()
    assert stat.S_ISFIFO(os.lstat(files["fifo_out"]).st_mode)
    assert os.readlink(files["devnull"]) == "/dev/null"
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)
    assert not (files["dir"] / "flip.log").exists()  # export of a damaged chunk wrote nothing
    assert not files["plots"].exists() or not any(files["plots"].rglob("*"))  # the ../ name wrote no figure
    assert not (files["dir"].parent / "escape").exists()
    assert sorted(p.name for p in (files["dir"] / "cwd").iterdir()) == []


# 6. recover keeps the rest of a log with a damaged chunk


def test_recover_skips_a_damaged_chunk_and_keeps_the_rest(files, tmp_path):
    out = tmp_path / "rec.mcap"
    p = _here(["mwov_hil", "recover", str(files["chunkflip"]), "-o", str(out)], tmp_path)
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr
    assert "1 damaged record(s) skipped" in p.stderr and "CRC" in p.stderr, p.stderr
    m = re.search(r"recovered (\d+) messages", p.stderr)
    assert m, p.stderr
    n = int(m.group(1))
    assert _message_count(out) == n
    assert 0.5 * files["good_messages"] < n < files["good_messages"]  # one chunk's messages lost, the rest kept


# 7. a flipped byte in a Metadata record: a warning and the rest read


def test_a_flipped_byte_in_a_metadata_record_is_a_warning_and_the_rest_is_read(files, tmp_path):
    p = _here(["mwov_hil", "analyze", str(files["metaflip"])], tmp_path)
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr
    err = _lines(p.stderr)
    assert len(err) == 1 and "warning: metadata record at byte" in err[0] and "is damaged" in err[0], p.stderr
    assert "metaflip.mcap" in p.stdout and "truncated" not in p.stdout + p.stderr
    p = _here(["mwov_hil", "export", str(files["metaflip"]), "--candump", str(tmp_path / "x.log")], tmp_path)
    good = _here(["mwov_hil", "export", str(files["good"]), "--candump", str(tmp_path / "g.log")], tmp_path)
    assert p.returncode == 0 and good.returncode == 0, p.stderr
    assert (tmp_path / "x.log").read_bytes() == (tmp_path / "g.log").read_bytes()  # every frame
    p = _here(["mwov_hil", "recover", str(files["metaflip"]), "-o", str(tmp_path / "r.mcap")], tmp_path)
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr
    assert _message_count(tmp_path / "r.mcap") == files["good_messages"]  # recover writes all of them
    # the 'run' record damaged: replay still has the configuration, warns and replays
    p = _here(["mwov_hil", "replay", str(files["runmetaflip"])], tmp_path)
    assert "Traceback" not in p.stderr, p.stderr
    assert "metadata record at byte" in p.stderr and p.stdout.startswith("replayed "), p.stderr + p.stdout
    assert p.returncode in (0, 1), p.stderr  # 1: replay found a difference (not this test's subject)


# 8. analyze --csv with two inputs that share a file name


def test_analyze_csv_names_clashing_stems_apart(files, tmp_path):
    out = tmp_path / "csv"
    p = _here(["mwov_hil", "analyze", str(files["same_a"]), str(files["same_b"]), "--csv", str(out)], tmp_path)
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr
    assert sorted(x.name for x in out.iterdir()) == ["run-2.csv", "run.csv"]
    assert (out / "run.csv").read_bytes() == (out / "run-2.csv").read_bytes()  # the same log twice, both written


# tracebacks: `export --candump - | head`, recover on an unreadable file, sim on a full disk


def test_export_to_a_closed_pipe_ends_quietly_with_141(files, tmp_path):
    p = subprocess.Popen([PY, "-m", "mwov_hil", "export", str(files["good"]), "--candump", "-"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, env=ENV, cwd=tmp_path)
    assert p.stdout is not None and p.stderr is not None
    first = p.stdout.readline()
    p.stdout.close()  # what `| head -1` does
    err = p.stderr.read().decode()
    p.wait(60)
    assert first.startswith(b"(") and len(first.split()) == 3  # (time) bus ID#DATA: the bus the frame was on
    assert p.returncode == 128 + signal.SIGPIPE, (p.returncode, err)
    assert err == "", err


def _without_read_permission() -> list[str] | None:
    """A command prefix under which a file without read permission cannot be read: nothing as a user;
    as root, `setpriv` without CAP_DAC_OVERRIDE/CAP_DAC_READ_SEARCH (root reads anything otherwise)."""
    if os.geteuid() != 0:
        return []
    if shutil.which("setpriv") is None:
        return None
    caps = "-dac_override,-dac_read_search"
    return ["setpriv", f"--inh-caps={caps}", f"--bounding-set={caps}"]


def test_recover_on_an_unreadable_file_is_one_line(files, tmp_path):
    prefix = _without_read_permission()
    if prefix is None:
        pytest.skip("root without setpriv: a file without read permission is readable")
    src = tmp_path / "unreadable.mcap"
    shutil.copy(files["good"], src)
    os.chmod(src, 0)
    p = subprocess.run([*prefix, PY, "-m", "mwov_hil", "recover", str(src), "-o", str(tmp_path / "r.mcap")],
                       capture_output=True, text=True, timeout=60, cwd=tmp_path, env=ENV)
    assert "Traceback" not in p.stderr
    assert p.returncode == 2, p.stderr
    assert _lines(p.stderr) == [f"mwov-hil recover: error: cannot read log {src}: permission denied"]
    assert not (tmp_path / "r.mcap").exists()


@pytest.mark.slow
def test_sim_on_a_full_disk_is_one_line_and_leaves_no_partial_log(tmp_path):
    """A full disk without root tricks: RLIMIT_FSIZE (Python ignores SIGXFSZ, so writes fail with EFBIG
    the way they fail with ENOSPC on a full disk). An empty numba cache directory too: the first sim
    after an install compiles and caches its kernel, and that cache write failing was an internal error."""
    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, 100_000))

    logs = tmp_path / "logs"
    logs.mkdir()
    env = dict(ENV, NUMBA_CACHE_DIR=str(tmp_path / "numba-cache"))
    p = subprocess.run([PY, "-m", "mwov_hil", "sim", "-C", "pid", "--duration", "5", "--log-dir", str(logs)],
                       capture_output=True, text=True, timeout=300, cwd=tmp_path, env=env, preexec_fn=limit)
    assert "Traceback" not in p.stderr
    assert p.returncode == 1, p.stderr
    err = _lines(p.stderr)
    assert len(err) == 1 and err[0].startswith("mwov-hil sim: error: cannot write log "), p.stderr
    assert "the partial file was removed" in err[0]
    assert list(logs.iterdir()) == []


# hangs: a foreign server on the hub's port


@pytest.fixture()
def foreign_server():
    """A TCP server on 127.0.0.1 that accepts and answers like a web server, never '< hi >'."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen()
    conns: list[socket.socket] = []

    def serve() -> None:
        while True:
            try:
                c, _ = srv.accept()
            except OSError:
                return
            conns.append(c)
            c.sendall(b"HTTP/1.1 400 Bad Request\r\n")

    threading.Thread(target=serve, daemon=True).start()
    yield srv.getsockname()[1]
    srv.close()
    for c in conns:
        c.close()


@pytest.mark.parametrize("prog", ["run", "plant-emulator"])
def test_a_foreign_server_on_the_port_is_one_line_not_a_hang(foreign_server, prog, tmp_path):
    bus = ["-i", "socketcand", "--bus-opt", "host=127.0.0.1", "--bus-opt", f"port={foreign_server}"]
    argv = (
        ["mwov_hil", "run", *bus, "--no-emulator", "--accept", "watchdog", "--startup-timeout", "1", "--no-log"]
        if prog == "run"
        else ["plant_emulator", *bus]
    )
    p = _run(argv, tmp_path, timeout=60)  # a hang is a TimeoutExpired here
    assert "Traceback" not in p.stderr
    assert p.returncode == (1 if prog == "run" else 2), p.stderr
    last = _lines(p.stderr)[-1]
    assert f"no socketcand greeting from 127.0.0.1:{foreign_server} within {1 if prog == 'run' else 5} s" in last, last
    assert last.startswith(f"{'mwov-hil run' if prog == 'run' else 'plant-emulator'}: error: ")


# tracebacks: the hub killed mid-run


def _until(stream, text: str, lines: list[str]) -> bool:
    for line in stream:
        lines.append(line)
        if text in line:
            return True
    return False


@pytest.mark.realtime
def test_the_hub_killed_mid_run_is_a_safe_stop_in_one_line(tmp_path):
    hub = subprocess.Popen([PY, "-m", "mwov_hil", "bus", "--port", "0"], stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True, env=ENV)
    try:
        assert hub.stdout is not None
        m = re.search(r"listening on (127\.0\.0\.1):(\d+)", hub.stdout.readline())
        assert m
        p = subprocess.Popen([PY, "-m", "mwov_hil", "run", "-i", "socketcand", "--bus-opt", "host=127.0.0.1",
                              "--bus-opt", f"port={m.group(2)}", "--emulator", "--duration", "20", "--no-log", *RT],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=tmp_path)
        assert p.stderr is not None
        err: list[str] = []
        assert _until(p.stderr, "drivers enabled", err), "".join(err)
        hub.kill()
        hub.wait()
        rest = p.stderr.read()
        p.wait(60)
    finally:
        if hub.poll() is None:
            hub.kill()
            hub.wait()
    text = "".join(err) + rest
    assert "Traceback" not in text, text
    assert p.returncode in (1, 3), text  # 3: fault stop (drivers lost), 1: the bus failed
    last = _lines(text)[-1]
    assert last.startswith("mwov-hil run: "), last
    assert "fault stop" in last or "CAN bus" in last, last


# 3. a dead log writer / a full disk: non-zero exit, the truth in the last line


def _children(pid: int) -> list[int]:
    out = []
    for t in os.listdir(f"/proc/{pid}/task"):
        try:
            out += [int(x) for x in Path(f"/proc/{pid}/task/{t}/children").read_text().split()]
        except OSError:
            pass
    return out


@pytest.mark.realtime
def test_a_dead_log_writer_is_exit_4_and_the_last_line_says_so(tmp_path):
    p = subprocess.Popen([PY, "-m", "mwov_hil", "run", "--duration", "3", "--log-dir", str(tmp_path / "logs"), *RT],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=tmp_path)
    assert p.stderr is not None
    err: list[str] = []
    assert _until(p.stderr, "drivers enabled", err), "".join(err)
    writers = [k for k in _children(p.pid) if b"process_writer" in Path(f"/proc/{k}/cmdline").read_bytes()]
    assert len(writers) == 1
    os.kill(writers[0], signal.SIGKILL)
    rest = p.stderr.read()
    p.wait(60)
    text = "".join(err) + rest
    assert "Traceback" not in text
    assert p.returncode == 4, text
    last = _lines(text)[-1]
    assert re.match(r"mwov-hil run: error: log \S+\.mcap is incomplete: the log writer process died \(killed by "
                    r"SIGKILL\)", last), last
    assert "record(s) never reached it" in last and "mwov-hil recover" in last
    assert "log written to" not in text


@pytest.mark.realtime
@pytest.mark.skipif(not private_shm_available(), reason="needs root and unshare for a private tmpfs (a full disk)")
def test_a_full_disk_mid_run_is_exit_4_and_the_last_line_says_so(tmp_path):
    """A 4 MB tmpfs (in a private mount namespace: nothing outside it is touched) as the log directory,
    filled by `dd` as soon as the run's log appears in it: a disk that fills up mid-run."""
    d = tmp_path / "full"
    d.mkdir()
    script = ('mount -t tmpfs -o size=4m tmpfs "$0" || exit 97; '
              '( while ! ls "$0"/*.mcap >/dev/null 2>&1; do sleep 0.05; done; sleep 0.3; '
              'dd if=/dev/zero of="$0/filler" bs=64k 2>/dev/null ) & "$@"; rc=$?; wait; exit $rc')
    p = subprocess.run(["unshare", "-m", "sh", "-c", script, str(d), PY, "-m", "mwov_hil", "run", "--duration", "3",
                        "-q", "--log-dir", str(d), *RT], capture_output=True, text=True, timeout=120, cwd=tmp_path,
                       env=ENV)
    assert "Traceback" not in p.stderr
    assert p.returncode == 4, p.stderr
    last = _lines(p.stderr)[-1]
    assert re.match(r"mwov-hil run: error: log \S+\.mcap is incomplete: .*No space left on device", last), last
    assert "log written to" not in p.stderr


# the bad-input contract: NaN commands in a real run are a fault stop (they were zeroed in silence)

NAN_RUN = """
import sys
from mwov_hil.control.stack import ControlStack
orig = ControlStack.step
n = [0]
def step(self, t, q, qdot):  # the 300th step's wheel speeds are NaN, so the controller's output is NaN
    n[0] += 1
    # (fed through the step's input, not by patching the inner controller: the loop's compiled step, the
    # default, never calls the Python controller's update)
    return orig(self, t, q, qdot if n[0] != 300 else [float("nan")] * 4)
ControlStack.step = step
from mwov_hil.cli.main import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.realtime
@pytest.mark.parametrize("control", ["compiled", "python"])
def test_nan_commands_in_a_real_run_are_a_fault_stop(tmp_path, control):
    script = tmp_path / "nan_run.py"
    script.write_text(NAN_RUN)
    env = dict(ENV, MWOV_HIL_CONTROL="python") if control == "python" else ENV
    p = subprocess.run([PY, str(script), "run", "--duration", "1", "--no-log", *RT], capture_output=True, text=True,
                       timeout=120, cwd=tmp_path, env=env)
    assert "Traceback" not in p.stderr
    assert p.returncode == 3, p.stderr
    assert re.search(r"mwov-hil run: fault stop at t = [\d.]+ s: the controller's torque command was not finite",
                     p.stderr), p.stderr
    assert "ended: fault (the controller's torque command was not finite (NaN or inf))" in p.stdout


# 1. /dev/shm: the ring is an anonymous memfd; nothing appears there during or after a SIGKILLed run


def _shm_names() -> set[str]:
    return set(os.listdir("/dev/shm")) if os.path.isdir("/dev/shm") else set()


@pytest.mark.realtime
def test_the_log_ring_is_anonymous_and_a_sigkilled_run_leaves_nothing_in_dev_shm(tmp_path):
    before = _shm_names()
    p = subprocess.Popen([PY, "-m", "mwov_hil", "run", "--duration", "30", "--log-dir", str(tmp_path / "logs"), *RT],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV, cwd=tmp_path)
    try:
        assert p.stderr is not None
        err: list[str] = []
        assert _until(p.stderr, "drivers enabled", err), "".join(err)
        fds = [os.readlink(f"/proc/{p.pid}/fd/{n}") for n in os.listdir(f"/proc/{p.pid}/fd")]
        during = _shm_names() - before
        p.send_signal(signal.SIGKILL)
        p.wait(30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert any(f.startswith("/memfd:") for f in fds), fds  # the ring: shared by fd, no name anywhere
    assert not any(f.startswith("/dev/shm/") for f in fds), fds
    # other runs on this machine may add entries meanwhile: ours would be named mwov-*
    assert sorted(n for n in during if n.startswith("mwov-")) == []
    time.sleep(1.0)  # the log writer (which survives the controller) finalises the log and exits
    assert sorted(n for n in _shm_names() - before if n.startswith("mwov-")) == []
    # and the log of the killed run was finalised by the writer, which outlives it: indexed, readable
    (log,) = sorted((tmp_path / "logs").glob("*.mcap"))
    assert _message_count(log) > 0


# SIGTERM during startup (before the drives are enabled) exits 143


@pytest.mark.realtime
def test_sigterm_while_the_run_starts_exits_143_in_one_line(tmp_path):
    p = subprocess.Popen([PY, "-m", "mwov_hil", "run", "--duration", "5", "--log-dir", str(tmp_path / "logs"), *RT],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=tmp_path)
    assert p.stderr is not None
    err: list[str] = []
    line = p.stderr.readline()  # the first info line comes after the log writer started, before the children
    err.append(line)
    p.send_signal(signal.SIGTERM)
    out, rest = p.communicate(timeout=60)
    text = "".join(err) + rest
    assert "Traceback" not in text, text
    assert p.returncode == 143, text
    assert "drivers enabled" not in text  # the signal came before ENABLE
    # the log it opened (if any) is whole and says why it ended
    for f in (tmp_path / "logs").glob("*.mcap"):
        assert _message_count(f) >= 1


# C. the safe-shutdown invariant: failures injected at each stage of a real run

STAGES = ("startup", "enabled", "closing")
KINDS = ("MemoryError", "OverflowError", "RuntimeError", "ring", "SIGTERM", "SIGKILL")
INJECTED = [(s, k) for s in STAGES for k in KINDS]


@pytest.fixture(scope="module")
def injected(tmp_path_factory):
    """Every (stage, kind) run once, three at a time. A run whose injection never fired (a host stall
    long enough to end the run with a fault stop first: the stamp is missing) is run again once."""
    base = tmp_path_factory.mktemp("inject")

    def one(stage: str, kind: str):
        for attempt in range(2):
            # the drivers' watchdog at 100 ms (RT): a host stall is not the failure under test
            # 'enabled': the 200th control step, which a loaded host reaches within 1.5 s even when
            # stale-feedback holds (no control step) take a good part of the cycles
            r = run_injected(stage, kind, base / f"{stage}-{kind}-{attempt}", duration_s=1.5,
                             extra=("--no-log",) if kind != "ring" else (), watchdog_ms=100.0, inject_step=200)
            if r.stop.t_fail_ns is not None:
                return r
        return r

    with ThreadPoolExecutor(3) as pool:
        futs = {sk: pool.submit(one, *sk) for sk in INJECTED}
        return {sk: f.result() for sk, f in futs.items()}


@pytest.mark.realtime
@pytest.mark.parametrize("stage, kind", INJECTED, ids=[f"{s}-{k}" for s, k in INJECTED])
def test_every_injected_failure_ends_with_zero_torque_and_disable(injected, stage, kind):
    r = injected[(stage, kind)]
    s = r.stop
    assert s.t_fail_ns is not None, f"the injection never fired: {r.stderr}"
    assert "Traceback" not in r.stderr, r.stderr
    assert s.torque_frames > 0
    if kind == "SIGKILL":
        assert r.code == -signal.SIGKILL
        # nothing the controller could send after the kill (torque frames stop at or before it) ...
        assert s.last_command_ms is not None and s.last_command_ms <= 0.0, s.row()
        if stage == "closing":  # ... at closing the drives had been stopped already
            assert s.zero_after_ms is not None and s.disable_after_ms is not None, s.row()
            assert s.zero_after_ms <= 0 and s.disable_after_ms <= 0, s.row()
        else:  # ... the drivers' own watchdog stops them
            assert s.watchdog_after_ms is not None and s.watchdog_after_ms > 0, s.row()
        assert "enabled" not in s.drivers_final.split("/"), s.row()
        assert r.shm_left == []
        return
    assert s.zero_after_ms is not None, s.row()  # the commands end with zero torque ...
    assert s.disable_after_ms is not None, s.row()  # ... and DISABLE comes after it
    # the loop stopped at the failure instead of running on to the end (over 1,000 more cycles): few
    # non-zero commands after it. Not zero: a signal lets the cycle in progress send its command (the
    # handler stops the loop at the next cycle)
    assert s.nonzero_after_fail < 50, s.row()
    assert "enabled" not in s.drivers_final.split("/"), s.row()
    assert r.shm_left == []
    err = _lines(r.stderr)
    if kind == "SIGTERM":
        assert r.code == 143, r.stderr
        if stage == "closing":
            assert err[-1] == ("mwov-hil run: SIGTERM during the close phase: the drives were already stopped; "
                               "closed the rest normally"), r.stderr
    elif (stage, kind) == ("closing", "ring"):
        # the ring fails after the loop stopped and its last records were put: nothing is lost, and
        # the log read back from disk holds every record the writer was handed, so it is exit 0
        # (a loaded machine can push the run over the 1 % hold budget, exit 1 with that line: holds are
        # tests/test_bringup.py's subject, not this one's)
        over = any("a run may hold" in ln for ln in err)
        assert r.code == (1 if over else 0), r.stderr
        if not over:
            assert re.match(r"mwov-hil run: log written to \S+\.mcap$", err[-1]), err[-1]
    else:
        assert r.code == 1, r.stderr
        assert err, r.stdout
        if kind == "ring":  # the log says it is incomplete (it was opened), then the error
            assert any("run did not complete" in ln or "incomplete" in ln for ln in err), r.stderr
            assert "the log ring's shared memory is gone (injected)" in err[-1], err[-1]
        else:
            assert err[-1].startswith(f"mwov-hil run: internal error: {kind}: injected at {stage}"), err[-1]


# exhaustion: the hub's error replies to a client that sends garbage and never reads are capped


def test_the_hub_caps_its_error_replies_to_a_client_that_does_not_read():
    from mwov_hil.bus import Hub

    hub = Hub(port=0, max_backlog_bytes=64 << 10)
    hub.start()
    try:
        s = socket.create_connection(("127.0.0.1", hub.port))
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # and it never reads: replies back up
        # the hub must keep reading while it cannot reply: a send that blocks this long means it stopped
        # (socket.timeout names the place, where the suite's 900 s timeout would only say "hung")
        s.settimeout(300)
        line = b"< garbage garbage garbage >\n"
        try:
            for _ in range(10):  # 10 MB of bad messages, each answered with an error reply
                s.sendall(line * ((1 << 20) // len(line)))
        except TimeoutError:  # seen twice in a loaded lane (not alone): say what every thread was doing
            import traceback

            stacks = "\n".join(f"--- thread {tid}:\n" + "".join(traceback.format_stack(f))
                               for tid, f in sys._current_frames().items())
            pytest.fail(f"the hub stopped reading (stats {hub.stats.as_dict()}); threads:\n{stacks}")
        deadline = time.monotonic() + 60
        while hub.stats.bad_messages < 10 * ((1 << 20) // len(line)) and time.monotonic() < deadline:
            time.sleep(0.05)
        buffered = sum(c.transport.get_write_buffer_size() for c in hub._clients)
        st = hub.stats
        s.close()
    finally:
        hub.stop()
    assert st.bad_messages == 10 * ((1 << 20) // len(line))  # every one was answered or counted ...
    assert st.dropped_replies > 0  # ... the replies it could not send were dropped and counted ...
    assert buffered <= (64 << 10) + 4096  # ... and never more than the cap (and one reply) is held
