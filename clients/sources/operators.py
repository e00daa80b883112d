"""Simulated operators of different skill for the demonstration study's dry run and its tests.

An `OperatorSource` is a hand source (clients.sources.HandSource) that performs the paper's pick-and-place on the
simulated robot through the server, like a person watching the scene:
- it sees the block (RobotStateMsg.objects, robot base frame) and where the twin's flange is when it starts
  (TwinSetpoint), and plans a side pinch: hand horizontal, fingers pointing forward (+x), thumb opposed, the block
  between the thumb and the index / middle fingers; reach above it, descend, close, lift, carry over the basket,
  lower, release, retreat;
- its skill (`SkillModel`) adds physiological tremor (a sum of sines near 9 Hz on position and flexion), path noise
  (random offsets of the waypoints, the grasp point included), timing (segment durations scaled and jittered), a
  closing rate and a reaction time;
- it grasps by **feel**: closes until the newest glove duty it received (HapticCommand.duty, max over the
  fingers) reaches its threshold, then stops closing after its reaction time (only possible with feedback on:
  with zero duty it closes all the way); by **servo**, as a person handling a fragile object does: closes fast to
  `PRESHAPE` of the closure it would judge enough by eye, then slowly until it feels contact on both sides of the
  pinch (thumb, and index or middle), then regulates the closure so that the duty it feels there (`reaction_s`
  late, the weaker side's) settles at its threshold, and holds it regulated while carrying (with zero duty it never
  feels contact and closes all the way, slowly); by **fingers**, the servo finger by finger, as a force-feedback
  glove lets a person feel each finger's resistance: the thumb, the index and the middle finger (the ring and the
  pinky follow the middle) each close to the preshape, then slowly until that finger feels contact, then regulate
  on that finger's felt duty, so no finger goes on pushing because another has not touched yet; or by **sight**:
  closes to a flexion it judges enough by eye (its own, noisy, fixed level).

Geometry (robot base frame, metres): the clutch maps hand motion 1:1 (`scale`), so a flange goal p becomes the
OpenXR hand position START + R^T (p - p_flange0) / scale with R = R_XR_TO_ROBOT, and a goal orientation R_g the
hand rotation R^T (R_g R_flange0^T) R. The anchor (hand at START, flange at p_flange0) is where the server engaged.

Thread model: `on_haptics` / `on_setpoint` / `on_robot_state` run on Zenoh's threads and only store the newest
value (atomic attribute writes); `sample()` runs on the client's loop thread.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Literal, get_args

import numpy as np

from clients.sources import HandSample
from teleserver.haptics.glove import force_to_duty

R_XR_TO_ROBOT = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # teleserver.twin.mapping
START_XR = np.array([0.0, 1.10, -0.35])  # m, OpenXR: the hand's rest pose in front of the chest (the anchor)
# Hand orientation of the side pinch in the base frame: hand x up (+z), thumb side (hand y) to -y, fingers (hand z)
# forward (+x); then turned about z by the block's yaw so the pinch faces a pair of block faces.
PINCH_BASE = np.column_stack([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])
PINCH_PITCH_RAD = 0.05  # fingers tilted down: keeps the wrist (link5) off the table
# The pinch point in the hand frame (link_eef): between the opposed thumb and the index / middle pads [m].
PINCH_POINT_HAND = np.array([-0.01, 0.08, 0.115])
# fingers: a precision pinch, the block nearer the fingertips and lower in the hand (the scripted demonstrator's
# grasp point, policy.scripted.ScriptedConfig.grasp_point). With PINCH_POINT_HAND the middle finger met the
# block's top edge and pressed 2.2 N at the lift's onset (a 0.43 N grip before it); with this one it did not.
PRECISION_PINCH_POINT_HAND = np.array([-0.025, 0.075, 0.13])
# (Yawing the hand like the demonstrator, 70 deg, reached the far blocks (x > 0.46 m: seeds 105, 107, never
# touched with the fingers ahead) but missed the basket: heavy 4/8 with feedback instead of 7/8. Not kept.)
FINGER_SHARE = 0.82  # finger flexion per unit of grasp closure (the thumb gets 1): 1.2 rad of 1.47 when fully closed
BASKET_XY = (0.42, 0.26)  # m, teleserver.sim.scene.SceneConfig.basket_center
BASKET_RELEASE_Z = 0.11  # m, block centre height when releasing over the basket (rim at 0.07)
LIFT_M = 0.10  # m above the grasp

Grasp = Literal["feel", "servo", "fingers", "sight"]
GRASPS: tuple[str, ...] = get_args(Grasp)
Pinch = Literal["precision", "palm"]
# servo: the visually guided approach ends at this fraction of the sight closure; then it closes at SQUEEZE_RATIO
# of its closing rate, and the felt duty above CONTACT_DUTY is contact (a light touch on the glove's vibration).
# It lifts once the felt duty has stayed within SETTLE_BAND of its threshold for hold_s (a firm grip by feel), or
# SETTLE_GIVE_UP_S after contact whatever it feels.
PRESHAPE, SQUEEZE_RATIO, CONTACT_DUTY, SETTLE_BAND, SETTLE_GIVE_UP_S = 0.75, 0.25, 0.1, 0.15, 3.0
# fingers: the thumb opposes the index and the middle finger together, so in a balanced pinch it presses their sum:
# twice one finger's force, sqrt(2) x its duty (duty = sqrt(force / n), teleserver.haptics.glove). Each finger's
# threshold is the operator's x this (thumb, index, middle).
THUMB_DUTY_SHARE = np.array([math.sqrt(2.0), 1.0, 1.0])
# fingers: the fast, visually guided approach ends here (x the sight closure), well before contact: the fingers
# touch at ~0.6-0.7 of the closure, and at the full closing rate PRESHAPE's 0.75 x ~0.85 met the block too fast
# (2.2 N at the impact, over a 2.1 N limit). The scripted demonstrator's preshape is 0.5 too.
FINGERS_PRESHAPE = 0.5
MAX_FINGER_DUTY = 0.9  # fingers: no finger's threshold above this (duty saturates at 1)
MAX_CLOSURE_DT_S = 0.05  # fingers: the closure integrates at most this much time per sample
_RELEASE = 3  # index of the release segment in _Plan.after (0 lift, 1 carry, 2 lower, 3 release, 4 retreat)


@dataclass(frozen=True)
class SkillModel:
    """How a (simulated) person moves and grasps. Lengths in m, times in s, flexion / duty in [0, 1]."""

    name: str
    tremor_m: float  # amplitude of the hand's tremor (per axis)
    tremor_flexion: float  # amplitude of the fingers' tremor
    tremor_hz: float  # centre frequency of the tremor
    path_noise_m: float  # sd of the random offset of each transit waypoint
    grasp_noise_m: float  # sd of the grasp point's offset (depth and height in the pinch plane)
    duration_scale: float  # >= 1 slower than the nominal motion
    timing_jitter: float  # relative sd of each segment's duration
    close_rate: float  # grasp closure per second
    reaction_s: float  # feel: from the duty reaching the threshold to the fingers stopping
    duty_threshold: float  # feel: the duty at which it means to stop closing
    duty_threshold_sd: float
    sight_closure: float  # sight: the closure it judges enough by eye
    sight_closure_sd: float

    def __post_init__(self) -> None:
        for n in ("tremor_m", "tremor_flexion", "path_noise_m", "grasp_noise_m", "timing_jitter", "reaction_s",
                  "duty_threshold_sd", "sight_closure_sd"):
            v = getattr(self, n)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"SkillModel.{n} must be finite and >= 0, got {v!r}")
        if not 0 < self.tremor_hz <= 30:
            raise ValueError(f"tremor_hz must be in (0, 30], got {self.tremor_hz}")
        if not 0.5 <= self.duration_scale <= 5:
            raise ValueError(f"duration_scale must be in [0.5, 5], got {self.duration_scale}")
        if not 0 < self.close_rate <= 5:
            raise ValueError(f"close_rate must be in (0, 5] per s, got {self.close_rate}")
        if not 0 < self.duty_threshold < 1:
            raise ValueError(f"duty_threshold must be in (0, 1), got {self.duty_threshold}")
        if not 0 < self.sight_closure <= 1:
            raise ValueError(f"sight_closure must be in (0, 1], got {self.sight_closure}")


# Experts: steadier, faster to react, a light and consistent touch; beginners: shakier, slower, they press harder
# and less consistently. The figures are a model, chosen so the simulated study has the paper's shape.
SKILLS: dict[str, SkillModel] = {
    "expert": SkillModel("expert", tremor_m=0.0005, tremor_flexion=0.004, tremor_hz=9.0, path_noise_m=0.004,
                         grasp_noise_m=0.002, duration_scale=1.0, timing_jitter=0.05, close_rate=0.45,
                         reaction_s=0.15, duty_threshold=0.68, duty_threshold_sd=0.03, sight_closure=0.82,
                         sight_closure_sd=0.02),
    "intermediate": SkillModel("intermediate", tremor_m=0.001, tremor_flexion=0.008, tremor_hz=9.0,
                               path_noise_m=0.007, grasp_noise_m=0.003, duration_scale=1.15, timing_jitter=0.1,
                               close_rate=0.5, reaction_s=0.2, duty_threshold=0.7, duty_threshold_sd=0.05,
                               sight_closure=0.85, sight_closure_sd=0.03),
    "beginner": SkillModel("beginner", tremor_m=0.0015, tremor_flexion=0.012, tremor_hz=8.0, path_noise_m=0.01,
                           grasp_noise_m=0.003, duration_scale=1.3, timing_jitter=0.15, close_rate=0.5,
                           reaction_s=0.25, duty_threshold=0.72, duty_threshold_sd=0.06, sight_closure=0.88,
                           sight_closure_sd=0.04),
}


def get_skill(name: str | SkillModel) -> SkillModel:
    if isinstance(name, SkillModel):
        return name
    try:
        return SKILLS[name]
    except KeyError:
        raise ValueError(f"unknown operator skill {name!r}; known: {sorted(SKILLS)}") from None


@dataclass(frozen=True)
class OperatorConfig:
    skill: str | SkillModel = "expert"
    grasp: Grasp = "sight"
    seed: int = 0  # this episode's randomness (noise, timing, threshold)
    settle_s: float = 0.8  # rest at the anchor before moving (the server engages meanwhile)
    scale: float = 1.0  # the server's clutch scale (robot m per hand m)
    hold_s: float = 0.4  # keep the closure this long before lifting
    place: bool = True  # carry the block to the basket and release it; False: lift it and hold (short episodes)
    # feel / servo / fingers: the duty it means to stop at, x this (< 1: a gentler touch, as for a block it knows to be
    # fragile). By sight it cannot see force, so its closure is what it judges enough to hold the block, care or not.
    care: float = 1.0
    # fingers: the summed grip [N] it means to press, judged from how fragile the block looks (the fragile block's
    # colour shows its limit); its per-finger duty threshold follows (the thumb twice a finger's force, each
    # finger's duty = teleserver.haptics.glove.force_to_duty of its force, with the skill's relative noise).
    # None: the skill's duty threshold x care.
    grip_n: float | None = None
    # Where the block sits in the hand: "precision" (nearer the fingertips, PRECISION_PINCH_POINT_HAND) or "palm"
    # (PINCH_POINT_HAND); None: precision for the fingers grasp, palm for the others. A study comparing a
    # fingers grasp with one by sight gives both the same pinch, so that only the feedback differs.
    pinch: Pinch | None = None

    def __post_init__(self) -> None:
        get_skill(self.skill)
        if self.grasp not in GRASPS:
            raise ValueError(f"grasp must be one of {', '.join(GRASPS)}, got {self.grasp!r}")
        if not 0 < self.scale <= 10:
            raise ValueError(f"scale must be in (0, 10], got {self.scale}")
        if self.settle_s < 0 or self.hold_s < 0:
            raise ValueError("settle_s and hold_s must be >= 0")
        if not 0 < self.care <= 1:
            raise ValueError(f"care must be in (0, 1], got {self.care}")
        if self.pinch is not None and self.pinch not in get_args(Pinch):
            raise ValueError(f"pinch must be one of {', '.join(get_args(Pinch))} or None, got {self.pinch!r}")
        if self.grip_n is not None and not (math.isfinite(self.grip_n) and 0 < self.grip_n <= 20):
            raise ValueError(f"grip_n must be in (0, 20] N, got {self.grip_n}")
        if self.grip_n is not None and self.grasp != "fingers":
            raise ValueError(f"grip_n is the fingers grasp's summed grip; grasp {self.grasp!r} stops at its duty "
                             "threshold x care")


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    from teleserver.robot.transforms import matrix_to_quat

    w, x, y, z = matrix_to_quat(R)
    return np.array([x, y, z, w])


def block_yaw(quat_wxyz: np.ndarray) -> float:
    """The block's yaw about +z [rad], folded into [-pi/4, pi/4) (a cube's faces repeat every quarter turn)."""
    R = _quat_wxyz_to_matrix(quat_wxyz)
    yaw = math.atan2(R[1, 0], R[0, 0])
    return (yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4


def min_jerk(u: float) -> float:
    u = min(max(u, 0.0), 1.0)
    return u**3 * (10 - 15 * u + 6 * u * u)


@dataclass
class GraspLog:
    """What happened in the grasp (for diagnostics and tests)."""

    felt_at_s: float | None = None  # feel: when the duty first reached the threshold (source time)
    stopped_closure: float | None = None  # where closing stopped
    threshold: float = float("nan")
    max_duty: float = 0.0
    haptics_received: int = 0


@dataclass
class _Plan:
    t0: float  # source time the motion starts
    R_goal: np.ndarray  # (3, 3) flange orientation of the pinch, base frame
    segments: list[tuple[np.ndarray, float]] = field(default_factory=list)  # (flange goal (3,), duration) before
    after: list[tuple[np.ndarray, float, float]] = field(default_factory=list)  # (goal, duration, closure) after


class OperatorSource:
    """A simulated operator (see the module docstring). `done` turns True once it has retreated after release."""

    def __init__(self, config: OperatorConfig | None = None) -> None:
        self.config = config or OperatorConfig()
        self.skill = get_skill(self.config.skill)
        rng = np.random.default_rng(self.config.seed)
        self._rng = rng
        sk = self.skill
        self._tremor_phase = rng.uniform(0, 2 * math.pi, size=(2, 4))
        self._tremor_f = sk.tremor_hz * np.array([1.0, 1.37])
        self.threshold = float(np.clip(rng.normal(sk.duty_threshold * self.config.care, sk.duty_threshold_sd),
                                       0.05, 0.95))
        if self.config.grip_n is not None:  # the same draw of its noise, relative
            finger_duty = float(force_to_duty(np.array([self.config.grip_n / 4]))[0])
            self.threshold = float(np.clip(finger_duty * self.threshold / (sk.duty_threshold * self.config.care),
                                           0.05, 0.95))
        self.sight_closure = float(np.clip(rng.normal(sk.sight_closure, sk.sight_closure_sd), 0.5, 1.0))
        self._duty: np.ndarray | None = None
        self._felt: deque[tuple[float, float]] = deque()  # servo: (source time, max duty) it received, to feel late
        self._contact = False  # servo: it has felt the block
        self._settled_since: float | None = None  # servo: since when the felt duty is near its threshold
        # fingers: the closure of the thumb, index and middle finger, what each felt, since when each touches
        self._closures = np.zeros(3)
        self._felt_fingers: deque[tuple[float, np.ndarray]] = deque()
        self._touching = np.zeros(3, dtype=bool)
        self._flange: tuple[np.ndarray, np.ndarray] | None = None  # (position (3,), quaternion wxyz)
        self._block: np.ndarray | None = None  # (7,)
        self._plan: _Plan | None = None
        self._anchor: tuple[np.ndarray, np.ndarray] | None = None  # flange position, rotation at the start
        self._closure = 0.0
        self._close_started: float | None = None
        self._close_done: float | None = None
        self._last_t: float | None = None
        self._first_t: float | None = None
        self.log = GraspLog(threshold=self.threshold)
        self.phase = "waiting"
        self.done = False
        self.rejected = 0
        self._subs: list = []

    # -- what the operator perceives (Zenoh threads: store the newest only) -----------------------------------
    def on_haptics(self, msg) -> None:
        """A HapticCommand: the glove's duty, what a feel-grasp closes on."""
        self._duty = np.asarray(msg.duty, dtype=float)
        self.log.haptics_received += 1

    def on_setpoint(self, msg) -> None:
        """A TwinSetpoint: where the flange is (the anchor of the plan)."""
        self._flange = (np.asarray(msg.flange_position, dtype=float), np.asarray(msg.flange_quaternion, dtype=float))

    def on_robot_state(self, msg) -> None:
        """A RobotStateMsg: the block's pose (what the operator sees)."""
        if msg.objects and "block" in msg.objects:
            self._block = np.asarray(msg.objects["block"], dtype=float)

    def attach(self, session, keys) -> None:
        """teleclient's hook: subscribe to what this operator perceives (glove, robot state, set-point)."""
        from teleproto.messages import HapticCommand, ProtocolError, RobotStateMsg, TwinSetpoint

        def feed(cls, fn):
            def on_sample(sample) -> None:
                try:
                    fn(cls.decode(sample.payload.to_bytes()))
                except ProtocolError:
                    self.rejected += 1  # a bad message is dropped, never fatal
            return on_sample

        self._subs = [session.declare_subscriber(keys.haptics, feed(HapticCommand, self.on_haptics)),
                      session.declare_subscriber(keys.robot_state, feed(RobotStateMsg, self.on_robot_state)),
                      session.declare_subscriber(keys.setpoint, feed(TwinSetpoint, self.on_setpoint))]

    def detach(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._subs = []

    # -- planning ------------------------------------------------------------------------------------------
    def _dur(self, nominal_s: float) -> float:
        sk = self.skill
        return max(0.2, nominal_s * sk.duration_scale * (1 + self._rng.normal(0, sk.timing_jitter)))

    def _noisy(self, p: np.ndarray) -> np.ndarray:
        return p + self._rng.normal(0, self.skill.path_noise_m, 3)

    def _make_plan(self, t: float) -> _Plan:
        assert self._flange is not None and self._block is not None
        p_f0, q_f0 = self._flange
        self._anchor = (p_f0.copy(), _quat_wxyz_to_matrix(q_f0))
        blk = self._block
        precision = self.config.pinch == "precision" or (self.config.pinch is None and self.config.grasp == "fingers")
        R_g = _rz(block_yaw(blk[3:])) @ _ry(PINCH_PITCH_RAD) @ PINCH_BASE
        # Grasp point error: in depth (along the fingers) and height, never sideways into the fingers.
        err = R_g @ np.array([self._rng.normal(0, self.skill.grasp_noise_m), 0.0,
                              self._rng.normal(0, self.skill.grasp_noise_m)])
        pinch = PRECISION_PINCH_POINT_HAND if precision else PINCH_POINT_HAND
        grasp = blk[:3] + err - R_g @ pinch
        above = grasp + np.array([0.0, 0.0, LIFT_M])
        basket = np.array([BASKET_XY[0], BASKET_XY[1], BASKET_RELEASE_Z]) - R_g @ pinch
        plan = _Plan(t0=t, R_goal=R_g)
        plan.segments = [(self._noisy(above), self._dur(1.6)), (grasp, self._dur(1.3))]
        plan.after = [(above, self._dur(1.1), 1.0)]
        if self.config.place:
            plan.after += [(self._noisy(basket + [0, 0, 0.05]), self._dur(1.6), 1.0), (basket, self._dur(0.8), 1.0),
                           (basket, self._dur(0.7), 0.0), (basket + [0.0, 0.0, 0.10], self._dur(0.9), 0.0)]
        else:
            plan.after.append((above, self.config.hold_s, 1.0))  # hold the block up, still grasped
        return plan

    # -- the hand ------------------------------------------------------------------------------------------
    def _tremor(self, t: float) -> tuple[np.ndarray, float]:
        s = np.sin(2 * math.pi * self._tremor_f[:, None] * t + self._tremor_phase)  # (2, 4)
        w = s.sum(axis=0) / 2
        return self.skill.tremor_m * w[:3], self.skill.tremor_flexion * float(w[3])

    def _to_hand(self, p_goal: np.ndarray, closure: float | np.ndarray, t: float) -> HandSample:
        """`closure`: the grasp's (scalar), or the thumb's, index's and middle's (3,) (ring and pinky follow the
        middle)."""
        assert self._anchor is not None and self._plan is not None
        p_f0, R_f0 = self._anchor
        R = R_XR_TO_ROBOT
        tremor_p, tremor_f = self._tremor(t)
        pos = START_XR + R.T @ (p_goal - p_f0) / self.config.scale + tremor_p
        R_xr = R.T @ (self._plan.R_goal @ R_f0.T) @ R
        c = np.broadcast_to(np.asarray(closure, dtype=float), (3,))
        c = np.clip(c + np.where(c > 0, tremor_f, 0.0), 0.0, 1.0)
        flexion = np.array([c[0], FINGER_SHARE * c[1], FINGER_SHARE * c[2], FINGER_SHARE * c[2], FINGER_SHARE * c[2]])
        return HandSample(pos, _matrix_to_quat_xyzw(R_xr), flexion, thumb_abduction=1.0, engaged=True)

    def _rest(self) -> HandSample:
        return HandSample(START_XR.copy(), np.array([0.0, 0.0, 0.0, 1.0]), np.zeros(5), thumb_abduction=1.0,
                          engaged=True)

    def _along(self, segs: list, t: float, start: np.ndarray) -> tuple[np.ndarray, int]:
        """Position along min-jerk segments t seconds after their start; the index of the current segment."""
        prev = start
        for i, seg in enumerate(segs):
            goal, dur = seg[0], seg[1]
            if t <= dur:
                return prev + min_jerk(t / dur) * (goal - prev), i
            t -= dur
            prev = goal
        return prev, len(segs)

    def _felt_duty(self, t: float) -> float:
        """servo: the grip it feels now: the duty received reaction_s ago (0 before any) on the weaker side of the
        pinch, the thumb or the stronger of the index and middle fingers (a thumb pushing the block alone is no
        grip)."""
        duty = self._duty
        grip = 0.0 if duty is None else float(min(duty[0], max(duty[1], duty[2])))
        self._felt.append((t, grip))
        while len(self._felt) > 1 and self._felt[1][0] <= t - self.skill.reaction_s:
            self._felt.popleft()
        when, felt = self._felt[0]
        return felt if when <= t - self.skill.reaction_s else 0.0

    def _servo(self, t: float, dt: float, holding: bool) -> float:
        """servo: one step of the closure (see the module docstring); `holding`: carrying, regulation only.
        Returns the duty it feels now."""
        sk = self.skill
        felt = self._felt_duty(t)
        if felt >= CONTACT_DUTY and not self._contact:
            self._contact = True
            self.log.felt_at_s = t
        if self._contact:  # proportional to the felt error, at most the squeeze rate either way
            rate = SQUEEZE_RATIO * sk.close_rate * float(np.clip((self.threshold - felt) / self.threshold, -1, 1))
        elif holding:
            rate = 0.0
        else:
            rate = sk.close_rate if self._closure < PRESHAPE * self.sight_closure else SQUEEZE_RATIO * sk.close_rate
        self._closure = float(np.clip(self._closure + rate * dt, 0.0, 1.0))
        return felt

    def _felt_by_finger(self, t: float) -> np.ndarray:
        """fingers: the duties of the thumb, index and middle finger as received reaction_s ago (0 before any)."""
        duty = self._duty
        now = np.zeros(3) if duty is None else np.asarray(duty[:3], dtype=float).copy()
        self._felt_fingers.append((t, now))
        while len(self._felt_fingers) > 1 and self._felt_fingers[1][0] <= t - self.skill.reaction_s:
            self._felt_fingers.popleft()
        when, felt = self._felt_fingers[0]
        return felt if when <= t - self.skill.reaction_s else np.zeros(3)

    def _servo_fingers(self, t: float, dt: float, holding: bool) -> np.ndarray:
        """fingers: one step of each finger's closure (the servo's rule, finger by finger). Returns what each
        feels now."""
        sk = self.skill
        felt = self._felt_by_finger(t)
        newly = (felt >= CONTACT_DUTY) & ~self._touching
        if newly.any() and self.log.felt_at_s is None:
            self.log.felt_at_s = t
        self._touching |= newly
        squeeze = SQUEEZE_RATIO * sk.close_rate
        thr = self.finger_thresholds
        err = (thr - felt) / thr
        # Below its threshold a touching finger squeezes on; above it by more than the settle band it opens in
        # proportion; in between it holds still ("firm enough"). Correcting both ways on a duty felt a reaction
        # time late made a limit cycle (the grip swinging 0.8-1.5 N until the give-up lifted it).
        regulate = np.where(err > 0, squeeze, np.where(err < -SETTLE_BAND, squeeze * np.clip(err, -1, 0), 0.0))
        approach = np.where(self._closures < FINGERS_PRESHAPE * self.sight_closure, sk.close_rate, squeeze)
        rate = np.where(self._touching, regulate, 0.0 if holding else approach)
        self._closures = np.clip(self._closures + rate * dt, 0.0, 1.0)
        return felt

    def _close(self, t: float, dt: float) -> bool:
        """Advance the closure by dt; True when the grasp is complete (closed and held hold_s)."""
        sk, log = self.skill, self.log
        duty = self._duty
        if duty is not None:
            log.max_duty = max(log.max_duty, float(np.max(duty)))
        if self.config.grasp == "fingers":  # complete: every finger firm for hold_s, else closed, else give up
            felt = self._servo_fingers(t, dt, holding=False)
            thr = self.finger_thresholds
            near = bool(self._touching.all() and (felt >= (1 - SETTLE_BAND) * thr).all()
                        and (felt <= (1 + SETTLE_BAND) * thr).all())
            self._settled_since = None if not near else t if self._settled_since is None else self._settled_since
            done = ((self._settled_since is not None and t - self._settled_since >= self.config.hold_s)
                    or bool((self._closures >= 1.0).all())
                    or (log.felt_at_s is not None and t - log.felt_at_s >= SETTLE_GIVE_UP_S))
            if done and self._close_done is None:
                self._close_done = t
                log.stopped_closure = float(self._closures.mean())
            return done
        if self.config.grasp == "servo":  # complete: a firm grip felt for hold_s, else fully closed, else give up
            felt = self._servo(t, dt, holding=False)
            near = self._contact and abs(felt - self.threshold) <= SETTLE_BAND * self.threshold
            self._settled_since = None if not near else t if self._settled_since is None else self._settled_since
            done = ((self._settled_since is not None and t - self._settled_since >= self.config.hold_s)
                    or self._closure >= 1.0 or (self._contact and t - log.felt_at_s >= SETTLE_GIVE_UP_S))
            if done and self._close_done is None:
                self._close_done = t
                log.stopped_closure = self._closure
            return done
        stopping = False
        if self.config.grasp == "feel":
            if log.felt_at_s is None and duty is not None and float(np.max(duty)) >= self.threshold:
                log.felt_at_s = t
            stopping = log.felt_at_s is not None and t - log.felt_at_s >= sk.reaction_s
            target = 1.0
        else:
            target = self.sight_closure
        if not stopping and self._closure < target:
            self._closure = min(target, self._closure + sk.close_rate * dt)
        elif self._close_done is None:
            self._close_done = t
            log.stopped_closure = self._closure
        return self._close_done is not None and t - self._close_done >= self.config.hold_s

    @property
    def finger_thresholds(self) -> np.ndarray:
        """fingers: the duty each of the thumb, index and middle finger regulates to: the threshold x
        THUMB_DUTY_SHARE, all scaled down so that none exceeds MAX_FINGER_DUTY (the glove's duty saturates at 1,
        so a higher target is never felt reached and that finger would squeeze on for good)."""
        thr = self.threshold * THUMB_DUTY_SHARE
        return thr * min(1.0, MAX_FINGER_DUTY / float(thr.max()))

    @property
    def closure(self) -> float | np.ndarray:
        """The grasp's closure in [0, 1]: one value, or (fingers) the thumb's, index's and middle's."""
        return self._closures.copy() if self.config.grasp == "fingers" else self._closure

    def sample(self, t: float) -> HandSample:
        dt = 0.0 if self._last_t is None else max(0.0, t - self._last_t)
        if self.config.grasp == "fingers":
            # at most MAX_CLOSURE_DT_S per sample: after a stall of this process (the simulation stalls with it)
            # the fingers go on from where they were instead of jumping a second's worth
            dt = min(dt, MAX_CLOSURE_DT_S)
        self._last_t = t
        if self._first_t is None:
            self._first_t = t
        if self._plan is None:
            if self._flange is None or self._block is None or t - self._first_t < self.config.settle_s:
                return self._rest()
            self._plan = self._make_plan(t)
            self.phase = "reach"
        plan = self._plan
        assert self._anchor is not None
        start = self._anchor[0]
        tau = t - plan.t0
        reach_s = sum(d for _, d in plan.segments)
        if tau < reach_s:
            p, _ = self._along(plan.segments, tau, start)
            return self._to_hand(p, 0.0, t)
        grasp_p = plan.segments[-1][0]
        if self.phase in ("reach", "close"):
            self.phase = "close"
            if not self._close(t, dt):
                return self._to_hand(grasp_p, self.closure, t)
            self.phase = "transport"
            self._close_started = t  # the transport's start
        assert self._close_started is not None
        tau = t - self._close_started
        p, i = self._along(plan.after, tau, grasp_p)
        if i >= len(plan.after):
            self.phase, self.done = "done", True
            return self._to_hand(p, 0.0 if self.config.place else self.closure, t)
        # Closure: held while carrying (servo, fingers: still regulated on the felt duty), opened smoothly over the
        # release.
        if plan.after[i][2] > 0:
            if self.config.grasp == "servo":
                self._servo(t, dt, holding=True)
            elif self.config.grasp == "fingers":
                self._servo_fingers(t, dt, holding=True)
            c = self.closure
        else:
            u = tau - sum(d for _, d, _ in plan.after[:i])
            c = self.closure * (1 - min_jerk(u / plan.after[i][1])) if i == _RELEASE else 0.0
        if i >= _RELEASE:
            self.phase = "release"
        return self._to_hand(p, c, t)

    def close(self) -> None:
        pass


def operator_for(skill: str, grasp: Grasp, seed: int, **kw) -> OperatorSource:
    """Shorthand: an operator of `skill` grasping by `grasp`, episode randomness from `seed`."""
    return OperatorSource(replace(OperatorConfig(), skill=skill, grasp=grasp, seed=seed, **kw))
