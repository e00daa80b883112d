"""Smoothing of the headset's wrist pose and finger readings: a first-order low-pass per stream.

Each update moves the estimate a fraction `1 - exp(-dt / tau)` of the way to the new reading (positions and
finger values linearly, the orientation along the shortest arc), so the filter does not depend on the frame rate.
Its latency cost, stated: a motion at constant velocity is followed about `tau` seconds late (exactly tau for
continuous input; at 72 Hz updates ~half a frame less: 24 ms for tau = 30 ms, so a 0.5 m/s hand trails by ~12 mm);
a step reaches 95 % after 3 tau (benchmarks/webxr_benchmark.py prints the lags). Tracking jitter above 1 / (2 pi tau) Hz (5 Hz at 30 ms)
is attenuated. tau = 0 passes readings through unchanged. A gap longer than `max_gap_s` restarts the filter at the
new reading, so a hand that reappears elsewhere is not dragged across the room.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SmoothingConfig:
    """Time constants [s] (0: off) and the gap [s] after which the filter restarts."""

    position_tau_s: float = 0.03
    rotation_tau_s: float = 0.03
    fingers_tau_s: float = 0.05
    max_gap_s: float = 0.2

    def __post_init__(self) -> None:
        for name in ("position_tau_s", "rotation_tau_s", "fingers_tau_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v <= 1.0):
                raise ValueError(f"{name} must be in [0, 1] s, got {v!r}")
        if not (math.isfinite(self.max_gap_s) and 0 < self.max_gap_s <= 10):
            raise ValueError(f"max_gap_s must be in (0, 10] s, got {self.max_gap_s!r}")


def _alpha(dt_s: float, tau_s: float) -> float:
    return 1.0 if tau_s <= 0 else 1.0 - math.exp(-dt_s / tau_s)


def slerp_xyzw(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    """Spherical interpolation of unit quaternions (x, y, z, w) along the shortest arc; u in [0, 1]."""
    q0, q1 = np.asarray(q0, dtype=float), np.asarray(q1, dtype=float)
    d = float(q0 @ q1)
    if d < 0:  # q and -q are the same rotation: take the short way
        q1, d = -q1, -d
    if d > 0.9995:  # nearly equal: linear is exact enough and avoids 0 / 0
        q = q0 + u * (q1 - q0)
    else:
        th = math.acos(d)
        q = (math.sin((1 - u) * th) * q0 + math.sin(u * th) * q1) / math.sin(th)
    return q / np.linalg.norm(q)


class PoseSmoother:
    """Low-pass of (wrist position (3,) m, wrist quaternion (4,) x, y, z, w, flexion (5,), thumb abduction) on
    the readings' own timestamps [s]. Not thread-safe: one producer."""

    def __init__(self, config: SmoothingConfig | None = None) -> None:
        self.config = config or SmoothingConfig()
        self._t: float | None = None
        self._pos = self._quat = self._fingers = None

    def reset(self) -> None:
        """Forget the history: the next reading passes through unchanged."""
        self._t = None

    def update(self, t_s: float, position: np.ndarray, quaternion_xyzw: np.ndarray, flexion: np.ndarray,
               thumb_abduction: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        q = np.asarray(quaternion_xyzw, dtype=float)
        q = q / np.linalg.norm(q)
        fingers = np.append(np.asarray(flexion, dtype=float), float(thumb_abduction))
        pos = np.asarray(position, dtype=float)
        c = self.config
        if self._t is None or not 0 <= t_s - self._t <= c.max_gap_s:
            self._pos, self._quat, self._fingers = pos.copy(), q, fingers
        else:
            dt = t_s - self._t
            self._pos = self._pos + _alpha(dt, c.position_tau_s) * (pos - self._pos)
            self._quat = slerp_xyzw(self._quat, q, _alpha(dt, c.rotation_tau_s))
            self._fingers = self._fingers + _alpha(dt, c.fingers_tau_s) * (fingers - self._fingers)
        self._t = t_s
        return self._pos.copy(), self._quat.copy(), self._fingers[:5].copy(), float(self._fingers[5])
