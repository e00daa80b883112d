"""The simulation driver through the RobotDriver contract: bad input, lockstep determinism, cameras, real time.

Real time without timing bounds: on the wall clock, the tests wait for what must happen and check that simulated
time never runs ahead of the clock; how exactly it follows the clock is checked on an injected FakeClock."""

import time

import numpy as np
import pytest

from teleserver.drivers.base import DriverError, TargetError
from teleserver.drivers.sim import SimDriver, SimDriverConfig
from teleserver.robot.robot import HOME, JOINT_NAMES, joint_limits
from teleserver.sim.scene import SceneConfig
from teleserver.timing import FakeClock

from test_teleop_e2e import wait_for

pytestmark = pytest.mark.realtime

SMALL = SceneConfig(camera_height=120, camera_width=160)


def lockstep(**kw) -> SimDriver:
    return SimDriver(SimDriverConfig(mode="lockstep", scene=kw.pop("scene", SMALL), **kw))


def first_frames(d: SimDriver, timeout_s: float = 60.0) -> dict:
    """The realtime driver's first frames: the camera thread's first render (EGL / OSMesa context, scene upload)
    can take well over a second on a loaded CI machine; until then `read_cameras()` returns {}."""
    deadline = time.monotonic() + timeout_s
    while not (frames := d.read_cameras()):
        assert time.monotonic() < deadline, f"no camera frame within {timeout_s} s"
        time.sleep(0.02)
    return frames


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.zeros(12), "shape"),
        (np.zeros(14), "shape"),
        (np.zeros((13, 1)), "shape"),
        ([0.0] * 12 + [float("nan")], "non-finite.*pinky"),
        ([float("inf")] + [0.0] * 12, "non-finite.*joint1"),
        (["a"] * 13, "numeric"),
        (None, "shape"),
    ],
)
def test_bad_targets_are_rejected_and_never_applied(bad, match):
    with lockstep(cameras=()) as d:
        good = HOME.copy()
        good[3] += 0.1
        d.send_target(good)
        with pytest.raises(TargetError, match=match):
            d.send_target(bad)
        d.step(seconds=0.5)
        np.testing.assert_allclose(d.read_state().q[3], good[3], atol=5e-3)  # still tracking the last good one
        assert d.stats.rejected_targets == 1 and d.stats.targets == 1


def test_out_of_range_targets_are_clamped_and_say_so():
    lim = joint_limits()
    with lockstep(cameras=()) as d:
        q = HOME.copy()
        q[1] = 5.0  # joint2 beyond 2.0944
        q[9] = -1.0  # index below 0
        applied = d.send_target(q)
        assert applied.was_clamped and applied.clamped_joints() == ["joint2", "index_proximal_joint"]
        assert applied.q[1] == lim.upper[1] and applied.q[9] == 0.0
        assert d.stats.clamped_targets == 1
        np.testing.assert_array_equal(d.sim._target, applied.q)


def test_strict_mode_rejects_out_of_range_targets():
    with SimDriver(SimDriverConfig(mode="lockstep", cameras=(), out_of_range="raise")) as d:
        q = HOME.copy()
        q[1] = 5.0
        with pytest.raises(TargetError, match=r"joint2=5\.0000 not in"):
            d.send_target(q)
        np.testing.assert_array_equal(d.sim._target, HOME)


def _run(seed: int) -> tuple[list, dict]:
    with lockstep(seed=seed) as d:
        states = []
        for k in range(40):
            q = HOME.copy()
            q[0] = 0.3 * np.sin(k / 10)
            q[9:] = 0.8 * (k / 40)
            d.send_target(q)
            d.step(seconds=0.02)
            states.append(d.read_state())
        return states, d.read_cameras()


def test_lockstep_runs_from_the_same_seed_are_identical():
    a, fa = _run(5)
    b, fb = _run(5)
    for sa, sb in zip(a, b):
        assert sa.timestamp_ns == sb.timestamp_ns
        np.testing.assert_array_equal(sa.q, sb.q)
        np.testing.assert_array_equal(sa.dq, sb.dq)
        np.testing.assert_array_equal(sa.objects["block"].position, sb.objects["block"].position)
    for name in fa:
        np.testing.assert_array_equal(fa[name].rgb, fb[name].rgb)
    c, _ = _run(6)  # another seed: another block
    assert not np.array_equal(a[0].objects["block"].position, c[0].objects["block"].position)


def test_lockstep_time_is_simulation_time():
    with lockstep(cameras=()) as d:
        d.step(steps=50)
        s = d.read_state()
        assert s.sim_time == pytest.approx(0.1) and s.timestamp_ns == 100_000_000


@pytest.mark.parametrize("height, width", [(120, 160), (480, 640)])
def test_camera_frames_have_the_configured_shape_and_show_the_scene(height, width):
    with lockstep(scene=SceneConfig(camera_height=height, camera_width=width)) as d:
        frames = d.read_cameras()
    assert set(frames) == {"front", "wrist"}
    for f in frames.values():
        assert f.rgb.shape == (height, width, 3) and f.rgb.dtype == np.uint8
        assert f.rgb.std() > 15  # not blank, not uniform
        assert len(np.unique(f.rgb.reshape(-1, 3), axis=0)) > 50
    assert not np.array_equal(frames["front"].rgb, frames["wrist"].rgb)
    # The red block is in the front view.
    rgb = frames["front"].rgb.astype(int)
    assert ((rgb[..., 0] > 150) & (rgb[..., 1] < 80) & (rgb[..., 2] < 80)).sum() > 10


def test_state_contract():
    with lockstep(cameras=()) as d:
        s = d.read_state()
    assert s.q.shape == (13,) and s.dq.shape == (13,) and s.motor_values.shape == (6,)
    assert s.fingertip_forces.shape == (5,) and np.all(s.fingertip_forces >= 0)
    assert set(s.objects) == {"block", "basket"}
    np.testing.assert_allclose(s.q, HOME, atol=1e-6)
    assert d.joint_names == JOINT_NAMES


def test_calls_before_connect_fail_clearly():
    d = lockstep()
    with pytest.raises(DriverError, match="not connected"):
        d.read_state()
    with pytest.raises(DriverError, match="not connected"):
        d.send_target(HOME)
    with pytest.raises(ValueError, match="unknown cameras"):
        SimDriverConfig(cameras=("top",))


def test_realtime_mode_runs_on_its_own_threads():
    cfg = SimDriverConfig(mode="realtime", scene=SMALL, camera_rate_hz=30.0)
    d = SimDriver(cfg)
    with d:
        threads = list(d._threads)
        before = first_frames(d)
        t0, s0 = time.perf_counter(), d.read_state()
        target = HOME.copy()
        target[0] = 0.6
        d.send_target(target)
        wait_for(lambda: abs(d.read_state().q[0] - 0.6) < 0.01, what="the arm on its target")
        s1, wall = d.read_state(), time.perf_counter() - t0

        def changed():  # the cameras follow the simulation: the arm turned, so both views changed
            f = d.read_cameras()
            return all(f[n].timestamp_ns > s1.timestamp_ns and np.abs(f[n].rgb.astype(int) - before[n].rgb.astype(
                int)).mean() > 1.0 for n in ("front", "wrist")) and f

        frames = wait_for(changed, what="frames of the turned arm")
        with pytest.raises(DriverError, match="lockstep"):
            d.step(steps=1)
    advanced = s1.sim_time - s0.sim_time
    # Paced by the wall clock: never ahead of it (a loaded machine only makes it fall behind; the exact pacing is
    # the FakeClock test's).
    assert 0 < advanced <= wall + 2 * cfg.scene.timestep
    assert s1.timestamp_ns > s0.timestamp_ns
    assert s1.q[0] == pytest.approx(0.6, abs=0.01)
    assert set(frames) == {"front", "wrist"} and frames["front"].rgb.shape == (120, 160, 3)
    assert not d.is_connected
    assert len(threads) == 2 and all(not t.is_alive() for t in threads)


def test_realtime_simulated_time_follows_an_injected_clock():
    """On a FakeClock the physics thread runs in lockstep with the clock (as fast as the CPU allows): simulated
    time equals the clock's, within one physics step, however the machine schedules the thread."""
    clock = FakeClock()
    cfg = SimDriverConfig(mode="realtime", cameras=())
    dt = cfg.scene.timestep
    with SimDriver(cfg, clock=clock) as d:
        s0 = d.read_state()
        target = HOME.copy()
        target[0] = 0.3
        d.send_target(target)
        wait_for(lambda: d.read_state().sim_time - s0.sim_time >= 2.0, what="2 s of the fake clock simulated")
        s1 = d.read_state()
    elapsed = (s1.timestamp_ns - s0.timestamp_ns) / 1e9  # the fake clock's time between the two reads
    assert abs((s1.sim_time - s0.sim_time) - elapsed) <= dt + 1e-6, (s1.sim_time - s0.sim_time, elapsed)
    assert d.stats.late_bursts == 0 and d.stats.dropped_sim_time_s == 0.0  # the fake clock never stalls
    assert s1.q[0] == pytest.approx(0.3, abs=0.01)


def test_reconnect_starts_fresh():
    d = SimDriver(SimDriverConfig(mode="realtime", scene=SMALL))
    with d:
        assert first_frames(d)
        d.send_target(HOME + 0.2 * (np.arange(13) == 0))
        wait_for(lambda: d.read_state().q[0] > HOME[0] + 0.05, what="the arm moving away from HOME")
    t_reconnect = time.time_ns()
    with d:
        frames = first_frames(d)
        assert all(f.timestamp_ns >= t_reconnect for f in frames.values())  # no frame of the old run
        np.testing.assert_allclose(d.read_state().q, HOME, atol=1e-3)  # a new simulation
    d.disconnect()  # twice is harmless


def test_a_camera_failure_leaves_control_running(monkeypatch):
    import teleserver.drivers.sim as simmod

    def broken(*a, **k):
        raise RuntimeError("no OpenGL here")

    monkeypatch.setattr(simmod, "CameraRig", broken)
    with SimDriver(SimDriverConfig(mode="realtime", scene=SMALL)) as d:
        def camera_failed() -> bool:
            try:
                d.read_cameras()
            except DriverError as e:
                assert "camera rendering failed" in str(e)
                return True
            return False

        wait_for(camera_failed, what="the camera thread's failure")
        target = HOME.copy()
        target[0] = 0.3
        d.send_target(target)
        wait_for(lambda: abs(d.read_state().q[0] - 0.3) < 0.02, what="the arm on its target")


def test_lockstep_steps_whole_physics_steps_only():
    with lockstep(cameras=()) as d:
        with pytest.raises(ValueError, match="whole number"):
            d.step(seconds=0.005)
        with pytest.raises(ValueError, match="backwards"):
            d.step(steps=-5)
        d.step(seconds=0.006)
        assert d.read_state().sim_time == pytest.approx(0.006)


def test_realtime_state_is_readable_from_many_threads():
    import threading

    errors = []
    with SimDriver(SimDriverConfig(mode="realtime", cameras=())) as d:
        def reader():
            try:
                for _ in range(200):
                    s = d.read_state()
                    assert np.all(np.isfinite(s.q))
            except Exception as e:  # pragma: no cover - reported below
                errors.append(e)

        threads = [threading.Thread(target=reader) for _ in range(3)]
        for t in threads:
            t.start()
        for k in range(100):
            d.send_target(HOME + 0.001 * k * (np.arange(13) < 7))
        for t in threads:
            t.join()
    assert not errors
