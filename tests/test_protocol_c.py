"""Generated C: compiles with -Werror, agrees with the Python vectors, and is not stale."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from firmware_proto import C_DIR, C_TEST_DIR, VECTORS_PATH, generate
from mwov_hil.protocol.decoder import FrameDecoder
from mwov_hil.protocol.dbc import PROTOCOL_VERSION, load_database

CFLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-Wpedantic"]


def _compiler() -> str:
    for cc in ("gcc", "cc", "clang"):
        path = shutil.which(cc)
        if path:
            return path
    pytest.skip("no C compiler (gcc, cc or clang) on PATH: cannot build the firmware_proto C test program")


def _build(tmp: Path, test_dir: Path) -> Path:
    cc = _compiler()
    exe = tmp / "test_vectors"
    cmd = [cc, *CFLAGS, f"-I{C_DIR}", f"-I{test_dir}", str(test_dir / "test_vectors.c"),
           str(C_DIR / "mwov.c"), str(C_DIR / "mwov_e2e.c"), "-lm", "-o", str(exe)]
    res = subprocess.run(cmd, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    return exe


def test_c_codec_matches_python_vectors(tmp_path: Path) -> None:
    res = subprocess.run([str(_build(tmp_path, C_TEST_DIR))], capture_output=True, text=True, timeout=60)
    n = len(json.loads(VECTORS_PATH.read_text())["vectors"])
    assert res.returncode == 0, res.stdout
    assert f"protocol 0x{PROTOCOL_VERSION:04X}, {n} vectors" in res.stdout
    assert res.stdout.strip().endswith(" 0 failures")


def test_c_program_fails_on_a_wrong_vector(tmp_path: Path) -> None:
    """The C test can fail: corrupt one expected byte in a copy of vectors.h."""
    (tmp_path / "t").mkdir()
    shutil.copy(C_TEST_DIR / "test_vectors.c", tmp_path / "t")
    header = (C_TEST_DIR / "vectors.h").read_text()
    marker = "static const struct mwov_test_vector mwov_test_vectors[] = {"
    head, tail = header.split(marker)
    # the first vector's first data byte (HostCommand, all zero -> 0x00u) becomes 0x01u
    first_bytes = tail.index("     {0x00u")
    tail = tail[:first_bytes] + "     {0x01u" + tail[first_bytes + len("     {0x00u"):]
    (tmp_path / "t" / "vectors.h").write_text(head + marker + tail)
    res = subprocess.run([str(_build(tmp_path, tmp_path / "t"))], capture_output=True, text=True, timeout=60)
    assert res.returncode == 1
    assert "FAIL unpack raw: HostCommand vector 0" in res.stdout


def test_generated_files_are_not_stale() -> None:
    """Regenerate C, version header and vectors into a temp dir: must equal the committed bytes."""
    stale = generate.stale_files()
    assert stale == [], f"run python firmware_proto/generate.py; stale: {stale}"


def test_vectors_are_accepted_by_python_and_match_cantools() -> None:
    vectors = json.loads(VECTORS_PATH.read_text())
    assert vectors["protocol_version"] == PROTOCOL_VERSION
    assert len({v["message"] for v in vectors["vectors"]}) == len(load_database().messages)
    for v in vectors["vectors"]:
        data = bytes.fromhex(v["bytes"])
        assert FrameDecoder().decode(v["id"], data) is not None, v
        msg = load_database().get_message_by_name(v["message"])
        assert msg.decode(data, decode_choices=False, scaling=False) == v["raw"]
        assert msg.encode(v["raw"], scaling=False) == data  # cantools agrees on the bit layout
