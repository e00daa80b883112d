"""Engage / disengage (the clutch) from the headset, with no button to hold on a glove-less hand.

- Hand tracking: the right hand drives the robot, so the gesture belongs to the LEFT hand: pinch (thumb tip to
  index tip closer than `pinch_on_m`) and hold for `hold_s` toggles engaged. The pinch must open again (past
  `pinch_off_m`, hysteresis) before the next toggle, so one long pinch toggles once.
- Controllers: the right controller's grip (squeeze) button is a dead-man switch: engaged while squeezed past
  `grip_on`, released below `grip_off`.
- Nothing toggles until the control has been seen released once ("armed"): after a (re)connection or a change of
  input mode the operator must let go and engage deliberately; a pinch or squeeze already held does not engage.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class GestureConfig:
    pinch_on_m: float = 0.025
    pinch_off_m: float = 0.045
    hold_s: float = 0.6
    grip_on: float = 0.7
    grip_off: float = 0.4

    def __post_init__(self) -> None:
        if not (math.isfinite(self.pinch_on_m) and 0 < self.pinch_on_m < self.pinch_off_m <= 0.2):
            raise ValueError(f"need 0 < pinch_on_m < pinch_off_m <= 0.2 m, got {self.pinch_on_m}, {self.pinch_off_m}")
        if not (math.isfinite(self.hold_s) and 0 <= self.hold_s <= 5):
            raise ValueError(f"hold_s must be in [0, 5] s, got {self.hold_s}")
        if not (0 <= self.grip_off < self.grip_on <= 1):
            raise ValueError(f"need 0 <= grip_off < grip_on <= 1, got {self.grip_off}, {self.grip_on}")


class EngageGesture:
    """The clutch state. `update_pinch` / `update_grip` take one reading each frame; `reset` disengages."""

    def __init__(self, config: GestureConfig | None = None) -> None:
        self.config = config or GestureConfig()
        self.engaged = False
        self.toggles = 0
        self._armed = False
        self._pinch_since: float | None = None  # when the current pinch closed [s]
        self._latched = False  # this pinch already toggled

    def reset(self) -> None:
        """Disengage and disarm (a dropped connection, a change of input mode)."""
        self.engaged = self._armed = self._latched = False
        self._pinch_since = None

    def progress(self, t_s: float) -> float:
        """How far the current pinch is toward toggling, 0..1 (for the page's cue)."""
        if self._pinch_since is None or self._latched:
            return 0.0
        return 1.0 if self.config.hold_s == 0 else min(1.0, (t_s - self._pinch_since) / self.config.hold_s)

    def update_pinch(self, t_s: float, distance_m: float | None) -> bool:
        """Left-hand pinch distance [m] at time t_s [s] (None: left hand not tracked). Returns engaged."""
        c = self.config
        if distance_m is None or distance_m > c.pinch_off_m:
            self._armed = True
            self._pinch_since, self._latched = None, False
        elif distance_m < c.pinch_on_m and self._armed and not self._latched:
            if self._pinch_since is None:
                self._pinch_since = t_s
            if t_s - self._pinch_since >= c.hold_s:
                self.engaged = not self.engaged
                self.toggles += 1
                self._latched = True
        return self.engaged

    def update_grip(self, grip: float) -> bool:
        """Right controller grip value 0..1. Returns engaged."""
        c = self.config
        if grip < c.grip_off:
            self._armed = True
            if self.engaged:
                self.toggles += 1
            self.engaged = False
        elif grip >= c.grip_on and self._armed and not self.engaged:
            self.engaged = True
            self.toggles += 1
        return self.engaged
