"""The safety filter: one concrete case per rule, the counters, configuration checks."""

import numpy as np
import pytest

from teleserver.control.safety import REASON_MALFORMED, REASON_WORKSPACE, SafetyConfig, SafetyFilter
from teleserver.robot import xarm7
from teleserver.robot.kinematics import xarm7_dh_flange
from teleserver.robot.robot import HOME, joint_limits, safe_joint_velocity

LIM = joint_limits()
ARM_STEP = xarm7.SAFE_JOINT_VELOCITY / 120.0


def flange_p(q: np.ndarray) -> np.ndarray:
    return xarm7_dh_flange(q[:7])[:3, 3]


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(rate_hz=0.0),
        dict(velocity_scale=0.0),
        dict(velocity_scale=1.01),
        dict(workspace_lower=(0.5, -0.6, 0.02), workspace_upper=(0.4, 0.6, 0.9)),
        dict(workspace_upper=(0.75, 0.6, float("nan"))),
        dict(workspace_lower=(0.0, 0.0)),
    ],
)
def test_config_rejects_bad_values(kwargs):
    with pytest.raises(ValueError):
        SafetyConfig(**kwargs)


def test_default_workspace_contains_home_and_zero_pose():
    f = SafetyFilter()
    assert f._box_distance(HOME) == 0.0 and f._box_distance(np.zeros(13)) == 0.0


def test_small_step_passes_unchanged():
    f = SafetyFilter()
    cmd = HOME + 0.004  # within every joint's step (the slowest, thumb pitch, moves 0.0044 rad per tick)
    res = f.filter(HOME, cmd)
    assert not res.rejected and res.reason == ""
    assert np.array_equal(res.q, cmd) and not res.clamped.any()
    assert f.counters.filtered == 1 and f.counters.clamped == 0


def test_position_limits_clamp():
    f = SafetyFilter()
    prev = HOME.copy()
    prev[3] = LIM.lower[3] + 0.005  # joint4 near its lower limit
    prev[8] = LIM.upper[8] - 0.001  # thumb pitch near its upper limit
    cmd = prev.copy()
    cmd[3] -= 0.01
    cmd[8] += 0.01
    res = f.filter(prev, cmd)
    assert not res.rejected
    assert res.q[3] == LIM.lower[3] and res.q[8] == LIM.upper[8]
    assert np.flatnonzero(res.clamped).tolist() == [3, 8]
    assert f.counters.clamped == 1


def test_step_bound_per_joint():
    f = SafetyFilter()
    cmd = HOME.copy()
    cmd[0] += 1.0  # arm: planner-safe 2.14 rad/s
    cmd[5] -= 1.0
    cmd[9] += 1.0  # index finger: 0.7 x its rated velocity (a servo driven at its limit overshoots it)
    res = f.filter(HOME, cmd)
    assert not res.rejected
    assert np.isclose(res.q[0] - HOME[0], ARM_STEP) and np.isclose(res.q[5] - HOME[5], -ARM_STEP)
    assert np.isclose(res.q[9] - HOME[9], 0.7 * LIM.velocity[9] / 120.0)
    assert np.allclose(f.config.max_step(), safe_joint_velocity() / 120.0)
    assert np.flatnonzero(res.clamped).tolist() == [0, 5, 9]
    # Half the velocity scale, half the step.
    half = SafetyFilter(SafetyConfig(velocity_scale=0.5)).filter(HOME, cmd)
    assert np.isclose(half.q[0] - HOME[0], 0.5 * ARM_STEP)


def test_step_bound_holds_when_prev_is_outside_a_limit():
    # A measured q_prev past a limit is walked back at the step bound, not snapped back (no jump).
    f = SafetyFilter()
    prev = HOME.copy()
    prev[3] = LIM.lower[3] - 0.05
    res = f.filter(prev, prev)
    assert np.isclose(res.q[3], prev[3] + ARM_STEP) and res.clamped[3]


@pytest.mark.parametrize("cmd", [np.full(13, np.nan), "inf", np.zeros(12), np.zeros((13, 1)), None, "text"])
def test_malformed_command_is_rejected_and_holds(cmd):
    f = SafetyFilter()
    if isinstance(cmd, str) and cmd == "inf":
        cmd = HOME.copy()
        cmd[4] = np.inf
    res = f.filter(HOME, cmd)
    assert res.rejected and res.reason == REASON_MALFORMED
    assert np.array_equal(res.q, HOME) and not res.clamped.any()
    assert f.counters.rejected_nonfinite == 1 and f.counters.filtered == 1


def test_workspace_exit_is_rejected_and_holds_prev():
    p_home = flange_p(HOME)
    # A box whose +x face is 1 mm in front of the home flange.
    cfg = SafetyConfig(workspace_upper=(p_home[0] + 0.001, 0.6, 0.9))
    f = SafetyFilter(cfg)
    cmd = HOME.copy()
    cmd[1] += 0.015  # joint2 leans the arm forward
    assert flange_p(cmd)[0] > cfg.workspace_upper[0]  # the case is what it claims to be
    prev = HOME.copy()
    prev[10] = 0.2  # hand state is held too
    cmd[10] = 0.21
    res = f.filter(prev, cmd)
    assert res.rejected and res.reason == REASON_WORKSPACE
    assert np.array_equal(res.q, prev)
    assert f.counters.rejected_workspace == 1
    # Moving back inside the box is accepted.
    back = HOME.copy()
    back[1] -= 0.015
    assert not f.filter(HOME, back).rejected


def test_default_workspace_floor():
    # Leaning forward step by step, the arm is stopped at the default box's z >= 0.02 m floor above the table.
    f = SafetyFilter()
    q_prev = HOME.copy()
    q_prev[1], q_prev[3] = 0.7, 1.4  # reaching forward, flange ~0.12 m above the table
    assert flange_p(q_prev)[2] > 0.1
    for _ in range(100):
        cmd = q_prev.copy()
        cmd[1] += 1.0  # asks for far more than a tick allows: the step bound makes it a walk
        res = f.filter(q_prev, cmd)
        if res.rejected:
            break
        q_prev = res.q
    assert res.rejected and res.reason == REASON_WORKSPACE
    assert np.array_equal(res.q, q_prev)
    stepped = q_prev.copy()
    stepped[1] += ARM_STEP
    assert flange_p(q_prev)[2] >= 0.02 > flange_p(stepped)[2]
    assert f.counters.rejected_workspace == 1 and f.counters.clamped == f.counters.filtered - 1


def test_outside_the_box_only_moves_that_bring_it_closer_are_accepted():
    p_home = flange_p(HOME)
    f = SafetyFilter(SafetyConfig(workspace_upper=(p_home[0] - 0.01, 0.6, 0.9)))  # home is 1 cm beyond the box
    toward, away = HOME.copy(), HOME.copy()
    toward[1] -= 0.01
    away[1] += 0.01
    assert flange_p(toward)[0] < p_home[0] < flange_p(away)[0]
    assert not f.filter(HOME, toward).rejected
    res = f.filter(HOME, away)
    assert res.rejected and np.array_equal(res.q, HOME)
    assert f.filter(HOME, HOME).rejected  # standing still outside the box is not "closer"


def test_non_finite_or_malformed_prev_raises():
    f = SafetyFilter()
    bad = HOME.copy()
    bad[2] = np.nan
    with pytest.raises(ValueError):
        f.filter(bad, HOME)
    with pytest.raises(ValueError):
        f.filter(HOME[:7], HOME)
    assert f.counters.filtered == 0


def test_counters_accumulate():
    f = SafetyFilter()
    far = HOME + 1.0
    f.filter(HOME, HOME)
    f.filter(HOME, far)
    f.filter(HOME, far)
    f.filter(HOME, np.full(13, np.nan))
    c = f.counters
    assert (c.filtered, c.clamped, c.rejected_nonfinite, c.rejected_workspace) == (4, 2, 1, 0)


def test_result_is_frozen():
    res = SafetyFilter().filter(HOME, HOME)
    with pytest.raises(AttributeError):
        res.rejected = True
