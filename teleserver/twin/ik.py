"""The digital twin's inverse kinematics: one placo QP step per control tick toward the newest operator target.

Frames and units: the target is the 4x4 pose of the flange `link_eef` in the robot base frame `link_base` (metres);
joint values are radians in the 13-vector order of :data:`teleserver.robot.robot.JOINT_NAMES`.

The arm (7 DoF) is solved by placo with a soft frame task, joint position limits and velocity limits (so one step
moves each arm joint by at most ``velocity_scale * SAFE_JOINT_VELOCITY / rate_hz``). The hand's 6 actuated DoF are
not part of the IK: they are set directly and the coupled joints follow through
:func:`~teleserver.robot.robot.full_joint_positions` (placo does not enforce ``<mimic>``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import placo

from teleserver.robot import xarm7
from teleserver.robot.robot import (
    ARM_JOINT_NAMES,
    FLANGE,
    HOME,
    N_JOINTS,
    full_joint_positions,
    joint_limits,
    safe_joint_velocity,
)
from teleserver.robot.urdf import packaged_urdf_path

_N_ARM = len(ARM_JOINT_NAMES)
_ROTATION_TOL = 1e-5  # max |R^T R - I| entry accepted for a target rotation
_NULLSPACE_DAMPING = 1e-6  # m^2: damps the null-space projector near singularities
_EYE3 = np.eye(3)
_EYE6 = np.eye(6)


@dataclass(frozen=True)
class TwinConfig:
    """IK settings of the twin.

    rate_hz: control ticks per second; the solver's dt is 1 / rate_hz [s].
    position_weight: weight of the flange position error [1/m^2 in the QP cost].
    orientation_weight: weight of the flange orientation error [1/rad^2].
    posture_weight: weight of the pull toward the HOME arm posture. It acts in the null space of the flange
        Jacobian (redundancy resolution), so it never biases a reachable pose; elsewhere it is a small damping.
    velocity_scale: fraction (0, 1] of xarm7.SAFE_JOINT_VELOCITY used as the per-joint IK velocity limit.
    """

    rate_hz: float = 120.0
    position_weight: float = 1.0
    orientation_weight: float = 0.5
    posture_weight: float = 1e-3
    velocity_scale: float = 1.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and 1.0 <= self.rate_hz <= 10_000.0):
            raise ValueError(f"rate_hz must be in [1, 10000] Hz, got {self.rate_hz}")
        if not (math.isfinite(self.position_weight) and self.position_weight > 0):
            raise ValueError(f"position_weight must be finite and > 0, got {self.position_weight}")
        if not (math.isfinite(self.orientation_weight) and self.orientation_weight >= 0):
            raise ValueError(f"orientation_weight must be finite and >= 0, got {self.orientation_weight}")
        if not (math.isfinite(self.posture_weight) and self.posture_weight >= 0):
            raise ValueError(f"posture_weight must be finite and >= 0, got {self.posture_weight}")
        if not (math.isfinite(self.velocity_scale) and 0 < self.velocity_scale <= 1):
            raise ValueError(f"velocity_scale must be in (0, 1], got {self.velocity_scale}")

    @property
    def dt(self) -> float:
        """Tick period [s]."""
        return 1.0 / self.rate_hz

    @property
    def max_arm_step(self) -> float:
        """Largest change of any arm joint in one tick [rad]."""
        return self.velocity_scale * xarm7.SAFE_JOINT_VELOCITY / self.rate_hz


def _check_pose(T: np.ndarray) -> np.ndarray:
    """A validated copy of a 4x4 homogeneous transform; ValueError if malformed or non-finite."""
    T = np.array(T, dtype=float)  # copy: the caller may mutate its array later
    if T.shape != (4, 4):
        raise ValueError(f"expected a 4x4 pose, got shape {T.shape}")
    if not np.isfinite(T).all():
        raise ValueError("pose contains non-finite values")
    if abs(T[3, 0]) + abs(T[3, 1]) + abs(T[3, 2]) + abs(T[3, 3] - 1.0) > 1e-9:
        raise ValueError(f"pose bottom row must be [0, 0, 0, 1], got {T[3]}")
    R = T[:3, :3]
    if np.abs(R.T @ R - _EYE3).max() > _ROTATION_TOL:
        raise ValueError("pose rotation is not orthonormal")
    # det(R) = (r0 x r1) . r2, written out: numpy's det/cross cost more than the rest of the check.
    (a, b, c), (d, e, f), (g, h, i) = R.tolist()
    if a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) <= 0.0:
        raise ValueError("pose rotation is a reflection (det < 0)")
    return T


class TwinIK:
    """The twin's kinematic state and its per-tick IK step.

    ``q`` is the 13-joint set-point [rad]. ``step()`` runs one QP toward the newest flange target and returns the
    new set-point; ``reset()`` re-synchronises the twin to a measured or applied configuration (call it when a
    downstream safety filter changed the command, so the twin does not run ahead of the robot).
    """

    def __init__(self, config: TwinConfig | None = None, q0: np.ndarray = HOME) -> None:
        self.config = config if config is not None else TwinConfig()
        lim = joint_limits()
        self._lower, self._upper = lim.lower, lim.upper
        # Hand DoF slew at their safe speed (a margin below the rated one), so a jump in the operator's flexion
        # never becomes a jump in q.
        self._max_hand_step = self.config.velocity_scale * safe_joint_velocity()[_N_ARM:] * self.config.dt

        self._robot = placo.RobotWrapper(str(packaged_urdf_path()), placo.Flags.ignore_collisions)
        names = list(self._robot.joint_names())
        self._arm_offsets = np.array([self._robot.get_joint_offset(n) for n in ARM_JOINT_NAMES])
        self._arm_v_offsets = np.array([self._robot.get_joint_v_offset(n) for n in ARM_JOINT_NAMES])
        self._all_names = names
        self._all_offsets = np.array([self._robot.get_joint_offset(n) for n in names])

        solver = placo.KinematicsSolver(self._robot)
        solver.mask_fbase(True)  # placo always adds a floating base; the arm is bolted to the table
        solver.dt = self.config.dt
        solver.enable_joint_limits(True)
        solver.enable_velocity_limits(True)
        for n in names:
            if n not in ARM_JOINT_NAMES:
                solver.mask_dof(n)
                # Masked DoF still enter placo's joint-limit constraint: a coupled value a hair outside its URDF
                # limit would make the QP infeasible. The hand is limited on our side instead (step()).
                self._robot.set_joint_limits(n, -10.0, 10.0)
        for n in ARM_JOINT_NAMES:
            self._robot.set_velocity_limit(n, self.config.velocity_scale * xarm7.SAFE_JOINT_VELOCITY)

        self._frame_task = solver.add_frame_task(FLANGE, np.eye(4))
        self._frame_task.configure(
            "flange", "soft", self.config.position_weight, self.config.orientation_weight
        )
        self._posture_task = None
        if self.config.posture_weight > 0:
            self._posture_task = solver.add_joints_task()
            self._posture_task.configure("posture", "soft", self.config.posture_weight)
        self._solver = solver
        self._home_arm = HOME[:_N_ARM].copy()

        self._q = np.zeros(N_JOINTS)
        self._target: np.ndarray | None = None
        self._step_count = 0
        self.reset(q0)

    # -- state -------------------------------------------------------------------------------------------------

    @property
    def q(self) -> np.ndarray:
        """Current 13-joint set-point [rad] (a copy)."""
        return self._q.copy()

    @property
    def target(self) -> np.ndarray | None:
        """The flange target being tracked (4x4, base frame), or None while holding still."""
        return None if self._target is None else self._target.copy()

    @property
    def step_count(self) -> int:
        """Number of step() calls since construction or the last reset()."""
        return self._step_count

    @property
    def max_hand_step(self) -> np.ndarray:
        """(6,) the most each actuated hand DoF moves in one step [rad] (velocity_scale x the safe velocity x dt)."""
        return self._max_hand_step.copy()

    def flange_pose(self) -> np.ndarray:
        """Pose of `link_eef` at the current set-point (4x4, robot base frame, metres)."""
        return np.array(self._robot.get_T_world_frame(FLANGE))

    def sync(self, q13: np.ndarray) -> None:
        """Set the twin to `q13` (what the robot was actually told, after a safety filter) and keep tracking the
        current target. Raises ValueError on a wrong shape or non-finite values, leaving the state unchanged."""
        target = self._target
        steps = self._step_count
        self.reset(q13)
        self._target, self._step_count = target, steps

    def reset(self, q13: np.ndarray) -> None:
        """Set the twin to `q13` (13,) [rad], clipped to the joint limits, and drop the target (hold still).

        Raises ValueError on a wrong shape or non-finite values, leaving the state unchanged.
        """
        q = np.array(q13, dtype=float)
        if q.shape != (N_JOINTS,):
            raise ValueError(f"expected a ({N_JOINTS},) joint vector, got shape {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError("joint vector contains non-finite values")
        # Clip: a measured configuration may sit a hair outside a limit, which would make the QP infeasible.
        self._q = np.clip(q, self._lower, self._upper)
        self._target = None
        self._step_count = 0
        self._write_state()

    # -- the tick ----------------------------------------------------------------------------------------------

    def step(self, flange_target: np.ndarray | None = None, hand_q: np.ndarray | None = None) -> np.ndarray:
        """One IK step; returns the new 13-joint set-point [rad].

        flange_target: 4x4 pose of `link_eef` in the base frame, or None to keep the last target (hold still if
            there is none since the last reset). A target out of reach is tracked as closely as the limits allow.
        hand_q: (6,) actuated hand DoF [rad], clipped to the hand's limits and approached at the hand's rated
            safe speed (velocity_scale x robot.safe_joint_velocity), or None to keep them.
        Raises ValueError (state unchanged) on a malformed or non-finite target or hand vector.
        """
        target = None if flange_target is None else _check_pose(flange_target)
        hand = None
        if hand_q is not None:
            hand = np.array(hand_q, dtype=float)
            if hand.shape != (N_JOINTS - _N_ARM,):
                raise ValueError(f"expected a ({N_JOINTS - _N_ARM},) hand vector, got shape {hand.shape}")
            if not np.all(np.isfinite(hand)):
                raise ValueError("hand vector contains non-finite values")

        # Validated: from here on the state changes.
        if target is not None:
            self._target = target
            self._frame_task.T_world_frame = target
        if hand is not None:
            prev_hand = self._q[_N_ARM:]
            hand = np.clip(hand, self._lower[_N_ARM:], self._upper[_N_ARM:])
            self._q[_N_ARM:] = prev_hand + np.clip(hand - prev_hand, -self._max_hand_step, self._max_hand_step)

        if self._target is not None:
            prev = self._q[:_N_ARM].copy()
            if self._posture_task is not None:
                self._update_posture(prev)
            self._solver.solve(True)
            arm = self._robot.state.q[self._arm_offsets]
            # placo holds the velocity bound to within rounding; clip so the bound is exact, and re-apply limits.
            step = self.config.max_arm_step
            arm = np.clip(arm, prev - step, prev + step)
            self._q[:_N_ARM] = np.clip(arm, self._lower[:_N_ARM], self._upper[:_N_ARM])

        self._write_state()
        self._step_count += 1
        return self._q.copy()

    # -- internals ---------------------------------------------------------------------------------------------

    def _update_posture(self, arm: np.ndarray) -> None:
        """Aim the posture task at arm + N (HOME - arm), N the flange Jacobian's null-space projector.

        A plain posture task toward HOME would trade flange error for posture (about 2 mm for a configuration
        0.5 rad from HOME at weight 1e-3); restricted to the null space it only resolves the arm's redundancy.
        """
        J = self._robot.frame_jacobian(FLANGE, "local_world_aligned")[:, self._arm_v_offsets]
        e = self._home_arm - arm
        # N e = e - J^T (J J^T + lambda I)^-1 J e (damped, so it stays bounded near singularities).
        goal = arm + e - J.T @ np.linalg.solve(J @ J.T + _NULLSPACE_DAMPING * _EYE6, J @ e)
        self._posture_task.set_joints(dict(zip(ARM_JOINT_NAMES, goal.tolist())))

    def _write_state(self) -> None:
        """Copy the 13-vector (and the hand's coupled joints) into placo and refresh its kinematics."""
        full = full_joint_positions(self._q)
        state_q = self._robot.state.q.copy()
        state_q[self._all_offsets] = [full[n] for n in self._all_names]
        self._robot.state.q = state_q
        self._robot.update_kinematics()
