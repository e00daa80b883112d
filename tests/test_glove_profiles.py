"""Glove profiles: brakes per finger, dead-band, gain, duty ceiling, the paper's duty law, JSON."""

from __future__ import annotations

import math

import numpy as np
import pytest

from teleserver.haptics.glove_profiles import (
    DK1, NOVA, GloveProfile, get_glove_profile, glove_duty, load_glove_profile, save_glove_profile,
)


def law(f):  # the paper: sqrt((f - m) / n), m = 1.72e-3 N, n = 2.57 N
    return math.sqrt((f - 1.72e-3) / 2.57) if f > 1.72e-3 else 0.0


def test_duty_law_values_by_hand():
    d = glove_duty(np.array([0.0, 0.5, 1.0, 2.0, 10.0]), DK1)
    np.testing.assert_allclose(d, [0.0, law(0.5), law(1.0), law(2.0), 1.0], rtol=1e-12)
    assert d[2] == pytest.approx(0.62325, abs=1e-5)  # sqrt(0.99828 / 2.57)


def test_nova_never_drives_the_pinky():
    for f in (np.full(5, 1.0), np.full(5, 100.0), np.array([0, 0, 0, 0, 5.0])):
        d = glove_duty(f, NOVA)
        assert d[4] == 0.0
    np.testing.assert_allclose(glove_duty(np.full(5, 1.0), NOVA)[:4], law(1.0))
    assert glove_duty(np.full(5, 1.0), DK1)[4] == pytest.approx(law(1.0))


def test_dead_band_and_gain():
    p = GloveProfile("test", (True,) * 5, gain=(2.0, 1.0, 1.0, 1.0, 0.0), dead_band_n=(0.1, 0.5, 0.0, 0.0, 0.0))
    d = glove_duty(np.array([0.09, 0.49, 0.3, 0.3, 3.0]), p)
    np.testing.assert_allclose(d, [0.0, 0.0, law(0.3), law(0.3), 0.0])
    d = glove_duty(np.array([0.5, 0.6, 0.0, 0.0, 0.0]), p)
    np.testing.assert_allclose(d[:2], [law(1.0), law(0.6)])  # gain after the dead band; a force above it is kept


def test_duty_is_clamped_and_never_nan():
    p = GloveProfile("soft", (True,) * 5, max_duty=0.4)
    d = glove_duty(np.array([100.0, 0.2, np.nan, -3.0, np.inf]), p)
    np.testing.assert_allclose(d, [0.4, min(law(0.2), 0.4), 0.0, 0.0, 0.0])
    assert np.all((d >= 0) & (d <= 0.4))


def test_bad_profiles_and_inputs_fail_clearly():
    for kw in (dict(fingers_with_brakes=(True,) * 4), dict(gain=(1, 1, 1, 1, -1)), dict(max_duty=0.0),
               dict(max_duty=1.5), dict(dead_band_n=(0, 0, 0, 0, np.nan))):
        args = dict(fingers_with_brakes=(True,) * 5) | kw
        with pytest.raises(ValueError):
            GloveProfile("bad", **args)
    with pytest.raises(ValueError, match="5 fingertip forces"):
        glove_duty(np.zeros(4), DK1)


def test_lookup_by_name_lists_the_builtins():
    assert get_glove_profile("Nova") is NOVA and get_glove_profile("dk1") is DK1
    with pytest.raises(ValueError, match="built-in: dk1, nova"):
        get_glove_profile("haptx")


def test_json_roundtrip(tmp_path):
    p = GloveProfile("lab-nova", (True, True, True, True, False), gain=(1.5, 1, 1, 1, 1),
                     dead_band_n=(0.05,) * 5, max_duty=0.8, description="lab glove")
    path = tmp_path / "lab.json"
    save_glove_profile(p, path)
    assert load_glove_profile(path) == p
    assert get_glove_profile(str(path)) == p
    path.write_text(path.read_text().replace('"schema_version": 1', '"schema_version": 9'))
    with pytest.raises(ValueError, match="schema_version"):
        load_glove_profile(path)
