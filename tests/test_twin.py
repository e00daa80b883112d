"""The twin's IK: convergence, the per-tick velocity bound, holding, bad input, the hand."""

import numpy as np
import pytest

from teleserver.control.safety import SafetyConfig, SafetyFilter
from teleserver.robot import xarm7
from teleserver.robot.kinematics import xarm7_dh_flange
from teleserver.robot.robot import HOME, joint_limits
from teleserver.robot.transforms import axis_angle_matrix
from teleserver.twin.ik import TwinConfig, TwinIK

LIM = joint_limits()
DT = 1.0 / 120.0
ARM_STEP = xarm7.SAFE_JOINT_VELOCITY * DT
STEP_TOL = 1e-12  # rounding only: the bound is enforced exactly


def pose_error(T: np.ndarray, T_ref: np.ndarray) -> tuple[float, float]:
    """(position error [m], rotation angle error [rad])."""
    R = T[:3, :3].T @ T_ref[:3, :3]
    return float(np.linalg.norm(T[:3, 3] - T_ref[:3, 3])), float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


def in_limits(q: np.ndarray) -> bool:
    return bool(np.all(q >= LIM.lower - 1e-12) and np.all(q <= LIM.upper + 1e-12))


@pytest.fixture(scope="module")
def twin() -> TwinIK:
    return TwinIK(TwinConfig())


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(rate_hz=0.0),
        dict(rate_hz=float("nan")),
        dict(position_weight=0.0),
        dict(orientation_weight=-1.0),
        dict(posture_weight=float("inf")),
        dict(velocity_scale=0.0),
        dict(velocity_scale=1.5),
    ],
)
def test_config_rejects_bad_values(kwargs):
    with pytest.raises(ValueError):
        TwinConfig(**kwargs)


def test_initial_state_is_home_and_flange_matches_dh(twin):
    twin.reset(HOME)
    assert np.array_equal(twin.q, HOME)
    assert twin.step_count == 0 and twin.target is None
    T = twin.flange_pose()
    assert np.allclose(T[:3, 3], (0.400, 0.0, 0.400), atol=1e-3)  # docs: home flange at (0.4, 0, 0.4), pointing down
    assert pose_error(T, xarm7_dh_flange(HOME[:7]))[0] < 1e-4


def test_converges_to_reachable_targets_within_velocity_bound(twin):
    rng = np.random.default_rng(7)
    for _ in range(6):
        q_goal = np.clip(HOME[:7] + rng.uniform(-0.5, 0.5, 7), LIM.lower[:7], LIM.upper[:7])
        target = xarm7_dh_flange(q_goal)
        twin.reset(HOME)
        q = twin.q
        for _ in range(240):  # 2 s at 120 Hz
            q_new = twin.step(target)
            assert np.abs(q_new[:7] - q[:7]).max() <= ARM_STEP + STEP_TOL
            assert in_limits(q_new)
            q = q_new
        pos_err, rot_err = pose_error(twin.flange_pose(), target)
        assert pos_err < 2e-3 and rot_err < 0.02, (pos_err, rot_err)
        # The set-point agrees with the vendor's independent kinematics (only the model's rounding differs).
        dh_err = pose_error(xarm7_dh_flange(q[:7]), target)
        assert dh_err[0] < 2e-3 and dh_err[1] < 0.02
        assert np.array_equal(q[7:], HOME[7:])  # the hand is not part of the IK


def test_far_jump_saturates_exactly_at_velocity_bound(twin):
    twin.reset(HOME)
    target = xarm7_dh_flange(HOME[:7])
    target[:3, 3] += (0.0, 0.3, -0.2)
    steps = []
    q = twin.q
    for _ in range(20):
        q_new = twin.step(target)
        steps.append(np.abs(q_new[:7] - q[:7]).max())
        q = q_new
    assert max(steps) <= ARM_STEP + STEP_TOL
    assert max(steps) > 0.99 * ARM_STEP  # the limiter is what shapes the motion here


def test_velocity_scale_lowers_the_bound():
    twin = TwinIK(TwinConfig(velocity_scale=0.25))
    target = xarm7_dh_flange(HOME[:7])
    target[:3, 3] += (0.0, 0.3, 0.0)
    q = twin.q
    for _ in range(30):
        q_new = twin.step(target)
        assert np.abs(q_new[:7] - q[:7]).max() <= 0.25 * ARM_STEP + STEP_TOL
        q = q_new


def test_unreachable_target_moves_toward_it_within_limits(twin):
    twin.reset(HOME)
    target = xarm7_dh_flange(HOME[:7])
    target[:3, 3] += (2.0, 0.0, 0.0)  # 2 m away: out of the arm's 0.7 m reach
    d0 = np.linalg.norm(twin.flange_pose()[:3, 3] - target[:3, 3])
    q = twin.q
    for _ in range(360):
        q_new = twin.step(target)  # must not raise (soft task)
        assert np.isfinite(q_new).all() and in_limits(q_new)
        assert np.abs(q_new[:7] - q[:7]).max() <= ARM_STEP + STEP_TOL
        q = q_new
    d1 = np.linalg.norm(twin.flange_pose()[:3, 3] - target[:3, 3])
    assert d1 < d0 - 0.25  # it stretched toward the target
    # Coming back from the stretched pose works too.
    back = xarm7_dh_flange(HOME[:7])
    for _ in range(480):
        twin.step(back)
    assert pose_error(twin.flange_pose(), back)[0] < 2e-3


def test_none_target_holds_still(twin):
    twin.reset(HOME)
    q0 = twin.q
    for _ in range(50):
        assert np.array_equal(twin.step(None), q0)  # no target since reset: nothing moves at all
    # After reaching a target, None keeps it: the set-point stays there.
    target = xarm7_dh_flange(HOME[:7])
    target[:3, 3] += (0.03, -0.02, 0.05)
    for _ in range(120):
        twin.step(target)
    q1 = twin.q
    for _ in range(60):
        q = twin.step(None)
    assert np.abs(q - q1).max() < 1e-5
    assert pose_error(twin.flange_pose(), target)[0] < 1e-4
    assert twin.step_count == 50 + 120 + 60


@pytest.mark.parametrize(
    "bad",
    [
        np.full((4, 4), np.nan),
        "inf",
        np.eye(3),
        "scaled",
        "reflected",
    ],
)
def test_bad_target_raises_and_leaves_state_unchanged(twin, bad):
    twin.reset(HOME)
    good = xarm7_dh_flange(HOME[:7])
    good[:3, 3] += (0.05, 0.0, 0.0)
    for _ in range(3):
        twin.step(good)
    if isinstance(bad, str):
        T = good.copy()
        if bad == "inf":
            T[1, 3] = np.inf
        elif bad == "scaled":
            T[:3, :3] *= 1.1
        else:
            T[:3, 0] *= -1.0
        bad = T
    q, count, pose = twin.q, twin.step_count, twin.flange_pose()
    with pytest.raises(ValueError):
        twin.step(bad, hand_q=np.full(6, 0.3))
    assert np.array_equal(twin.q, q) and twin.step_count == count
    assert np.array_equal(twin.flange_pose(), pose)
    assert np.array_equal(twin.target, good)  # the last valid target is still the one tracked


def test_hand_passes_through_clipped(twin):
    twin.reset(HOME)
    hand = np.array([0.5, 0.3, -0.2, 0.7, 2.0, 1.0])
    max_step = 0.7 * LIM.velocity[7:] / twin.config.rate_hz
    prev = twin.q
    for _ in range(180):  # 1.5 s: longer than a full 0.8 s stroke at 0.7 x the rated speed
        q = twin.step(None, hand_q=hand)
        assert np.all(np.abs(q[7:] - prev[7:]) <= max_step + 1e-12)  # slews at the safe speed, never jumps
        prev = q
    assert np.allclose(q[7:], np.clip(hand, LIM.lower[7:], LIM.upper[7:]))
    assert np.array_equal(q[:7], HOME[:7])
    q2 = twin.step(None, hand_q=None)  # None keeps the hand
    assert np.array_equal(q2, q)
    with pytest.raises(ValueError):
        twin.step(None, hand_q=np.array([0.1, np.nan, 0, 0, 0, 0]))
    with pytest.raises(ValueError):
        twin.step(None, hand_q=np.zeros(5))
    assert np.array_equal(twin.q, q)


def test_hand_open_and_closed_extremes_do_not_break_the_ik(twin):
    # At an open hand the finger intermediates' mimic value sits just below their URDF limit: the IK must cope.
    twin.reset(HOME)
    target = xarm7_dh_flange(HOME[:7])
    target[:3, 3] += (0.0, 0.05, 0.0)
    for hand in (LIM.lower[7:], LIM.upper[7:]):
        for _ in range(180):
            q = twin.step(target, hand_q=hand)
        assert np.allclose(q[7:], hand, atol=1e-12)
    assert pose_error(twin.flange_pose(), target)[0] < 2e-3


def test_reset_clips_to_limits_and_validates(twin):
    q = HOME.copy()
    q[3] = LIM.lower[3] - 1e-4  # a measured value a hair outside the limit
    twin.reset(q)
    assert twin.q[3] == LIM.lower[3]
    twin.step(xarm7_dh_flange(HOME[:7]))  # and the QP stays feasible
    for bad in (np.zeros(12), np.full(13, np.nan)):
        before = twin.q
        with pytest.raises(ValueError):
            twin.reset(bad)
        assert np.array_equal(twin.q, before)


def test_twin_set_points_pass_the_safety_filter_unclamped(twin):
    # Same rate and velocity scale: the twin's arm steps are inside the filter's step bound.
    safety = SafetyFilter(SafetyConfig())
    twin.reset(HOME)
    target = xarm7_dh_flange(HOME[:7])
    target[:3, :3] = axis_angle_matrix(np.array([0.0, 0.0, 1.0]), 0.6) @ target[:3, :3]
    target[:3, 3] += (0.1, -0.15, 0.1)
    q_prev = twin.q
    for _ in range(120):
        res = safety.filter(q_prev, twin.step(target))
        assert not res.rejected and not res.clamped.any()
        q_prev = res.q


def test_sync_keeps_tracking_the_target(twin):
    twin.reset(HOME)
    target = xarm7_dh_flange(HOME[:7])
    target[:3, 3] += (0.05, 0.0, -0.03)
    for _ in range(5):
        twin.step(target)
    moved = twin.q
    twin.sync(HOME)  # a safety filter sent HOME instead
    np.testing.assert_array_equal(twin.q, HOME)
    assert twin.target is not None
    for _ in range(240):
        twin.step(None)
    assert pose_error(twin.flange_pose(), target)[0] < 2e-3
    assert not np.array_equal(moved, twin.q)
    with pytest.raises(ValueError):
        twin.sync(np.full(13, np.nan))
