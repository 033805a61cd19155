"""The mwov-hil CAN protocol as files: the DBC (single source of truth), generated C, test vectors.

This package holds data only and imports nothing from ``mwov_hil``; ``mwov_hil.protocol`` reads the
DBC through :data:`DBC_PATH`. ``generate.py`` beside this file is a build tool (it uses the Python
codec to write the test vectors) and is never imported by the package itself.
"""

from pathlib import Path

#: Directory of this package.
PROTO_DIR: Path = Path(__file__).resolve().parent
#: The DBC file every codec (Python and generated C) is derived from.
DBC_PATH: Path = PROTO_DIR / "mwov.dbc"
#: Generated (and hand-written E2E) C sources for motor-driver firmware.
C_DIR: Path = PROTO_DIR / "c"
#: Test vectors produced by the Python codec, consumed by the C test program.
VECTORS_PATH: Path = PROTO_DIR / "vectors.json"
#: C test program and its generated vector header.
C_TEST_DIR: Path = PROTO_DIR / "test"
#: Database name given to ``cantools generate_c_source`` (prefix of every C symbol).
DATABASE_NAME: str = "mwov"

__all__ = ["PROTO_DIR", "DBC_PATH", "C_DIR", "VECTORS_PATH", "C_TEST_DIR", "DATABASE_NAME"]
