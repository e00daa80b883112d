"""Descriptive statistics and two-group comparisons (Student's and Welch's t-tests, Cohen's d).

One module for every analysis of the project: the demonstration study (fingertip force by haptic condition and
operator group, the paper's Figure 5) and the policy evaluation (Figure 6(b)). NaNs are dropped everywhere, so a
missing finger or episode never poisons a group; a group too small for a statistic yields nan, not an error.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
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


# -- success rates ---------------------------------------------------------------------------------------------
Z_95 = 1.959963984540054  # the standard normal's 97.5 % quantile


@dataclass(frozen=True)
class Rate:
    """A success rate with its Wilson score interval (95 % by default)."""

    successes: int
    n: int
    rate: float  # successes / n (nan when n == 0)
    low: float
    high: float

    def to_dict(self) -> dict:
        return asdict(self)

    def text(self) -> str:
        """'21/25 (84 %, 95 % CI 65-94 %)'."""
        if self.n == 0:
            return "0/0"
        return (f"{self.successes}/{self.n} ({100 * self.rate:.0f} %, 95 % CI {100 * self.low:.0f}-"
                f"{100 * self.high:.0f} %)")


def wilson(successes: int, n: int, z: float = Z_95) -> Rate:
    """The Wilson score interval of a binomial proportion (Wilson 1927; Newcombe 1998, method 3): unlike the
    normal approximation it stays inside [0, 1] and keeps its coverage near 0 and n successes."""
    if n < 0 or not 0 <= successes <= max(n, 0):
        raise ValueError(f"need 0 <= successes <= n, got {successes}/{n}")
    if n == 0:
        nan = float("nan")
        return Rate(0, 0, nan, nan, nan)
    p = successes / n
    z2 = z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z / (1 + z2 / n) * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    # exact ends at 0 and n (the formula gives them up to rounding)
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return Rate(successes, n, p, low, high)


def _log_hypergeom(x: int, a_n: int, b_n: int, k: int) -> float:
    """log P(x of a's a_n among the k successes of a_n + b_n) under no association."""
    return (math.lgamma(a_n + 1) - math.lgamma(x + 1) - math.lgamma(a_n - x + 1)
            + math.lgamma(b_n + 1) - math.lgamma(k - x + 1) - math.lgamma(b_n - k + x + 1)
            - math.lgamma(a_n + b_n + 1) + math.lgamma(k + 1) + math.lgamma(a_n + b_n - k + 1))


def fisher_exact(a_successes: int, a_n: int, b_successes: int, b_n: int) -> float:
    """Two-sided p of Fisher's exact test on the 2x2 table [[a_s, a_n - a_s], [b_s, b_n - b_s]]: the summed
    hypergeometric probability of every table with the same margins no more likely than the observed one (the
    convention of R's fisher.test and scipy.stats.fisher_exact). 1.0 when a margin is empty."""
    for s, n in ((a_successes, a_n), (b_successes, b_n)):
        if not 0 <= s <= n:
            raise ValueError(f"need 0 <= successes <= n, got {s}/{n}")
    k = a_successes + b_successes  # column margin: successes in all
    if a_n == 0 or b_n == 0 or k == 0 or k == a_n + b_n:
        return 1.0
    lo, hi = max(0, k - b_n), min(k, a_n)
    observed = _log_hypergeom(a_successes, a_n, b_n, k)
    # "no more likely": with a relative tolerance, as R and scipy, so that ties are not lost to rounding
    total = sum(math.exp(lp) for x in range(lo, hi + 1) if (lp := _log_hypergeom(x, a_n, b_n, k)) <= observed + 1e-7)
    return min(1.0, total)


def stratified_exact(strata: Sequence[tuple[int, int, int, int]]) -> float:
    """Two-sided p of the exact conditional test of no association in K 2x2 tables, one per stratum
    (a_successes, a_n, b_successes, b_n): the exact Cochran-Mantel-Haenszel test, R's `mantelhaen.test(exact =
    TRUE)`. The statistic is a's successes summed over the strata; given every stratum's margins its null
    distribution is the convolution of the strata's hypergeometrics, and p sums the totals no more likely than the
    observed one (the convention of fisher_exact). Stratifying by evaluation seed compares two policies on the same
    block poses and limits, so a seed both fail (or both pass) carries no evidence. One stratum: fisher_exact."""
    dist, observed = np.ones(1), 0
    for a_s, a_n, b_s, b_n in strata:
        for s, n in ((a_s, a_n), (b_s, b_n)):
            if not 0 <= s <= n:
                raise ValueError(f"need 0 <= successes <= n, got {s}/{n}")
        k = a_s + b_s
        lo, hi = max(0, k - b_n), min(k, a_n)
        pmf = np.exp([_log_hypergeom(x, a_n, b_n, k) for x in range(lo, hi + 1)])
        dist = np.convolve(dist, pmf / pmf.sum())
        observed += a_s - lo  # index of the observed total in dist
    if len(dist) == 1:
        return 1.0
    total = dist[dist <= dist[observed] * (1 + 1e-7)].sum()  # the relative tolerance of R and scipy
    return float(min(1.0, total))


@dataclass(frozen=True)
class RateComparison:
    """Group b's success rate against group a's: the difference, Fisher's exact p, whether the intervals overlap,
    and the stratified exact p over the strata given (n_strata of them; None and 0 without)."""

    a: str
    b: str
    rate_a: Rate
    rate_b: Rate
    diff: float  # rate_b - rate_a
    p_fisher: float
    intervals_overlap: bool
    # stratified_exact over the strata the two groups share (evaluation seeds); None: none given
    p_stratified: float | None = None
    n_strata: int = 0

    def to_dict(self) -> dict:
        d = asdict(self)
        d["marks"] = significance_marks(self.p_fisher)
        for k in ("p_fisher", "p_stratified"):  # files are the same on any CPU: no last bits of a float
            d[k] = None if d[k] is None else float(f"{d[k]:.6g}")
        return d


def compare_rates(a_name: str, a_successes: int, a_n: int, b_name: str, b_successes: int, b_n: int,
                  strata: Sequence[tuple[int, int, int, int]] | None = None) -> RateComparison:
    """b against a; with `strata` (per stratum: a's successes, a's n, b's successes, b's n) also the stratified
    exact test over them."""
    ra, rb = wilson(a_successes, a_n), wilson(b_successes, b_n)
    overlap = not (ra.high < rb.low or rb.high < ra.low)
    return RateComparison(a_name, b_name, ra, rb, rb.rate - ra.rate, fisher_exact(a_successes, a_n, b_successes, b_n),
                          overlap, stratified_exact(strata) if strata else None, len(strata or ()))
