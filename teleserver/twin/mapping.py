"""Operator mapping: OpenXR poses into the robot base frame, the clutch (relative motion), and glove -> hand DoF.

Frames: OpenXR is right-handed with +X right, +Y up, -Z forward (metres, quaternions x, y, z, w); the robot base
frame has +x forward, +y left, +z up. All poses here are 4x4 homogeneous transforms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from teleserver.robot import inspire_hand

# Change of basis OpenXR -> robot: columns are the robot-frame images of OpenXR's X, Y, Z axes
# (X right -> -y, Y up -> +z, Z backward -> -x).
R_XR_TO_ROBOT = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
R_XR_TO_ROBOT.setflags(write=False)


def quat_xyzw_to_matrix(quaternion_xyzw: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) -> 3x3 rotation matrix. The input is normalised; ValueError if degenerate."""
    q = np.asarray(quaternion_xyzw, dtype=float)
    if q.shape != (4,):
        raise ValueError(f"expected a (4,) quaternion (x, y, z, w), got shape {q.shape}")
    if not np.isfinite(q).all():
        raise ValueError("quaternion contains non-finite values")
    n = math.sqrt(float(q @ q))
    if n < 1e-6:
        raise ValueError("quaternion has (near) zero norm")
    x, y, z, w = (q / n).tolist()
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def openxr_to_robot(position: np.ndarray, quaternion_xyzw: np.ndarray) -> np.ndarray:
    """An OpenXR pose (position (3,) [m], quaternion (x, y, z, w)) as a 4x4 pose in robot axes.

    T_robot = R T_xr R^-1 with R = :data:`R_XR_TO_ROBOT`: the position becomes R p and the rotation R R_xr R^T.
    Only the axes change: the origin stays the XR reference space's origin (the clutch removes it).
    """
    p = np.asarray(position, dtype=float)
    if p.shape != (3,):
        raise ValueError(f"expected a (3,) position, got shape {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError("position contains non-finite values")
    R = R_XR_TO_ROBOT
    T = np.eye(4)
    T[:3, :3] = R @ quat_xyzw_to_matrix(quaternion_xyzw) @ R.T
    T[:3, 3] = R @ p
    return T


def _check_pose(T: np.ndarray, what: str) -> np.ndarray:
    T = np.array(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"{what}: expected a 4x4 pose, got shape {T.shape}")
    if not np.isfinite(T).all():
        raise ValueError(f"{what}: pose contains non-finite values")
    return T


@dataclass(frozen=True)
class ClutchConfig:
    """scale: robot translation per unit of hand translation (> 0, e.g. 0.5 for finer motion).
    rotation: follow the hand's rotation (False keeps the flange orientation of the moment of engagement)."""

    scale: float = 1.0
    rotation: bool = True

    def __post_init__(self) -> None:
        if not (isinstance(self.scale, (int, float)) and math.isfinite(self.scale) and 0 < self.scale <= 10):
            raise ValueError(f"scale must be in (0, 10], got {self.scale!r}")
        if not isinstance(self.rotation, bool):
            raise ValueError(f"rotation must be a bool, got {self.rotation!r}")


class Clutch:
    """Relative (clutched) mapping from the operator's hand pose to a flange target, both in the robot base frame.

    On :meth:`engage` the hand and flange poses become the origins; afterwards
    ``target(hand)`` = flange origin moved by ``scale * (p_hand - p_hand_origin)`` and, with rotation on, turned by
    ``R_hand R_hand_origin^T`` (a rotation expressed in the base frame, applied about the flange origin).
    While disengaged the operator can move freely (re-centre) without moving the robot.
    """

    def __init__(self, config: ClutchConfig | None = None) -> None:
        self.config = config if config is not None else ClutchConfig()
        self._hand_origin: np.ndarray | None = None
        self._robot_origin: np.ndarray | None = None

    @property
    def engaged(self) -> bool:
        return self._hand_origin is not None

    def engage(self, hand_pose: np.ndarray, robot_flange_pose: np.ndarray) -> None:
        """Store the origins: the operator's hand pose and the robot's current flange pose (4x4, base frame)."""
        hand = _check_pose(hand_pose, "hand pose")
        robot = _check_pose(robot_flange_pose, "robot flange pose")
        self._hand_origin, self._robot_origin = hand, robot

    def disengage(self) -> None:
        self._hand_origin = self._robot_origin = None

    def target(self, hand_pose: np.ndarray) -> np.ndarray:
        """The flange target (4x4, base frame) for the current hand pose. RuntimeError when disengaged."""
        if self._hand_origin is None or self._robot_origin is None:
            raise RuntimeError("clutch is not engaged")
        hand = _check_pose(hand_pose, "hand pose")
        h0, r0 = self._hand_origin, self._robot_origin
        T = r0.copy()
        T[:3, 3] = r0[:3, 3] + self.config.scale * (hand[:3, 3] - h0[:3, 3])
        # Skip the product when the hand has not turned: R R^T is I only to rounding, and engaging must give the
        # flange origin bit for bit (no jump, not even a 1e-16 one).
        if self.config.rotation and not np.array_equal(hand[:3, :3], h0[:3, :3]):
            T[:3, :3] = hand[:3, :3] @ h0[:3, :3].T @ r0[:3, :3]
        return T


def fingers_to_hand_q(flexion: np.ndarray, thumb_abduction: float) -> np.ndarray:
    """Glove readings -> the hand's 6 actuated DoF [rad] in JOINT_NAMES order.

    flexion: (5,) normalised flexion in FINGERS order (thumb, index, middle, ring, pinky), 0 extended .. 1 flexed.
    thumb_abduction: 0 (thumb beside the palm) .. 1 (full opposition). Inputs are clipped to [0, 1];
    non-finite values raise ValueError.
    Returns (thumb_yaw, thumb_pitch, index, middle, ring, pinky): each lower + value * (upper - lower) of its range.
    """
    f = np.asarray(flexion, dtype=float)
    if f.shape != (len(inspire_hand.FINGERS),):
        raise ValueError(f"expected ({len(inspire_hand.FINGERS)},) flexion values, got shape {f.shape}")
    a = float(thumb_abduction)
    if not (np.isfinite(f).all() and math.isfinite(a)):
        raise ValueError("glove values contain non-finite values")
    f = np.clip(f, 0.0, 1.0)
    a = min(max(a, 0.0), 1.0)

    def span(r: tuple[float, float], x):
        return r[0] + x * (r[1] - r[0])

    return np.concatenate(
        (
            [span(inspire_hand.THUMB_YAW_RANGE, a), span(inspire_hand.THUMB_PITCH_RANGE, f[0])],
            span(inspire_hand.FINGER_PROXIMAL_RANGE, f[1:]),
        )
    )
