"""MuJoCo physics of the scene: targets in, joints, contact forces and object poses out. No threads here.

`MujocoSim` is used by exactly one thread at a time (the simulation driver's physics thread, or the caller in
lockstep mode). Cameras live in `render.py`.
"""

from __future__ import annotations

import mujoco
import numpy as np

from teleserver.drivers.base import Pose
from teleserver.robot import inspire_hand
from teleserver.robot.robot import FINGERS, HAND_JOINT_NAMES, HOME, JOINT_NAMES, ROBOT, full_joint_positions
from teleserver.sim.scene import BlockPhysics, BlockSpec, SceneConfig, build_model

# Bodies whose contacts count as each fingertip's force (FINGERS order): the distal phalanges.
FINGERTIP_BODIES = ("thumb_distal_link",) + tuple(f"{f}_intermediate_link" for f in FINGERS[1:])


class MujocoSim:
    """The scene's model and data, with the 13-joint interface of the drivers."""

    def __init__(
        self, config: SceneConfig, seed: int, hand_speed: float = 1.0, *, model: mujoco.MjModel | None = None,
        block_physics: BlockPhysics | None = None,
    ) -> None:
        """`hand_speed` in (0, 1] scales the hand servos' slew rate, like the hand's SPEED_SET / 1000.
        `model` replaces the compiled scene (tests that add instruments to it); the block spec still comes from
        `seed`. `block_physics`: a task variant's block (None: the pick-and-place one)."""
        if not 0 < hand_speed <= 1:
            raise ValueError(f"hand_speed must be in (0, 1], got {hand_speed}")
        self.config, self.seed, self.block_physics = config, seed, block_physics
        self.model, self.block = build_model(config, seed, block_physics)
        if model is not None:
            self.model = model
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in JOINT_NAMES])
        self._vadr = np.array([m.jnt_dofadr[m.joint(n).id] for n in JOINT_NAMES])
        self._act = np.array([m.actuator(n).id for n in JOINT_NAMES])
        self._all_joints = {n: m.jnt_qposadr[m.joint(n).id] for n in full_joint_positions(HOME)}
        tip_bodies = [m.body(b).id for b in FINGERTIP_BODIES]
        # geom id -> finger index (or -1), for contact attribution.
        self._geom_finger = np.full(m.ngeom, -1)
        for i, b in enumerate(tip_bodies):
            self._geom_finger[m.geom_bodyid == b] = i
        self._block_body = m.body("block").id
        self._basket_body = m.body("basket").id
        n_hand = len(HAND_JOINT_NAMES)
        self._hand_rate = hand_speed * np.array([ROBOT.joint(n).velocity for n in HAND_JOINT_NAMES])  # rad/s
        self._hand_slice = slice(len(JOINT_NAMES) - n_hand, len(JOINT_NAMES))
        self._target = HOME.copy()
        self.reset()

    # -- state ------------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Robot at home (hand open, at rest), block at its seeded pose."""
        mujoco.mj_resetData(self.model, self.data)
        for name, q in full_joint_positions(HOME).items():
            self.data.qpos[self._all_joints[name]] = q
        self._target = HOME.copy()
        self.data.ctrl[self._act] = HOME
        mujoco.mj_forward(self.model, self.data)

    @property
    def time(self) -> float:
        """Simulation time [s]."""
        return float(self.data.time)

    @property
    def timestep(self) -> float:
        return float(self.model.opt.timestep)

    def set_target(self, q: np.ndarray) -> None:
        """13-joint position target [rad]. Drivers validate and clamp first (drivers.target); this last guard keeps
        a non-finite value out of MuJoCo's ctrl, where it would zero every actuator for a step. Out-of-range values
        are clipped again by the actuators' ctrlrange."""
        target = np.array(q, dtype=float)
        if target.shape != (len(JOINT_NAMES),) or not np.all(np.isfinite(target)):
            raise ValueError(f"set_target needs a finite ({len(JOINT_NAMES)},) vector, got {target!r}")
        self._target = target

    def step(self, n: int = 1) -> None:
        """Advance `n` physics steps. The hand's servos slew toward their target at their rated speed."""
        d, hs = self.data, self._hand_slice
        for _ in range(n):
            ctrl = self._target.copy()
            current = d.ctrl[self._act[hs]]
            max_step = self._hand_rate * self.timestep
            ctrl[hs] = current + np.clip(self._target[hs] - current, -max_step, max_step)
            d.ctrl[self._act] = ctrl
            mujoco.mj_step(self.model, d)

    def joint_positions(self) -> np.ndarray:
        return self.data.qpos[self._qadr].copy()

    def joint_velocities(self) -> np.ndarray:
        return self.data.qvel[self._vadr].copy()

    def actuator_forces(self) -> np.ndarray:
        """(13,) actuator torques [N m], positive in the joints' positive direction."""
        return self.data.actuator_force[self._act].copy()

    def contact_forces(self) -> np.ndarray:
        """(5,) normal contact force [N] on each fingertip's distal phalanx, FINGERS order."""
        d, out = self.data, np.zeros(len(FINGERS))
        if d.ncon == 0:
            return out
        g1 = self._geom_finger[d.contact.geom1[: d.ncon]]
        g2 = self._geom_finger[d.contact.geom2[: d.ncon]]
        wrench = np.zeros(6)
        for i in np.flatnonzero((g1 >= 0) | (g2 >= 0)):
            mujoco.mj_contactForce(self.model, d, int(i), wrench)
            out[g1[i] if g1[i] >= 0 else g2[i]] += abs(wrench[0])  # contact frame x = normal
        return out

    def hand_motor_torques(self) -> np.ndarray:
        """(6,) hand actuator torques [N m] (thumb yaw, thumb pitch, index..pinky)."""
        return self.actuator_forces()[self._hand_slice]

    def body_pose(self, body_id: int) -> Pose:
        return Pose(self.data.xpos[body_id].copy(), self.data.xquat[body_id].copy())

    def object_poses(self) -> dict[str, Pose]:
        return {"block": self.body_pose(self._block_body), "basket": self.body_pose(self._basket_body)}

    def site_position(self, name: str) -> np.ndarray:
        return self.data.site_xpos[self.model.site(name).id].copy()

    def body_transform(self, name: str) -> np.ndarray:
        b = self.model.body(name).id
        T = np.eye(4)
        T[:3, :3] = self.data.xmat[b].reshape(3, 3)
        T[:3, 3] = self.data.xpos[b]
        return T


def motor_values_from_sim(sim: MujocoSim, profile) -> np.ndarray:
    """The hand's 6 simulated FORCE_ACT readings (ACTUATED order).

    The 5 force DoFs encode their fingertip's contact force with the simulator's calibration profile, so the real
    hand's path (motor value -> profile -> newtons) reproduces the contact forces. The thumb-yaw reading has no
    fingertip; it is the actuator's load as a fraction of its effort limit, in 0..1000.
    """
    values = np.zeros(len(HAND_JOINT_NAMES))
    values[list(inspire_hand.FORCE_DOF)] = profile.to_motor_values(sim.contact_forces())
    yaw = ROBOT.joint(HAND_JOINT_NAMES[0])
    values[0] = np.clip(round(1000.0 * abs(sim.hand_motor_torques()[0]) / yaw.effort), 0, 1000)
    return values


__all__ = ["FINGERTIP_BODIES", "BlockSpec", "MujocoSim", "motor_values_from_sim"]
