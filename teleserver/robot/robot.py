"""The assembled robot: xArm7 + Inspire-style right hand, and its 13-joint command vector.

The 13-vector (`JOINT_NAMES`) is what every driver, the twin and the policy exchange: 7 arm joints [rad], then the
hand's 6 actuated DoF [rad] (thumb yaw, thumb pitch, index, middle, ring, pinky). The 6 coupled hand joints are
derived from it with :func:`full_joint_positions`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from teleproto import layout
from teleserver.robot import inspire_hand, xarm7
from teleserver.robot.spec import RobotDescription


def build_robot(joint4: str = "current") -> RobotDescription:
    """The arm + hand description; `joint4` selects the arm generation's joint-4 range (xarm7.JOINT4_LIMITS)."""
    hand_links, hand_joints, hand_sites = inspire_hand.build(parent=xarm7.FLANGE)
    return RobotDescription(
        name="xarm7_inspire",
        root=xarm7.BASE,
        links=xarm7.LINKS + tuple(hand_links),
        joints=xarm7.joints(joint4) + tuple(hand_joints),
        sites=tuple(hand_sites),
    )


ROBOT = build_robot()  # the current arm generation; the packaged URDF is this one
ARM_JOINT_NAMES = xarm7.ARM_JOINT_NAMES
HAND_JOINT_NAMES = inspire_hand.ACTUATED
JOINT_NAMES: tuple[str, ...] = ARM_JOINT_NAMES + HAND_JOINT_NAMES
N_JOINTS = len(JOINT_NAMES)  # 13
assert N_JOINTS == layout.N_JOINTS and len(ARM_JOINT_NAMES) == layout.N_ARM_JOINTS, "the model breaks the wire layout"
FINGERS = inspire_hand.FINGERS
FINGERTIP_SITES = tuple(f"{f}_tip" for f in FINGERS)
FLANGE = xarm7.FLANGE


@dataclass(frozen=True)
class JointLimits:
    """Per-entry limits of the 13-vector: positions [rad], velocities [rad/s], efforts [N m]."""

    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray


def joint_limits() -> JointLimits:
    js = [ROBOT.joint(n) for n in JOINT_NAMES]
    return JointLimits(
        lower=np.array([j.lower for j in js]),
        upper=np.array([j.upper for j in js]),
        velocity=np.array([j.velocity for j in js]),
        effort=np.array([j.effort for j in js]),
    )


def safe_joint_velocity() -> np.ndarray:
    """(13,) the largest speed the twin and the safety filter command [rad/s]: the arm's planner-safe
    xarm7.SAFE_JOINT_VELOCITY, the hand's rated speed x inspire_hand.SAFE_VELOCITY_FRACTION."""
    v = joint_limits().velocity.copy()
    v[: len(ARM_JOINT_NAMES)] = xarm7.SAFE_JOINT_VELOCITY
    v[len(ARM_JOINT_NAMES):] *= inspire_hand.SAFE_VELOCITY_FRACTION
    return v


HOME = np.array(xarm7.HOME_Q + (0.0,) * 6)  # arm at the vendor's home pose, hand open


def full_joint_positions(q: np.ndarray) -> dict[str, float]:
    """All 19 movable joints from the 13-vector, applying the hand's mimic couplings.

    placo loads `<mimic>` joints as independent ones, so callers that drive placo set all of these.
    """
    q = np.asarray(q, dtype=float)
    if q.shape != (N_JOINTS,):
        raise ValueError(f"expected a ({N_JOINTS},) joint vector, got shape {q.shape}")
    out = dict(zip(JOINT_NAMES, (float(v) for v in q)))
    for j in ROBOT.movable_joints:
        if j.mimic is not None:
            out[j.name] = j.mimic.multiplier * out[j.mimic.joint] + j.mimic.offset
    return out
