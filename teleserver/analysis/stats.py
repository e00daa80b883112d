"""Descriptive statistics and two-group comparisons (Student's and Welch's t-tests, Cohen's d).

One module for every analysis of the project: the demonstration study (fingertip force by haptic condition and
operator group, the paper's Figure 5) and the policy evaluation (Figure 6(b)). NaNs are dropped everywhere, so a
missing finger or episode never poisons a group; a group too small for a statistic yields nan, not an error.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy import stats as _st


def _clean(x: ArrayLike) -> np.ndarray:
    a = np.asarray(x, dtype=float).ravel()
    return a[np.isfinite(a)]


def significance_marks(p: float) -> str:
    """'***' p < 0.001, '**' p < 0.01, '*' p < 0.05, 'n.s.' otherwise (and for a nan p)."""
    if p is None or not math.isfinite(p):
        return "n.s."
    if p < 0.001:
        return "***"
    if p < 0.01:
        return "**"
    if p < 0.05:
        return "*"
    return "n.s."


@dataclass(frozen=True)
class Summary:
    """Descriptive statistics of one sample (NaNs dropped); std and sem with ddof=1 (nan when n < 2)."""

    n: int
    mean: float
    std: float
    sem: float
    median: float
    q1: float
    q3: float
    min: float
    max: float

    def to_dict(self) -> dict:
        return asdict(self)


def summarize(x: ArrayLike) -> Summary:
    a = _clean(x)
    n = int(a.size)
    if n == 0:
        nan = float("nan")
        return Summary(0, nan, nan, nan, nan, nan, nan, nan, nan)
    std = float(np.std(a, ddof=1)) if n >= 2 else float("nan")
    sem = std / math.sqrt(n) if n >= 2 else float("nan")
    q1, med, q3 = (float(v) for v in np.percentile(a, [25, 50, 75]))
    return Summary(n, float(np.mean(a)), std, sem, med, q1, q3, float(a.min()), float(a.max()))


@dataclass(frozen=True)
class Comparison:
    """Group b against group a: differences, both t-tests (two-sided) and the pooled-sd effect size."""

    a: str
    b: str
    n_a: int
    n_b: int
    mean_a: float
    mean_b: float
    diff: float  # mean_b - mean_a
    rel_diff: float  # (mean_b - mean_a) / mean_a  (nan when mean_a == 0)
    t_student: float
    p_student: float  # scipy.stats.ttest_ind(equal_var=True)
    t_welch: float
    p_welch: float  # equal_var=False
    cohen_d: float  # (mean_b - mean_a) / pooled sd (ddof=1)

    def marks(self, p: float | None = None) -> str:
        """Significance marks of `p` (default: Student's p, the paper's test)."""
        return significance_marks(self.p_student if p is None else p)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["marks_student"] = significance_marks(self.p_student)
        d["marks_welch"] = significance_marks(self.p_welch)
        return d


def cohen_d(a: ArrayLike, b: ArrayLike) -> float:
    """(mean_b - mean_a) / pooled standard deviation (ddof=1); nan when undefined (n_a + n_b < 3 or sd 0)."""
    x, y = _clean(a), _clean(b)
    na, nb = x.size, y.size
    if na < 1 or nb < 1 or na + nb < 3:
        return float("nan")
    ssa = float(np.sum((x - x.mean()) ** 2))
    ssb = float(np.sum((y - y.mean()) ** 2))
    sp = math.sqrt((ssa + ssb) / (na + nb - 2))
    if sp == 0.0:
        return float("nan")
    return (float(y.mean()) - float(x.mean())) / sp


def _ttest(x: np.ndarray, y: np.ndarray, equal_var: bool) -> tuple[float, float]:
    if x.size < 2 or y.size < 2:
        return float("nan"), float("nan")
    r = _st.ttest_ind(x, y, equal_var=equal_var)
    return float(r.statistic), float(r.pvalue)


def compare(a_name: str, a: ArrayLike, b_name: str, b: ArrayLike) -> Comparison:
    """Compare sample b with sample a (NaNs dropped). t statistics are signed as scipy's ttest_ind(a, b)."""
    x, y = _clean(a), _clean(b)
    ma = float(x.mean()) if x.size else float("nan")
    mb = float(y.mean()) if y.size else float("nan")
    diff = mb - ma
    rel = diff / ma if (math.isfinite(ma) and ma != 0.0) else float("nan")
    ts, ps = _ttest(x, y, True)
    tw, pw = _ttest(x, y, False)
    return Comparison(a_name, b_name, int(x.size), int(y.size), ma, mb, diff, rel, ts, ps, tw, pw, cohen_d(x, y))
