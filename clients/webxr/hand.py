"""Glove-less finger readings from the 25 XRHand joint positions: flexion per finger, thumb abduction, pinch.

Flexion uses only joint positions (tracking gives those more reliably than joint orientations): a digit's bend is
the sum of the angles between its consecutive bones (metacarpal -> proximal -> intermediate -> distal: the MCP, PIP
and DIP bends; the thumb's MCP and IP bends), mapped linearly from `open_rad` (0) to `closed_rad` (1) and clipped.
Thumb abduction is the angle between the thumb's and the index finger's metacarpal bones, mapped the same way.
A flat hand reads ~0, a fist ~1; a pinch bends the thumb and the index finger and leaves the others at ~0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from clients.webxr.joints import CHAINS, INDEX_TIP, N_JOINTS, THUMB_TIP


@dataclass(frozen=True)
class HandMathConfig:
    """Angles in rad. finger_*: total bend of a finger (MCP + PIP + DIP); thumb_*: MCP + IP bend of the thumb;
    abduction_*: angle between the thumb and index metacarpals. Quest hand tracking reads a flat hand at a few
    degrees of bend per joint and a tight fist at ~70-90 degrees per joint."""

    finger_open_rad: float = 0.25
    finger_closed_rad: float = 3.8
    thumb_open_rad: float = 0.2
    thumb_closed_rad: float = 1.6
    abduction_min_rad: float = 0.35  # ~20 deg: thumb alongside the index
    abduction_max_rad: float = 1.05  # ~60 deg: spread / opposed

    def __post_init__(self) -> None:
        for lo, hi in (("finger_open_rad", "finger_closed_rad"), ("thumb_open_rad", "thumb_closed_rad"),
                       ("abduction_min_rad", "abduction_max_rad")):
            a, b = getattr(self, lo), getattr(self, hi)
            if not (math.isfinite(a) and math.isfinite(b) and 0 <= a < b <= 2 * math.pi):
                raise ValueError(f"need 0 <= {lo} < {hi} <= 2 pi, got {a}, {b}")


def _check_points(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=float)
    if p.shape != (N_JOINTS, 3):
        raise ValueError(f"expected ({N_JOINTS}, 3) joint positions, got shape {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError("joint positions contain non-finite values")
    return p


def _angle(u: np.ndarray, v: np.ndarray) -> float:
    """Unsigned angle [rad] between two vectors (0 for a degenerate one)."""
    nu, nv = float(np.linalg.norm(u)), float(np.linalg.norm(v))
    if nu < 1e-9 or nv < 1e-9:
        return 0.0
    return math.acos(min(1.0, max(-1.0, float(u @ v) / (nu * nv))))


def bend_angles(points: np.ndarray) -> np.ndarray:
    """(5,) total bend [rad] of each digit (FINGERS order) from (25, 3) joint positions [m]."""
    p = _check_points(points)
    out = np.zeros(len(CHAINS))
    for i, chain in enumerate(CHAINS):
        bones = np.diff(p[list(chain)], axis=0)  # base -> tip bone vectors
        out[i] = sum(_angle(bones[k], bones[k + 1]) for k in range(len(bones) - 1))
    return out


def _unit_map(x: float | np.ndarray, lo: float, hi: float) -> np.ndarray:
    return np.clip((np.asarray(x, dtype=float) - lo) / (hi - lo), 0.0, 1.0)


def flexion(points: np.ndarray, config: HandMathConfig = HandMathConfig()) -> np.ndarray:
    """(5,) flexion in [0, 1], FINGERS order (thumb, index, middle, ring, pinky): 0 extended, 1 fully flexed."""
    bends = bend_angles(points)
    out = _unit_map(bends, config.finger_open_rad, config.finger_closed_rad)
    out[0] = float(_unit_map(bends[0], config.thumb_open_rad, config.thumb_closed_rad))
    return out


def abduction_angle(points: np.ndarray) -> float:
    """Angle [rad] between the thumb metacarpal (joint 1 -> 2) and the index metacarpal (joint 5 -> 6)."""
    p = _check_points(points)
    return _angle(p[2] - p[1], p[6] - p[5])


def thumb_abduction(points: np.ndarray, config: HandMathConfig = HandMathConfig()) -> float:
    """Thumb abduction in [0, 1]: 0 alongside the index, 1 spread or opposed."""
    return float(_unit_map(abduction_angle(points), config.abduction_min_rad, config.abduction_max_rad))


def pinch_distance(points: np.ndarray) -> float:
    """Distance [m] between the thumb tip and the index fingertip."""
    p = _check_points(points)
    return float(np.linalg.norm(p[THUMB_TIP] - p[INDEX_TIP]))
