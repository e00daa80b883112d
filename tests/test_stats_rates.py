"""Success-rate statistics: Wilson intervals, Fisher's exact test and its stratified form (the exact
Cochran-Mantel-Haenszel test) against published values and scipy."""

from __future__ import annotations

import random

import pytest
from scipy.stats import binomtest
from scipy.stats import fisher_exact as scipy_fisher

from teleserver.analysis.stats import compare_rates, fisher_exact, stratified_exact, wilson


def test_wilson_matches_published_intervals():
    # Newcombe (1998), Stat. Med. 17:857, Table I, method 3 (Wilson score): 81/263 -> 0.2553-0.3662,
    # 15/148 -> 0.0624-0.1605, 0/20 -> 0-0.1611, 1/29 -> 0.0061-0.1718
    for (k, n), (lo, hi) in {(81, 263): (0.2553, 0.3662), (15, 148): (0.0624, 0.1605), (0, 20): (0.0, 0.1611),
                             (1, 29): (0.0061, 0.1718)}.items():
        r = wilson(k, n)
        assert (round(r.low, 4), round(r.high, 4)) == (lo, hi)
    assert wilson(10, 10).high == 1.0 and wilson(0, 10).low == 0.0
    assert wilson(21, 25).text() == "21/25 (84 %, 95 % CI 65-94 %)"
    with pytest.raises(ValueError, match="successes <= n"):
        wilson(5, 4)


def test_fisher_matches_the_tea_tasting_and_scipy():
    assert fisher_exact(3, 4, 1, 4) == pytest.approx(0.4857142857, rel=1e-9)  # Fisher's lady tasting tea
    assert fisher_exact(0, 10, 0, 10) == 1.0 and fisher_exact(0, 0, 3, 5) == 1.0
    rng = random.Random(19)
    for _ in range(500):
        an, bn = rng.randint(1, 120), rng.randint(1, 120)
        a, b = rng.randint(0, an), rng.randint(0, bn)
        assert fisher_exact(a, an, b, bn) == pytest.approx(scipy_fisher([[a, an - a], [b, bn - b]]).pvalue,
                                                           rel=1e-9, abs=1e-300)


def test_compare_rates_says_when_the_goal_of_20_points_is_met():
    # 50 episodes each: 40 vs 25 successes is 30 points apart, separated (p ~0.0025) with disjoint intervals
    c = compare_rates("act", 25, 50, "haptic-act", 40, 50)
    assert c.diff == pytest.approx(0.3) and c.p_fisher < 0.01 and not c.intervals_overlap
    near = compare_rates("act", 21, 25, "haptic-act", 21, 25)
    assert near.p_fisher == pytest.approx(1.0) and near.intervals_overlap


def test_stratified_exact_matches_r_and_reduces_to_fisher_and_mcnemar():
    # R's ?mantelhaen.test, Agresti (1990) penicillin and rabbits: 5 strata (penicillin level) of immediate vs
    # delayed injection, cured of n; `mantelhaen.test(Rabbits, exact = TRUE)` gives p = 0.040 (S = 16).
    rabbits = [(0, 6, 0, 5), (3, 6, 0, 6), (6, 6, 2, 6), (5, 6, 6, 6), (2, 2, 5, 5)]
    assert stratified_exact(rabbits) == pytest.approx(0.0399449036, rel=1e-8)  # R prints 0.03994
    rng = random.Random(23)
    for _ in range(200):  # one stratum: Fisher's exact test
        an, bn = rng.randint(1, 60), rng.randint(1, 60)
        a, b = rng.randint(0, an), rng.randint(0, bn)
        assert stratified_exact([(a, an, b, bn)]) == pytest.approx(fisher_exact(a, an, b, bn), rel=1e-9, abs=1e-300)
    for _ in range(200):  # matched pairs (one episode each per seed): the exact McNemar test, a binomial test
        pairs = [(rng.random() < 0.6, rng.random() < 0.3) for _ in range(rng.randint(1, 60))]
        a_only = sum(x and not y for x, y in pairs)
        discordant = sum(x != y for x, y in pairs)
        want = binomtest(a_only, discordant, 0.5).pvalue if discordant else 1.0
        assert stratified_exact([(int(x), 1, int(y), 1) for x, y in pairs]) == pytest.approx(want, rel=1e-9)
    for _ in range(300):  # against enumerating every set of tables with the strata's margins, in exact fractions
        strata = []
        for _ in range(rng.randint(1, 4)):
            an, bn = rng.randint(0, 4), rng.randint(0, 4)
            strata.append((rng.randint(0, an), an, rng.randint(0, bn), bn))
        assert stratified_exact(strata) == pytest.approx(_enumerated_p(strata), rel=1e-12, abs=1e-15)
    # Seeds both groups always pass or always fail carry no evidence; order does not matter.
    padded = [(0, 2, 0, 2), *rabbits, (2, 2, 2, 2), (0, 0, 1, 3)]
    assert stratified_exact(padded) == pytest.approx(stratified_exact(rabbits[::-1]), rel=1e-12)
    assert stratified_exact([]) == 1.0 and stratified_exact([(1, 1, 0, 1)]) == 1.0
    with pytest.raises(ValueError, match="successes <= n"):
        stratified_exact([(3, 2, 0, 2)])


def _enumerated_p(strata):
    """The exact stratified p by brute force: every combination of per-stratum tables with the same margins, its
    probability a product of hypergeometrics (math.comb, exact fractions), the observed total's p summed."""
    from fractions import Fraction
    from itertools import product
    from math import comb

    options = []
    for a_s, a_n, b_s, b_n in strata:
        k = a_s + b_s
        xs = range(max(0, k - b_n), min(k, a_n) + 1)
        options.append([(x, Fraction(comb(a_n, x) * comb(b_n, k - x), comb(a_n + b_n, k))) for x in xs])
    by_total: dict[int, Fraction] = {}
    for combo in product(*options):
        total = sum(x for x, _ in combo)
        p = Fraction(1)
        for _, q in combo:
            p *= q
        by_total[total] = by_total.get(total, Fraction(0)) + p
    observed = by_total[sum(s[0] for s in strata)]
    return float(sum(p for p in by_total.values() if p <= observed * (1 + Fraction(1, 10**7))))
