"""Reference forward kinematics, independent of any URDF parser: used to check the description."""

from __future__ import annotations

import math

import numpy as np

from teleserver.robot import xarm7
from teleserver.robot.spec import RobotDescription
from teleserver.robot.transforms import axis_angle_matrix, make_transform, rpy_to_matrix


_DH = tuple((d, a, math.cos(alpha), math.sin(alpha)) for d, a, alpha in zip(xarm7.DH_D, xarm7.DH_A, xarm7.DH_ALPHA))


def xarm7_dh_flange(q: np.ndarray) -> np.ndarray:
    """Flange pose (4x4, base frame, metres) from the vendor's modified DH table.

    T = A_1 ... A_7 with A_i = [[cq, -sq, 0, a], [sq ca, cq ca, -sa, -sa d], [sq sa, cq sa, ca, ca d], [0, 0, 0, 1]],
    multiplied out on Python floats: the safety filter calls this every tick, and 7 small numpy products cost
    ~10x more in call overhead than the arithmetic."""
    r00, r01, r02, p0 = 1.0, 0.0, 0.0, 0.0
    r10, r11, r12, p1 = 0.0, 1.0, 0.0, 0.0
    r20, r21, r22, p2 = 0.0, 0.0, 1.0, 0.0
    for qi, (d, a, ca, sa) in zip(np.asarray(q, dtype=float).tolist(), _DH):
        cq, sq = math.cos(qi), math.sin(qi)
        x, y, z = sq * ca, cq * ca, -sa * d
        u, v, w = sq * sa, cq * sa, ca * d
        p0 += r00 * a + r01 * z + r02 * w
        p1 += r10 * a + r11 * z + r12 * w
        p2 += r20 * a + r21 * z + r22 * w
        r00, r01, r02 = r00 * cq + r01 * x + r02 * u, -r00 * sq + r01 * y + r02 * v, -r01 * sa + r02 * ca
        r10, r11, r12 = r10 * cq + r11 * x + r12 * u, -r10 * sq + r11 * y + r12 * v, -r11 * sa + r12 * ca
        r20, r21, r22 = r20 * cq + r21 * x + r22 * u, -r20 * sq + r21 * y + r22 * v, -r21 * sa + r22 * ca
    return np.array([[r00, r01, r02, p0], [r10, r11, r12, p1], [r20, r21, r22, p2], [0.0, 0.0, 0.0, 1.0]])


def link_poses(robot: RobotDescription, q: dict[str, float]) -> dict[str, np.ndarray]:
    """World pose (4x4) of every link of `robot` (root at identity) for joint positions `q` (missing = 0).

    A direct walk of the description's tree: what a URDF parser must reproduce.
    """
    poses = {robot.root: np.eye(4)}
    stack = [robot.root]
    while stack:
        parent = stack.pop()
        for j in robot.child_joints(parent):
            T = poses[parent] @ make_transform(rpy_to_matrix(j.rpy), np.array(j.xyz, dtype=float))
            if j.type == "revolute":
                T = T @ make_transform(axis_angle_matrix(np.array(j.axis), q.get(j.name, 0.0)), np.zeros(3))
            poses[j.child] = T
            stack.append(j.child)
    return poses


def site_positions(robot: RobotDescription, q: dict[str, float]) -> dict[str, np.ndarray]:
    poses = link_poses(robot, q)
    return {s.name: (poses[s.link] @ np.append(s.pos, 1.0))[:3] for s in robot.sites}
