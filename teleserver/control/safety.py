"""The last check between the twin and the robot driver: every 13-joint set-point passes through here.

Rules, in order (joints [rad], 13-vector order of :data:`teleserver.robot.robot.JOINT_NAMES`):
1. a command of the wrong shape or with a non-finite entry is rejected: the result is q_prev (hold);
2. each joint is clamped to its position limits;
3. each joint's change from q_prev is bounded by velocity * velocity_scale / rate_hz (robot.safe_joint_velocity:
   arm, the vendor's planner-safe xarm7.SAFE_JOINT_VELOCITY; hand, 0.7 x the joint's rated velocity);
4. if the flange position (vendor DH forward kinematics, robot base frame) is outside the workspace box, the
   command is rejected: the result is q_prev (hold). Exception: when q_prev's flange is itself outside the box, a
   command that brings it strictly closer to the box is accepted, so the arm can always be brought back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from teleserver.robot.kinematics import xarm7_dh_flange
from teleserver.robot.robot import N_JOINTS, joint_limits, safe_joint_velocity

_N_ARM = 7

REASON_OK = ""
REASON_MALFORMED = "command is malformed (wrong shape or non-finite)"
REASON_WORKSPACE = "flange would leave the workspace box"


@dataclass(frozen=True)
class SafetyConfig:
    """rate_hz: command rate [Hz] (the step bound is per call, so it must match the caller's tick).
    velocity_scale: fraction (0, 1] of the joint velocity limits allowed per tick.
    workspace_lower / workspace_upper: the flange position box [m] in the robot base frame (x, y, z)."""

    rate_hz: float = 120.0
    velocity_scale: float = 1.0
    workspace_lower: tuple[float, float, float] = (-0.1, -0.6, 0.02)
    workspace_upper: tuple[float, float, float] = (0.75, 0.6, 0.9)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and 1.0 <= self.rate_hz <= 10_000.0):
            raise ValueError(f"rate_hz must be in [1, 10000] Hz, got {self.rate_hz}")
        if not (math.isfinite(self.velocity_scale) and 0 < self.velocity_scale <= 1):
            raise ValueError(f"velocity_scale must be in (0, 1], got {self.velocity_scale}")
        lo, hi = (np.asarray(b, dtype=float) for b in (self.workspace_lower, self.workspace_upper))
        if lo.shape != (3,) or hi.shape != (3,):
            raise ValueError("workspace_lower and workspace_upper must be (x, y, z) triples")
        if not (np.isfinite(lo).all() and np.isfinite(hi).all() and (lo < hi).all()):
            raise ValueError(f"workspace box must be finite with lower < upper, got {tuple(lo)} .. {tuple(hi)}")

    def max_step(self) -> np.ndarray:
        """(13,) largest change of each joint per call [rad]."""
        return safe_joint_velocity() * self.velocity_scale / self.rate_hz


@dataclass(frozen=True)
class SafetyResult:
    """q: (13,) the command to send [rad]; clamped: (13,) bool, joints changed by rule 2 or 3;
    rejected: the command was replaced by q_prev; reason: why it was rejected ("" if not)."""

    q: np.ndarray
    clamped: np.ndarray
    rejected: bool
    reason: str


@dataclass
class SafetyCounters:
    """Calls to filter(), calls with at least one clamped joint, and rejections by cause."""

    filtered: int = 0
    clamped: int = 0
    rejected_nonfinite: int = 0  # also counts wrong shapes
    rejected_workspace: int = 0


class SafetyFilter:
    """Stateless apart from its counters: the caller passes the last command actually sent as q_prev."""

    def __init__(self, config: SafetyConfig | None = None) -> None:
        self.config = config if config is not None else SafetyConfig()
        lim = joint_limits()
        self._lower, self._upper = lim.lower, lim.upper
        self._max_step = self.config.max_step()
        self._box_lo = np.array(self.config.workspace_lower, dtype=float)
        self._box_hi = np.array(self.config.workspace_upper, dtype=float)
        self.counters = SafetyCounters()

    def _box_distance(self, q: np.ndarray) -> float:
        """Distance [m] from q's flange position to the workspace box (0 inside)."""
        p = xarm7_dh_flange(q[:_N_ARM])[:3, 3]
        return float(np.linalg.norm(np.maximum(self._box_lo - p, 0.0) + np.maximum(p - self._box_hi, 0.0)))

    def filter(self, q_prev: np.ndarray, q_cmd: np.ndarray) -> SafetyResult:
        """The safe command to send after q_prev (13,) [rad], given the wanted command q_cmd (13,) [rad].

        Raises ValueError if q_prev itself is malformed or non-finite (the caller's state is broken).
        """
        prev = np.array(q_prev, dtype=float)
        if prev.shape != (N_JOINTS,) or not np.isfinite(prev).all():
            raise ValueError(f"q_prev must be a finite ({N_JOINTS},) vector, got shape {prev.shape}")
        self.counters.filtered += 1
        no_clamp = np.zeros(N_JOINTS, dtype=bool)

        try:
            cmd = np.array(q_cmd, dtype=float)
        except (TypeError, ValueError):
            cmd = None
        if cmd is None or cmd.shape != (N_JOINTS,) or not np.isfinite(cmd).all():
            self.counters.rejected_nonfinite += 1
            return SafetyResult(prev, no_clamp, True, REASON_MALFORMED)

        q = np.clip(cmd, self._lower, self._upper)
        # Bound the step from q_prev after the limit clamp, so there is never a jump: a q_prev outside a limit
        # (a measured value, say) is walked back at the velocity bound instead of snapped.
        q = np.clip(q, prev - self._max_step, prev + self._max_step)
        clamped = q != cmd

        d = self._box_distance(q)
        if d > 0.0 and not d < self._box_distance(prev):
            self.counters.rejected_workspace += 1
            return SafetyResult(prev, no_clamp, True, REASON_WORKSPACE)

        if clamped.any():
            self.counters.clamped += 1
        return SafetyResult(q, clamped, False, REASON_OK)
