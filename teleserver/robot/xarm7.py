"""UFACTORY xArm7 from its published kinematics (shared/reference/hardware.md), primitive geometry only.

Joint origins, axes (+z), limits, efforts, velocities and link masses are the vendor's; the shapes are capsules and
cylinders sized like the real links (~90 mm tubes). The flange frame `link_eef` sits at the link7 origin.
"""

from __future__ import annotations

import math

from teleserver.robot.spec import Capsule, Cylinder, Joint, Link

PI = math.pi
HALF_PI = 1.5708  # as published
TWO_PI = 2.0 * math.pi

# Planner-safe joint speed and acceleration (vendor): use these in safety filters, not the hardware maxima.
SAFE_JOINT_VELOCITY = 2.14  # rad/s
SAFE_JOINT_ACCELERATION = 10.0  # rad/s^2

HOME_Q = (0.0, -0.247, 0.0, 0.909, 0.0, 1.15644, 0.0)

# Official modified DH parameters (Craig convention): per joint i, T = Rx(alpha_i) Tx(a_i) Rz(q_i) Tz(d_i).
DH_D = (0.267, 0.0, 0.293, 0.0, 0.3425, 0.0, 0.097)
DH_A = (0.0, 0.0, 0.0, 0.0525, 0.0775, 0.0, 0.076)
DH_ALPHA = (0.0, -PI / 2, PI / 2, PI / 2, PI / 2, PI / 2, -PI / 2)

_WHITE = (0.92, 0.92, 0.92, 1.0)
_GREY = (0.55, 0.55, 0.58, 1.0)

# (xyz, rpy, lower, upper, effort, velocity) per joint, from the vendor's description.
_JOINTS = (
    ((0, 0, 0.267), (0, 0, 0), -TWO_PI, TWO_PI, 50.0, 3.14),
    ((0, 0, 0), (-HALF_PI, 0, 0), -2.059, 2.0944, 50.0, 3.14),
    ((0, -0.293, 0), (HALF_PI, 0, 0), -TWO_PI, TWO_PI, 30.0, 3.14),
    ((0.0525, 0, 0), (HALF_PI, 0, 0), None, None, 30.0, 3.14),  # limits: JOINT4_LIMITS[variant]
    ((0.0775, -0.3425, 0), (HALF_PI, 0, 0), -TWO_PI, TWO_PI, 30.0, 3.14),
    ((0, 0, 0), (HALF_PI, 0, 0), -1.69297, PI, 20.0, 3.14),
    ((0.076, 0.097, 0), (-HALF_PI, 0, 0), -TWO_PI, TWO_PI, 20.0, 3.14),
)
# Joint 4's range differs between arm generations (vendor: "check" the arm): current vs older type.
JOINT4_LIMITS = {"current": (-0.19198, 3.927), "legacy": (-3.927, 0.19198)}

_MASSES = (0.886, 2.382, 1.869, 1.638, 1.727, 1.320, 1.325, 0.170)  # base, link1..link7 [kg]

_Y_AXIS = (HALF_PI, 0.0, 0.0)  # rpy turning a cylinder's z onto the link's y


def _links() -> list[Link]:
    r = 0.045  # tube radius [m]
    shapes = {
        "link_base": (Cylinder(0.063, 0.16, pos=(0, 0, 0.08)),),
        "link1": (Cylinder(0.05, 0.11, pos=(0, 0, -0.055)), Cylinder(0.05, 0.11, rpy=_Y_AXIS)),
        "link2": (Capsule((0, 0, 0), (0, -0.293, 0), r),),
        "link3": (Cylinder(0.045, 0.09, pos=(0, 0, -0.045)), Capsule((0, 0, 0), (0.0525, 0, 0), r)),
        "link4": (Cylinder(0.045, 0.10), Capsule((0, 0, 0), (0.0775, -0.3425, 0), 0.042)),
        "link5": (Cylinder(0.042, 0.09, pos=(0, 0, -0.03)),),
        "link6": (Capsule((0, 0, 0), (0.076, 0.097, 0), 0.04),),
        "link7": (Cylinder(0.038, 0.03, pos=(0, 0, -0.015)),),
    }
    colors = {"link_base": _GREY, "link7": _GREY}
    return [
        Link(name, shapes[name], mass=m, rgba=colors.get(name, _WHITE))
        for name, m in zip(("link_base", *(f"link{i}" for i in range(1, 8))), _MASSES)
    ] + [Link("link_eef")]


def joints(joint4: str = "current") -> tuple[Joint, ...]:
    """The arm's joints; `joint4` picks the range of joint 4 ("current" or "legacy", see JOINT4_LIMITS)."""
    if joint4 not in JOINT4_LIMITS:
        raise ValueError(f"joint4 variant {joint4!r} unknown; valid: {sorted(JOINT4_LIMITS)}")
    # Damping, friction loss and armature after a well-known MuJoCo xArm7 model.
    out = [
        Joint(
            f"joint{i + 1}",
            parent="link_base" if i == 0 else f"link{i}",
            child=f"link{i + 1}",
            xyz=xyz,
            rpy=rpy,
            lower=lo if lo is not None else JOINT4_LIMITS[joint4][0],
            upper=hi if hi is not None else JOINT4_LIMITS[joint4][1],
            effort=eff,
            velocity=vel,
            damping=10.0,
            frictionloss=1.0,
            armature=0.1,
        )
        for i, (xyz, rpy, lo, hi, eff, vel) in enumerate(_JOINTS)
    ]
    out.append(Joint("joint_eef", parent="link7", child="link_eef", type="fixed"))
    return tuple(out)


LINKS = tuple(_links())
ARM_JOINT_NAMES = tuple(f"joint{i}" for i in range(1, 8))
FLANGE = "link_eef"
BASE = "link_base"
