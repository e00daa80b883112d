"""Fit a motor value -> fingertip force calibration profile from force-gauge measurements (`teleserver calibrate`).

Input: rows (finger, motor value, gauge force [N]), e.g. from a CSV with header `finger,motor_value,force_n`.
Per finger, a least-squares cubic f = a v^3 + b v^2 + c v + d (the paper's form, `ForceProfile`), with its
residual RMS and maximum [N], R^2, and whether it is monotonic (f' >= 0 on a dense grid over the observed
motor values and over the profile's operating range). Fingers without measurements keep a base profile's row
(Table 1 by default) and are marked so.
"""

from __future__ import annotations

import csv
import math
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, TextIO

import numpy as np

from teleserver.haptics.calibration import MOTOR_MAX, MOTOR_MIN, ForceProfile, load_profile
from teleserver.robot.inspire_hand import FINGERS

HEADER = ("finger", "motor_value", "force_n")
DEFAULT_BASE = "inspire_rh56_table1"
MIN_POINTS = 4  # a cubic has 4 coefficients
SLOPE_TOLERANCE = 1e-6  # N per count: flatter than this counts as flat, not falling
GRID_POINTS = 1001
ZERO_NOISE_N = 0.2  # gauge readings down to this much below 0 are zero noise, kept for an unbiased fit


class CalibrationCsvError(ValueError):
    """A calibration CSV that cannot be used; the message lists the bad lines."""


@dataclass(frozen=True)
class CalibrationRow:
    finger: str
    motor_value: float
    force_n: float


@dataclass(frozen=True)
class FingerFit:
    finger: str
    fitted: bool  # False: too few points / absent, the base profile's row is kept
    coefficients: np.ndarray  # (4,) a, b, c, d
    n_points: int = 0
    value_range: tuple[float, float] | None = None  # observed motor values (min, max)
    rms_n: float = math.nan  # residual RMS [N]
    max_residual_n: float = math.nan  # largest |residual| [N]
    r2: float = math.nan
    monotonic_observed: bool = True  # f' >= 0 over the observed motor values
    monotonic_range: bool = True  # f' >= 0 over the profile's motor_range (what the hand can report)
    negative_in_range: bool = False  # f < 0 somewhere in motor_range: those values read 0 N

    @property
    def monotonic(self) -> bool:
        return self.monotonic_observed and self.monotonic_range


@dataclass(frozen=True)
class FitReport:
    profile: ForceProfile
    fingers: tuple[FingerFit, ...]  # FINGERS order
    base_name: str

    def finger(self, name: str) -> FingerFit:
        return self.fingers[FINGERS.index(name)]

    @property
    def warnings(self) -> list[str]:
        out = []
        for f in self.fingers:
            if not f.fitted:
                out.append(f"{f.finger}: not measured, kept from {self.base_name}")
                if not f.monotonic_range:
                    out.append(f"{f.finger}: the kept row is not monotonic over {self.profile.motor_range}")
            elif not f.monotonic_observed:
                out.append(f"{f.finger}: not monotonic over the measured values: more force would read less")
            elif not f.monotonic_range:
                out.append(f"{f.finger}: not monotonic over {self.profile.motor_range} (outside the measured "
                           f"{f.value_range}): measure the whole range")
            if f.negative_in_range:
                out.append(f"{f.finger}: negative over part of {self.profile.motor_range}: reads 0 N there")
        return out


def _slope_stats(c: np.ndarray, lo: float, hi: float) -> tuple[float, float]:
    """(min f', min f) of the cubic `c` on a dense grid over [lo, hi]."""
    v = np.linspace(lo, hi, GRID_POINTS)
    a, b, cc, d = c
    return float(np.min((3 * a * v + 2 * b) * v + cc)), float(np.min(((a * v + b) * v + cc) * v + d))


def fit_cubic(values: np.ndarray, forces: np.ndarray) -> np.ndarray:
    """Least-squares (a, b, c, d) of f = a v^3 + b v^2 + c v + d; v scaled to ~1 inside for conditioning."""
    v = np.asarray(values, float)
    s = max(float(np.max(np.abs(v))), 1.0)
    x = v / s
    A = np.stack([x**3, x**2, x, np.ones_like(x)], axis=1)
    k, *_ = np.linalg.lstsq(A, np.asarray(forces, float), rcond=None)
    return k / np.array([s**3, s**2, s, 1.0])


def _fit_finger(name: str, v: np.ndarray, f: np.ndarray, motor_range: tuple[float, float]) -> FingerFit:
    c = fit_cubic(v, f)
    pred = ((c[0] * v + c[1]) * v + c[2]) * v + c[3]
    res = f - pred
    ss_res = float(np.sum(res**2))
    ss_tot = float(np.sum((f - np.mean(f)) ** 2))
    r2 = 1.0 - ss_res / ss_tot if ss_tot > 0 else (1.0 if ss_res == 0 else 0.0)
    lo, hi = float(np.min(v)), float(np.max(v))
    slope_obs, _ = _slope_stats(c, lo, hi)
    slope_rng, f_min = _slope_stats(c, *motor_range)
    return FingerFit(name, True, c, len(v), (lo, hi), float(np.sqrt(ss_res / len(v))), float(np.max(np.abs(res))),
                     r2, slope_obs >= -SLOPE_TOLERANCE, slope_rng >= -SLOPE_TOLERANCE, f_min < 0.0)


def _base_finger(name: str, c: np.ndarray, motor_range: tuple[float, float]) -> FingerFit:
    slope, f_min = _slope_stats(c, *motor_range)
    return FingerFit(name, False, c.copy(), monotonic_range=slope >= -SLOPE_TOLERANCE, negative_in_range=f_min < 0)


def fit_profile(rows: Iterable[CalibrationRow | tuple[str, float, float]], name: str = "calibrated",
                base: ForceProfile | str = DEFAULT_BASE, motor_range: tuple[float, float] | None = None,
                description: str = "") -> FitReport:
    """Fit every finger with >= 4 distinct motor values; the others keep `base`'s coefficients.

    `motor_range` (default: the base profile's) is the new profile's operating range: motor values are clipped
    to it before the polynomial, so it should be the range that was measured.
    """
    base_profile = base if isinstance(base, ForceProfile) else load_profile(base)
    rng = tuple(map(float, motor_range)) if motor_range is not None else base_profile.motor_range
    by_finger: dict[str, list[tuple[float, float]]] = {f: [] for f in FINGERS}
    for row in rows:
        finger, v, f = (row.finger, row.motor_value, row.force_n) if isinstance(row, CalibrationRow) else row
        if finger not in by_finger:
            raise ValueError(f"unknown finger {finger!r}; valid: {', '.join(FINGERS)}")
        if not (math.isfinite(v) and math.isfinite(f)):
            raise ValueError(f"non-finite measurement for {finger}: ({v}, {f})")
        by_finger[finger].append((float(v), float(f)))
    fits = []
    for i, finger in enumerate(FINGERS):
        pts = np.array(by_finger[finger]).reshape(-1, 2)
        if len(np.unique(pts[:, 0])) >= MIN_POINTS:
            fits.append(_fit_finger(finger, pts[:, 0], pts[:, 1], rng))
        else:
            fits.append(_base_finger(finger, base_profile.coefficients[i], rng))
    fitted = [f.finger for f in fits if f.fitted]
    if not fitted:
        raise ValueError(f"no finger has {MIN_POINTS} distinct motor values: nothing to fit")
    kept = [f.finger for f in fits if not f.fitted]
    desc = description or (f"fitted from gauge measurements: {', '.join(fitted)}"
                           + (f"; kept from {base_profile.name}: {', '.join(kept)}" if kept else ""))
    profile = ForceProfile(name, np.array([f.coefficients for f in fits]), rng, desc)
    return FitReport(profile, tuple(fits), base_profile.name)


def read_calibration_csv(path: str | Path) -> list[CalibrationRow]:
    """Rows of a `finger,motor_value,force_n` CSV; blank lines and lines starting with '#' are skipped.

    Raises CalibrationCsvError listing every bad line (`path:line: problem`).
    """
    path = Path(path)
    rows: list[CalibrationRow] = []
    errors: list[str] = []
    with path.open(newline="") as fh:
        lines = ((n, line) for n, line in enumerate(fh, start=1) if line.strip() and not line.lstrip().startswith("#"))
        header_seen = False
        for n, line in lines:
            cells = [c.strip() for c in next(csv.reader([line]))]
            if not header_seen:
                header_seen = True
                if tuple(c.lower() for c in cells) != HEADER:
                    errors.append(f"{path}:{n}: header must be {','.join(HEADER)}, got {','.join(cells)}")
                    break
                continue
            if len(cells) != 3:
                errors.append(f"{path}:{n}: expected 3 fields (finger,motor_value,force_n), got {len(cells)}")
                continue
            finger = cells[0].lower()
            problems = []
            if finger not in FINGERS:
                problems.append(f"unknown finger {cells[0]!r} (valid: {', '.join(FINGERS)})")
            v = _number(cells[1], "motor_value", problems)
            f = _number(cells[2], "force_n", problems)
            if v is not None and not MOTOR_MIN <= v <= MOTOR_MAX:
                problems.append(f"motor_value {v:g} outside the int16 register range")
            if f is not None and f < -ZERO_NOISE_N:
                problems.append(f"force_n {f:g} is below -{ZERO_NOISE_N:g} N (a pushed gauge reads >= 0: "
                                f"re-zero it, or check the sign)")
            if problems:
                errors.append(f"{path}:{n}: {'; '.join(problems)}")
            else:
                rows.append(CalibrationRow(finger, v, f))
        if not header_seen:
            errors.append(f"{path}: empty (need a {','.join(HEADER)} header and rows)")
    if errors:
        shown = errors[:20] + ([f"... and {len(errors) - 20} more"] if len(errors) > 20 else [])
        raise CalibrationCsvError("bad calibration CSV:\n  " + "\n  ".join(shown))
    return rows


def _number(text: str, what: str, problems: list[str]) -> float | None:
    try:
        x = float(text)
    except ValueError:
        problems.append(f"{what} {text!r} is not a number")
        return None
    if not math.isfinite(x):
        problems.append(f"{what} {text!r} is not finite")
        return None
    return x


def format_report(report: FitReport) -> str:
    """A small fixed-width table of the fit, then the warnings."""
    p = report.profile
    lines = [f"profile {p.name!r}, motor range {p.motor_range[0]:g}..{p.motor_range[1]:g}",
             f"{'finger':<7} {'points':>6} {'measured':>11} {'a':>10} {'b':>10} {'c':>10} {'d':>10} "
             f"{'rms N':>7} {'max N':>7} {'R^2':>7}  monotonic"]
    for f in report.fingers:
        coeffs = " ".join(f"{x:>10.3e}" for x in f.coefficients)
        if f.fitted:
            lo, hi = f.value_range
            mono = "yes" if f.monotonic else ("no (measured)" if not f.monotonic_observed else "no (range)")
            lines.append(f"{f.finger:<7} {f.n_points:>6} {f'{lo:.0f}..{hi:.0f}':>11} {coeffs} {f.rms_n:>7.3f} "
                         f"{f.max_residual_n:>7.3f} {f.r2:>7.4f}  {mono}")
        else:
            lines.append(f"{f.finger:<7} {'-':>6} {'-':>11} {coeffs} {'':>7} {'':>7} {'':>7}  "
                         f"(kept from {report.base_name})")
    lines += [f"warning: {w}" for w in report.warnings]
    return "\n".join(lines)


_NAME = re.compile(r"[A-Za-z0-9_.-]+")


def calibrate_main(csv_path: str | Path, name: str, out_path: str | Path | None = None, *,
                   base: ForceProfile | str = DEFAULT_BASE, motor_range: tuple[float, float] | None = None,
                   out: TextIO | None = None) -> FitReport:
    """Read the CSV, fit, print the report to `out` (stdout) and write the profile JSON to `out_path`
    (default `<name>.json` in the current directory). Load it later with `load_profile(path)`."""
    if not _NAME.fullmatch(name):
        raise ValueError(f"profile name {name!r} must match [A-Za-z0-9_.-]+ (it names a file)")
    out = out or sys.stdout
    report = fit_profile(read_calibration_csv(csv_path), name, base, motor_range)
    target = Path(out_path) if out_path is not None else Path(f"{name}.json")
    target.write_text(report.profile.to_json() + "\n")
    print(format_report(report), file=out)
    print(f"wrote {target}", file=out)
    return report


__all__ = ["CalibrationCsvError", "CalibrationRow", "FingerFit", "FitReport", "calibrate_main", "fit_cubic",
           "fit_profile", "format_report", "read_calibration_csv"]
