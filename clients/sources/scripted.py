"""A scripted operator: a smooth, repeatable pick-and-place-like wrist trajectory with finger closing.

Waypoints in the OpenXR frame (metres, +Y up, -Z forward), blended with minimum-jerk segments; a seed perturbs
amplitudes and timing, so runs are repeatable per seed and differ between seeds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from clients.sources import HandSample

_START = np.array([0.0, 1.10, -0.35])  # hand in front of the chest
# (offset from start [m] in the OpenXR frame, finger flexion 0..1, segment duration [s])
_PATH = (
    (np.array([0.00, 0.00, 0.00]), 0.0, 1.0),  # settle
    (np.array([0.00, -0.08, -0.10]), 0.0, 1.5),  # reach forward and down
    (np.array([0.00, -0.12, -0.12]), 0.0, 1.0),  # approach
    (np.array([0.00, -0.12, -0.12]), 0.8, 1.0),  # close the fingers
    (np.array([0.00, -0.02, -0.10]), 0.8, 1.2),  # lift
    (np.array([-0.12, -0.02, -0.06]), 0.8, 1.5),  # carry to the left (robot +y)
    (np.array([-0.12, -0.06, -0.06]), 0.8, 0.8),  # lower
    (np.array([-0.12, -0.06, -0.06]), 0.0, 0.8),  # release
    (np.array([0.00, 0.00, 0.00]), 0.0, 1.7),  # back home
)


def min_jerk(u: float) -> float:
    u = min(max(u, 0.0), 1.0)
    return u**3 * (10 - 15 * u + 6 * u * u)


@dataclass(frozen=True)
class ScriptedConfig:
    seed: int = 0
    amplitude: float = 1.0  # scales every offset
    loop: bool = True

    def __post_init__(self) -> None:
        if not 0 < self.amplitude <= 3:
            raise ValueError(f"amplitude must be in (0, 3], got {self.amplitude}")


class ScriptedSource:
    def __init__(self, config: ScriptedConfig | None = None) -> None:
        self.config = config or ScriptedConfig()
        rng = np.random.default_rng(self.config.seed)
        scale = self.config.amplitude * rng.uniform(0.8, 1.2, size=3)
        self._points = [(off * scale, flex, dur * rng.uniform(0.9, 1.1)) for off, flex, dur in _PATH]
        self.period = sum(d for _, _, d in self._points)

    def pose_at(self, t: float) -> tuple[np.ndarray, float]:
        """(wrist position (3,) OpenXR, flexion 0..1) at time t [s]."""
        t = t % self.period if self.config.loop else min(t, self.period)
        prev_off, prev_flex = self._points[0][0], self._points[0][1]
        for off, flex, dur in self._points:
            if t <= dur:
                a = min_jerk(t / dur)
                return _START + prev_off + a * (off - prev_off), prev_flex + a * (flex - prev_flex)
            t -= dur
            prev_off, prev_flex = off, flex
        return _START + prev_off, prev_flex

    def sample(self, t: float) -> HandSample:
        pos, flex = self.pose_at(t)
        flexion = np.array([flex * 0.7, flex, flex, flex, flex])
        return HandSample(pos, np.array([0.0, 0.0, 0.0, 1.0]), flexion, thumb_abduction=0.9 if flex > 0 else 0.6,
                          engaged=True)

    def close(self) -> None:
        pass
