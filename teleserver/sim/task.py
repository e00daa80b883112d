"""The paper's simulated task: pick the block from the table and place it into the basket (scored the same way in
the lockstep rollouts of `policy eval` and live by the realtime simulation driver, see `teleserver scene`).

One episode is `steps` control steps at `fps` (the paper: 400 steps at 50 FPS = 8 s) from the robot at HOME and
the block at the pose and size drawn from the episode's seed (teleserver.sim.scene.BlockSpec).

`TaskMonitor` watches the physics every control step and records the events (world frame, metres):
- grasp: the block first touches both the thumb and another finger of the hand at once;
- lift: the block, grasped, is first `lift_height_m` above its resting height;
- release: the hand first lets go of a lifted block (no robot contact) while it is over the basket's opening;
- drop: the hand lets go of a lifted block anywhere else (it falls beside the basket, or onto the table);
- struck: a part of the robot first presses on the table or the basket harder than `strike_force_n` (the arm's
  forearm or wrist driven into the table, the fingers onto the basket's wall). It does not decide success (the
  collision's effect does: a blocked reach is never lifted); it says what a real arm would have hit.

Success cannot be fooled by a block still held over the basket, balanced on its rim, or dropped beside it: at the
end the block must lie inside the basket (its centre within the inner walls, below the rim, above the floor), at
rest (speed under `rest_speed_mps`), touched by no part of the robot, and it must have been lifted on the way.

Variants (`TaskConfig.variant`), where force decides success; each episode's seed also draws a force threshold
(`EpisodeTask`, from its own random stream, so the block's pose and size are those of the same seed in every
variant), shown by the block's colour and recorded with the result:
- pick_place: the paper's task (a 50 g red block), unchanged;
- fragile: the block breaks when the robot's summed normal force on it (the fingertips', in a grasp) exceeds
  `break_force_n` drawn from `TaskConfig.break_force_n` (checked every control step: the 50 Hz forces a policy
  sees); a broken block turns dark grey and the episode fails, wherever it lands (event `broke`). Pale blue: a
  low limit, deep blue: a high one;
- heavy: a heavier, slippery block (friction `heavy_friction`, which decides all its contacts) whose mass is
  `slip_force_n` x friction / g: a grip whose summed normal force stays under that slips (it is dropped, or never
  lifted). Light grey: light, dark grey: heavy.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Literal, get_args

import mujoco
import numpy as np

from teleproto.messages import TASK_VARIANTS
from teleserver.sim.physics import MujocoSim
from teleserver.sim.scene import BlockPhysics

TaskVariant = Literal["pick_place", "fragile", "heavy"]
assert get_args(TaskVariant) == TASK_VARIANTS  # the wire's names (SceneRequest.task) are these
GRAVITY_MPS2 = 9.81
_VARIANT_STREAM = 19  # the threshold's random stream: (seed, this), apart from the block's pose (seed alone)
BROKEN_RGBA = (0.12, 0.12, 0.12, 1.0)


def check_variant(name: str) -> TaskVariant:
    """`name` if it is a task variant, else a ValueError naming them."""
    if name not in TASK_VARIANTS:
        raise ValueError(f"unknown task {name!r}; choose from {', '.join(TASK_VARIANTS)}")
    return name  # type: ignore[return-value]


def _lerp(a: tuple[float, ...], b: tuple[float, ...], u: float) -> tuple[float, ...]:
    return tuple(round(x + (y - x) * u, 4) for x, y in zip(a, b))


@dataclass(frozen=True)
class TaskConfig:
    steps: int = 400  # control steps per episode
    fps: float = 50.0  # control rate [Hz]; the physics (2 ms) runs in between
    lift_height_m: float = 0.03  # a grasped block this far above its resting height counts as lifted
    rest_speed_mps: float = 0.05  # the block's speed at the end below which it is at rest
    variant: TaskVariant = "pick_place"
    break_force_n: tuple[float, float] = (1.5, 3.0)  # fragile: the per-episode limit's range [N], uniform
    slip_force_n: tuple[float, float] = (2.0, 3.5)  # heavy: the per-episode slip force's range [N], uniform
    heavy_friction: float = 0.4  # heavy: the block's sliding friction (pick_place: 1.0, the fingertips 1.2)
    fragile_timeconst_s: float = 0.05  # fragile: a softer block (MuJoCo solref time constant; pick_place 0.02)
    # a robot part pressing on the table or basket over this is a strike (event `struck`) [N]; a hand brushing
    # them presses a few newtons, an arm driven into the table tens to hundreds
    strike_force_n: float = 10.0

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps}")
        if not 1 <= self.fps <= 500:
            raise ValueError(f"fps must be in [1, 500], got {self.fps}")
        if self.lift_height_m <= 0 or self.rest_speed_mps <= 0:
            raise ValueError("lift_height_m and rest_speed_mps must be > 0")
        check_variant(self.variant)
        for name in ("break_force_n", "slip_force_n"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi <= 50:
                raise ValueError(f"{name} must be a range 0 < lo <= hi <= 50 N, got {(lo, hi)}")
        if not 0.05 <= self.heavy_friction <= 2:
            raise ValueError(f"heavy_friction must be in [0.05, 2], got {self.heavy_friction}")
        if not 0 < self.strike_force_n <= 1000:
            raise ValueError(f"strike_force_n must be in (0, 1000] N, got {self.strike_force_n}")

    @property
    def dt(self) -> float:
        """Control period [s]."""
        return 1.0 / self.fps

    @property
    def duration_s(self) -> float:
        return self.steps / self.fps

    def episode(self, seed: int) -> "EpisodeTask":
        """What `seed` draws for this variant (the block's pose and size: teleserver.sim.scene.BlockSpec)."""
        if self.variant == "pick_place":
            return EpisodeTask("pick_place", seed)
        rng = np.random.default_rng((seed, _VARIANT_STREAM))
        lo, hi = self.break_force_n if self.variant == "fragile" else self.slip_force_n
        u = float(rng.uniform())
        force = round(lo + (hi - lo) * u, 4)  # rounded: the value recorded is the value used
        if self.variant == "fragile":
            rgba = _lerp((0.72, 0.88, 1.0, 1.0), (0.1, 0.3, 0.85, 1.0), u)
            return EpisodeTask("fragile", seed, break_force_n=force,
                               block_physics=BlockPhysics(0.05, 1.0, rgba, priority=0,
                                                          contact_timeconst_s=self.fragile_timeconst_s))
        mass = round(force * self.heavy_friction / GRAVITY_MPS2, 6)
        rgba = _lerp((0.75, 0.75, 0.75, 1.0), (0.22, 0.22, 0.26, 1.0), u)
        return EpisodeTask("heavy", seed, slip_force_n=force,
                           block_physics=BlockPhysics(mass, self.heavy_friction, rgba))


@dataclass(frozen=True)
class EpisodeTask:
    """One episode's task: the variant, the seed, its drawn threshold and the block's physics (None: pick_place's).

    fragile: the block breaks above `break_force_n` (the robot's summed normal force on it) [N];
    heavy: a summed grip under `slip_force_n` (= weight / friction) cannot hold it [N]."""

    variant: TaskVariant
    seed: int
    break_force_n: float | None = None
    slip_force_n: float | None = None
    block_physics: BlockPhysics | None = None

    def to_dict(self) -> dict:
        d = {"variant": self.variant, "seed": self.seed}
        if self.break_force_n is not None:
            d["break_force_n"] = self.break_force_n
        if self.slip_force_n is not None:
            d["slip_force_n"] = self.slip_force_n
        if self.block_physics is not None:
            d["block_mass_kg"], d["block_friction"] = self.block_physics.mass_kg, self.block_physics.friction
        return d

    def describe(self) -> str:
        """One line, e.g. 'fragile: breaks above 2.10 N'."""
        if self.break_force_n is not None:
            return f"fragile: breaks above {self.break_force_n:.2f} N"
        if self.slip_force_n is not None and self.block_physics is not None:
            return (f"heavy: {1e3 * self.block_physics.mass_kg:.0f} g, friction {self.block_physics.friction:g}, "
                    f"slips under {self.slip_force_n:.2f} N")
        return "pick_place"


@dataclass
class TaskEvents:
    """Control-step index of each event's first occurrence (None: it did not happen)."""

    grasp: int | None = None
    lift: int | None = None
    release: int | None = None
    drop: int | None = None
    broke: int | None = None  # fragile: the robot pressed the block harder than its limit
    struck: int | None = None  # a robot part pressed the table or the basket over TaskConfig.strike_force_n


@dataclass
class TaskResult:
    success: bool
    reason: str  # why not, or "block in the basket, released, at rest"
    events: TaskEvents
    block_position: tuple[float, float, float]  # m, world, at the end
    block_speed_mps: float
    touching_at_end: bool
    steps: int
    peak_force_n: float = 0.0  # the largest summed normal force of the robot on the block, over the episode [N]
    task: dict = field(default_factory=lambda: {"variant": "pick_place"})  # EpisodeTask.to_dict()

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class _State:
    lifted: bool = False  # lifted since the last let-go
    events: TaskEvents = field(default_factory=TaskEvents)


class TaskMonitor:
    """Task events and the success check for one episode of `sim` (call `update()` after every control step)."""

    def __init__(self, sim: MujocoSim, config: TaskConfig = TaskConfig(), episode: EpisodeTask | None = None) -> None:
        """`episode` None: drawn from `sim`'s seed; `sim` must have been built with its block physics."""
        self.sim, self.config = sim, config
        self.episode = config.episode(sim.seed) if episode is None else episode
        if self.episode.variant != config.variant or self.episode.block_physics != sim.block_physics:
            raise ValueError(f"the simulation's block ({sim.block_physics}) is not the {config.variant} task's "
                             f"({self.episode.block_physics}): build it with block_physics=episode.block_physics")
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
        # the geoms a strike is on: the table and the basket's (a model without them: none)
        self._scene_geom = np.zeros(m.ngeom, dtype=bool)
        basket = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "basket")
        if basket >= 0:
            self._scene_geom[m.geom_bodyid == basket] = True
        table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table")
        if table >= 0:
            self._scene_geom[table] = True
        scene = sim.config
        self._basket_xy = np.array(scene.basket_center)
        self._inner_half = scene.basket_inner_half
        self._rim_z = scene.basket_wall_height
        self._rest_z = float(sim.block.half_size)
        self.step = 0
        self._s = _State()
        self.peak_force_n = 0.0
        self._wrench = np.zeros(6)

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

    def robot_force_n(self) -> float:
        """The summed normal force of the robot's contacts on the block now [N]."""
        d, total = self.sim.data, 0.0
        for i in range(d.ncon):
            g1, g2 = d.contact.geom1[i], d.contact.geom2[i]
            if (g1 == self._block_geom and self._robot_geom[g2]) or (g2 == self._block_geom and self._robot_geom[g1]):
                mujoco.mj_contactForce(self.sim.model, d, i, self._wrench)
                total += abs(self._wrench[0])  # contact frame x = the normal
        return total

    def inside_basket(self, p: np.ndarray) -> bool:
        """The block's centre within the inner walls (less its half size), below the rim, not under the floor."""
        h = self._inner_half - self._rest_z * 0.5
        return bool(np.all(np.abs(p[:2] - self._basket_xy) <= h) and 0.0 < p[2] < self._rim_z)

    def over_basket(self, p: np.ndarray) -> bool:
        return bool(np.all(np.abs(p[:2] - self._basket_xy) <= self._inner_half))

    def strike_force_n(self) -> float:
        """The largest normal force of one robot contact on the table or the basket now [N] (0: none)."""
        d, worst = self.sim.data, 0.0
        for i in range(d.ncon):
            g1, g2 = d.contact.geom1[i], d.contact.geom2[i]
            if (self._robot_geom[g1] and self._scene_geom[g2]) or (self._robot_geom[g2] and self._scene_geom[g1]):
                mujoco.mj_contactForce(self.sim.model, d, i, self._wrench)
                worst = max(worst, abs(self._wrench[0]))
        return worst

    # -- the episode -------------------------------------------------------------------------------------------
    def update(self) -> None:
        s, ev, k = self._s, self._s.events, self.step
        if ev.struck is None and self.strike_force_n() > self.config.strike_force_n:
            ev.struck = k
        touch = self.robot_contacts()
        p = self.block_position()
        grasping = 1 in touch and 2 in touch
        if touch:
            force = self.robot_force_n()
            self.peak_force_n = max(self.peak_force_n, force)
            limit = self.episode.break_force_n
            if limit is not None and force > limit and ev.broke is None:
                ev.broke = k
                self.sim.model.geom_rgba[self._block_geom] = BROKEN_RGBA  # shown in the cameras and the viewer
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
        if ev.broke is not None:
            reason = (f"the block broke at step {ev.broke} (pressed over its {self.episode.break_force_n:.2f} N "
                      f"limit; peak {self.peak_force_n:.2f} N)")
        elif ev.lift is None:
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
        return TaskResult(ok, reason, replace(ev), tuple(float(x) for x in p), speed, touching, self.step,
                          round(self.peak_force_n, 4), self.episode.to_dict())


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


__all__ = ["BROKEN_RGBA", "EpisodeTask", "TaskConfig", "TaskEvents", "TaskVariant", "check_variant", "TaskMonitor", "TaskResult", "block_yaw_mod_quarter", "set_block_pose"]
