"""What the test suite's files cost, this checkout against another one, side by side.

    .venv/bin/python bench/bench_tests.py --other ../old tests/test_adversarial.py tests/test_bad_input.py
    .venv/bin/python bench/bench_tests.py --other ../old --lane        # the whole fast lane (README command)
    .venv/bin/python bench/bench_tests.py --other ../old --fresh-clone # README's whole command, as on a new machine

Each file runs as `python -m pytest -q -p no:cacheprovider -n 0 FILE` (one process: its CPU is not shared
with another worker), once in each checkout with that checkout's own .venv, the two alternating, and the
table gives wall and CPU (user + sys of the pytest process and every process it started) per file, and
their ratio. `--lane` runs the README's command (`python -m pytest -q`, xdist as tests/conftest.py sets it)
in each checkout instead, with a JUnit XML, and prints its wall and CPU and the seconds of tests per xdist
group (the largest group bounds the lane's wall). `--fresh-clone` clones each checkout into a temporary
directory and runs the README's whole test command there (venv, install and fast lane, read from that clone's
README.md) with an empty numba kernel cache (MWOV_HIL_KERNEL_DIR), as on a new machine. The load average is
printed before and after: on a shared machine read the ratios, not the seconds.
"""

from __future__ import annotations

import argparse
import collections
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent


def _load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def _timed(cmd: list[str], cwd: Path) -> tuple[float, float, int, str]:
    """(wall s, CPU s of the process tree, exit code, last output line)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, stdin=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    lines = [x for x in p.stdout.splitlines() if x.strip()]
    tail = next((x for x in reversed(lines) if re.search(r"\d+ (passed|failed|error|skipped|deselected)", x)), "")
    compiles = next((x for x in lines if x.startswith("numba compiles during the tests:")), "")
    return wall, cpu, p.returncode, tail.strip("= ") + (f"; {compiles}" if compiles else "")


def _python(tree: Path) -> str:
    py = tree / ".venv" / "bin" / "python"
    if not py.exists():
        sys.exit(f"bench_tests: error: no venv at {py}")
    return str(py)


def files_table(trees: dict[str, Path], files: list[str]) -> None:
    print(f"load before: {_load()}")
    rows = []
    for f in files:
        got = {}
        for name, tree in trees.items():
            if not (tree / f).exists():
                got[name] = None
                continue
            got[name] = _timed([_python(tree), "-m", "pytest", "-q", "-p", "no:cacheprovider", "-n", "0", f], tree)
        rows.append((f, got))
        cells = []
        for name in trees:
            g = got[name]
            cells.append(f"{name}: absent" if g is None else f"{name}: {g[0]:6.1f} s wall {g[1]:6.1f} s CPU ({g[3]})")
        print(f"  {f}: " + " | ".join(cells), flush=True)
    print(f"load after: {_load()}")
    names = list(trees)
    print(f"\n{'file':42s} " + " ".join(f"{n + ' CPU s':>12s}" for n in names) + f" {'other/this':>10s}"
          + " ".join(f"{n + ' wall s':>13s}" for n in names))
    tot = collections.Counter()
    for f, got in rows:
        cpu = [got[n][1] if got[n] else float("nan") for n in names]
        wall = [got[n][0] if got[n] else float("nan") for n in names]
        for n, c in zip(names, cpu):
            tot[n] += c if c == c else 0.0
        ratio = cpu[0] / cpu[1] if len(cpu) == 2 and cpu[1] > 0 else float("nan")
        print(f"{Path(f).name:42s} " + " ".join(f"{c:12.1f}" for c in cpu) + f" {ratio:10.2f}"
              + " ".join(f"{w:13.1f}" for w in wall))
    print(f"{'all':42s} " + " ".join(f"{tot[n]:12.1f}" for n in names))


def _groups(xml: Path) -> tuple[collections.Counter, float]:
    per_file: collections.Counter = collections.Counter()
    total = 0.0
    for tc in ET.parse(xml).iter("testcase"):
        t = float(tc.get("time") or 0)
        per_file[(tc.get("classname") or "?").split(".")[1] + ".py"] += t
        total += t
    return per_file, total


def lane_table(trees: dict[str, Path], keep: Path | None = None) -> None:
    print(f"load before: {_load()}")
    res = {}
    for name, tree in trees.items():
        with tempfile.TemporaryDirectory(prefix="bench-lane-") as d:
            xml = (keep or Path(d)) / f"lane-{name}.xml"
            wall, cpu, code, tail = _timed([_python(tree), "-m", "pytest", "-q", "-p", "no:cacheprovider",
                                            f"--junitxml={xml}"], tree)
            per_file, total = _groups(xml) if xml.exists() else (collections.Counter(), 0.0)
        res[name] = (wall, cpu, code, tail, per_file, total)
        print(f"  {name}: {wall:.1f} s wall, {cpu:.1f} s CPU, exit {code}: {tail}; load {_load()}", flush=True)
    print(f"load after: {_load()}")
    names = list(trees)
    print(f"\n{'':30s} " + " ".join(f"{n:>14s}" for n in names))
    print(f"{'lane wall s':30s} " + " ".join(f"{res[n][0]:14.1f}" for n in names))
    print(f"{'lane CPU s':30s} " + " ".join(f"{res[n][1]:14.1f}" for n in names))
    print(f"{'sum of test times s':30s} " + " ".join(f"{res[n][5]:14.1f}" for n in names))
    top = collections.Counter()
    for n in names:
        top.update(res[n][4])
    print("\nseconds of tests per file (largest 25 of either):")
    for f, _ in top.most_common(25):
        print(f"  {f:40s} " + " ".join(f"{res[n][4].get(f, 0.0):14.1f}" for n in names))


def _readme_command(tree: Path) -> str:
    """The test command of README.md ("The two commands"): the line after `# the tests`."""
    lines = (tree / "README.md").read_text().splitlines()
    for i, line in enumerate(lines[:-1]):
        if line.strip() == "# the tests":
            return lines[i + 1].strip()
    sys.exit(f"bench_tests: error: no '# the tests' command in {tree / 'README.md'}")


def fresh_clone_table(trees: dict[str, Path], repeat: int = 1) -> None:
    print(f"load before: {_load()}")
    res: dict[str, list[tuple[float, float, float, int, str]]] = {n: [] for n in trees}
    for r in range(repeat):
        for name, tree in trees.items():
            with tempfile.TemporaryDirectory(prefix="bench-clone-") as d, \
                    tempfile.TemporaryDirectory(prefix="bench-kernels-") as kernels:
                clone = Path(d) / "clone"
                subprocess.run(["git", "clone", "-q", str(tree), str(clone)], check=True)
                cmd = _readme_command(clone)
                env = {**os.environ, "MWOV_HIL_KERNEL_DIR": kernels}
                env.pop("VIRTUAL_ENV", None)
                before = resource.getrusage(resource.RUSAGE_CHILDREN)
                t0 = time.perf_counter()
                p = subprocess.run(["bash", "-c", cmd], cwd=clone, capture_output=True, text=True, env=env,
                                   stdin=subprocess.DEVNULL)
                wall = time.perf_counter() - t0
                after = resource.getrusage(resource.RUSAGE_CHILDREN)
                cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
            lines = [x for x in p.stdout.splitlines() if x.strip()]
            tail = next((x for x in reversed(lines) if re.search(r"\d+ (passed|failed|error)", x)), "").strip("= ")
            m = re.search(r" in ([0-9.]+)s", tail)
            pytest_s = float(m.group(1)) if m else float("nan")
            compiles = next((x for x in lines if x.startswith("numba compiles during the tests:")), "")
            res[name].append((wall, pytest_s, cpu, p.returncode, f"{tail}; {compiles}"))
            print(f"  {name} #{r + 1} ({cmd}): {wall:.1f} s whole, {pytest_s:.1f} s pytest, {cpu:.1f} s CPU, "
                  f"exit {p.returncode}: {tail}; {compiles}; load {_load()}", flush=True)
    print(f"load after: {_load()}")
    names = list(trees)
    print(f"\n{'(median of ' + str(repeat) + ')':30s} " + " ".join(f"{n:>14s}" for n in names))
    for label, i in (("whole command s", 0), ("of it pytest s", 1), ("CPU (user + sys) s", 2)):
        med = [sorted(x[i] for x in res[n])[len(res[n]) // 2] for n in names]
        print(f"{label:30s} " + " ".join(f"{v:14.1f}" for v in med))
    print(f"{'install (whole - pytest) s':30s} " + " ".join(
        f"{sorted(x[0] - x[1] for x in res[n])[len(res[n]) // 2]:14.1f}" for n in names))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--other", type=Path, required=True, help="another checkout with its own .venv (e.g. main)")
    ap.add_argument("--lane", action="store_true", help="the whole fast lane in each, not single files")
    ap.add_argument("--fresh-clone", action="store_true",
                    help="README's whole test command in a fresh clone of each, empty kernel cache (a new machine)")
    ap.add_argument("--repeat", type=int, default=1, help="with --fresh-clone: runs of each, alternating")
    ap.add_argument("--keep-xml", type=Path, metavar="DIR", help="with --lane: keep each lane's JUnit XML in DIR")
    ap.add_argument("files", nargs="*", help="test files, relative to the checkouts")
    a = ap.parse_args(argv)
    trees = {"other": a.other.resolve(), "this": HERE}
    if a.fresh_clone:
        fresh_clone_table(trees, a.repeat)
    elif a.lane:
        lane_table(trees, a.keep_xml.resolve() if a.keep_xml else None)
    elif a.files:
        files_table(trees, a.files)
    else:
        ap.error("give test files or --lane")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("RERUN_ANALYTICS", "0")
    sys.exit(main())
