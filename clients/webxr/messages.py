"""The page <-> shim protocol on the WebSocket (`/ws`): JSON text messages with a version, plus binary messages.

Page -> shim (text, JSON objects, at most MAX_MESSAGE_BYTES):
    {"v": 1, "type": "hello", "agent": "...", "xr": "immersive-vr" | "sim" | "none"}
    {"v": 1, "type": "frame", "seq": 12, "t_ms": 1.7e12,        one per XR frame; t_ms: the frame's time on the
     "right": INPUT | null, "left": INPUT | null}              page's clock (Unix ms, performance.timeOrigin based)
    {"v": 1, "type": "pong", "id": 3, "t_ms": 1.7e12}           answer to a ping: the page's clock when it answered
  INPUT, in the session's reference space ("local-floor": +X right, +Y up, -Z forward, metres; quaternion x, y, z, w):
    {"kind": "hand", "joints": [25 x (x, y, z, qx, qy, qz, qw)], flattened to 175 numbers, XRHand joint order}
    {"kind": "controller", "pose": [x, y, z, qx, qy, qz, qw] (grip space), "trigger": 0..1, "grip": 0..1}
Shim -> page:
    {"v": 1, "type": "ping", "id": 3}                           clock offset and round trip (1 Hz)
    {"v": 1, "type": "status", "engaged": bool, "mode": "hands" | "controller" | "none", "control": "...",
     "reason": "...", "rtt_ms": float, "haptic_latency_ms": float, "pinch": 0..1}
    {"v": 1, "type": "haptics", "forces": [5] N, "duty": [5] 0..1}     FINGERS order (thumb..pinky)
    binary: one JPEG image, the newest frame of the robot's camera (latest value, ~12 Hz)
A message that fails these checks is counted by kind and dropped; the connection stays up.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np

from clients.webxr.joints import N_JOINTS

VERSION = 1
MAX_MESSAGE_BYTES = 16_384  # a frame with two hands is ~4 KB
MAX_POSITION_M = 10.0


class PageMessageError(ValueError):
    """A malformed page message; `kind` names the check that failed (used as a counter name)."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(detail)
        self.kind = kind


@dataclass(frozen=True)
class XRInput:
    """One tracked input: a hand (joints (25, 7)) or a controller (pose (7,), trigger, grip)."""

    kind: str  # "hand" | "controller"
    joints: np.ndarray | None = None  # (25, 7): x, y, z [m], qx, qy, qz, qw
    pose: np.ndarray | None = None  # (7,): x, y, z [m], qx, qy, qz, qw
    trigger: float = 0.0
    grip: float = 0.0

    @property
    def wrist(self) -> np.ndarray:
        """(7,) the wrist joint's pose for a hand, the grip pose for a controller."""
        return self.joints[0] if self.joints is not None else self.pose  # type: ignore[index, return-value]


@dataclass(frozen=True)
class XRFrame:
    seq: int
    t_ms: float
    right: XRInput | None
    left: XRInput | None


def _number(x: object) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _unit(obj: dict, key: str) -> float:
    v = obj.get(key, 0.0)
    if not _number(v) or not -1e-6 <= v <= 1 + 1e-6:
        raise PageMessageError("OutOfRange", f"{key!r} must be a number in [0, 1]")
    return float(min(max(v, 0.0), 1.0))


def _poses(values: object, n: int, what: str) -> np.ndarray:
    if not isinstance(values, list) or len(values) != 7 * n:
        raise PageMessageError("BadShape", f"{what} must be a list of {7 * n} numbers")
    if not all(_number(x) for x in values):
        raise PageMessageError("NonFinite", f"{what} must hold finite numbers only")
    a = np.array(values, dtype=float).reshape(n, 7)
    if np.abs(a[:, :3]).max() > MAX_POSITION_M:
        raise PageMessageError("OutOfRange", f"{what}: a position is further than {MAX_POSITION_M} m")
    norms = np.linalg.norm(a[:, 3:], axis=1)
    if not ((norms >= 0.5) & (norms <= 2.0)).all():  # as the wire protocol: [0.5, 2], then normalised
        raise PageMessageError("OutOfRange", f"{what}: a quaternion is far from unit norm")
    a[:, 3:] /= norms[:, None]
    return a


def _input(obj: object, side: str) -> XRInput | None:
    if obj is None:
        return None
    if not isinstance(obj, dict):
        raise PageMessageError("BadShape", f"{side!r} must be an object or null")
    kind = obj.get("kind")
    if kind == "hand":
        return XRInput("hand", joints=_poses(obj.get("joints"), N_JOINTS, f"{side}.joints"))
    if kind == "controller":
        return XRInput("controller", pose=_poses(obj.get("pose"), 1, f"{side}.pose")[0],
                       trigger=_unit(obj, "trigger"), grip=_unit(obj, "grip"))
    raise PageMessageError("BadKind", f"{side}.kind must be 'hand' or 'controller', got {kind!r}")


def parse(data: str | bytes) -> dict | XRFrame:
    """Decode one page message: an XRFrame for "frame", else the checked JSON object ("hello", "pong")."""
    if isinstance(data, bytes):
        raise PageMessageError("Binary", "the page sends text messages only")
    if len(data) > MAX_MESSAGE_BYTES:
        raise PageMessageError("Oversized", f"message of {len(data)} characters exceeds {MAX_MESSAGE_BYTES}")
    try:
        obj = json.loads(data)
    except json.JSONDecodeError as e:
        raise PageMessageError("NotJson", f"not JSON: {e}") from None
    if not isinstance(obj, dict):
        raise PageMessageError("BadShape", "a message must be a JSON object")
    if obj.get("v") != VERSION:
        raise PageMessageError("Version", f"protocol version {obj.get('v')!r}, this shim speaks {VERSION}")
    kind = obj.get("type")
    if kind == "frame":
        seq, t_ms = obj.get("seq"), obj.get("t_ms")
        if not (isinstance(seq, int) and not isinstance(seq, bool) and seq >= 0):
            raise PageMessageError("BadShape", "'seq' must be an integer >= 0")
        if not (_number(t_ms) and t_ms > 0):
            raise PageMessageError("BadShape", "'t_ms' must be a positive number (Unix ms)")
        return XRFrame(seq, float(t_ms), _input(obj.get("right"), "right"), _input(obj.get("left"), "left"))
    if kind == "pong":
        if not (isinstance(obj.get("id"), int) and _number(obj.get("t_ms"))):
            raise PageMessageError("BadShape", "a pong needs an integer 'id' and a number 't_ms'")
        return obj
    if kind == "hello":
        return obj
    raise PageMessageError("BadType", f"unknown message type {kind!r}; valid: frame, pong, hello")


def dumps(obj: dict) -> str:
    """A shim -> page message (adds the version)."""
    return json.dumps({"v": VERSION, **obj}, separators=(",", ":"))
