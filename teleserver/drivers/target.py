"""Validation of 13-joint targets, shared by every driver so no backend ever applies a bad command."""

from __future__ import annotations

from typing import Literal

import numpy as np

from teleserver.drivers.base import TargetError
from teleserver.robot.robot import JOINT_NAMES, JointLimits

OutOfRange = Literal["clamp", "raise"]


def validate_target(q: object, limits: JointLimits, out_of_range: OutOfRange = "clamp") -> tuple[np.ndarray, np.ndarray]:
    """(q, clamped mask) for a 13-vector within `limits`; raises TargetError for anything unusable.

    Wrong shape or type and non-finite values always raise. Out-of-range values are clamped to the limit (and
    flagged in the mask) or, with out_of_range="raise", rejected with the offending joints named.
    """
    try:
        arr = np.asarray(q, dtype=float)
    except (TypeError, ValueError) as e:
        raise TargetError(f"target is not a numeric vector: {e}") from None
    n = len(JOINT_NAMES)
    if arr.shape != (n,):
        raise TargetError(f"target must have shape ({n},) ({', '.join(JOINT_NAMES)}), got {arr.shape}")
    bad = ~np.isfinite(arr)
    if bad.any():
        raise TargetError(f"non-finite target for {[JOINT_NAMES[i] for i in np.flatnonzero(bad)]}")
    clipped = np.clip(arr, limits.lower, limits.upper)
    mask = clipped != arr
    if mask.any() and out_of_range == "raise":
        detail = ", ".join(
            f"{JOINT_NAMES[i]}={arr[i]:.4f} not in [{limits.lower[i]:.4f}, {limits.upper[i]:.4f}]"
            for i in np.flatnonzero(mask)
        )
        raise TargetError(f"target out of joint limits: {detail}")
    return clipped, mask
