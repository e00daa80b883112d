"""Text -> value parsers for flags (argparse types): a bad value is one line naming what is expected."""

from __future__ import annotations

import argparse


def image_size(text: str) -> tuple[int, int]:
    """An argparse type: "HEIGHTxWIDTH" in pixels, e.g. 240x320."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HEIGHTxWIDTH (e.g. 240x320), got {text!r}") from None
    if h < 16 or w < 16:
        raise argparse.ArgumentTypeError(f"{text}: at least 16x16")
    return h, w


def camera_list(text: str) -> tuple[str, ...]:
    from teleserver.sim.scene import CAMERAS

    names = tuple(c for c in text.split(",") if c)
    unknown = [c for c in names if c not in CAMERAS]
    if not names or unknown:
        raise argparse.ArgumentTypeError(f"unknown cameras {unknown or text!r}; available: {','.join(CAMERAS)}")
    return names


def ensemble_weight(text: str) -> float | None:
    if text.lower() in ("off", "none"):
        return None
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a weight M >= 0 or off, got {text!r}") from None


def nonneg_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def on_off(text: str) -> bool:
    """An argparse type: on | off."""
    if text.lower() not in ("on", "off"):
        raise argparse.ArgumentTypeError(f"expected on or off, got {text!r}")
    return text.lower() == "on"
