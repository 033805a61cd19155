"""The mwov-hil CAN protocol in Python: frames, not physics.

Rooms: this package imports only ``firmware_proto`` (the DBC), cantools, numpy and the stdlib; never
``mwov_hil.model``/``control``/``runtime``. Files:

- ``dbc``       DBC path, lazy cached cantools database, ``PROTOCOL_VERSION``, CAN ID constants
- ``crc``       CRC-8 SAE J1850 and the E2E frame CRC (over ID + payload)
- ``layout``    bit layouts compiled from the DBC for the integer fast path
- ``messages``  frozen dataclasses (units in names) and the value tables / bit flags
- ``clamp``     ``ClampStats``: how many values were clamped / NaN-replaced at encode
- ``codec``     ``encode_*`` (clamp, counter, CRC) and unchecked ``decode_*``
- ``e2e``       ``E2EChecker`` (CRC, stale, skipped) and ``RollingCounter``
- ``decoder``   ``FrameDecoder``: checked, never-raising receive path with accounting counters
- ``unwrap``    ``AngleUnwrapper``: 24-bit wrapped encoder angle -> multi-turn angle
- ``busload``   frame bit counts with stuffing and the steady bus load (the prediction)
- ``stuffing``  exact bits of a frame seen; ``measured_load`` the load measured from frames seen
  (the drives that speak other protocols are in mwov_hil.drives)
"""

from .clamp import DEFAULT_CLAMP_STATS, ClampStats
from .codec import (
    decode_message,
    encode_driver_status,
    encode_ground_truth_pose,
    encode_host_command,
    encode_torque_command,
    encode_wheel_feedback,
    feedback_encoder,
    torque_command_encoder,
)
from .crc import crc8_j1850, frame_crc
from .dbc import (
    DBC_PATH,
    DRIVER_STATUS_IDS,
    GROUND_TRUTH_POSE_ID,
    HOST_COMMAND_ID,
    NODE_IDS,
    PROTOCOL_VERSION,
    WHEEL_FEEDBACK_IDS,
    WHEEL_TORQUE_CMD_ID,
    load_database,
)
from .decoder import DecoderCounters, FrameDecoder
from .e2e import E2EChecker, E2EResult, RollingCounter
from .messages import (
    Command,
    DriverFault,
    DriverState,
    DriverStatus,
    FeedbackStatus,
    GroundTruthPose,
    HostCommand,
    Message,
    TorqueCommand,
    WheelFeedback,
    node_mask,
)
from .unwrap import AngleUnwrapper

__all__ = [
    "AngleUnwrapper",
    "ClampStats",
    "Command",
    "DBC_PATH",
    "DEFAULT_CLAMP_STATS",
    "DRIVER_STATUS_IDS",
    "DecoderCounters",
    "DriverFault",
    "DriverState",
    "DriverStatus",
    "E2EChecker",
    "E2EResult",
    "FeedbackStatus",
    "FrameDecoder",
    "GROUND_TRUTH_POSE_ID",
    "GroundTruthPose",
    "HOST_COMMAND_ID",
    "HostCommand",
    "Message",
    "NODE_IDS",
    "PROTOCOL_VERSION",
    "RollingCounter",
    "TorqueCommand",
    "WHEEL_FEEDBACK_IDS",
    "WHEEL_TORQUE_CMD_ID",
    "WheelFeedback",
    "crc8_j1850",
    "decode_message",
    "encode_driver_status",
    "encode_ground_truth_pose",
    "encode_host_command",
    "encode_torque_command",
    "encode_wheel_feedback",
    "feedback_encoder",
    "torque_command_encoder",
    "frame_crc",
    "load_database",
    "node_mask",
]
