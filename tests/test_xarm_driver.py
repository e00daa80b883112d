"""The xArm7 servo-mode driver against a fake of the vendor SDK: mode sequence, step limits, stalls, errors."""

from __future__ import annotations

import importlib.util
import threading
import time

import numpy as np
import pytest

from fakes.xarm_sdk import FakeXArmAPI
from teleserver.drivers.base import DriverError, TargetError
from teleserver.drivers.xarm import XArmArm, XArmConfig, arm_limits, limit_step, sdk_factory, tcp_step
from teleserver.robot import xarm7

HOME = np.array(xarm7.HOME_Q)


def wait_until(pred, timeout=3.0, what="condition"):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(0.002)
    raise AssertionError(f"timed out waiting for {what}")


class Factory:
    def __init__(self, **kw):
        self.kw = kw
        self.api: FakeXArmAPI | None = None
        self.args = None

    def __call__(self, ip, **kwargs):
        self.args = (ip, kwargs)
        self.api = FakeXArmAPI(ip, **kwargs, **self.kw)
        return self.api


@pytest.fixture
def factory():
    return Factory()


@pytest.fixture
def arm(factory):
    a = XArmArm(XArmConfig(ip="10.0.0.7", settle_s=0.0), api_factory=factory)
    a.connect()
    yield a
    a.disconnect()


def commands(api):
    return [np.array(q) for _, q in list(api.servo_commands)]


def test_connect_runs_the_servo_mode_sequence_before_any_command(arm, factory):
    ip, kwargs = factory.args
    assert ip == "10.0.0.7" and kwargs == {"is_radian": True, "report_type": "real"}
    arm.set_target(HOME + 0.01)
    wait_until(lambda: factory.api.servo_commands, what="a servo command")
    names = factory.api.call_names()
    setup = names[:names.index("set_servo_angle_j")]
    assert setup[:7] == ["clean_warn", "clean_error", "motion_enable", "set_mode", "set_state", "get_err_warn_code",
                         "get_servo_angle"]
    assert set(setup[7:]) <= {"get_err_warn_code"}  # the state thread's polls
    calls = {c[0]: c for c in factory.api.calls}
    assert calls["set_mode"][1] == (1,) and calls["set_state"][2] == {"state": 0}
    assert calls["motion_enable"][2]["enable"] is True
    assert calls["set_servo_angle_j"][2] == {"is_radian": True}
    assert factory.api.servo_before_ready == 0
    wait_until(lambda: np.allclose(arm.read().q, HOME + 0.01, atol=1e-12), what="the report read back")


def test_no_motion_before_the_first_target(arm, factory):
    time.sleep(0.05)
    assert factory.api.servo_commands == []
    np.testing.assert_allclose(arm.read().command, HOME)


def test_a_big_jump_becomes_many_small_steps(arm, factory):
    target = HOME + np.array([0.4, 0.3, -0.3, 0.5, 0.3, -0.4, 0.6])
    arm.set_target(target)
    wait_until(lambda: np.array_equal(arm.read().command, target), what="reaching the target")
    cmds = [HOME] + commands(factory.api)
    assert len(cmds) > 20
    for a, b in zip(cmds, cmds[1:]):
        assert tcp_step(a, b) < 0.01  # flange and the hand's finger roots
        assert np.max(np.abs(b - a)) <= xarm7.SAFE_JOINT_VELOCITY / 100 + 1e-12
    np.testing.assert_array_equal(cmds[-1], target)
    c = arm.read().counters
    assert c.step_limited >= len(cmds) - 2 and c.commands_sent == len(cmds) - 1
    time.sleep(0.05)
    assert len(commands(factory.api)) == len(cmds) - 1  # at the target: nothing more to send


def test_limit_step_properties(rng):
    lo, hi = arm_limits()
    for _ in range(200):
        q0 = rng.uniform(np.maximum(lo, -3), np.minimum(hi, 3))
        q1 = rng.uniform(np.maximum(lo, -3), np.minimum(hi, 3))
        cmd, limited = limit_step(q0, q1, 0.0214, 0.01)
        assert limited and tcp_step(q0, cmd) < 0.01 and np.max(np.abs(cmd - q0)) <= 0.0214 + 1e-12
        d, s = q1 - q0, cmd - q0
        np.testing.assert_allclose(s, d * (s @ d) / (d @ d), atol=1e-12)  # on the straight line to the target
    small = HOME + 1e-4
    cmd, limited = limit_step(HOME, small, 0.0214, 0.01)
    assert not limited and np.array_equal(cmd, small)


def test_a_stalled_sdk_call_never_delays_set_target(arm, factory):
    api = factory.api
    a = HOME + np.array([0.0, 0.0, 0.0, 0.05, 0.0, 0.0, 0.0])
    b = HOME + np.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    api.stall_s = 0.5  # longer than the loop below even on a loaded machine
    arm.set_target(a)
    wait_until(lambda: "set_servo_angle_j" in api.call_names(), what="the stalled call to start")
    stalled_at = [c[3] for c in api.calls if c[0] == "set_servo_angle_j"][0]
    t_read = arm.read().timestamp_ns
    worst = 0.0
    for i in range(20):  # 120 Hz set-points during the stall
        t0 = time.perf_counter()
        arm.set_target(b if i == 19 else a + i * 1e-4)
        worst = max(worst, time.perf_counter() - t0)
        time.sleep(1 / 240)
    assert worst < 0.05  # a blocked call would take the whole stall (0.5 s)
    assert time.perf_counter() - stalled_at < 0.5  # all of that happened inside the stall
    wait_until(lambda: arm.read().timestamp_ns > t_read, what="state during the stall")
    wait_until(lambda: np.array_equal(arm.read().command, b), what="reaching the newest target")
    after = [q for t, q in api.servo_commands if t > stalled_at]
    dist = [np.max(np.abs(q - b)) for q in after]
    assert all(x >= y for x, y in zip(dist, dist[1:]))  # straight for the newest target, no stale detours
    c = arm.read().counters
    assert c.stalls == 1 and c.max_call_ms >= 190


def test_sdk_error_stops_commanding_and_is_reported(arm, factory):
    api = factory.api
    arm.set_target(HOME + 0.003)
    wait_until(lambda: api.servo_commands, what="first command")
    api.inject_error(31)
    wait_until(lambda: not arm.read().commanding, what="the fault")
    r = arm.read()
    assert r.error_code == 31 and "31" in r.fault and arm.health().startswith("fault")
    n = len(api.calls)
    arm.set_target(HOME + 0.2)  # still accepted (stored), never sent
    time.sleep(0.08)
    assert [c[0] for c in api.calls[n:]] == []
    arm.recover()
    wait_until(lambda: np.array_equal(arm.read().command, np.clip(HOME + 0.2, *arm_limits())), what="resume")
    assert arm.read().commanding and arm.read().error_code == 0


def test_command_codes_from_the_sdk_are_counted(factory):
    arm = XArmArm(XArmConfig(settle_s=0.0, max_command_failures=3), api_factory=factory)
    with arm:
        factory.api.set_mode(0)  # someone switched the arm out of servo mode: commands return "not ready"
        arm.set_target(HOME + 0.05)
        wait_until(lambda: not arm.read().commanding, what="fault after repeated failures")
        assert arm.read().counters.command_errors == 3 and "returned 9" in arm.read().fault


def test_targets_are_validated_and_clipped(factory):
    arm = XArmArm(XArmConfig(settle_s=0.0, joint4="legacy"), api_factory=factory)
    with arm:
        with pytest.raises(TargetError):
            arm.set_target(np.zeros(6))
        with pytest.raises(TargetError):
            arm.set_target(np.array([0, 0, 0, np.inf, 0, 0, 0]))
        stored = arm.set_target(np.array([0, 0, 0, 1.0, 0, 0, 0]))
        assert stored[3] == pytest.approx(xarm7.JOINT4_LIMITS["legacy"][1])


def test_connect_failures_are_driver_errors():
    def refuse(ip, **kw):
        raise ConnectionRefusedError("no route")

    with pytest.raises(DriverError, match="cannot connect"):
        XArmArm(XArmConfig(settle_s=0.0), api_factory=refuse).connect()

    class Faulty(FakeXArmAPI):
        def set_mode(self, mode=0):
            return 12

    with pytest.raises(DriverError, match="set_mode"):
        XArmArm(XArmConfig(settle_s=0.0), api_factory=lambda ip, **kw: Faulty(ip, **kw)).connect()


@pytest.mark.skipif(importlib.util.find_spec("xarm") is not None, reason="the vendor SDK is installed")
def test_missing_sdk_is_a_clear_error():
    with pytest.raises(DriverError, match="hardware"):
        sdk_factory("192.168.1.185")


def test_config_is_validated():
    for bad in (dict(command_rate_hz=300), dict(max_tcp_step_m=0.02), dict(report_type="fast"),
                dict(joint4="old")):
        with pytest.raises(ValueError):
            XArmConfig(**bad)


def test_reads_are_thread_safe_under_load(arm, factory):
    stop = threading.Event()
    errors = []

    def reader():
        while not stop.is_set():
            try:
                r = arm.read()
                assert r.q.shape == (7,) and r.dq.shape == (7,)
            except Exception as e:  # pragma: no cover - reported below
                errors.append(e)
            time.sleep(0.0002)

    t = threading.Thread(target=reader)
    t.start()
    for i in range(50):
        arm.set_target(HOME + 0.001 * i)
        time.sleep(0.001)
    stop.set()
    t.join()
    assert not errors


def test_an_arm_that_stops_without_an_error_code_is_a_fault(arm, factory):
    factory.api.set_state(state=4)  # e.g. stopped from xArm Studio
    wait_until(lambda: not arm.read().commanding, what="the fault")
    assert "state 4" in arm.read().fault


def test_joint_velocity_from_the_report(arm, factory):
    target = HOME + np.array([0.3, 0, 0, 0, 0, 0, 0])
    arm.set_target(target)
    wait_until(lambda: arm.read().dq[0] > 0.5, what="joint 1 moving")  # ~2.14 rad/s at the step limit
    assert np.all(np.abs(arm.read().dq[1:]) < 1e-9)
    wait_until(lambda: np.array_equal(arm.read().command, target), what="the target")
    wait_until(lambda: not arm.read().dq.any(), what="at rest")


def test_connect_waits_for_the_ready_state():
    class NeverReady(FakeXArmAPI):
        def set_state(self, state=0):
            self._record("set_state", state=state)
            return 0  # the report keeps showing state 4

    arm = XArmArm(XArmConfig(settle_s=0.0, ready_timeout_s=0.05), api_factory=lambda ip, **kw: NeverReady(ip, **kw))
    with pytest.raises(DriverError, match="did not become ready"):
        arm.connect()
    assert not arm.is_connected
