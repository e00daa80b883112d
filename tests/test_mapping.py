"""Operator mapping: OpenXR -> robot change of basis, the clutch, glove -> hand DoF."""

import numpy as np
import pytest

from teleserver.robot.robot import joint_limits
from teleserver.robot.transforms import axis_angle_matrix, make_transform
from teleserver.twin.mapping import (
    R_XR_TO_ROBOT,
    Clutch,
    ClutchConfig,
    fingers_to_hand_q,
    openxr_to_robot,
    quat_xyzw_to_matrix,
)

IDENTITY_Q = np.array([0.0, 0.0, 0.0, 1.0])
Z = np.array([0.0, 0.0, 1.0])


def quat_xyzw(axis, angle: float) -> np.ndarray:
    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    return np.append(np.sin(angle / 2) * a, np.cos(angle / 2))


def random_pose(rng) -> np.ndarray:
    return make_transform(axis_angle_matrix(rng.normal(size=3), rng.uniform(0, np.pi)), rng.uniform(-0.5, 0.5, 3))


@pytest.mark.parametrize(
    "xr, robot",
    [
        ((0, 0, -1), (1, 0, 0)),  # OpenXR forward (-Z) -> robot forward (+x)
        ((0, 1, 0), (0, 0, 1)),  # up (+Y) -> up (+z)
        ((1, 0, 0), (0, -1, 0)),  # right (+X) -> robot right (-y)
    ],
)
def test_change_of_basis_maps_axes(xr, robot):
    T = openxr_to_robot(np.array(xr, dtype=float) * 0.3, IDENTITY_Q)
    assert np.allclose(T[:3, 3], np.array(robot) * 0.3, atol=1e-15)
    assert np.allclose(T[:3, :3], np.eye(3))


def test_change_of_basis_is_a_similarity_transform(rng):
    p, q = rng.normal(size=3), rng.normal(size=4)
    T_xr = make_transform(quat_xyzw_to_matrix(q), p)
    R4 = make_transform(R_XR_TO_ROBOT, np.zeros(3))
    assert np.allclose(openxr_to_robot(p, q), R4 @ T_xr @ np.linalg.inv(R4), atol=1e-12)
    assert np.isclose(np.linalg.det(R_XR_TO_ROBOT), 1.0)  # a rotation: handedness is preserved


def test_rotations_map_to_the_robot_axes():
    # A turn about OpenXR up (+Y) is a turn about robot up (+z); about OpenXR -Z (forward) one about robot +x.
    a = 0.4
    assert np.allclose(openxr_to_robot(np.zeros(3), quat_xyzw((0, 1, 0), a))[:3, :3], axis_angle_matrix(Z, a))
    assert np.allclose(
        openxr_to_robot(np.zeros(3), quat_xyzw((0, 0, -1), a))[:3, :3], axis_angle_matrix(np.array([1.0, 0, 0]), a)
    )


def test_quaternion_is_normalised_and_validated():
    R = quat_xyzw_to_matrix(3.0 * quat_xyzw((1, 2, 3), 0.7))
    assert np.allclose(R, axis_angle_matrix(np.array([1, 2, 3]), 0.7))
    for bad in (np.zeros(4), np.array([0, 0, np.nan, 1.0]), np.zeros(3)):
        with pytest.raises(ValueError):
            quat_xyzw_to_matrix(bad)
    with pytest.raises(ValueError):
        openxr_to_robot(np.array([0, np.inf, 0]), IDENTITY_Q)


@pytest.mark.parametrize("kwargs", [dict(scale=0.0), dict(scale=-1.0), dict(scale=float("nan")), dict(rotation=1)])
def test_clutch_config_validates(kwargs):
    with pytest.raises(ValueError):
        ClutchConfig(**kwargs)


def test_clutch_engage_gives_no_jump(rng):
    clutch = Clutch(ClutchConfig(scale=0.7))
    assert not clutch.engaged
    with pytest.raises(RuntimeError):
        clutch.target(np.eye(4))
    for _ in range(5):
        hand0, flange0 = random_pose(rng), random_pose(rng)
        clutch.engage(hand0, flange0)
        assert clutch.engaged
        assert np.array_equal(clutch.target(hand0), flange0)  # exactly, bit for bit
    clutch.disengage()
    assert not clutch.engaged
    with pytest.raises(RuntimeError):
        clutch.target(hand0)


def test_engage_copies_its_inputs(rng):
    hand0, flange0 = random_pose(rng), random_pose(rng)
    expected = flange0.copy()
    clutch = Clutch()
    clutch.engage(hand0, flange0)
    flange0[:3, 3] += 1.0  # the caller reuses its buffers
    assert np.array_equal(clutch.target(hand0.copy()), expected)


@pytest.mark.parametrize("scale", [1.0, 0.5, 2.0])
def test_hand_translation_is_scaled_in_the_mapped_direction(rng, scale):
    # The operator moves the hand 10 cm forward (OpenXR -Z) while holding its orientation.
    q_hand = rng.normal(size=4)
    p0 = np.array([0.1, 1.2, -0.3])
    hand0 = openxr_to_robot(p0, q_hand)
    hand1 = openxr_to_robot(p0 + (0, 0, -0.10), q_hand)
    flange0 = random_pose(rng)
    clutch = Clutch(ClutchConfig(scale=scale))
    clutch.engage(hand0, flange0)
    T = clutch.target(hand1)
    assert np.allclose(T[:3, 3] - flange0[:3, 3], (scale * 0.10, 0.0, 0.0), atol=1e-12)  # robot +x
    assert np.allclose(T[:3, :3], flange0[:3, :3], atol=1e-12)


def test_hand_rotation_about_robot_z_turns_the_target_the_same_way(rng):
    flange0 = make_transform(axis_angle_matrix(np.array([1.0, 0, 0]), np.pi), np.array([0.4, 0.0, 0.4]))
    hand0 = openxr_to_robot(np.array([0.0, 1.3, -0.4]), rng.normal(size=4))
    clutch = Clutch()
    clutch.engage(hand0, flange0)
    for angle in (0.3, -1.0, 2.5):
        hand = hand0.copy()
        hand[:3, :3] = axis_angle_matrix(Z, angle) @ hand0[:3, :3]
        T = clutch.target(hand)
        assert np.allclose(T[:3, :3], axis_angle_matrix(Z, angle) @ flange0[:3, :3], atol=1e-12)
        assert np.allclose(T[:3, 3], flange0[:3, 3])  # turning in place does not translate the target


def test_rotation_off_keeps_the_engaged_orientation(rng):
    clutch = Clutch(ClutchConfig(rotation=False))
    hand0, flange0 = random_pose(rng), random_pose(rng)
    clutch.engage(hand0, flange0)
    hand = random_pose(rng)
    T = clutch.target(hand)
    assert np.array_equal(T[:3, :3], flange0[:3, :3])
    assert np.allclose(T[:3, 3], flange0[:3, 3] + hand[:3, 3] - hand0[:3, 3])


def test_reengaging_after_a_recentre_gives_no_jump(rng):
    clutch = Clutch()
    hand0, flange0 = random_pose(rng), random_pose(rng)
    clutch.engage(hand0, flange0)
    hand1 = random_pose(rng)
    flange1 = clutch.target(hand1)
    clutch.disengage()
    hand2 = random_pose(rng)  # the operator moved while disengaged
    clutch.engage(hand2, flange1)
    assert np.array_equal(clutch.target(hand2), flange1)


def test_fingers_to_hand_q_ranges_and_clipping():
    lim = joint_limits()
    lo, hi = lim.lower[7:], lim.upper[7:]
    assert np.allclose(fingers_to_hand_q(np.zeros(5), 0.0), lo)
    assert np.allclose(fingers_to_hand_q(np.ones(5), 1.0), hi)
    flex = np.array([0.5, 0.25, 0.0, 1.0, 0.75])
    q = fingers_to_hand_q(flex, 0.5)
    # thumb yaw <- abduction, thumb pitch <- thumb flexion, the four fingers <- their flexion.
    assert np.allclose(q, lo + np.array([0.5, 0.5, 0.25, 0.0, 1.0, 0.75]) * (hi - lo))
    assert np.isclose(q[0], 0.5 * 1.308) and np.isclose(q[1], 0.5 * 0.6) and np.isclose(q[2], 0.25 * 1.47)
    assert np.allclose(fingers_to_hand_q(np.array([-1.0, 2.0, 0.5, -0.1, 1.1]), 3.0),
                       lo + np.array([1.0, 0.0, 1.0, 0.5, 0.0, 1.0]) * (hi - lo))
    with pytest.raises(ValueError):
        fingers_to_hand_q(np.zeros(4), 0.0)
    with pytest.raises(ValueError):
        fingers_to_hand_q(np.array([0, np.nan, 0, 0, 0]), 0.0)
    with pytest.raises(ValueError):
        fingers_to_hand_q(np.zeros(5), float("nan"))
