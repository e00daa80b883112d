"""Motor value -> newton profiles: the paper's Table 1, the simulator's profile, the safety rules."""

import json

import numpy as np
import pytest

from teleserver.haptics.calibration import ForceProfile, available_profiles, load_profile

TABLE1 = np.array([
    [2.25e-9, -5.28e-6, 8.03e-3, 3.23e-1],
    [3.23e-10, -4.18e-7, 2.05e-3, -2.11e-2],
    [5.51e-10, -1.88e-6, 3.45e-4, -3.76e-2],
    [-4.98e-10, 2.40e-6, 1.71e-3, -1.13e-2],
    [0.0, 5.73e-7, 1.43e-3, 2.39e-2],
])


def cubic(c, v):
    return c[0] * v**3 + c[1] * v**2 + c[2] * v + c[3]


def test_table1_is_the_packaged_real_hand_profile():
    p = load_profile("inspire_rh56_table1")
    np.testing.assert_array_equal(p.coefficients, TABLE1)
    v = np.array([300.0, 500.0, 700.0, 800.0, 900.0])
    expected = np.maximum([cubic(TABLE1[i], v[i]) for i in range(5)], 0.0)
    np.testing.assert_allclose(p.to_newtons(v), expected, rtol=1e-12)
    assert p.to_newtons(v)[0] > 2.0  # thumb at 300 counts: ~2.3 N


def test_middle_finger_row_never_goes_negative():
    p = load_profile("inspire_rh56_table1")
    assert cubic(TABLE1[2], 1000.0) < -0.9  # as printed
    grid = np.linspace(-2000, 3000, 501)
    for v in grid:
        f = p.to_newtons(np.full(5, v))
        assert np.all(f >= 0) and np.all(np.isfinite(f))
    assert p.to_newtons(np.full(5, 1000.0))[2] == 0.0


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 1e300, -1e300])
def test_corrupt_readings_give_finite_non_negative_forces(bad):
    for name in available_profiles():
        f = load_profile(name).to_newtons(np.array([bad, 100.0, bad, 200.0, 300.0]))
        assert np.all(np.isfinite(f)) and np.all(f >= 0)
        if not np.isfinite(bad):
            assert f[0] == 0.0 and f[2] == 0.0


def test_motor_values_are_clipped_to_the_operating_range():
    p = load_profile("inspire_rh56_table1")
    np.testing.assert_array_equal(p.to_newtons(np.full(5, 5000.0)), p.to_newtons(np.full(5, 1000.0)))


def test_sim_profile_inverse_roundtrip():
    p = load_profile("sim_inspire")
    forces = np.array([0.0, 0.5, 1.7, 3.0, 8.0])
    motor = p.to_motor_values(forces)
    assert np.all(motor == np.round(motor))
    back = p.to_newtons(motor)
    assert np.all(back >= forces - 1e-9) and np.all(back - forces <= p.coefficients[:, 2] + 1e-9)
    assert np.all(p.to_motor_values(np.array([1e9] * 5)) == 1000)
    assert np.all(p.to_motor_values(np.array([np.nan] * 5)) == 0)


def test_profile_json_roundtrip_and_loading_by_path(tmp_path):
    p = load_profile("inspire_rh56_table1")
    path = tmp_path / "mine.json"
    path.write_text(p.to_json())
    q = load_profile(path)
    np.testing.assert_array_equal(q.coefficients, p.coefficients)
    assert q.name == p.name and q.motor_range == p.motor_range


def test_bad_profiles_are_rejected_with_reasons(tmp_path):
    with pytest.raises(FileNotFoundError, match="inspire_rh56_table1"):
        load_profile("no_such_profile")
    with pytest.raises(ValueError, match="shape"):
        ForceProfile("x", np.zeros((4, 4)))
    with pytest.raises(ValueError, match="finite"):
        ForceProfile("x", np.full((5, 4), np.nan))
    for bad_range in ((0, 1e200), (0, float("inf")), (500, 100), (-1e6, 0)):
        with pytest.raises(ValueError, match="motor_range"):
            ForceProfile("x", TABLE1, bad_range)
    data = json.loads(load_profile("sim_inspire").to_json())
    del data["coefficients"]["ring"]
    path = tmp_path / "broken.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="ring"):
        load_profile(path)
    data["schema_version"] = 99
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="schema_version"):
        load_profile(path)
