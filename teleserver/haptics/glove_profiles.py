"""Per-glove force feedback: which fingers have a brake, per-finger gain and dead-band, the duty ceiling.

`glove_duty(forces, profile)` turns fingertip forces [N] (FINGERS order: thumb, index, middle, ring, pinky) into
brake duty cycles in [0, max_duty]: forces below the finger's dead-band give 0 (contact noise must not buzz the
brake), the rest are scaled by the gain and mapped by the paper's law (`glove.force_to_duty`:
sqrt((f - m) / n)); fingers without a brake always get 0. Built-ins: DK1 (SenseGlove DK1, five brakes) and NOVA
(SenseGlove Nova: thumb, index, middle, ring; no pinky brake). Custom profiles are JSON files (`save_glove_profile`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from teleserver.haptics.glove import force_to_duty
from teleserver.robot.inspire_hand import FINGERS

SCHEMA_VERSION = 1
N = len(FINGERS)


@dataclass(frozen=True)
class GloveProfile:
    name: str
    fingers_with_brakes: tuple[bool, ...]  # (5,) thumb..pinky
    gain: tuple[float, ...] = (1.0,) * N  # (5,) force multiplier before the duty law
    dead_band_n: tuple[float, ...] = (0.0,) * N  # (5,) N: forces below read 0
    max_duty: float = 1.0  # duty ceiling in (0, 1]
    description: str = ""

    def __post_init__(self) -> None:
        brakes = tuple(bool(b) for b in self.fingers_with_brakes)
        gain = tuple(float(g) for g in self.gain)
        band = tuple(float(d) for d in self.dead_band_n)
        for what, v in (("fingers_with_brakes", brakes), ("gain", gain), ("dead_band_n", band)):
            if len(v) != N:
                raise ValueError(f"glove profile {self.name!r}: {what} needs {N} entries ({', '.join(FINGERS)})")
        if not all(math.isfinite(g) and g >= 0 for g in gain):
            raise ValueError(f"glove profile {self.name!r}: gains must be finite and >= 0, got {gain}")
        if not all(math.isfinite(d) and d >= 0 for d in band):
            raise ValueError(f"glove profile {self.name!r}: dead bands must be finite and >= 0 N, got {band}")
        if not (math.isfinite(self.max_duty) and 0 < self.max_duty <= 1):
            raise ValueError(f"glove profile {self.name!r}: max_duty must be in (0, 1], got {self.max_duty}")
        object.__setattr__(self, "fingers_with_brakes", brakes)
        object.__setattr__(self, "gain", gain)
        object.__setattr__(self, "dead_band_n", band)
        object.__setattr__(self, "max_duty", float(self.max_duty))

    def to_json(self) -> str:
        return json.dumps({
            "schema_version": SCHEMA_VERSION, "name": self.name, "description": self.description,
            "fingers": list(FINGERS), "brakes": dict(zip(FINGERS, self.fingers_with_brakes)),
            "gain": dict(zip(FINGERS, self.gain)), "dead_band_n": dict(zip(FINGERS, self.dead_band_n)),
            "max_duty": self.max_duty,
        }, indent=2)

    @classmethod
    def from_json(cls, text: str) -> "GloveProfile":
        data = json.loads(text)
        if data.get("schema_version") != SCHEMA_VERSION:
            raise ValueError(f"unsupported glove profile schema_version {data.get('schema_version')!r} "
                             f"(want {SCHEMA_VERSION})")

        def per_finger(key: str, default: float | bool) -> tuple:
            table = data.get(key, {})
            unknown = sorted(set(table) - set(FINGERS))
            if unknown:
                raise ValueError(f"glove profile {data.get('name')!r}: unknown fingers in {key}: {unknown}")
            return tuple(table.get(f, default) for f in FINGERS)

        return cls(data["name"], per_finger("brakes", False), per_finger("gain", 1.0),
                   per_finger("dead_band_n", 0.0), data.get("max_duty", 1.0), data.get("description", ""))


DK1 = GloveProfile("dk1", (True,) * N, description="SenseGlove DK1: a brake on each of the five fingers")
NOVA = GloveProfile("nova", (True, True, True, True, False),
                    description="SenseGlove Nova: brakes on thumb, index, middle, ring (none on the pinky)")
BUILTIN = {p.name: p for p in (DK1, NOVA)}


def glove_duty(forces_n: np.ndarray, profile: GloveProfile) -> np.ndarray:
    """(5,) fingertip forces [N] -> (5,) brake duty in [0, profile.max_duty]; non-finite forces give 0."""
    f = np.asarray(forces_n, dtype=float)
    if f.shape != (N,):
        raise ValueError(f"expected {N} fingertip forces ({', '.join(FINGERS)}), got shape {f.shape}")
    f = np.where(np.isfinite(f), f, 0.0)
    f = np.where(f < np.array(profile.dead_band_n), 0.0, f)
    duty = np.clip(force_to_duty(np.array(profile.gain) * f), 0.0, profile.max_duty)
    return np.where(np.array(profile.fingers_with_brakes), duty, 0.0)


def get_glove_profile(name_or_path: str | Path) -> GloveProfile:
    """A built-in profile by name (case-insensitive: dk1, nova) or a custom one from a .json file."""
    key = str(name_or_path)
    if key.lower() in BUILTIN:
        return BUILTIN[key.lower()]
    if key.endswith(".json"):
        return load_glove_profile(key)
    raise ValueError(f"unknown glove profile {key!r}; built-in: {', '.join(sorted(BUILTIN))} (or a .json file)")


def load_glove_profile(path: str | Path) -> GloveProfile:
    return GloveProfile.from_json(Path(path).read_text())


def save_glove_profile(profile: GloveProfile, path: str | Path) -> None:
    Path(path).write_text(profile.to_json() + "\n")


__all__ = ["BUILTIN", "DK1", "GloveProfile", "NOVA", "get_glove_profile", "glove_duty", "load_glove_profile",
           "save_glove_profile"]
