"""The scripted demonstrator of the pick-and-place task: waypoints in Cartesian space, IK to joints, a grasp that
closes each finger until a gentle contact force, as an operator feeling the block through the glove would.

Hand frame (= the flange `link_eef`): fingers extend along +z, the palm faces +y, the thumb and the index side at
-x. The grasp is a side pinch: the hand comes level with the block, palm facing it, the thumb and the
index / middle fingers closing on two opposite faces along the hand's z axis. The hand's x axis points up (so the
ring and pinky pass above a small block instead of striking the table); its yaw follows the block's (a cube repeats
every quarter turn), choosing the quarter that keeps the arm's wrist comfortable.

The demonstrator uses privileged state (the block's pose from the simulator), like the paper's scripted data. It
drives the same twin IK (placo) as teleoperation, at the task's control rate.

Noise injection (DART, Laskey et al. 2017; `ScriptedConfig.closure_noise`): while the hand closes, the closure as
sent is the demonstrator's own plus a slowly varying offset (an Ornstein-Uhlenbeck process, a fraction of the full
stroke), faded out before the lift. The demonstrator regulates on the force this produces (with `backoff_ratio` set
it also opens a finger pressing over that multiple of its target), and its intended set-point (`expert_action`,
without the offset) is what training learns: so the demonstrations show what to do after a closure error, which
noise-free ones never do.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from teleserver.sim.task import EpisodeTask, TaskConfig, block_yaw_mod_quarter
from teleserver.robot import inspire_hand
from teleserver.robot.kinematics import link_poses
from teleserver.robot.robot import ARM_JOINT_NAMES, FLANGE, HOME, ROBOT, full_joint_positions
from teleserver.sim.scene import BlockSpec, SceneConfig
from teleserver.twin.ik import TwinConfig, TwinIK

_N_ARM = len(ARM_JOINT_NAMES)
HAND = slice(_N_ARM, None)  # the hand's 6 DoFs in a 13-joint set-point
CLOSING = slice(_N_ARM + 1, _N_ARM + 6)  # its closing DoFs: thumb pitch, index, middle, ring, pinky
# Hand DoF order: thumb yaw, thumb pitch, index, middle, ring, pinky (ACTUATED).
_OPEN = np.array([inspire_hand.THUMB_YAW_RANGE[1], 0.0, 0.0, 0.0, 0.0, 0.0])  # thumb opposed, fingers open
_CLOSED = np.array([inspire_hand.THUMB_YAW_RANGE[1], inspire_hand.THUMB_PITCH_RANGE[1],
                    *([inspire_hand.FINGER_PROXIMAL_RANGE[1]] * 4)])
# Which fingertip force (FINGERS order) stops each hand DoF closing; ring and pinky follow the middle finger.
_FORCE_OF_DOF = (None, 0, 1, 2, 2, 2)
MAX_CLOSURE_NOISE = 0.3  # of the full stroke
MAX_PRESHAPE = 0.9  # of the way to closed: more closes on the block in the reach
# A fragile recording whose configuration lacks `fragile_preshape` came from the demonstrator of its day: 0.5.
LEGACY_PRESHAPE = 0.5
_CLOSURE_NOISE_STREAM = 23  # the noise's random stream: (episode seed, this), apart from the task's draws

# (phase, duration [s]); 8.0 s in all = the paper's 400 steps at 50 FPS.
PHASES = (("approach", 2.0), ("reach", 1.0), ("close", 1.0), ("lift", 0.8), ("carry", 1.5), ("lower", 0.5),
          ("release", 0.5), ("retreat", 0.7))
GRIP_PHASES = ("close", "lift", "carry", "lower")  # the hand regulates its grip on the forces


@dataclass(frozen=True)
class ScriptedConfig:
    grasp_force_n: float = 1.0  # each closing finger stops at this fingertip force [N] (gentle: the block is 50 g)
    close_speed: float = 0.6  # fraction of the hand's rated speed while closing (a careful operator)
    # The block centre in the hand frame at the grasp [m]: between the thumb and the index / middle fingertips.
    grasp_point: tuple[float, float, float] = (-0.025, 0.075, 0.13)
    standoff_m: float = 0.07  # the reach starts this far back from the block, palm facing it
    approach_height_m: float = 0.03  # ... and this much higher
    lift_m: float = 0.12  # lift the block this high above the table
    basket_height_m: float = 0.15  # carry the block over the basket at this height [m, world z]
    lower_m: float = 0.05  # then lower it this much before opening
    # Yaw of the hand's finger axis [rad]: the quarter turn closest to it is chosen (70 deg: hand yaws in 25..115 deg,
    # where the arm reaches the grasp without a wrist limit; fingers pointing straight ahead fail the IK).
    preferred_yaw: float = math.radians(70.0)
    # The force-critical variants (privileged, like the block's pose: the episode's drawn threshold) replace
    # grasp_force_n by a target for the three grasping fingers' summed force: 1/3 of it per finger.
    fragile_fraction: float = 0.6  # fragile: the summed target as a fraction of the block's break force
    heavy_margin: float = 2.0  # heavy: the summed target as a multiple of the block's slip force
    # fragile: a slower touch (the first contact's impact is what breaks a soft block): the fingers pre-close to
    # this fraction of the way to closed during the reach, then close at fragile_close_speed. 0.5 leaves a policy
    # almost no margin: a closure 0.15 rad ahead of it in the reach breaks the block in every episode, 0.25 in few
    # (`policy margin`; docs/results/policy-cpu-small-fragile). `policy collect --preshape`.
    fragile_preshape: float = 0.5
    fragile_close_speed: float = 0.3
    # DART: the sd of the closure offset added while the hand closes, as a fraction of each finger's full stroke
    # (0: none, the demonstrator as always), and its correlation time [s]. It is drawn over the first
    # closure_noise_until of the close and faded to 0 over the rest (smoothly), so that the demonstrator has
    # regulated the grip without it before the lift.
    closure_noise: float = 0.0
    closure_noise_tau_s: float = 0.3
    closure_noise_until: float = 0.6
    # With a ratio set, a finger that presses over backoff_ratio x its target while the hand closes opens (None:
    # the demonstrator only ever closes, as noise-free demonstrations always did). Not once the block is lifted:
    # its weight and the lift's pull raise the fingertip forces over 1.3 x the target without any over-closure.
    # `policy collect --closure-noise` sets 1.3.
    backoff_ratio: float | None = None

    @classmethod
    def noise_injected(cls, closure_noise: float, **kw) -> "ScriptedConfig":
        """The demonstrator of `policy collect --closure-noise SD`: that noise, and with it the back-off (1.3)."""
        return cls(closure_noise=closure_noise, backoff_ratio=1.3 if closure_noise > 0 else None, **kw)

    def __post_init__(self) -> None:
        if not 0 <= self.closure_noise <= MAX_CLOSURE_NOISE or not 0.02 <= self.closure_noise_tau_s <= 10:
            raise ValueError(f"need closure_noise in [0, {MAX_CLOSURE_NOISE}] and closure_noise_tau_s in "
                             f"[0.02, 10] s, got {self.closure_noise}, {self.closure_noise_tau_s}")
        if not 0 < self.closure_noise_until < 1:
            raise ValueError(f"closure_noise_until must be in (0, 1), got {self.closure_noise_until}")
        if self.backoff_ratio is not None and not 1 < self.backoff_ratio <= 3:
            raise ValueError(f"backoff_ratio must be None or in (1, 3], got {self.backoff_ratio}")
        if not 0.05 <= self.fragile_fraction < 1 or not 1 <= self.heavy_margin <= 5:
            raise ValueError(f"need fragile_fraction in [0.05, 1), heavy_margin in [1, 5], got "
                             f"{self.fragile_fraction}, {self.heavy_margin}")
        if not 0.05 <= self.grasp_force_n <= 10:
            raise ValueError(f"grasp_force_n must be in [0.05, 10] N, got {self.grasp_force_n}")
        if not 0 < self.close_speed <= 1:
            raise ValueError(f"close_speed must be in (0, 1], got {self.close_speed}")
        if not 0 <= self.fragile_preshape <= MAX_PRESHAPE:
            raise ValueError(f"fragile_preshape must be in [0, {MAX_PRESHAPE}] (of the way to closed), got "
                             f"{self.fragile_preshape}")


def resolve_preshape(preshape: float | None) -> float:
    """A `--preshape` option's value: None is the demonstrator's default (ScriptedConfig.fragile_preshape)."""
    return ScriptedConfig.fragile_preshape if preshape is None else preshape


def check_preshape_task(preshape: float | None, variant: str) -> None:
    """Refuse a pre-shape (`--preshape`) for a task whose demonstrator does not pre-shape: only fragile's does."""
    if preshape is not None and variant != "fragile":
        raise ValueError(f"--preshape is the fragile demonstrator's (its hand pre-closes in the reach), not "
                         f"{variant}'s")


def _schedule_bounds(task: TaskConfig) -> np.ndarray:
    """The phases' boundaries [s]: PHASES scaled to fill the episode, whatever its length."""
    return np.cumsum([0.0] + [d for _, d in PHASES]) * task.duration_s / sum(d for _, d in PHASES)


def _position(bounds: np.ndarray, t: float) -> tuple[int, float]:
    """The phase index at schedule time t [s] and the fraction of it done (0-1)."""
    i = int(np.searchsorted(bounds, t, side="right") - 1)
    i = min(max(i, 0), len(PHASES) - 1)
    u = (t - bounds[i]) / (bounds[i + 1] - bounds[i])
    return i, min(max(u, 0.0), 1.0)


def schedule_position(step: int, task: TaskConfig = TaskConfig()) -> tuple[str, float]:
    """The phase of the scripted schedule that control step `step`'s set-point follows, and the fraction of it done
    (a demonstrator that no take-over delayed: ScriptedPickPlace.position): set-point k aims at time (k + 1) dt,
    so of the 400 steps the approach is 0-98, the reach 99-148, the close 149-198."""
    i, u = _position(_schedule_bounds(task), (step + 1) * task.dt)
    return PHASES[i][0], u


def schedule_phase(step: int, task: TaskConfig = TaskConfig()) -> str:
    """schedule_position's phase; reports place a policy's events in it."""
    return schedule_position(step, task)[0]


def broke_in(events: list[dict], task: TaskConfig = TaskConfig()) -> dict[str, int]:
    """How many episodes broke the block in each part of the scripted schedule (schedule_phase of the `broke`
    event's step): "before" the close (the approach and the reach), in the "close", "after" it (from the lift on)."""
    counts = {"before": 0, "close": 0, "after": 0}
    for e in events:
        if e.get("broke") is not None:
            phase = schedule_phase(int(e["broke"]), task)
            counts["before" if phase in ("approach", "reach") else "close" if phase == "close" else "after"] += 1
    return counts


def preshape_closure(u: float, preshape: float) -> np.ndarray:
    """The hand set-point (6, rad) a fraction `u` into the reach of a demonstrator pre-shaping to `preshape` of the
    way to closed (the thumb's yaw stays opposed)."""
    hand = _OPEN + min_jerk(u) * preshape * (_CLOSED - _OPEN)
    hand[0] = _OPEN[0]
    return hand


def untouched_reach(steps: int, task: TaskConfig, forces_n: np.ndarray | None = None,
                    contact_n: float = 0.05) -> list[tuple[int, float]]:
    """The reach's control steps among the first `steps` (each with the fraction of the reach done), on the
    undelayed schedule; with `forces_n` ((steps, 5) N) only those before the fingertips first sum over `contact_n`:
    where a hand meets the block with nothing felt yet. The window of the reports' reach lead and reach offset."""
    if forces_n is not None:
        touching = np.flatnonzero(np.asarray(forces_n)[:steps].sum(1) > contact_n)
        steps = int(touching[0]) if len(touching) else steps
    bounds, reach = _schedule_bounds(task), [p for p, _ in PHASES].index("reach")
    return [(k, u) for k, (i, u) in ((k, _position(bounds, (k + 1) * task.dt)) for k in range(steps)) if i == reach]


def reach_lead_rad(actions: np.ndarray, task: TaskConfig, preshape: float, forces_n: np.ndarray | None = None,
                   contact_n: float = 0.05) -> float:
    """How far a hand closed ahead of the scripted demonstrator in the reach [rad]: the largest, over the reach's
    steps, of the mean over the five closing DoFs of the set-point (`actions`, (steps, 13) rad) less the
    demonstrator's pre-shape (`preshape`; 0 where it does not pre-shape); nan with no such step. With `forces_n`
    ((steps, 5) N), only the steps before the fingertips first sum over `contact_n`: the closure that met the block,
    not what followed (`untouched_reach`). The lead is against the schedule's time, so a hand whose whole motion
    runs early leads too. `policy margin` adds exactly such a lead to the demonstrator."""
    lead = [closure_lead_rad(actions[k], preshape_closure(u, preshape))
            for k, u in untouched_reach(len(actions), task, forces_n, contact_n)]
    return max(lead) if lead else float("nan")


def grasp_point_m(setpoint: np.ndarray, config: ScriptedConfig = ScriptedConfig()) -> np.ndarray:
    """Where a 13-joint set-point (rad) puts the point the demonstrator brings to the block's centre
    (`config.grasp_point`, in the hand frame): world (= robot base) position [m]."""
    flange = link_poses(ROBOT, full_joint_positions(np.asarray(setpoint, dtype=float)))[FLANGE]
    return flange[:3, 3] + flange[:3, :3] @ np.asarray(config.grasp_point)


def reach_path_m(block: BlockSpec, task: TaskConfig = TaskConfig(), config: ScriptedConfig = ScriptedConfig(),
                 scene: SceneConfig = SceneConfig()) -> np.ndarray:
    """The scripted demonstrator's own way to the grasp for `block`: the grasp point (`grasp_point_m`) of its
    set-points over the approach and the reach, (steps, 3) [m]. Its arm there depends on nothing measured (the IK
    tracks its own twin, the hand pre-shapes on the schedule), so no simulation is needed."""
    demo = ScriptedPickPlace(config, task, scene)
    demo.reset(block)
    end = untouched_reach(task.steps, task)[-1][0] + 1
    return np.array([grasp_point_m(demo.act(k, HOME, np.zeros(5)), config) for k in range(end)])


def reach_offset_m(actions: np.ndarray, path: np.ndarray, task: TaskConfig, config: ScriptedConfig =
                   ScriptedConfig(), forces_n: np.ndarray | None = None, contact_n: float = 0.05) -> float:
    """How far a rollout's arm strayed from the demonstrator's way in (`reach_path_m`) in the reach [m]: the largest,
    over the reach's steps, of the distance from the set-point's grasp point (`actions`, (steps, 13) rad) to the
    nearest point of that path (any of its steps: a hand early or late along the way strays nothing); nan with no
    such step. With `forces_n`, only the steps before the first contact, as `reach_lead_rad`. A position only: a
    hand turned about its grasp point strays nothing. The demonstrator's own set-points stray 0 (to rounding)."""
    steps = [k for k, _ in untouched_reach(len(actions), task, forces_n, contact_n)]
    if not steps:
        return float("nan")
    return float(path_distance_m(np.array([grasp_point_m(actions[k], config) for k in steps]), path).max())


def path_distance_m(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """The distance of each of `points` ((m, 3) [m]) to the polyline `path` ((n, 3)): (m,) [m]."""
    a, b = path[:-1], path[1:]  # the path's segments (n - 1, 3)
    ab = b - a
    u = np.einsum("mnk,nk->mn", points[:, None, :] - a[None], ab) / np.maximum(np.einsum("nk,nk->n", ab, ab), 1e-12)
    nearest = a[None] + np.clip(u, 0.0, 1.0)[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - nearest, axis=2).min(axis=1)


def closure_lead_rad(setpoint: np.ndarray, hand: np.ndarray) -> float:
    """How far a 13-joint set-point's closing DoFs are ahead of the hand set-point `hand` (6), on average [rad]."""
    return float(np.mean(np.asarray(setpoint)[CLOSING] - np.asarray(hand)[1:]))


def min_jerk(u: float) -> float:
    u = min(max(u, 0.0), 1.0)
    return u**3 * (10 - 15 * u + 6 * u * u)


def hand_rotation(yaw: float) -> np.ndarray:
    """Flange rotation (world) of the side grasp: x up, z (fingers) horizontal at `yaw`, y (palm) = z x x."""
    z = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    x = np.array([0.0, 0.0, 1.0])
    return np.column_stack([x, np.cross(z, x), z])


class ScriptedPickPlace:
    """One episode's demonstrator: `reset(block)`, then `act(t_step, q_measured, forces)` every control step."""

    def __init__(self, config: ScriptedConfig = ScriptedConfig(), task: TaskConfig = TaskConfig(),
                 scene: SceneConfig = SceneConfig()) -> None:
        self.config, self.task, self.scene = config, task, scene
        self._ik = TwinIK(TwinConfig(rate_hz=task.fps))
        rated = np.abs(_CLOSED - _OPEN) / inspire_hand.STROKE_TIME  # rad/s
        self._close_step = config.close_speed * rated * task.dt
        self._bounds = _schedule_bounds(task)
        self._delay_s = 0.0  # a take-over's rewind of the schedule [s] (reset sets it again)
        self.phase = "approach"

    def reset(self, block: BlockSpec, q0: np.ndarray = HOME, task: EpisodeTask | None = None) -> None:
        """A new episode; `task` (the drawn threshold of a force-critical variant) sets the grasp's force target."""
        c = self.config
        # Each closing finger stops at this force; three of them (thumb, index, middle) carry the grasp.
        self._finger_target_n = c.grasp_force_n
        self._preshape, self._speed = 0.0, 1.0  # _speed scales close_speed
        if task is not None and task.break_force_n is not None:
            self._finger_target_n = c.fragile_fraction * task.break_force_n / 3
            self._preshape, self._speed = c.fragile_preshape, c.fragile_close_speed / c.close_speed
        elif task is not None and task.slip_force_n is not None:
            self._finger_target_n = c.heavy_margin * task.slip_force_n / 3
        self._ik.reset(q0)
        quarter = block_yaw_mod_quarter(block.yaw)
        yaw = min((quarter + k * math.pi / 2 for k in range(-2, 3)), key=lambda y: abs(y - c.preferred_yaw))
        R = hand_rotation(yaw)
        self._R = R
        self._G = np.array(c.grasp_point)
        grasp = np.array([block.x, block.y, block.half_size])
        pre = grasp - R[:, 1] * c.standoff_m + [0, 0, c.approach_height_m]
        lifted = grasp + [0, 0, c.lift_m]
        bx, by = self.scene.basket_center
        over = np.array([bx, by, c.basket_height_m])
        down = over - [0, 0, c.lower_m]
        away = over + [0, 0, 0.08] - R[:, 1] * 0.05
        T0 = self._ik.flange_pose()
        start = T0[:3, 3] + T0[:3, :3] @ self._G  # where the grasp point is at the start
        # The block-centre path, one point per phase boundary.
        self._path = [start, pre, grasp, grasp, lifted, over, down, down, away]
        self._slerp = Slerp([0.0, 1.0], Rotation.from_matrix([T0[:3, :3], R]))
        self._delay_s = 0.0  # a take-over's rewind of the schedule [s]
        self._hand = q0[_N_ARM:].copy()
        self._closing = np.zeros(6, dtype=bool)
        self.phase = "approach"
        # DART: the closure offset's process, seeded by the episode (the same seed, the same noise)
        self._rng = np.random.default_rng((task.seed if task is not None else 0, _CLOSURE_NOISE_STREAM))
        self._offset = 0.0  # the process
        self.offset = 0.0  # the offset sent this step (the process, faded out at the close's end) [of the stroke]
        self._expert_hand = self._hand.copy()
        self.expert_action: np.ndarray | None = None  # the last set-point without the offset (what training learns)

    @property
    def finger_target_n(self) -> float:
        """This episode's target for each closing finger's fingertip force [N] (set by `reset`)."""
        return self._finger_target_n

    def phase_of(self, step: int) -> str:
        """The phase the set-point of control step `step` belongs to (that `act(step, ...)` follows)."""
        return self.position(step)[0]

    def position(self, step: int) -> tuple[str, float]:
        """The phase of control step `step`'s set-point and the fraction of it done, on this demonstrator's schedule
        (delayed by any take-over)."""
        i, u = self._phase_at(self._time(step))
        return PHASES[i][0], u

    def reach_closure(self, step: int) -> np.ndarray:
        """The hand set-point (6, rad) this demonstrator's reach gives control step `step` (its pre-shape so far;
        the open hand where it does not pre-shape); only meaningful for a step in the reach."""
        return preshape_closure(self.position(step)[1], self._preshape)

    def _time(self, step: int) -> float:
        """The time on this demonstrator's schedule [s] of the set-point of control step `step`: where the robot
        should be at the next step, less any delay a take-over rewound the schedule by."""
        return (step + 1) * self.task.dt - self._delay_s

    def grasp_offset_m(self, q: np.ndarray) -> float:
        """How far the flange at the joints `q` (13, rad) is from where this episode's grasp puts it [m]."""
        flange = link_poses(ROBOT, full_joint_positions(np.asarray(q, dtype=float)))[FLANGE]
        grasp = self.target_pose(self._phase_start("close"))
        return float(np.linalg.norm(flange[:3, 3] - grasp[:3, 3]))

    def take_over(self, q: np.ndarray, hand_setpoint: np.ndarray, step: int | None = None,
                  restart: str | None = None) -> None:
        """Drive from here on (a correction, policy.dagger): the arm's IK restarts at the measured joints `q` (13,
        rad) and the hand's closure at `hand_setpoint` (6, rad: what the robot was last told), so the first
        set-point continues from where another controller left the robot instead of jumping to this one's path.
        With `restart` (a phase name) the schedule is delayed so that this phase starts again at control step
        `step` (a hand that did not grip by the lift closes again before lifting: the episode's end comes sooner)."""
        if restart is not None:
            if step is None:
                raise ValueError("restart needs the step it restarts at")
            self._delay_s = max(self._delay_s, (step + 1) * self.task.dt - self._phase_start(restart))
        self._ik.reset(np.asarray(q, dtype=float))
        self._hand = np.asarray(hand_setpoint, dtype=float).copy()
        self._expert_hand = self._hand.copy()
        self._offset = self.offset = 0.0

    def _phase_start(self, name: str) -> float:
        """When phase `name` starts on the schedule, without delay [s]."""
        return float(self._bounds[[p for p, _ in PHASES].index(name)])

    def _phase_at(self, t: float) -> tuple[int, float]:
        return _position(self._bounds, t)

    def target_pose(self, t: float) -> np.ndarray:
        """The flange target (4x4, world = robot base) at episode time t [s]."""
        i, u = self._phase_at(t)
        a = min_jerk(u)
        p = self._path[i] + a * (self._path[i + 1] - self._path[i])
        R = self._slerp(min_jerk(min(t / self._bounds[1], 1.0))).as_matrix() if i == 0 else self._R
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = p - R @ self._G
        return T

    def act(self, step: int, q: np.ndarray, forces_n: np.ndarray) -> np.ndarray:
        """The 13-joint set-point [rad] for control step `step`, from the measured joints and fingertip forces."""
        t = self._time(step)
        c = self.config
        i, u = self._phase_at(t)
        self.phase = PHASES[i][0]
        if self.phase == "reach" and self._preshape > 0:
            self._hand = preshape_closure(u, self._preshape)
        elif self.phase in ("approach", "reach"):
            self._hand = _OPEN.copy()
        elif self.phase in GRIP_PHASES:
            self._hand[0] = _OPEN[0]
            for dof in range(1, 6):
                f = forces_n[_FORCE_OF_DOF[dof]]
                dq = self._close_step[dof] * self._speed
                # Close until the target force; squeeze a little more if the contact slackens (the block slips).
                if f < (self._finger_target_n if self.phase == "close" else 0.5 * self._finger_target_n):
                    self._hand[dof] = min(self._hand[dof] + dq, _CLOSED[dof])
                elif (c.backoff_ratio is not None and self.phase == "close"
                      and f > c.backoff_ratio * self._finger_target_n):  # pressing too hard while closing: ease off
                    self._hand[dof] = max(self._hand[dof] - dq, _OPEN[dof])
        else:  # release, retreat
            self._hand = _OPEN.copy()
        pose = self.target_pose(t)
        if c.closure_noise == 0:
            self.expert_action = self._ik.step(pose, self._hand)
            return self.expert_action
        # Noise while closing, where a policy's closure errors break the block: drawn over the close's first part,
        # faded out smoothly over the rest, so the sent closure never jumps and the lift starts without it.
        a = math.exp(-self.task.dt / c.closure_noise_tau_s)
        closing = self.phase == "close"
        kick = c.closure_noise * math.sqrt(1 - a * a) * self._rng.standard_normal() if closing else 0.0
        self._offset = a * self._offset + kick if closing else 0.0
        fade = 1.0 - min_jerk((u - c.closure_noise_until) / (1.0 - c.closure_noise_until))
        self.offset = self._offset * fade if closing else 0.0
        sent = self._hand.copy()
        sent[1:] = np.clip(sent[1:] + self.offset * (_CLOSED[1:] - _OPEN[1:]), _OPEN[1:], _CLOSED[1:])
        q = self._ik.step(pose, sent)
        self.expert_action = q.copy()
        if self.phase in ("close", "lift", "carry", "lower"):
            # the same arm; the hand as the demonstrator means it, through the IK's rate limit as a noise-free
            # set-point goes (from the last expert action: they part only while the hand holds)
            lim = self._ik.max_hand_step
            self._expert_hand = self._expert_hand + np.clip(self._hand - self._expert_hand, -lim, lim)
            self.expert_action[_N_ARM:] = self._expert_hand
        self._expert_hand = self.expert_action[_N_ARM:].copy()
        return q


__all__ = ["CLOSING", "GRIP_PHASES", "HAND", "LEGACY_PRESHAPE", "PHASES", "ScriptedConfig", "ScriptedPickPlace",
           "broke_in", "check_preshape_task", "closure_lead_rad", "grasp_point_m", "hand_rotation", "min_jerk",
           "path_distance_m", "preshape_closure", "reach_lead_rad", "reach_offset_m", "reach_path_m",
           "resolve_preshape", "schedule_phase", "schedule_position", "untouched_reach"]
