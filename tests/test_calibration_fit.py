"""Fitting motor value -> force profiles from gauge measurements (`teleserver calibrate`)."""

from __future__ import annotations

import io

import numpy as np
import pytest

from teleserver.haptics.calibration import ForceProfile, load_profile
from teleserver.haptics.fit import (
    CalibrationCsvError, calibrate_main, fit_profile, format_report, read_calibration_csv,
)
from teleserver.robot.inspire_hand import FINGERS

TABLE1 = load_profile("inspire_rh56_table1").coefficients
TRUE = {  # a plausible monotone hand: thumb stiffer than the fingers
    "thumb": (1.0e-9, -2.0e-6, 4.0e-3, 0.05),
    "index": (0.0, 1.0e-6, 2.0e-3, 0.0),
    "ring": (-5.0e-10, 1.5e-6, 1.5e-3, 0.02),
}


def cubic(c, v):
    a, b, cc, d = c
    return ((a * v + b) * v + cc) * v + d


def synthetic(rng, coeffs, fingers, n=60, noise=0.02):
    rows = []
    for f in fingers:
        v = rng.uniform(0, 1000, n).round()
        rows += [(f, float(x), float(y)) for x, y in zip(v, cubic(coeffs[f], v) + rng.normal(0, noise, n))]
    return rows


def test_recovers_known_curves_from_noisy_pairs(rng):
    report = fit_profile(synthetic(rng, TRUE, TRUE), name="lab")
    grid = np.linspace(0, 1000, 101)
    for f, c in TRUE.items():
        fit = report.finger(f)
        assert fit.fitted and fit.n_points == 60 and fit.r2 > 0.99
        assert fit.rms_n == pytest.approx(0.02, rel=0.35) and fit.max_residual_n < 0.1
        assert np.max(np.abs(cubic(fit.coefficients, grid) - cubic(c, grid))) < 0.03  # N, over the whole range
        assert fit.monotonic
    p = report.profile
    assert isinstance(p, ForceProfile) and p.name == "lab" and p.motor_range == (0.0, 1000.0)
    np.testing.assert_allclose(p.to_newtons(np.full(5, 500.0))[0], cubic(TRUE["thumb"], 500.0), atol=0.02)


def test_unmeasured_fingers_keep_the_base_profile(rng):
    report = fit_profile(synthetic(rng, TRUE, ["thumb", "index", "ring"]))
    for i in (2, 4):  # middle, pinky
        assert not report.fingers[i].fitted
        np.testing.assert_array_equal(report.profile.coefficients[i], TABLE1[i])
    assert any("middle: not measured" in w for w in report.warnings)
    assert any("middle: negative" in w for w in report.warnings)  # Table 1's middle row reads 0 N over most values
    assert "kept from inspire_rh56_table1" in report.profile.description
    text = format_report(report)
    assert "(kept from inspire_rh56_table1)" in text and text.count("\n") >= 6


def test_table1_middle_row_is_flagged_non_monotonic(rng):
    v = np.linspace(0, 1000, 50)
    rows = [("middle", float(x), float(y)) for x, y in zip(v, cubic(TABLE1[2], v) + rng.normal(0, 1e-3, 50))]
    fit = fit_profile(rows).finger("middle")
    np.testing.assert_allclose(fit.coefficients, TABLE1[2], rtol=0.05, atol=1e-4)
    assert not fit.monotonic_observed and not fit.monotonic and fit.negative_in_range
    report = fit_profile(rows)
    assert any("middle: not monotonic over the measured values" in w for w in report.warnings)
    assert any("middle: negative" in w for w in report.warnings)
    assert "no (measured)" in format_report(report)


def test_extrapolation_outside_the_measured_values_is_flagged():
    v = np.linspace(0, 300, 20)
    c = (-1e-8, 0.0, 3e-3, 0.0)  # rises up to ~316 counts, then falls
    fit = fit_profile([("index", float(x), float(cubic(c, x))) for x in v]).finger("index")
    assert fit.monotonic_observed and not fit.monotonic_range and not fit.monotonic


def test_too_few_points_fall_back_to_the_base_or_fail():
    rows = [("thumb", 100.0, 1.0), ("thumb", 200.0, 2.0), ("thumb", 200.0, 2.1), ("thumb", 300.0, 3.0)]
    with pytest.raises(ValueError, match="nothing to fit"):
        fit_profile(rows)
    with pytest.raises(ValueError, match="unknown finger"):
        fit_profile([("palm", 1.0, 1.0)])


def write(tmp_path, text, name="cal.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_csv_reading_and_errors_with_line_numbers(tmp_path):
    good = write(tmp_path, "# gauge session 1\nfinger,motor_value,force_n\nthumb,100,0.5\n\nIndex , 200 , 1.25\n"
                           "ring,0,-0.01\n")
    rows = read_calibration_csv(good)
    assert [(r.finger, r.motor_value, r.force_n) for r in rows] == [
        ("thumb", 100.0, 0.5), ("index", 200.0, 1.25), ("ring", 0.0, -0.01)]  # zero noise is kept

    bad = write(tmp_path, "finger,motor_value,force_n\nthumb,100,0.5\npalm,1,1\nindex,abc,1\nring,5,nan\n"
                          "pinky,5\nmiddle,40000,-2\n")
    with pytest.raises(CalibrationCsvError) as e:
        read_calibration_csv(bad)
    msg = str(e.value)
    for line, what in ((3, "unknown finger 'palm'"), (4, "motor_value 'abc' is not a number"),
                       (5, "force_n 'nan' is not finite"), (6, "expected 3 fields"),
                       (7, "outside the int16 register range"), (7, "force_n -2 is below -0.2 N")):
        assert f"cal.csv:{line}:" in msg and what in msg
    assert "cal.csv:2:" not in msg

    with pytest.raises(CalibrationCsvError, match="cal.csv:1: header must be"):
        read_calibration_csv(write(tmp_path, "finger;value;N\nthumb;1;1\n"))
    with pytest.raises(CalibrationCsvError, match="empty"):
        read_calibration_csv(write(tmp_path, "# nothing\n"))


def test_calibrate_main_writes_a_loadable_profile(tmp_path, rng):
    lines = ["finger,motor_value,force_n"] + [f"{f},{v:g},{y:.6f}" for f, v, y in synthetic(rng, TRUE, TRUE)]
    csv_path = write(tmp_path, "\n".join(lines) + "\n")
    out = tmp_path / "profiles" / "lab1.json"
    out.parent.mkdir()
    buf = io.StringIO()
    report = calibrate_main(csv_path, "lab1", out, out=buf)
    loaded = load_profile(out)
    assert loaded.name == "lab1"
    np.testing.assert_allclose(loaded.coefficients, report.profile.coefficients)
    assert f"wrote {out}" in buf.getvalue() and "thumb" in buf.getvalue()
    with pytest.raises(ValueError, match="must match"):
        calibrate_main(csv_path, "../evil", out=buf)


def test_calibrate_main_default_output_is_name_json(tmp_path, rng, monkeypatch):
    lines = ["finger,motor_value,force_n"] + [f"{f},{v:g},{y:.6f}" for f, v, y in synthetic(rng, TRUE, ["index"])]
    csv_path = write(tmp_path, "\n".join(lines) + "\n")
    monkeypatch.chdir(tmp_path)
    calibrate_main(csv_path, "idx", out=io.StringIO())
    assert load_profile(tmp_path / "idx.json").name == "idx"
    assert FINGERS[1] == "index"
