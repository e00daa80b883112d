"""The teleoperation wire protocol: Zenoh key expressions (`keys`) and msgpack messages (`messages`).

docs/protocol.md is the language-neutral specification; this package is its Python implementation.
"""

from teleproto.keys import (
    DEFAULT_ROBOT, PER_CLIENT, PREFIX, KeyInfo, Keys, is_valid_name, parse_key, sender, validate_name,
)
from teleproto.messages import (
    ACTIONS,
    CAMERA_MAX_BYTES,
    DRIVERS,
    FRAMES,
    MAX_ACTION_CHUNK,
    MAX_BYTES,
    MAX_POSITION_M,
    MESSAGE_TYPES,
    ROLES,
    SCHEMA_VERSION,
    SOURCES,
    CameraFrameMsg,
    ControlReply,
    ControlRequest,
    HapticCommand,
    Heartbeat,
    MalformedMessage,
    Message,
    NonFiniteValue,
    OperatorHand,
    OutOfRange,
    OversizedMessage,
    PolicyAction,
    ProtocolError,
    RecordReply,
    RecordRequest,
    SceneReply,
    SceneRequest,
    RobotStateMsg,
    SequenceTracker,
    Sequencer,
    ServerStatus,
    TwinSetpoint,
    VersionMismatch,
    WrongType,
    decode_any,
    message_class,
    peek_type,
    peek_version,
)

__all__ = [
    "DEFAULT_ROBOT", "PER_CLIENT", "PREFIX", "KeyInfo", "Keys", "is_valid_name", "parse_key", "sender", "validate_name",
    "ACTIONS", "CAMERA_MAX_BYTES", "DRIVERS", "FRAMES", "MAX_ACTION_CHUNK", "MAX_BYTES", "MAX_POSITION_M", "MESSAGE_TYPES",
    "ROLES", "SCHEMA_VERSION", "SOURCES",
    "ProtocolError", "MalformedMessage", "VersionMismatch", "WrongType", "OversizedMessage", "NonFiniteValue",
    "OutOfRange",
    "Message", "OperatorHand", "Heartbeat", "TwinSetpoint", "RobotStateMsg", "HapticCommand", "CameraFrameMsg",
    "PolicyAction", "ControlRequest", "ControlReply", "RecordRequest", "RecordReply", "SceneRequest", "SceneReply",
    "ServerStatus",
    "decode_any", "message_class", "peek_type", "peek_version", "Sequencer", "SequenceTracker",
]
