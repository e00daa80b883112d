"""Emit the robot of a :class:`RobotDescription` into an MJCF (MuJoCo XML) tree.

Same links, joint origins, axes, limits and inertias as the URDF (both come from the description); MuJoCo-only
extras are added here: position actuators, `<mimic>` couplings as joint equalities, gravity compensation, and
contact filtering (robot geoms do not collide with each other, only with the scene).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass

from teleserver.robot.spec import Box, Capsule, Cylinder, Link, RobotDescription, Shape, Sphere
from teleserver.robot.transforms import matrix_to_quat, rpy_to_matrix
from teleserver.robot.urdf import format_number as _f  # same CPU-independent rounding as the URDF

# Contact bits: robot geoms are type 2 / affinity 1, scene geoms type 1 / affinity 3, so robot-robot pairs
# never collide (no self-collision in sim; the twin handles it) while robot-scene and scene-scene pairs do.
ROBOT_CONTYPE, ROBOT_CONAFFINITY = 2, 1
SCENE_CONTYPE, SCENE_CONAFFINITY = 1, 3


@dataclass(frozen=True)
class PositionGains:
    """Position actuator of one joint: torque = kp (ctrl - q) - kv dq, clipped to +-effort."""

    kp: float  # N m / rad
    kv: float  # N m s / rad


def _vec(v) -> str:
    return " ".join(_f(x) for x in v)


def _quat(rpy) -> str:
    return _vec(matrix_to_quat(rpy_to_matrix(rpy)))


def _geom(parent: ET.Element, shape: Shape, link: Link, name: str) -> None:
    attrs = {"name": name, "rgba": _vec(link.rgba), "mass": "0"}  # mass comes from the link's <inertial>
    if link.collide:
        attrs |= {"contype": str(ROBOT_CONTYPE), "conaffinity": str(ROBOT_CONAFFINITY)}
    else:
        attrs |= {"contype": "0", "conaffinity": "0"}
    if isinstance(shape, Capsule):
        attrs |= {"type": "capsule", "fromto": _vec((*shape.start, *shape.end)), "size": _f(shape.radius)}
    elif isinstance(shape, Box):
        attrs |= {"type": "box", "size": _vec(shape.half_extents), "pos": _vec(shape.pos), "quat": _quat(shape.rpy)}
    elif isinstance(shape, Cylinder):
        attrs |= {
            "type": "cylinder",
            "size": f"{_f(shape.radius)} {_f(shape.length / 2)}",
            "pos": _vec(shape.pos),
            "quat": _quat(shape.rpy),
        }
    elif isinstance(shape, Sphere):
        attrs |= {"type": "sphere", "size": _f(shape.radius), "pos": _vec(shape.pos)}
    else:
        raise TypeError(f"unsupported shape {shape!r}")
    ET.SubElement(parent, "geom", attrs)


def _body(parent: ET.Element, robot: RobotDescription, link_name: str, pos, rpy) -> ET.Element:
    link = robot.link(link_name)
    body = ET.SubElement(parent, "body", name=link.name, pos=_vec(pos), quat=_quat(rpy), gravcomp="1")
    inertial = link.inertial()
    if inertial is not None:
        I = inertial.inertia
        ET.SubElement(
            body,
            "inertial",
            pos=_vec(inertial.com),
            mass=_f(inertial.mass),
            fullinertia=_vec((I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2])),
        )
    for i, shape in enumerate(link.shapes):
        _geom(body, shape, link, f"{link.name}_geom{i}")
    for s in robot.sites_on(link_name):
        ET.SubElement(body, "site", name=s.name, pos=_vec(s.pos), quat=_quat(s.rpy), size="0.004", rgba="1 0.3 0.1 1")
    return body


def add_robot(
    mujoco: ET.Element,
    robot: RobotDescription,
    actuated: dict[str, PositionGains],
    base_pos: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> None:
    """Append the robot to `mujoco`'s <worldbody>, <equality> and <actuator> sections (created if absent).

    `actuated` maps joint names to gains, in actuator order; actuators are named after their joints.
    """

    def section(tag: str) -> ET.Element:
        el = mujoco.find(tag)
        return el if el is not None else ET.SubElement(mujoco, tag)

    worldbody, equality, actuator = section("worldbody"), section("equality"), section("actuator")
    root = _body(worldbody, robot, robot.root, base_pos, (0, 0, 0))
    stack = [(robot.root, root)]
    while stack:
        link_name, el = stack.pop()
        for j in robot.child_joints(link_name):
            child = _body(el, robot, j.child, j.xyz, j.rpy)
            if j.type == "revolute":
                child.insert(
                    0,
                    ET.Element(
                        "joint",
                        name=j.name,
                        type="hinge",
                        axis=_vec(j.axis),
                        range=f"{_f(j.lower)} {_f(j.upper)}",
                        limited="true",
                        damping=_f(j.damping),
                        frictionloss=_f(j.frictionloss),
                        armature=_f(j.armature),
                    ),
                )
            stack.append((j.child, child))
    for j in robot.movable_joints:
        if j.mimic is not None:
            ET.SubElement(
                equality,
                "joint",
                name=f"{j.name}_mimic",
                joint1=j.name,
                joint2=j.mimic.joint,
                polycoef=_vec((j.mimic.offset, j.mimic.multiplier, 0, 0, 0)),
                solref="0.005 1",
            )
    for name, g in actuated.items():
        j = robot.joint(name)
        if j.mimic is not None or j.type == "fixed":
            raise ValueError(f"joint {name!r} is not independently actuable")
        ET.SubElement(
            actuator,
            "position",
            name=name,
            joint=name,
            kp=_f(g.kp),
            kv=_f(g.kv),
            ctrlrange=f"{_f(j.lower)} {_f(j.upper)}",
            forcerange=f"{_f(-j.effort)} {_f(j.effort)}",
        )


def bodies_of_site(robot: RobotDescription, site: str) -> str:
    """The link (MuJoCo body) a site is attached to."""
    for s in robot.sites:
        if s.name == site:
            return s.link
    raise KeyError(f"no site {site!r}; sites: {[s.name for s in robot.sites]}")


__all__ = ["PositionGains", "add_robot", "bodies_of_site"]
