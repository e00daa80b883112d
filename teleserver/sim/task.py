"""The paper's simulated task: pick the block from the table and place it into the basket (scored the same way in
the lockstep rollouts of `policy eval` and live by the realtime simulation driver, see `teleserver scene`).

One episode is `steps` control steps at `fps` (the paper: 400 steps at 50 FPS = 8 s) from the robot at HOME and
the block at the pose and size drawn from the episode's seed (teleserver.sim.scene.BlockSpec).

`TaskMonitor` watches the physics every control step and records the events (world frame, metres):
- grasp: the block first touches both the thumb and another finger of the hand at once;
- lift: the block, grasped, is first `lift_height_m` above its resting height;
- release: the hand first lets go of a lifted block (no robot contact) while it is over the basket's opening;
- drop: the hand lets go of a lifted block anywhere else (it falls beside the basket, or onto the table).

Success cannot be fooled by a block still held over the basket, balanced on its rim, or dropped beside it: at the
end the block must lie inside the basket (its centre within the inner walls, below the rim, above the floor), at
rest (speed under `rest_speed_mps`), touched by no part of the robot, and it must have been lifted on the way.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

import mujoco
import numpy as np

from teleserver.sim.physics import MujocoSim


@dataclass(frozen=True)
class TaskConfig:
    steps: int = 400  # control steps per episode
    fps: float = 50.0  # control rate [Hz]; the physics (2 ms) runs in between
    lift_height_m: float = 0.03  # a grasped block this far above its resting height counts as lifted
    rest_speed_mps: float = 0.05  # the block's speed at the end below which it is at rest

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps}")
        if not 1 <= self.fps <= 500:
            raise ValueError(f"fps must be in [1, 500], got {self.fps}")
        if self.lift_height_m <= 0 or self.rest_speed_mps <= 0:
            raise ValueError("lift_height_m and rest_speed_mps must be > 0")

    @property
    def dt(self) -> float:
        """Control period [s]."""
        return 1.0 / self.fps

    @property
    def duration_s(self) -> float:
        return self.steps / self.fps


@dataclass
class TaskEvents:
    """Control-step index of each event's first occurrence (None: it did not happen)."""

    grasp: int | None = None
    lift: int | None = None
    release: int | None = None
    drop: int | None = None


@dataclass
class TaskResult:
    success: bool
    reason: str  # why not, or "block in the basket, released, at rest"
    events: TaskEvents
    block_position: tuple[float, float, float]  # m, world, at the end
    block_speed_mps: float
    touching_at_end: bool
    steps: int

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class _State:
    lifted: bool = False  # lifted since the last let-go
    events: TaskEvents = field(default_factory=TaskEvents)


class TaskMonitor:
    """Task events and the success check for one episode of `sim` (call `update()` after every control step)."""

    def __init__(self, sim: MujocoSim, config: TaskConfig = TaskConfig()) -> None:
        self.sim, self.config = sim, config
        m = sim.model
        self._block_geom = m.geom("block").id
        self._block_body = m.body("block").id
        self._block_dof = m.jnt_dofadr[m.joint("block_free").id]
        robot_root = m.body("link_base").id
        # geom -> 0 not robot, 1 thumb distal, 2 another finger's link, 3 any other robot part
        self._robot_geom = np.zeros(m.ngeom, dtype=np.int8)
        finger_bodies = {m.body(b).id for b in range(m.nbody)
                         if any(f in m.body(b).name for f in ("index", "middle", "ring", "pinky"))}
        thumb_bodies = {m.body(b).id for b in range(m.nbody) if "thumb" in m.body(b).name}
        for g in range(m.ngeom):
            b = m.geom_bodyid[g]
            if m.body_rootid[b] != robot_root:
                continue
            self._robot_geom[g] = 1 if b in thumb_bodies else 2 if b in finger_bodies else 3
        scene = sim.config
        self._basket_xy = np.array(scene.basket_center)
        self._inner_half = scene.basket_inner_half
        self._rim_z = scene.basket_wall_height
        self._rest_z = float(sim.block.half_size)
        self.step = 0
        self._s = _State()

    # -- observations of the physics ---------------------------------------------------------------------------
    def block_position(self) -> np.ndarray:
        return self.sim.data.xpos[self._block_body].copy()

    def block_speed(self) -> float:
        return float(np.linalg.norm(self.sim.data.qvel[self._block_dof:self._block_dof + 3]))

    def robot_contacts(self) -> set[int]:
        """Kinds of robot geoms touching the block now (1 thumb, 2 other finger, 3 other robot part)."""
        d = self.sim.data
        kinds: set[int] = set()
        for i in range(d.ncon):
            g1, g2 = d.contact.geom1[i], d.contact.geom2[i]
            if g1 == self._block_geom and self._robot_geom[g2]:
                kinds.add(int(self._robot_geom[g2]))
            elif g2 == self._block_geom and self._robot_geom[g1]:
                kinds.add(int(self._robot_geom[g1]))
        return kinds

    def inside_basket(self, p: np.ndarray) -> bool:
        """The block's centre within the inner walls (less its half size), below the rim, not under the floor."""
        h = self._inner_half - self._rest_z * 0.5
        return bool(np.all(np.abs(p[:2] - self._basket_xy) <= h) and 0.0 < p[2] < self._rim_z)

    def over_basket(self, p: np.ndarray) -> bool:
        return bool(np.all(np.abs(p[:2] - self._basket_xy) <= self._inner_half))

    # -- the episode -------------------------------------------------------------------------------------------
    def update(self) -> None:
        s, ev, k = self._s, self._s.events, self.step
        touch = self.robot_contacts()
        p = self.block_position()
        grasping = 1 in touch and 2 in touch
        if grasping and ev.grasp is None:
            ev.grasp = k
        if grasping and p[2] - self._rest_z >= self.config.lift_height_m and ev.lift is None:
            ev.lift = k
        if grasping:
            s.lifted = s.lifted or ev.lift is not None
        elif s.lifted and not touch:
            if self.over_basket(p):
                ev.release = k if ev.release is None else ev.release
            elif ev.drop is None:
                ev.drop = k
            s.lifted = False  # a regrasp must lift again
        self.step += 1

    def result(self) -> TaskResult:
        p = self.block_position()
        speed = self.block_speed()
        touching = bool(self.robot_contacts())
        ev = self._s.events
        if ev.lift is None:
            reason = "the block was never lifted"
        elif touching:
            reason = "the robot still touches the block"
        elif not self.inside_basket(p):
            reason = "the block is not inside the basket"
        elif speed > self.config.rest_speed_mps:
            reason = f"the block is still moving ({speed:.2f} m/s)"
        else:
            reason = "block in the basket, released, at rest"
        ok = reason.startswith("block in the basket")
        return TaskResult(ok, reason, replace(ev), tuple(float(x) for x in p), speed, touching, self.step)


def block_yaw_mod_quarter(yaw: float) -> float:
    """A cube's yaw folded into [-pi/4, pi/4) (its faces repeat every quarter turn)."""
    return (yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4


def set_block_pose(sim: MujocoSim, position, quaternion=(1.0, 0.0, 0.0, 0.0)) -> None:
    """Teleport the block (tests and what-if checks); velocities zeroed, kinematics refreshed."""
    m, d = sim.model, sim.data
    j = m.joint("block_free").id
    d.qpos[m.jnt_qposadr[j]:m.jnt_qposadr[j] + 7] = [*position, *quaternion]
    d.qvel[m.jnt_dofadr[j]:m.jnt_dofadr[j] + 6] = 0.0
    mujoco.mj_forward(m, d)


__all__ = ["TaskConfig", "TaskEvents", "TaskMonitor", "TaskResult", "block_yaw_mod_quarter", "set_block_pose"]
