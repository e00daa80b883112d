"""Grasp-phase segmentation of a fingertip-force time series.

Definition (used by every analysis and documented in docs/analysis.md):
- contact: the *total* fingertip force (sum over the five fingers, N) is above `contact_threshold_n`;
- the grasp starts at the first sample of the first contact run that lasts at least `min_duration_s`
  (t of its last sample minus t of its first >= min_duration_s), so a brush against the block does not count;
- the grasp ends at the release: the last sample in contact anywhere after the start. The phase is the
  half-open index range [start, end), end = that sample's index + 1; brief dips inside it (re-grips, sensor
  noise) stay inside the phase.
- no sustained contact at all: no grasp (None).

Forces are (T, 5) in FINGERS order (thumb, index, middle, ring, pinky) in N; t is (T,) in s, non-decreasing.
NaN forces count as no contact.
"""

from __future__ import annotations

import numpy as np

N_FINGERS = 5


def _check(forces_n: np.ndarray, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    f = np.asarray(forces_n, dtype=float)
    t = np.asarray(t_s, dtype=float)
    if f.ndim != 2 or f.shape[1] != N_FINGERS:
        raise ValueError(f"forces_n must be (T, {N_FINGERS}) in FINGERS order, got shape {f.shape}")
    if t.shape != (f.shape[0],):
        raise ValueError(f"t_s must be ({f.shape[0]},) to match forces_n, got shape {t.shape}")
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) < 0):
        raise ValueError("t_s must be finite and non-decreasing")
    return f, t


def grasp_phase(forces_n: np.ndarray, t_s: np.ndarray, contact_threshold_n: float = 0.05,
                min_duration_s: float = 0.2) -> tuple[int, int] | None:
    """[start, end) sample indices of the grasp phase (see the module docstring), or None without a grasp."""
    if not contact_threshold_n >= 0 or not min_duration_s >= 0:
        raise ValueError("contact_threshold_n and min_duration_s must be >= 0")
    f, t = _check(forces_n, t_s)
    if f.shape[0] == 0:
        return None
    total = np.nansum(np.where(np.isfinite(f), f, 0.0), axis=1)
    contact = total > contact_threshold_n
    if not contact.any():
        return None
    # Runs of consecutive contact samples: starts where contact rises, ends where it falls.
    edges = np.diff(np.concatenate(([0], contact.astype(np.int8), [0])))
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1)  # exclusive
    for s, e in zip(starts, ends):
        if t[e - 1] - t[s] >= min_duration_s:
            last = int(np.flatnonzero(contact)[-1])
            return int(s), last + 1
    return None


def grasp_forces(forces_n: np.ndarray, t_s: np.ndarray, **kw) -> np.ndarray:
    """(k, 5) the force samples inside the grasp phase [N]; an empty (0, 5) array without a grasp."""
    f, t = _check(forces_n, t_s)
    phase = grasp_phase(f, t, **kw)
    if phase is None:
        return np.zeros((0, N_FINGERS))
    return f[phase[0]:phase[1]]
