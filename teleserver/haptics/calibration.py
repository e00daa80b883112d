"""Motor value -> fingertip force [N]: per-finger cubic calibration profiles (the paper's Table 1 and others).

A profile maps the hand's FORCE_ACT reading of each finger's force DoF (thumb bend, index, middle, ring, pinky;
see `inspire_hand.FORCE_DOF`) to newtons with f = a v^3 + b v^2 + c v + d. Safety rules, applied on every path:
- the motor value is clipped to the profile's operating range before the polynomial (no extrapolation);
- the force is clipped below at 0 N: a force gauge never reads a pull. The paper's printed middle-finger row is
  negative over most of 0..1000 (f(1000) ~ -1.0 N) and so reads 0 N there; that row deserves re-calibration
  (`teleserver calibrate`, a later issue);
- a non-finite motor value (a corrupt reading) gives 0 N, never NaN, and is counted by the caller.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from teleserver.robot.inspire_hand import FINGERS

PROFILE_DIR = Path(__file__).parent / "profiles"
SCHEMA_VERSION = 1
MOTOR_MIN, MOTOR_MAX = -32768, 32767  # int16 register


@dataclass(frozen=True)
class ForceProfile:
    name: str
    coefficients: np.ndarray  # (5, 4): rows FINGERS order, columns a, b, c, d (N per unit^k)
    motor_range: tuple[float, float] = (0.0, 1000.0)  # operating range of the motor value
    description: str = ""

    def __post_init__(self) -> None:
        c = np.asarray(self.coefficients, dtype=float)
        if c.shape != (len(FINGERS), 4) or not np.all(np.isfinite(c)):
            raise ValueError(f"profile {self.name!r}: coefficients must be finite, shape (5, 4); got {c.shape}")
        lo, hi = self.motor_range
        # FORCE_ACT is an int16 register: a range beyond it is a broken file (and would make the inverse table huge).
        if not (np.isfinite(lo) and np.isfinite(hi) and MOTOR_MIN <= lo < hi <= MOTOR_MAX):
            raise ValueError(
                f"profile {self.name!r}: motor_range {self.motor_range} must be finite, ordered, within "
                f"[{MOTOR_MIN}, {MOTOR_MAX}]"
            )
        object.__setattr__(self, "coefficients", c)

    def to_newtons(self, motor_values: np.ndarray) -> np.ndarray:
        """(5,) motor values (FINGERS order) -> (5,) forces [N], >= 0 and finite."""
        v = np.asarray(motor_values, dtype=float)
        if v.shape != (len(FINGERS),):
            raise ValueError(f"expected 5 motor values (thumb..pinky), got shape {v.shape}")
        finite = np.isfinite(v)
        v = np.clip(np.where(finite, v, 0.0), *self.motor_range)
        a, b, c, d = self.coefficients.T
        f = ((a * v + b) * v + c) * v + d
        return np.where(finite, np.maximum(f, 0.0), 0.0)

    def to_motor_values(self, forces: np.ndarray) -> np.ndarray:
        """Inverse for simulation: the smallest integer motor value whose force reaches each (5,) force [N].

        Exact for monotone profiles (the simulator's); values saturate at the range ends; non-finite -> range start.
        """
        f = np.asarray(forces, dtype=float)
        grid, tables = self._inverse_tables
        out = np.full(len(FINGERS), grid[0])
        for i in np.flatnonzero(np.isfinite(f)):
            out[i] = grid[min(int(np.searchsorted(tables[i], f[i] - 1e-12)), len(grid) - 1)]
        return out

    @cached_property
    def _inverse_tables(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.motor_range
        grid = np.arange(np.ceil(lo), np.floor(hi) + 1.0)
        tables = np.array([np.maximum.accumulate(self.to_newtons_row(i, grid)) for i in range(len(FINGERS))])
        return grid, tables

    def to_newtons_row(self, finger: int, values: np.ndarray) -> np.ndarray:
        a, b, c, d = self.coefficients[finger]
        v = np.clip(values, *self.motor_range)
        return np.maximum(((a * v + b) * v + c) * v + d, 0.0)

    def to_json(self) -> str:
        return json.dumps(
            {
                "schema_version": SCHEMA_VERSION,
                "name": self.name,
                "description": self.description,
                "fingers": list(FINGERS),
                "motor_range": list(self.motor_range),
                "coefficients": {f: dict(zip("abcd", map(float, row))) for f, row in zip(FINGERS, self.coefficients)},
            },
            indent=2,
        )

    @classmethod
    def from_json(cls, text: str) -> "ForceProfile":
        data = json.loads(text)
        if data.get("schema_version") != SCHEMA_VERSION:
            raise ValueError(f"unsupported profile schema_version {data.get('schema_version')!r} (want {SCHEMA_VERSION})")
        coeffs = data["coefficients"]
        missing = [f for f in FINGERS if f not in coeffs]
        if missing:
            raise ValueError(f"profile {data.get('name')!r} lacks fingers {missing}")
        rows = [[float(coeffs[f][k]) for k in "abcd"] for f in FINGERS]
        return cls(data["name"], np.array(rows), tuple(data.get("motor_range", (0, 1000))), data.get("description", ""))


def available_profiles() -> list[str]:
    return sorted(p.stem for p in PROFILE_DIR.glob("*.json"))


def load_profile(name_or_path: str | Path) -> ForceProfile:
    """A packaged profile by name (see :func:`available_profiles`) or a profile file by path."""
    path = Path(name_or_path)
    if not path.suffix:
        path = PROFILE_DIR / f"{name_or_path}.json"
        if not path.exists():
            raise FileNotFoundError(f"no calibration profile {name_or_path!r}; packaged: {available_profiles()}")
    return ForceProfile.from_json(path.read_text())
