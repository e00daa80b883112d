"""An Inspire RH56-style right hand (6 actuated DoF, 12 joints) from primitive shapes.

Hand frame `hand_base` (on the xArm flange): +z from the wrist toward the finger roots, +y the palm normal (the
side the fingers curl toward), +x across the fingers from thumb/index (-x) to pinky (+x).
Dimensions follow shared/reference/hardware.md: proximal phalanx 32.1 mm, fingertips 45.3 / 48.3 / 45.3 / 37.3 mm
beyond the intermediate joint, thumb tip 25.3 mm beyond its distal joint, finger roots 137 mm from the wrist,
19 mm apart, palm ~80 x 40 x 80 mm, ~0.5 kg in all.
"""

from __future__ import annotations

from teleproto.layout import FINGERS  # noqa: F401  fingertip order used everywhere (forces, sites)
from teleproto.layout import HAND_JOINT_NAMES as ACTUATED  # noqa: F401  the 6 hand entries of the 13-joint vector, our order
from teleserver.robot.spec import Box, Capsule, Cylinder, Joint, Link, Mimic, Site

# The hand's own register order (ANGLE_SET[0..5]): pinky, ring, middle, index, thumb bend, thumb rotation,
# given as indices into ACTUATED.
REGISTER_ORDER = (5, 4, 3, 2, 1, 0)
# Which actuated DoF's motor reading measures each fingertip's force (FINGERS order): the thumb's is its bend.
FORCE_DOF = (1, 2, 3, 4, 5)

FINGER_ROOT_Z = 0.137  # m, wrist to finger roots
FINGER_SPACING = 0.019  # m
FINGER_RADIUS = 0.0085  # m
PROXIMAL_LENGTH = 0.0321  # m
TIP_LENGTH = {"index": 0.0453, "middle": 0.0483, "ring": 0.0453, "pinky": 0.0373}  # m beyond intermediate joint
THUMB_TIP_LENGTH = 0.0253  # m beyond the distal joint
THUMB_RADIUS = 0.0095
FINGER_PROXIMAL_RANGE = (0.0, 1.47)
FINGER_INTERMEDIATE = Mimic("", 1.06399, -0.04545)  # q_int = 1.06399 q_prox - 0.04545
THUMB_YAW_RANGE = (0.0, 1.308)
THUMB_PITCH_RANGE = (0.0, 0.6)
THUMB_INTERMEDIATE_GAIN = 1.334
THUMB_DISTAL_GAIN = 0.667
# Full stroke in ~0.8 s at SPEED_SET 1000 (vendor): the joint speed limits of the simulated servos.
STROKE_TIME = 0.8  # s
# What the twin and the safety filter command at most, as a fraction of that speed: a servo driven at exactly its
# limit overshoots it (measured in simulation: up to 1.15 x on a fast close, 1.3 x when the command reverses), as
# the arm keeps its planner-safe 2.14 of 3.14 rad/s (0.68).
SAFE_VELOCITY_FRACTION = 0.7

_SKIN = (0.25, 0.25, 0.28, 1.0)
_PALM = (0.18, 0.18, 0.2, 1.0)

# The thumb's lateral direction at yaw = 0 is turned this much toward the palm side, so that at full yaw
# the thumb opposes the index and middle fingers.
_THUMB_YAW_OFFSET = 0.437  # rad


def _finger(name: str, x: float, parent: str) -> tuple[list[Link], list[Joint], list[Site]]:
    tip = TIP_LENGTH[name]
    r = FINGER_RADIUS
    lo, hi = FINGER_PROXIMAL_RANGE
    links = [
        Link(f"{name}_proximal_link", (Capsule((0, 0, 0), (0, 0, PROXIMAL_LENGTH), r),), mass=0.012, rgba=_SKIN),
        Link(f"{name}_intermediate_link", (Capsule((0, 0, 0), (0, 0, tip - r), r),), mass=0.012, rgba=_SKIN),
    ]
    prox = Joint(
        f"{name}_proximal_joint",
        parent=parent,
        child=f"{name}_proximal_link",
        xyz=(x, 0.005, FINGER_ROOT_Z),
        axis=(-1, 0, 0),
        lower=lo,
        upper=hi,
        effort=0.6,
        velocity=(hi - lo) / STROKE_TIME,
        damping=0.02,
        armature=0.001,
    )
    inter = Joint(
        f"{name}_intermediate_joint",
        parent=f"{name}_proximal_link",
        child=f"{name}_intermediate_link",
        xyz=(0, 0, PROXIMAL_LENGTH),
        axis=(-1, 0, 0),
        # The reference range (-0.045 .. 1.56), widened to what the coupling reaches (-0.04545 at proximal 0) so the
        # coupling never fights a joint limit.
        lower=min(-0.045, FINGER_INTERMEDIATE.offset),
        upper=max(1.56, FINGER_INTERMEDIATE.multiplier * hi + FINGER_INTERMEDIATE.offset),
        effort=0.6,
        velocity=1.06399 * (hi - lo) / STROKE_TIME,
        mimic=Mimic(f"{name}_proximal_joint", FINGER_INTERMEDIATE.multiplier, FINGER_INTERMEDIATE.offset),
        damping=0.01,
        armature=0.0005,
    )
    site = Site(f"{name}_tip", f"{name}_intermediate_link", (0.0, 0.0, tip - r))
    return links, [prox, inter], [site]


def _thumb(parent: str) -> tuple[list[Link], list[Joint], list[Site]]:
    r = THUMB_RADIUS
    links = [
        Link("thumb_yaw_link", (Capsule((0, 0, 0), (-0.03, 0, 0), 0.011),), mass=0.02, rgba=_SKIN),
        Link("thumb_proximal_link", (Capsule((0, 0, 0), (-0.035, 0, 0), r),), mass=0.015, rgba=_SKIN),
        Link("thumb_intermediate_link", (Capsule((0, 0, 0), (-0.025, 0, 0), r),), mass=0.01, rgba=_SKIN),
        Link("thumb_distal_link", (Capsule((0, 0, 0), (-(THUMB_TIP_LENGTH - r), 0, 0), r),), mass=0.008, rgba=_SKIN),
    ]
    ylo, yhi = THUMB_YAW_RANGE
    plo, phi = THUMB_PITCH_RANGE
    common = dict(effort=0.9, damping=0.02, armature=0.001)
    joints = [
        # Yaw (rotation, opposition): swings the thumb from beside the palm to in front of it.
        Joint("thumb_yaw_joint", parent, "thumb_yaw_link", xyz=(-0.03, 0.012, 0.06), rpy=(0, 0, -_THUMB_YAW_OFFSET),
              axis=(0, 0, -1), lower=ylo, upper=yhi, velocity=(yhi - ylo) / STROKE_TIME, **common),
        # Pitch (bend): curls the thumb toward the fingers; the two distal joints follow it.
        Joint("thumb_pitch_joint", "thumb_yaw_link", "thumb_proximal_link", xyz=(-0.03, 0, 0), axis=(0, 1, 0),
              lower=plo, upper=phi, velocity=(phi - plo) / STROKE_TIME, **common),
        Joint("thumb_intermediate_joint", "thumb_proximal_link", "thumb_intermediate_link", xyz=(-0.035, 0, 0),
              axis=(0, 1, 0), lower=0.0, upper=max(0.8, THUMB_INTERMEDIATE_GAIN * phi), effort=0.9,
              velocity=THUMB_INTERMEDIATE_GAIN * phi / STROKE_TIME,
              mimic=Mimic("thumb_pitch_joint", THUMB_INTERMEDIATE_GAIN), damping=0.01, armature=0.0005),
        Joint("thumb_distal_joint", "thumb_intermediate_link", "thumb_distal_link", xyz=(-0.025, 0, 0),
              axis=(0, 1, 0), lower=0.0, upper=max(0.4, THUMB_DISTAL_GAIN * phi), effort=0.9,
              velocity=THUMB_DISTAL_GAIN * phi / STROKE_TIME,
              mimic=Mimic("thumb_pitch_joint", THUMB_DISTAL_GAIN), damping=0.01, armature=0.0005),
    ]
    sites = [Site("thumb_tip", "thumb_distal_link", (-(THUMB_TIP_LENGTH - r), 0.0, 0.0))]
    return links, joints, sites


def build(parent: str, mount_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> tuple[
    list[Link], list[Joint], list[Site]
]:
    """The hand's links, joints and fingertip sites, mounted on `parent` by a fixed joint `hand_mount`."""
    base = Link(
        "hand_base",
        (
            Cylinder(0.035, 0.05, pos=(0, 0, 0.025)),  # wrist adaptor
            Box((0.043, 0.02, 0.0435), pos=(0, 0, FINGER_ROOT_Z - 0.0435)),  # palm
        ),
        mass=0.35,
        rgba=_PALM,
    )
    links, joints, sites = [base], [Joint("hand_mount", parent, "hand_base", xyz=mount_xyz, type="fixed")], []
    for part in (_thumb("hand_base"),) + tuple(
        _finger(n, (i - 1.5) * FINGER_SPACING, "hand_base") for i, n in enumerate(("index", "middle", "ring", "pinky"))
    ):
        links += part[0]
        joints += part[1]
        sites += part[2]
    return links, joints, sites
