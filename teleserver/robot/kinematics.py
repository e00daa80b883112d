"""Reference forward kinematics, independent of any URDF parser: used to check the description."""

from __future__ import annotations

import numpy as np

from teleserver.robot import xarm7
from teleserver.robot.spec import RobotDescription
from teleserver.robot.transforms import axis_angle_matrix, make_transform, rpy_to_matrix


def xarm7_dh_flange(q: np.ndarray) -> np.ndarray:
    """Flange pose (4x4, base frame, metres) from the vendor's modified DH table."""
    T = np.eye(4)
    for qi, d, a, alpha in zip(q, xarm7.DH_D, xarm7.DH_A, xarm7.DH_ALPHA):
        ca, sa, cq, sq = np.cos(alpha), np.sin(alpha), np.cos(qi), np.sin(qi)
        T = T @ np.array(
            [
                [cq, -sq, 0, a],
                [sq * ca, cq * ca, -sa, -sa * d],
                [sq * sa, cq * sa, ca, ca * d],
                [0, 0, 0, 1],
            ]
        )
    return T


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
