"""Set-point -> feedback: how far, and how far behind, the measured arm is from the twin's set-point.

Computed in the viewer from the two streams it already receives (120 Hz set-points, 30 Hz robot states), on the
source's own clock (arrival times at the viewer live, log times in playback), so no clock synchronisation is
needed. Arm joints only by default: the hand's joints are force-limited, so a grasping finger never reaches its
set-point by design.

- error: max over the joints of |q_setpoint - q_measured|, against the newest set-point at or before the state.
- lag: the set-point that best explains the measured configuration is the one the robot "is at"; lag is how long
  before the state that set-point arrived (the most recent one within 0.1 mrad of the best match, so a robot at
  rest shows 0 ms). residual is what is left at that lag (dynamics, gravity sag, safety clamping).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from teleserver.robot.robot import ARM_JOINT_NAMES
from teleserver.viewer.sources import SetpointHistory

ARM = slice(0, len(ARM_JOINT_NAMES))
_TIE_RAD = 1e-4  # set-points within this of the best match count as equally good (prefer the newest)


@dataclass(frozen=True)
class Tracking:
    error_rad: float  # max |q_sp - q| now, rad
    lag_ms: float  # ms from the best-matching set-point to the state
    residual_rad: float  # max |q_sp(lag) - q|, rad
    n_setpoints: int  # set-points searched

    @property
    def settled(self) -> bool:
        """The measured arm is within 1 mrad of the newest set-point."""
        return self.error_rad < 1e-3


def tracking(history: SetpointHistory, state_t_ns: int, q_measured: np.ndarray,
             joints: slice = ARM) -> Tracking | None:
    """The measure for one robot state (q_measured (13,) rad, received at state_t_ns); None without set-points."""
    before = history.t_ns <= state_t_ns
    if not before.any():
        return None
    t, q = history.t_ns[before], history.q[before]
    errs = np.abs(q[:, joints] - np.asarray(q_measured)[joints]).max(axis=1)  # (n,)
    best = int(np.flatnonzero(errs <= errs.min() + _TIE_RAD)[-1])
    return Tracking(error_rad=float(errs[-1]), lag_ms=(state_t_ns - int(t[best])) / 1e6,
                    residual_rad=float(errs[best]), n_setpoints=int(len(t)))
