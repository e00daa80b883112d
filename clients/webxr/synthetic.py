"""Synthetic XRHand joints from a small kinematic hand model: for tests, the benchmark and the page's demo.

The model: per finger a fixed metacarpal bone (wrist frame) then proximal, intermediate and distal phalanges that
bend toward the palm about their joint's X axis by the given MCP, PIP and DIP angles [rad]; the thumb's metacarpal
leaves the wrist turned by `thumb_yaw` (toward the thumb side: abduction), `thumb_roll` about its own axis (so it
bends across the palm) and `thumb_cmc` toward the palm, then bends by `thumb_mcp` and `thumb_ip`. Proportions of
an adult hand (index finger ~84 mm from knuckle to tip). Joint frames follow the WebXR convention: -Z along the bone
toward the tip, +Y out of the back of the hand; the wrist frame of a right hand has +X toward the little finger.
A left hand is the mirror image (x -> -x in the wrist frame).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from teleserver.robot.transforms import axis_angle_matrix, matrix_to_quat
from teleserver.twin.mapping import quat_xyzw_to_matrix

# (metacarpal base, knuckle) in the right wrist frame [m]; (proximal, intermediate, distal) lengths [m].
_FINGERS = (
    (np.array([-0.012, 0.0, -0.020]), np.array([-0.024, 0.0, -0.090]), (0.040, 0.024, 0.020)),  # index
    (np.array([-0.002, 0.0, -0.020]), np.array([-0.004, 0.0, -0.092]), (0.045, 0.028, 0.022)),  # middle
    (np.array([0.008, 0.0, -0.020]), np.array([0.014, 0.0, -0.086]), (0.042, 0.027, 0.021)),  # ring
    (np.array([0.016, 0.0, -0.018]), np.array([0.030, 0.0, -0.076]), (0.034, 0.020, 0.019)),  # pinky
)
_THUMB_BASE = np.array([-0.022, -0.012, -0.028])
_THUMB_LENGTHS = (0.045, 0.032, 0.028)  # metacarpal, proximal, distal [m]
_X, _Y, _Z = np.eye(3)


@dataclass(frozen=True)
class HandShape:
    """Joint angles [rad]. fingers: (4, 3) MCP, PIP, DIP bends of index..pinky (positive toward the palm)."""

    fingers: np.ndarray = field(default_factory=lambda: np.full((4, 3), 0.05))
    thumb_yaw: float = 0.9
    thumb_roll: float = 1.0
    thumb_cmc: float = 0.2
    thumb_mcp: float = 0.05
    thumb_ip: float = 0.05


def open_hand() -> HandShape:
    """A relaxed flat hand: a few degrees at every joint."""
    return HandShape()


def fist() -> HandShape:
    return HandShape(fingers=np.tile([1.45, 1.6, 0.9], (4, 1)), thumb_yaw=0.9, thumb_cmc=0.5, thumb_mcp=0.8,
                     thumb_ip=0.9)


def pinch() -> HandShape:
    """Thumb tip on the index fingertip (~6 mm apart), the other fingers straight."""
    fingers = np.full((4, 3), 0.05)
    fingers[0] = (0.7, 0.8, 0.45)
    return HandShape(fingers=fingers, thumb_yaw=1.8, thumb_roll=1.0, thumb_cmc=1.3, thumb_mcp=0.5, thumb_ip=0.4)


def blend(a: HandShape, b: HandShape, u: float) -> HandShape:
    """Joint angles interpolated linearly: u = 0 gives a, 1 gives b."""
    mix = lambda x, y: (1 - u) * x + u * y  # noqa: E731
    return HandShape(fingers=mix(a.fingers, b.fingers), thumb_yaw=mix(a.thumb_yaw, b.thumb_yaw),
                     thumb_roll=mix(a.thumb_roll, b.thumb_roll), thumb_cmc=mix(a.thumb_cmc, b.thumb_cmc),
                     thumb_mcp=mix(a.thumb_mcp, b.thumb_mcp), thumb_ip=mix(a.thumb_ip, b.thumb_ip))


def _look(forward: np.ndarray, up: np.ndarray = _Y) -> np.ndarray:
    """A joint frame whose -Z is `forward` and whose +Y is as close to `up` as it can be."""
    z = -forward / np.linalg.norm(forward)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    return np.column_stack((x, np.cross(z, x), z))


def _chain(base: np.ndarray, R: np.ndarray, lengths: tuple[float, ...], bends: tuple[float, ...],
           first_bone: np.ndarray | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """(position, rotation) of every joint along a digit, wrist frame. Bones run along each joint's -Z; bend i
    turns the frame toward the palm (-Y) about its X axis before bone i + 1."""
    out = [(base, R)]
    p = base
    if first_bone is not None:  # the fixed metacarpal bone
        p = p + first_bone
        out.append((p, R))
    for i, length in enumerate(lengths):
        if i > 0 or first_bone is not None:
            R = R @ axis_angle_matrix(_X, -bends[i - (0 if first_bone is not None else 1)])
        p = p + R @ np.array([0.0, 0.0, -length])
        out.append((p, R))
    return out


def local_joints(shape: HandShape) -> tuple[np.ndarray, np.ndarray]:
    """(25, 3) positions [m] and (25, 3, 3) rotations of a right hand's joints in its wrist frame."""
    joints: list[tuple[np.ndarray, np.ndarray]] = [(np.zeros(3), np.eye(3))]
    R_thumb = (axis_angle_matrix(_Y, shape.thumb_yaw) @ axis_angle_matrix(_Z, shape.thumb_roll)
               @ axis_angle_matrix(_X, -shape.thumb_cmc))
    joints += _chain(_THUMB_BASE, R_thumb, _THUMB_LENGTHS, (shape.thumb_mcp, shape.thumb_ip))
    for (base, knuckle, lengths), bends in zip(_FINGERS, np.asarray(shape.fingers, dtype=float)):
        R = _look(knuckle - base)
        joints += _chain(base, R, lengths, tuple(bends), first_bone=knuckle - base)
    pos = np.array([p for p, _ in joints])
    rot = np.array([R for _, R in joints])
    assert pos.shape == (25, 3)
    return pos, rot


def _xyzw(R: np.ndarray) -> np.ndarray:
    w, x, y, z = matrix_to_quat(R)
    return np.array([x, y, z, w])


def hand_joints(shape: HandShape, wrist_position, wrist_quaternion_xyzw=(0.0, 0.0, 0.0, 1.0),
                left: bool = False) -> np.ndarray:
    """(25, 7) joint poses in the reference space: position x, y, z [m] then quaternion x, y, z, w, in
    JOINT_NAMES order, for a wrist at `wrist_position` [m] turned by `wrist_quaternion_xyzw`."""
    pos, rot = local_joints(shape)
    if left:
        M = np.diag([-1.0, 1.0, 1.0])
        pos = pos @ M
        rot = np.einsum("ij,njk,kl->nil", M, rot, M)
    Rw = quat_xyzw_to_matrix(np.asarray(wrist_quaternion_xyzw, dtype=float))
    pw = np.asarray(wrist_position, dtype=float)
    out = np.zeros((25, 7))
    out[:, :3] = pw + pos @ Rw.T
    for i in range(25):
        out[i, 3:] = _xyzw(Rw @ rot[i])
    return out


def shape_with(shape: HandShape, **changes) -> HandShape:
    return replace(shape, **changes)
