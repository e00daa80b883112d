"""Hand sources for the client shim: where the operator's wrist pose and finger flexion come from."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class HandSample:
    """One operator hand reading, in the OpenXR frame (right-handed, +X right, +Y up, -Z forward, metres)."""

    wrist_position: np.ndarray  # (3,) m
    wrist_quaternion: np.ndarray  # (4,) x, y, z, w
    flexion: np.ndarray  # (5,) thumb..pinky, 0 extended .. 1 flexed
    thumb_abduction: float  # 0..1
    engaged: bool  # clutch held
    frame: str = "openxr"
    t_ns: int | None = None  # when the source captured it (None: now)


class HandSource(Protocol):
    def sample(self, t: float) -> HandSample | None:
        """The newest sample at `t` seconds since start, or None when there is nothing (yet)."""

    def close(self) -> None: ...
