"""Channel schemas of a recording.

Foxglove's well-known schemas where one exists (JSON encoding): `foxglove.CompressedImage` for the cameras,
`foxglove.FrameTransforms` for the robot's link poses (the 3D panel shows the robot with the URDF from
`/robot_description`, a `std_msgs/String`-shaped message), and JSON schemas derived from the wire protocol's
messages for everything else (plots in Foxglove, arrays for training).
"""

from __future__ import annotations

import base64
import json
from typing import Any

import numpy as np

RECORDING_SCHEMA_VERSION = 1

# Foxglove well-known schemas (https://docs.foxglove.dev/docs/visualization/message-schemas), JSON encoding.
_TIME = {
    "type": "object",
    "title": "time",
    "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}},
}
COMPRESSED_IMAGE = {
    "title": "foxglove.CompressedImage",
    "description": "A compressed image",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"},
    },
}
_VECTOR3 = {"type": "object", "title": "foxglove.Vector3",
            "properties": {k: {"type": "number"} for k in "xyz"}}
_QUATERNION = {"type": "object", "title": "foxglove.Quaternion",
               "properties": {k: {"type": "number"} for k in "xyzw"}}
FRAME_TRANSFORM = {
    "title": "foxglove.FrameTransform",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "parent_frame_id": {"type": "string"},
        "child_frame_id": {"type": "string"},
        "translation": _VECTOR3,
        "rotation": _QUATERNION,
    },
}
FRAME_TRANSFORMS = {
    "title": "foxglove.FrameTransforms",
    "type": "object",
    "properties": {"transforms": {"type": "array", "items": FRAME_TRANSFORM}},
}
STRING = {"title": "std_msgs/String", "type": "object", "properties": {"data": {"type": "string"}}}


def foxglove_time(t_ns: int) -> dict[str, int]:
    return {"sec": int(t_ns // 1_000_000_000), "nsec": int(t_ns % 1_000_000_000)}


def compressed_image(t_ns: int, frame_id: str, jpeg: bytes) -> dict[str, Any]:
    return {"timestamp": foxglove_time(t_ns), "frame_id": frame_id, "data": base64.b64encode(jpeg).decode("ascii"),
            "format": "jpeg"}


def frame_transforms(t_ns: int, transforms: list[tuple[str, str, np.ndarray]]) -> dict[str, Any]:
    """(parent, child, 4x4 pose of child in parent) -> a foxglove.FrameTransforms message."""
    from teleserver.robot.transforms import matrix_to_quat

    stamp = foxglove_time(t_ns)
    out = []
    for parent, child, T in transforms:
        w, x, y, z = matrix_to_quat(T[:3, :3])
        p = T[:3, 3]
        out.append({"timestamp": stamp, "parent_frame_id": parent, "child_frame_id": child,
                    "translation": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
                    "rotation": {"x": float(x), "y": float(y), "z": float(z), "w": float(w)}})
    return {"transforms": out}


def infer_schema(title: str, value: Any, description: str = "") -> dict[str, Any]:
    """A JSON schema for a JSON-able value (the first message of a channel): types, nesting, array items."""

    def walk(v: Any) -> dict[str, Any]:
        if isinstance(v, bool):
            return {"type": "boolean"}
        if isinstance(v, int):
            return {"type": "integer"}
        if isinstance(v, float):
            return {"type": "number"}
        if isinstance(v, str):
            return {"type": "string"}
        if v is None:
            return {"type": ["null", "array", "string", "number"]}
        if isinstance(v, list):
            return {"type": "array", "items": walk(v[0]) if v else {}}
        if isinstance(v, dict):
            return {"type": "object", "properties": {k: walk(x) for k, x in v.items()}}
        raise TypeError(f"not JSON-able: {type(v).__name__}")

    schema = walk(value)
    schema["title"] = title
    if description:
        schema["description"] = " ".join(description.split())
    return schema


def to_jsonable(value: Any) -> Any:
    """numpy arrays -> lists, bytes -> base64 strings, recursively (msgpack wire maps become JSON)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (bytes, bytearray, memoryview)):
        return base64.b64encode(bytes(value)).decode("ascii")
    if isinstance(value, dict):
        return {k: to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def dumps(value: Any) -> bytes:
    return json.dumps(value, separators=(",", ":"), allow_nan=False).encode()
