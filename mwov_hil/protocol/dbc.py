"""The protocol database: where the DBC is, its version, and the CAN IDs it defines.

The DBC (``firmware_proto/mwov.dbc``) is the single source of truth. It is parsed by cantools once,
lazily, on first use: importing :mod:`mwov_hil.protocol` stays cheap, and the fast codec derives its
bit layouts from the parsed database (see :mod:`mwov_hil.protocol.layout`), so it cannot drift from
the DBC. The ID constants below are duplicated for readability; ``tests/test_protocol_dbc.py``
checks them against the DBC.
"""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path

import cantools
from cantools.database.can import Database

from firmware_proto import DBC_PATH

__all__ = [
    "DBC_PATH",
    "PROTOCOL_VERSION",
    "protocol_version_of",
    "load_database",
    "NODE_IDS",
    "HOST_COMMAND_ID",
    "WHEEL_TORQUE_CMD_ID",
    "WHEEL_FEEDBACK_IDS",
    "GROUND_TRUTH_POSE_ID",
    "DRIVER_STATUS_IDS",
    "feedback_id",
    "status_id",
    "CAN_BITRATE",
]

#: Nominal bit rate of the bus, bit/s (DBC attribute ``Baudrate``).
CAN_BITRATE: int = 1_000_000

#: Driver node IDs; node i drives wheel i of eq (1) of the paper.
NODE_IDS: tuple[int, int, int, int] = (1, 2, 3, 4)

#: Host -> drivers command (enable / disable / e-stop / clear faults); lowest ID = highest priority.
HOST_COMMAND_ID: int = 0x010
#: Host -> drivers, the four wheel torques in one frame, at the control rate.
WHEEL_TORQUE_CMD_ID: int = 0x100
#: Driver i -> host wheel angle and velocity, at the control rate: 0x200 + node.
WHEEL_FEEDBACK_IDS: tuple[int, int, int, int] = (0x201, 0x202, 0x203, 0x204)
#: Emulator -> host true pose (analysis only).
GROUND_TRUTH_POSE_ID: int = 0x300
#: Driver i -> host 10 Hz heartbeat: 0x700 + node.
DRIVER_STATUS_IDS: tuple[int, int, int, int] = (0x701, 0x702, 0x703, 0x704)


def feedback_id(node: int) -> int:
    """CAN ID of ``WheelFeedback<node>`` (node 1..4)."""
    if node not in NODE_IDS:
        raise ValueError(f"node must be one of {NODE_IDS}, got {node!r}")
    return 0x200 + node


def status_id(node: int) -> int:
    """CAN ID of ``DriverStatus<node>`` (node 1..4)."""
    if node not in NODE_IDS:
        raise ValueError(f"node must be one of {NODE_IDS}, got {node!r}")
    return 0x700 + node


def protocol_version_of(dbc_bytes: bytes) -> int:
    """Protocol version of a DBC: the first two bytes of SHA-256(file bytes), big-endian, as uint16.

    Any byte change of the DBC (even a comment) changes the version; drivers report theirs in
    ``DriverStatus.ProtocolVersion`` so a host can refuse to run against mismatched firmware.
    """
    digest = hashlib.sha256(dbc_bytes).digest()
    return int.from_bytes(digest[:2], "big")


def _read_version(path: Path) -> int:
    return protocol_version_of(path.read_bytes())


#: Version of the DBC this package was built against (see :func:`protocol_version_of`).
PROTOCOL_VERSION: int = _read_version(DBC_PATH)


@functools.cache
def load_database() -> Database:
    """Parse the DBC with cantools (strict), once; later calls return the same object."""
    db = cantools.database.load_file(str(DBC_PATH), database_format="dbc", strict=True)
    assert isinstance(db, Database)
    return db
