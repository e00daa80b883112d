"""The arm + hand composite driver through the RobotDriver contract, with real (fake-backed) and simulated parts."""

from __future__ import annotations

import time

from fakes import wait_until as _wait_until

import numpy as np
import pytest

from fakes.inspire_device import FakeInspireDevice
from fakes.xarm_sdk import FakeXArmAPI
from teleserver.drivers import inspire as ih
from teleserver.drivers.base import DriverError, TargetError
from teleserver.drivers.composite import ArmHandDriver, SimArmPart, SimHandPart, robot_limits
from teleserver.drivers.sim import SimDriver, SimDriverConfig
from teleserver.drivers.xarm import XArmArm, XArmConfig
from teleserver.robot import xarm7
from teleserver.robot.robot import HOME, joint_limits
from teleserver.sim.scene import SceneConfig


def wait_until(pred, timeout=30.0, what="condition"):  # generous: a loaded machine only makes a pass slower
    _wait_until(pred, timeout, what)


@pytest.fixture
def device():
    d = FakeInspireDevice()
    yield d
    d.close()


def real_hand(device):
    # A 0.25 s reply timeout: the fake answers in well under a millisecond; a short one would let a machine stalled
    # by load time transactions out (the hand then reports failures these tests do not expect).
    return ih.InspireHand(ih.InspireConfig(port=device.port_path, timeout_s=0.25, poll_hz=200),
                          port_factory=device.open_port)


def fake_arm():
    holder = {}

    def factory(ip, **kw):
        holder["api"] = FakeXArmAPI(ip, **kw)
        return holder["api"]

    return XArmArm(XArmConfig(settle_s=0.0), api_factory=factory), holder


def realtime_sim(**kw):
    return SimDriver(SimDriverConfig(mode="realtime", cameras=(), **kw))


def test_real_hand_on_a_simulated_arm_end_to_end(device):
    sim = realtime_sim()
    driver = ArmHandDriver(SimArmPart(sim), real_hand(device))
    assert driver.profile.name == "inspire_rh56_table1"  # a real hand reads through Table 1
    with driver as d:
        assert d.is_connected and sim.is_connected
        q = HOME.copy()
        q[0] += 0.2
        q[7:] = [0.0, 0.3, 1.47, 0.0, 0.735, 1.47]
        applied = d.send_target(q)
        assert not applied.was_clamped
        wait_until(lambda: device.block(ih.ANGLE_SET) == [0, 500, 1000, 0, 500, 1000], what="hand command")
        wait_until(lambda: abs(d.read_state().q[0] - q[0]) < 0.01, what="the simulated arm to follow")
        np.testing.assert_allclose(sim.sim._target[7:], HOME[7:], atol=1e-9)  # the sim hand holds (open)

        # FORCE_ACT in register order: pinky, ring, middle, index, thumb bend, thumb rotation.
        device.set_block(ih.FORCE_ACT, [100, 200, 900, 400, 300, 50])
        wait_until(lambda: d.read_state().motor_values[1] == 300, what="new motor values")
        st = d.read_state()
        np.testing.assert_array_equal(st.motor_values, [50, 300, 400, 900, 200, 100])
        thumb = 2.25e-9 * 300**3 - 5.28e-6 * 300**2 + 8.03e-3 * 300 + 0.323  # Table 1, by hand: 2.31755 N
        index = 3.23e-10 * 400**3 - 4.18e-7 * 400**2 + 2.05e-3 * 400 - 2.11e-2
        ring = -4.98e-10 * 200**3 + 2.40e-6 * 200**2 + 1.71e-3 * 200 - 1.13e-2
        pinky = 5.73e-7 * 100**2 + 1.43e-3 * 100 + 2.39e-2
        assert thumb == pytest.approx(2.31755)
        # The printed middle row is negative at 900 counts (~ -0.85 N): it reads 0 N.
        np.testing.assert_allclose(st.fingertip_forces, [thumb, index, 0.0, ring, pinky], rtol=1e-12)
        np.testing.assert_allclose(st.q[7:], q[7:], atol=1e-12)  # the hand's ANGLE_ACT, not the sim's
        assert st.contact_forces is None  # the sim's fingertips are not the real hand's
        assert set(st.objects) and st.sim_time is not None  # the simulated scene still reports
        assert st.timestamp_ns <= time.time_ns()
        health = d.health()
        assert health["arm"].startswith("ok (simulated") and health["hand"].startswith("ok")
        counters = d.counters()
        assert counters["hand.transactions"] > 0 and counters["hand.crc_errors"] == 0
        assert not any(k.startswith("arm.") for k in counters)  # the simulated arm has none
        assert d.read_cameras() == {}
    assert not sim.is_connected  # the part connected the sim, so it disconnected it


def test_targets_are_validated_before_either_part_sees_them(device):
    arm, holder = fake_arm()
    with ArmHandDriver(arm, real_hand(device)) as d:
        for bad in (np.zeros(12), np.full(13, np.nan)):
            with pytest.raises(TargetError):
                d.send_target(bad)
        assert holder["api"].servo_commands == [] and device.writes_to(ih.ANGLE_SET) == []
        q = HOME.copy()
        q[1] = 5.0
        q[9] = -1.0
        applied = d.send_target(q)
        assert applied.clamped_joints() == ["joint2", "index_proximal_joint"]
        assert applied.q[1] == joint_limits().upper[1]
        wait_until(lambda: device.writes_to(ih.ANGLE_SET), what="the hand command")
        wait_until(lambda: holder["api"].servo_commands, what="the arm command")
        assert device.block(ih.ANGLE_SET)[3] == 1000  # index clamped to 0 rad = open
        # Neither part ever saw the bad targets (however late a part's thread ran): every hand write is the clamped
        # target's, every arm command 7 finite angles within the limits.
        hand_want = ih.to_register_order(ih.q_to_values(applied.q[7:]))
        assert all(w == hand_want for w in device.writes_to(ih.ANGLE_SET))
        lim = joint_limits()
        for _, cmd in list(holder["api"].servo_commands):
            assert len(cmd) == 7 and np.all(np.isfinite(cmd))
            assert np.all(np.array(cmd) >= lim.lower[:7] - 1e-9) and np.all(np.array(cmd) <= lim.upper[:7] + 1e-9)
        assert "fault" not in d.health()["arm"]


def test_xarm_with_a_simulated_hand(device):
    sim = realtime_sim()
    arm, holder = fake_arm()
    with ArmHandDriver(arm, SimHandPart(sim)) as d:
        assert d.profile.name == sim.profile.name == "sim_inspire"
        assert d.camera_names == ()  # no simulated frames next to a real arm
        q = HOME.copy()
        q[3] += 0.05
        q[9] = 0.8
        d.send_target(q)
        wait_until(lambda: np.allclose(holder["api"].angles, q[:7]), what="the arm to reach the target")
        wait_until(lambda: abs(d.read_state().q[9] - 0.8) < 0.05, what="the simulated index to close")
        np.testing.assert_allclose(sim.sim._target[:7], HOME[:7], atol=1e-9)  # the sim arm holds
        st = d.read_state()
        assert st.contact_forces is not None and st.contact_forces.shape == (5,)
        np.testing.assert_allclose(st.fingertip_forces, sim.profile.to_newtons(st.motor_values[1:]))
        assert d.read_cameras() == {}


def test_two_sim_parts_share_one_simulator():
    sim = realtime_sim()
    arm, hand = SimArmPart(sim), SimHandPart(sim)
    with ArmHandDriver(arm, hand) as d:
        q = HOME.copy()
        q[0] = 0.1
        q[8] = 0.4
        d.send_target(q)
        np.testing.assert_allclose(sim.sim._target, q)
        q2 = q.copy()
        q2[0] = -0.1
        arm.set_target(q2[:7])  # the arm alone: the hand keeps its last target
        np.testing.assert_allclose(sim.sim._target, q2)
    assert not sim.is_connected


def test_a_sim_connected_by_its_owner_stays_connected():
    sim = realtime_sim()
    with sim:
        with ArmHandDriver(SimArmPart(sim), SimHandPart(sim)) as d:
            d.read_state()
        assert sim.is_connected


def test_cameras_come_with_a_simulated_arm_only(device):
    sim = SimDriver(SimDriverConfig(mode="lockstep", scene=SceneConfig(camera_height=60, camera_width=80)))
    assert ArmHandDriver(SimArmPart(sim), real_hand(device)).camera_names == sim.camera_names == ("front", "wrist")
    arm, _ = fake_arm()
    assert ArmHandDriver(arm, SimHandPart(sim)).camera_names == ()


def test_a_failing_hand_rolls_the_arm_back(device):
    device.silent = True
    arm, holder = fake_arm()
    d = ArmHandDriver(arm, real_hand(device))
    with pytest.raises(DriverError, match="did not answer"):
        d.connect()
    assert not arm.is_connected and not d.is_connected
    with pytest.raises(DriverError, match="not connected"):
        d.read_state()


def test_arm_fault_shows_in_health_without_raising(device):
    arm, holder = fake_arm()
    with ArmHandDriver(arm, real_hand(device)) as d:
        holder["api"].inject_error(22)
        wait_until(lambda: d.health()["arm"].startswith("fault"), what="the arm fault")
        assert "22" in d.health()["arm"]
        d.send_target(HOME)  # no exception: the server keeps ticking, the status says why nothing moves
        assert d.read_state().q.shape == (13,)
        assert "arm.commands_sent" in d.counters() and "hand.timeouts" in d.counters()


def test_robot_limits_follow_the_joint4_variant():
    np.testing.assert_array_equal(robot_limits().lower, joint_limits().lower)
    legacy = robot_limits("legacy")
    assert (legacy.lower[3], legacy.upper[3]) == xarm7.JOINT4_LIMITS["legacy"]


def test_make_driver_builds_each_backend():
    from teleserver.drivers.registry import BACKENDS, make_driver

    assert isinstance(make_driver("sim"), SimDriver)
    d = make_driver("xarm+inspire", arm=XArmConfig(ip="10.1.1.1", joint4="legacy"))
    assert isinstance(d.arm, XArmArm) and isinstance(d.hand, ih.InspireHand) and d.arm.config.ip == "10.1.1.1"
    assert d.name == "XArmArm+InspireHand"
    assert d.profile.name == "inspire_rh56_table1" and d._limits.upper[3] == xarm7.JOINT4_LIMITS["legacy"][1]
    d = make_driver("sim-arm+inspire", profile="sim_inspire")
    assert isinstance(d.arm, SimArmPart) and d.profile.name == "sim_inspire"
    d = make_driver("xarm+sim-hand")
    assert isinstance(d.hand, SimHandPart) and d.profile.name == "sim_inspire"
    assert d.hand.sim.camera_names == ()  # nothing rendered next to a real arm
    assert set(BACKENDS) == {"sim", "xarm+inspire", "sim-arm+inspire", "xarm+sim-hand"}
    with pytest.raises(ValueError, match="valid: sim, xarm"):
        make_driver("ur5")
    with pytest.raises(ValueError, match="realtime"):
        make_driver("sim-arm+inspire", sim=SimDriverConfig(mode="lockstep"))
