"""The policy source of the arbitration: timestamped action chunks in, a 120 Hz set-point out.

A policy worker answers an observation (the server's RobotStateMsg, timestamp `obs_t_ns`) with a chunk of k
13-joint targets [rad]: actions[i] is meant for obs_t_ns + i * dt_s, at the policy's rate (e.g. 50 Hz, dt_s 0.02).
The server's tick asks `setpoint(now_ns)` at the control rate and gets the chunk interpolated linearly in time:

- chunk queue (ensemble_m None): the newest chunk replaces the previous one, from its first tick on;
- temporal ensembling (ensemble_m >= 0): every kept chunk that still covers now contributes, weighted exp(-m i),
  i = 0 for the oldest (ACT's scheme, applied to chunks as they arrive rather than at every policy step).

Offers are checked in order: malformed timing or joint values -> "invalid" (the server holds when it comes from the
policy in control); an older sequence number (reordered, duplicated) or an observation not newer than the newest
accepted one -> "stale" (ignored: a newer answer was already used); a chunk whose last action is already in the
past -> "expired" (ignored). When the newest chunk's last action lies more than `horizon_slack_s` in the past,
`setpoint` reports "horizon exceeded" (the worker died, hangs or lags) and the server holds.

Times are time.time_ns() values of the server's clock: obs_t_ns is the server's own state timestamp echoed back,
so no clock synchronisation with the worker is needed. Thread-safe: `offer` runs on Zenoh's threads, `setpoint` on
the tick.
"""

from __future__ import annotations

import functools
import math
import threading
from collections import deque
from dataclasses import dataclass
from typing import Literal

import numpy as np

from teleproto.messages import PolicyAction, SequenceTracker
from teleserver.robot.robot import N_JOINTS, joint_limits

OfferKind = Literal["accepted", "stale", "expired", "invalid"]


@dataclass(frozen=True)
class PolicySourceConfig:
    """blend_s: handover blend [s] (operator <-> policy, the policy resuming after a hold); 0 switches at once
    (the safety filter's per-tick step bound still applies).
    ensemble_m: >= 0: temporal ensembling weight (ACT's 0.01, the default); None: chunk queue (the newest chunk
    wins). Measured through the live server (`policy live-eval`, cpu-small Haptic-ACT, seeds 1000-1009): 9/10 with
    0.01, 0/10 with the chunk queue: a new chunk every ~35 ms restarts the policy's plan from each newest
    observation, and the arm hesitates at the block.
    horizon_slack_s: how long past the newest chunk's last action the server keeps that action before it holds.
    first_chunk_timeout_s: how long, after the policy gets control, the server waits (holding still) for a chunk.
    max_future_s: an observation stamped later than now + this is invalid (obs_t_ns is the server's own clock).
    limit_tolerance_rad: an action beyond a joint limit by more than this is invalid (within it the safety filter
    clamps): a learned policy regresses joints that its demonstrations held at a limit to a little past it (a
    cpu-small Haptic-ACT: at most 0.033 rad in its own task's rollouts, 0.20 rad at the far end of a chunk when
    driving from a state its demonstrations never saw). What it catches is gross (degrees for radians, another
    robot's arm); a wrong joint order within the ranges passes, and the safety filter bounds whatever passes.
    min_dt_s / max_dt_s: the accepted spacing of actions [s]. max_chunks: chunks kept for ensembling."""

    blend_s: float = 0.5
    ensemble_m: float | None = 0.01
    horizon_slack_s: float = 0.1
    first_chunk_timeout_s: float = 2.0
    max_future_s: float = 0.05
    limit_tolerance_rad: float = 0.5
    min_dt_s: float = 1e-3
    max_dt_s: float = 1.0
    max_chunks: int = 64

    def __post_init__(self) -> None:
        for name, lo, hi in (("blend_s", 0.0, 10.0), ("horizon_slack_s", 0.0, 10.0),
                             ("first_chunk_timeout_s", 0.01, 60.0), ("max_future_s", 0.0, 10.0),
                             ("limit_tolerance_rad", 0.0, 1.0)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"{name} must be in [{lo}, {hi}], got {v!r}")
        if self.ensemble_m is not None and not (math.isfinite(self.ensemble_m) and self.ensemble_m >= 0):
            raise ValueError(f"ensemble_m must be None or >= 0, got {self.ensemble_m}")
        if not 0 < self.min_dt_s < self.max_dt_s <= 10:
            raise ValueError(f"need 0 < min_dt_s < max_dt_s <= 10 s, got {self.min_dt_s}, {self.max_dt_s}")
        if not 1 <= self.max_chunks <= 1000:
            raise ValueError(f"max_chunks must be in [1, 1000], got {self.max_chunks}")


@dataclass(frozen=True)
class Offer:
    """What became of one offered chunk: kind and, unless accepted, why."""

    kind: OfferKind
    reason: str = ""


@dataclass(frozen=True)
class PolicySetpoint:
    """q: (13,) [rad] the policy's set-point now, or None (no chunk covers now: hold still).
    fault: why the server must hold ("" when none; None q without a fault: waiting for a first chunk).
    obs_t_ns: the observation answered by the newest chunk in use (None without one); first_use: this is the
    first set-point from that chunk (observation-to-action latency); chunks: how many chunks were combined."""

    q: np.ndarray | None
    fault: str = ""
    obs_t_ns: int | None = None
    first_use: bool = False
    chunks: int = 0


@dataclass(frozen=True)
class _Chunk:
    actions: np.ndarray  # (k, 13) rad
    dt_ns: float
    obs_t_ns: int

    @property
    def end_ns(self) -> float:
        """When the last action is meant for [ns]."""
        return self.obs_t_ns + (len(self.actions) - 1) * self.dt_ns


@functools.cache
def _limits():
    return joint_limits()


def sample_chunk(actions: np.ndarray, dt_s: float, obs_t_ns: int, now_ns: int) -> np.ndarray:
    """The chunk (k, 13) [rad], actions[i] at obs_t_ns + i dt_s, linearly interpolated at now_ns (clipped to the
    first / last action outside the chunk's span)."""
    u = (now_ns - obs_t_ns) / (dt_s * 1e9)
    k = len(actions)
    if u <= 0 or k == 1:
        return np.array(actions[0], dtype=float)
    if u >= k - 1:
        return np.array(actions[-1], dtype=float)
    i = int(u)
    f = u - i
    return (1.0 - f) * actions[i] + f * actions[i + 1]


def check_chunk(msg: PolicyAction, now_ns: int, config: PolicySourceConfig) -> str:
    """Why the chunk is invalid ("" if it is valid): timing, and joint values within the limits (+ tolerance)."""
    if not config.min_dt_s <= msg.dt_s <= config.max_dt_s:
        return f"dt_s {msg.dt_s:g} s outside [{config.min_dt_s:g}, {config.max_dt_s:g}] s"
    ahead_s = (msg.obs_t_ns - now_ns) / 1e9
    if ahead_s > config.max_future_s:
        return f"obs_t_ns is {ahead_s * 1e3:.0f} ms in the future (it must echo a state timestamp)"
    a = np.asarray(msg.actions)
    if a.ndim != 2 or a.shape[1] != N_JOINTS:
        return f"actions must be (k, {N_JOINTS}), got {a.shape}"
    lim = _limits()
    tol = config.limit_tolerance_rad
    beyond = (a < lim.lower - tol) | (a > lim.upper + tol)
    if beyond.any():
        i, j = np.argwhere(beyond)[0]
        return (f"action {i} joint {j} = {a[i, j]:.3f} rad is outside its limits "
                f"[{lim.lower[j]:.3f}, {lim.upper[j]:.3f}] by more than {tol:g} rad")
    return ""


class PolicySource:
    """The chunks of one policy worker (keep one per worker client id)."""

    def __init__(self, config: PolicySourceConfig | None = None) -> None:
        self.config = config or PolicySourceConfig()
        self._lock = threading.Lock()
        self._chunks: deque[_Chunk] = deque(maxlen=self.config.max_chunks)  # accepted, oldest first
        self._seq = SequenceTracker()
        self._newest_obs_ns: int | None = None
        self._used_obs_ns: int | None = None  # newest chunk that already produced a set-point
        self.counts = {"accepted": 0, "stale": 0, "expired": 0, "invalid": 0}

    def offer(self, msg: PolicyAction, now_ns: int) -> Offer:
        """Consider one decoded chunk received at now_ns; returns what became of it."""
        why = check_chunk(msg, now_ns, self.config)
        with self._lock:
            if why:
                return self._count(Offer("invalid", why))
            if not self._seq.observe(msg.seq, msg.t_ns):
                return self._count(Offer("stale", f"sequence number {msg.seq} is not newer than {self._seq.last_seq}"))
            if self._newest_obs_ns is not None and msg.obs_t_ns <= self._newest_obs_ns:
                return self._count(Offer("stale", f"answers an observation ({msg.obs_t_ns}) not newer than the "
                                                  f"newest chunk's ({self._newest_obs_ns})"))
            chunk = _Chunk(np.array(msg.actions, dtype=float), msg.dt_s * 1e9, msg.obs_t_ns)
            late_ms = (now_ns - chunk.end_ns) / 1e6
            if late_ms > 0:
                return self._count(Offer("expired", f"its last action was due {late_ms:.0f} ms ago"))
            self._chunks.append(chunk)
            self._newest_obs_ns = chunk.obs_t_ns
            return self._count(Offer("accepted"))

    def setpoint(self, now_ns: int) -> PolicySetpoint:
        """The policy's set-point at now_ns (the tick's clock)."""
        with self._lock:
            if not self._chunks:
                return PolicySetpoint(None)
            newest = self._chunks[-1]
            first = newest.obs_t_ns != self._used_obs_ns
            past_ms = (now_ns - newest.end_ns) / 1e6
            if past_ms > self.config.horizon_slack_s * 1e3:
                return PolicySetpoint(None, f"horizon exceeded: the newest chunk (observation {newest.obs_t_ns}) "
                                            f"ended {past_ms:.0f} ms ago", newest.obs_t_ns)
            self._used_obs_ns = newest.obs_t_ns
            m = self.config.ensemble_m
            if m is None or past_ms > 0:  # chunk queue, or only the newest's last action left (within the slack)
                self._drop_older_than(newest)
                return PolicySetpoint(self._sample(newest, now_ns), "", newest.obs_t_ns, first, 1)
            while self._chunks[0].end_ns < now_ns:  # the newest covers now, so this stops
                self._chunks.popleft()
            preds = np.stack([self._sample(c, now_ns) for c in self._chunks])  # oldest first
            w = np.exp(-m * np.arange(len(preds)))
            q = (w[:, None] * preds).sum(0) / w.sum()
            return PolicySetpoint(q, "", newest.obs_t_ns, first, len(preds))

    def reset(self) -> None:
        """Forget the chunks (e.g. the worker restarted); the sequence position too. Counters are kept."""
        with self._lock:
            self._chunks.clear()
            self._seq.reset()
            self._newest_obs_ns = self._used_obs_ns = None

    @property
    def newest_obs_ns(self) -> int | None:
        with self._lock:
            return self._newest_obs_ns

    # -- helpers (lock held) ----------------------------------------------------------------------------------
    def _count(self, offer: Offer) -> Offer:
        self.counts[offer.kind] += 1
        return offer

    def _drop_older_than(self, newest: _Chunk) -> None:
        while len(self._chunks) > 1 and self._chunks[0] is not newest:
            self._chunks.popleft()

    @staticmethod
    def _sample(c: _Chunk, now_ns: int) -> np.ndarray:
        return sample_chunk(c.actions, c.dt_ns / 1e9, c.obs_t_ns, now_ns)


__all__ = ["Offer", "PolicySetpoint", "PolicySource", "PolicySourceConfig", "check_chunk", "sample_chunk"]
