"""Handover blending: a new source takes over from the current set-point over a short time, without a jump.

When control passes from the operator to the policy (or back), the new source's set-point generally differs from
the one the robot was just told. A blend starts at the current set-point q_from and moves to the new source's
(moving) set-point q_new(t) with a smoothstep weight:

    q(t) = q_from + w(t) (q_new(t) - q_from),    w(t) = 3 u^2 - 2 u^3,  u = (t - t0) / duration, clipped to [0, 1]

so q(t0) = q_from and the blend is done (q = q_new) after `duration_s`. For a still q_new the per-tick change is at
most 1.5 |q_new - q_from| / (duration_s * rate_hz) (the smoothstep's steepest slope is 1.5): `max_blend_step`.
Pure functions and one small class; the server calls them from its tick (one thread).
"""

from __future__ import annotations

import math

import numpy as np

MAX_BLEND_S = 10.0


def smoothstep(u: float) -> float:
    """3u^2 - 2u^3 for u clipped to [0, 1]: 0 -> 0, 1 -> 1, zero slope at both ends."""
    u = min(max(u, 0.0), 1.0)
    return u * u * (3.0 - 2.0 * u)


def max_blend_step(distance: np.ndarray | float, duration_s: float, rate_hz: float) -> np.ndarray | float:
    """The largest per-tick change [same unit as distance] a blend of `duration_s` makes toward a still target
    `distance` away, at `rate_hz` ticks per second."""
    if duration_s <= 0:
        return np.abs(distance)
    return 1.5 * np.abs(distance) / (duration_s * rate_hz)


class Blend:
    """One handover: from q_from (13,) [rad] at t0_ns [ns, the caller's clock] over duration_s [s]."""

    def __init__(self, q_from: np.ndarray, t0_ns: int, duration_s: float) -> None:
        q = np.array(q_from, dtype=float)
        if q.ndim != 1 or not np.isfinite(q).all():
            raise ValueError(f"q_from must be a finite vector, got shape {q.shape}")
        if not (math.isfinite(duration_s) and 0.0 <= duration_s <= MAX_BLEND_S):
            raise ValueError(f"duration_s must be in [0, {MAX_BLEND_S}] s, got {duration_s}")
        self.q_from = q
        self.t0_ns = int(t0_ns)
        self.duration_s = float(duration_s)

    def weight(self, now_ns: int) -> float:
        """The new source's weight in [0, 1] at now_ns (1: the blend is over)."""
        if self.duration_s == 0.0:
            return 1.0
        return smoothstep((now_ns - self.t0_ns) / 1e9 / self.duration_s)

    def done(self, now_ns: int) -> bool:
        return self.weight(now_ns) >= 1.0

    def apply(self, q_new: np.ndarray, now_ns: int) -> np.ndarray:
        """The blended set-point (13,) [rad] at now_ns toward the new source's set-point q_new (13,) [rad]."""
        q = np.asarray(q_new, dtype=float)
        if q.shape != self.q_from.shape:
            raise ValueError(f"q_new has shape {q.shape}, the blend started from {self.q_from.shape}")
        w = self.weight(now_ns)
        return q.copy() if w >= 1.0 else self.q_from + w * (q - self.q_from)


__all__ = ["Blend", "MAX_BLEND_S", "max_blend_step", "smoothstep"]
