"""teleserver.analysis: statistics against scipy on fixed data, grasp segmentation on known contact times,
plots and reports written for real."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import stats as st

from teleserver.analysis.grasp import grasp_forces, grasp_phase
from teleserver.analysis.report import markdown_table, write_report
from teleserver.analysis.stats import compare, significance_marks, summarize

# Fixed data (not random): two groups of fingertip forces [N] with a clear difference and unequal spreads.
A = np.array([2.31, 1.87, 2.95, 2.44, 3.10, 2.62, 1.99, 2.78, 2.51, 2.20])
B = np.array([1.62, 1.95, 1.41, 1.88, 1.70, 2.02, 1.55, 1.79, np.nan, 1.66, 1.73, 1.49])


def test_summary_matches_numpy_and_drops_nans():
    s = summarize(B)
    b = B[np.isfinite(B)]
    assert s.n == 11
    assert s.mean == pytest.approx(b.mean())
    assert s.std == pytest.approx(np.std(b, ddof=1))
    assert s.sem == pytest.approx(st.sem(b))
    assert (s.q1, s.median, s.q3) == pytest.approx(tuple(np.percentile(b, [25, 50, 75])))
    assert (s.min, s.max) == (1.41, 2.02)
    one = summarize([3.0, np.nan])
    assert one.n == 1 and one.mean == 3.0 and math.isnan(one.std) and math.isnan(one.sem)
    assert summarize([]).n == 0 and math.isnan(summarize([]).mean)


def test_compare_matches_scipy():
    c = compare("off", A, "on", B)
    b = B[np.isfinite(B)]
    student = st.ttest_ind(A, b, equal_var=True)
    welch = st.ttest_ind(A, b, equal_var=False)
    assert (c.n_a, c.n_b) == (10, 11)
    assert c.t_student == pytest.approx(student.statistic) and c.p_student == pytest.approx(student.pvalue)
    assert c.t_welch == pytest.approx(welch.statistic) and c.p_welch == pytest.approx(welch.pvalue)
    assert c.t_student != pytest.approx(c.t_welch)  # unequal n and spreads: the two tests differ
    assert c.diff == pytest.approx(b.mean() - A.mean())
    assert c.rel_diff == pytest.approx((b.mean() - A.mean()) / A.mean())
    sp = math.sqrt(((len(A) - 1) * A.var(ddof=1) + (len(b) - 1) * b.var(ddof=1)) / (len(A) + len(b) - 2))
    assert c.cohen_d == pytest.approx((b.mean() - A.mean()) / sp)
    assert c.cohen_d < -1.5 and c.p_student < 0.001 and c.marks() == "***"
    d = c.to_dict()
    assert d["a"] == "off" and d["marks_student"] == "***" and d["p_welch"] == c.p_welch


def test_compare_degenerate_groups_are_nan_not_errors():
    c = compare("a", [1.0], "b", [2.0, 3.0])
    assert math.isnan(c.p_student) and math.isnan(c.p_welch) and c.marks() == "n.s."
    z = compare("a", [0.0, 0.0], "b", [1.0, 2.0])
    assert math.isnan(z.rel_diff) and z.diff == 1.5


@pytest.mark.parametrize("p,marks", [(0.0005, "***"), (0.001, "**"), (0.009, "**"), (0.01, "*"), (0.049, "*"),
                                     (0.05, "n.s."), (0.7, "n.s."), (float("nan"), "n.s.")])
def test_significance_marks(p, marks):
    assert significance_marks(p) == marks


def _episode(dt=1 / 30, duration=6.0):
    """Known contacts: a 0.1 s brush at 1.0 s (index only), the grasp from 2.0 s to 4.5 s with a 0.1 s dip
    at 3.0 s, then free; t starts at an offset like a real recording."""
    t = 100.0 + np.arange(0, duration, dt)
    rel = t - 100.0
    f = np.zeros((t.size, 5))
    f[(rel >= 1.0) & (rel < 1.1), 1] = 0.4  # brush: shorter than min_duration_s
    grasp = (rel >= 2.0) & (rel < 4.5) & ~((rel >= 3.0) & (rel < 3.1))
    f[grasp] = [1.0, 0.8, 0.6, 0.3, 0.1]
    return f, t, rel


def test_grasp_phase_on_known_contact_times():
    f, t, rel = _episode()
    s, e = grasp_phase(f, t)
    assert rel[s] == pytest.approx(2.0, abs=1 / 30)
    assert rel[e - 1] == pytest.approx(4.5, abs=1 / 30) and rel[e - 1] < 4.5
    assert np.all(f[e:] == 0)  # nothing in contact after the release
    g = grasp_forces(f, t)
    assert g.shape == (e - s, 5)
    assert (g[:, 0] == 0).sum() == pytest.approx(3, abs=1)  # the dip stays inside the phase
    # A longer required duration than the brush but shorter than the grasp changes nothing; a threshold above
    # the total force finds no grasp; a min duration longer than any run finds none.
    assert grasp_phase(f, t, min_duration_s=0.5) == (s, e)
    assert grasp_phase(f, t, contact_threshold_n=5.0) is None
    assert grasp_phase(f, t, min_duration_s=3.0) is None
    # The brush alone counts when min_duration_s allows it.
    s2, _ = grasp_phase(f, t, min_duration_s=0.0)
    assert rel[s2] == pytest.approx(1.0, abs=1 / 30)


def test_grasp_no_contact_and_bad_input():
    t = np.arange(10) / 30
    assert grasp_phase(np.zeros((10, 5)), t) is None
    assert grasp_forces(np.zeros((10, 5)), t).shape == (0, 5)
    nan = np.full((10, 5), np.nan)
    assert grasp_phase(nan, t) is None
    with pytest.raises(ValueError, match=r"\(T, 5\)"):
        grasp_phase(np.zeros((10, 4)), t)
    with pytest.raises(ValueError, match="match"):
        grasp_phase(np.zeros((10, 5)), t[:5])
    with pytest.raises(ValueError, match="non-decreasing"):
        grasp_phase(np.zeros((10, 5)), t[::-1])


def test_markdown_table_and_report(tmp_path):
    table = markdown_table(["group", "n", "mean [N]", "p"],
                           [["on|off", 3, 1.23456, 1.2e-5], ["x", 0, float("nan"), 0.5]])
    lines = table.strip().splitlines()
    assert lines[0] == "| group | n | mean [N] | p |" and lines[1] == "|---|---|---|---|"
    assert lines[2] == "| on\\|off | 3 | 1.235 | 1.20e-05 |" and "nan" in lines[3]
    with pytest.raises(ValueError):
        markdown_table(["a", "b"], [[1]])
    c = compare("off", A, "on", B)
    md, js = write_report(tmp_path / "r", "Study", [("Forces", table + "\n![box](box.png)\n")],
                          {"comparison": c, "array": np.array([1.0, np.nan]), "n": np.int64(3),
                           "floats": [2 / 3, 1e-7 / 3, 4.621251693999511, np.float32(0.1)]},
                          ["teleserver analyze x.mcap -o r"])
    text = md.read_text()
    assert text.startswith("# Study") and "teleserver analyze x.mcap -o r" in text and "## Forces" in text
    assert "![box](box.png)" in text
    data = json.loads(js.read_text())
    assert data["commands"] == ["teleserver analyze x.mcap -o r"]
    assert data["data"]["comparison"]["p_student"] == pytest.approx(c.p_student, rel=1e-5)
    assert data["data"]["array"] == [1.0, None] and data["data"]["n"] == 3
    # every float to 6 significant digits (the last bits differ between CPUs), however small or from float32
    assert data["data"]["floats"] == [0.666667, 3.33333e-08, 4.62125, 0.1]


def test_plots_write_pngs(tmp_path):
    from teleserver.analysis.plots import bar_chart, box_plot_per_finger, mean_force_curves

    rng = np.random.default_rng(0)
    groups = {"off": rng.normal(2.5, 0.3, (8, 5)), "on": rng.normal(1.8, 0.2, (7, 5))}
    groups["on"][0, 4] = np.nan  # a missing finger value is tolerated
    comps = {("off", "on"): [compare("off", groups["off"][:, i], "on", groups["on"][:, i]) for i in range(5)]}
    for fn, name in ((box_plot_per_finger, "box.png"), (bar_chart, "bar.png")):
        p = fn(groups, tmp_path / name, title="t", comparisons=comps)
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5000
    with pytest.raises(ValueError, match="not plotted"):
        box_plot_per_finger(groups, tmp_path / "x.png", comparisons={("off", "nope"): comps[("off", "on")]})
    with pytest.raises(ValueError, match=r"\(n, 5\)"):
        bar_chart({"a": np.zeros((3, 4))}, tmp_path / "y.png")
    curves = {"off": [rng.random((30, 5)), rng.random((45, 5))], "on": [rng.random((20, 5))]}
    p = mean_force_curves(curves, tmp_path / "curves.png", dt_s=1 / 30)
    assert p.read_bytes()[:4] == b"\x89PNG"
