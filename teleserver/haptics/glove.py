"""Fingertip force [N] -> glove brake duty cycle in [0, 1], the paper's square-root law.

duty = sqrt((f - m) / n) with m = 1.72e-3 N and n = 2.57 N; f <= m gives 0, and the duty saturates at 1 (about
2.57 N). Non-finite forces give 0 (no feedback is the safe failure for a brake).
"""

from __future__ import annotations

import numpy as np

DUTY_OFFSET_N = 1.72e-3  # m
DUTY_SCALE_N = 2.57  # n


def force_to_duty(forces: np.ndarray, m: float = DUTY_OFFSET_N, n: float = DUTY_SCALE_N) -> np.ndarray:
    f = np.asarray(forces, dtype=float)
    f = np.where(np.isfinite(f), f, 0.0)
    return np.clip(np.sqrt(np.maximum(f - m, 0.0) / n), 0.0, 1.0)
