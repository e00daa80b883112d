"""The split layout: the simulation in a process of its own (teleserver.drivers.sim_process) behind the driver
contract, supervised by the server. A child that dies or stalls makes the server hold at once and say which
process and why; it is restarted (the twin reset where the new robot is); the child never outlives its parent;
`teleserver serve` stops every process on Ctrl-C.

No timing bounds: the tests wait on conditions (what the status, the set-points and /proc say), and judge "at
once" by ticks (the first tick after the fault was seen holds), not by the wall clock."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from PIL import Image

from teleserver.drivers.base import DriverError, TargetError
from teleserver.drivers.sim import SimDriverConfig
from teleserver.drivers.sim_process import SimProcessConfig, SimProcessDriver, WorkerConfig
from teleserver.robot.robot import HOME
from teleserver.sim.scene import SceneConfig

from test_teleop_e2e import (SPAWN_WAIT_S, P0, MovableSource, client, flange_position, free_port, teleop,
                             wait_following, wait_for)

pytestmark = pytest.mark.realtime

SMALL = SceneConfig(camera_height=120, camera_width=160)


def gone(pid: int) -> bool:
    """The process has exited (a zombie waiting for its reaper counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except FileNotFoundError:
        return True


def test_driver_contract_through_the_child():
    """Targets reach the child's physics, its state and JPEG frames come back, a reset answers with the new scene
    and discards the old scene's frames, bad targets are refused on this side."""
    cfg = SimProcessConfig(stall_timeout_s=2.0,  # a loaded machine stalls processes for 100s of ms: not a fault
                           worker=WorkerConfig(sim=SimDriverConfig(cameras=("front",), scene=SMALL, seed=2)))
    with SimProcessDriver(cfg) as d:
        assert d.fault() is None and d.pid != os.getpid()
        q = HOME.copy()
        q[0] += 0.2
        d.send_target(q)
        wait_for(lambda: abs(d.read_state().q[0] - q[0]) < 2e-3, what="the child's arm on the target")
        frames = wait_for(lambda: d.read_jpeg_frames(), what="a JPEG frame")
        img = Image.open(io.BytesIO(frames["front"].jpeg))
        assert img.format == "JPEG" and img.size == (160, 120) == (frames["front"].width, frames["front"].height)
        assert d.read_cameras()["front"].rgb.shape == (120, 160, 3)
        with pytest.raises(TargetError, match="non-finite"):
            d.send_target(np.full(13, np.nan))
        t_reset = d.clock.time_ns()
        st = d.reset_scene(7)
        assert st.seed == 7 and st.episode == 1
        np.testing.assert_allclose(d.read_state().q, HOME, atol=1e-9)  # the new scene's state, before the reply
        assert all(f.timestamp_ns >= t_reset for f in d.read_jpeg_frames().values())  # no frame of the old scene
        assert d.scene_status().seed == 7
        c = d.counters()
        assert c["sim.targets"] >= 1 and c["sim.process_restarts"] == 0 and c["sim.torn_reads"] >= 0
        pid = d.pid
    assert gone(pid) or wait_for(lambda: gone(pid), what="the child stopped by disconnect")
    with pytest.raises(DriverError, match="not running"):
        d.send_target(HOME)


def test_killed_simulator_holds_at_once_says_why_and_is_restarted():
    with teleop(layout="split") as (server, session, rec, port), client(port, src := MovableSource()) as c:
        wait_for(lambda: server.arbiter.state[1] == "operator-1", what="engage")
        wait_following(server)
        src.position = P0 + np.array([0.0, 0.0, -0.08])  # 8 cm forward: the robot leaves HOME
        wait_for(lambda: rec.states and np.linalg.norm(flange_position(rec.states[-1].q) - flange_position(HOME))
                 > 0.05, what="the robot away from HOME")
        old_pid = server.driver.pid
        os.kill(old_pid, signal.SIGKILL)
        held = rec.wait_source("hold")
        reason = server.arbiter.state[2]
        assert f"simulator process (pid {old_pid}) exited (killed by signal 9)" in reason, reason
        # At once: every set-point after the first hold is a hold (no tick drove on after the fault was seen).
        assert all(m.source == "hold" for m in rec.after_tick(held.tick))
        assert server.status().counters["backend.faults"] >= 1
        # Restarted: a new child, the twin reset where the new robot is (HOME), the status says so.
        wait_for(lambda: server.status().counters.get("backend.restarts", 0) == 1, SPAWN_WAIT_S, "a restart")
        assert server.driver.pid != old_pid and gone(old_pid)
        after = rec.wait_ticks(5)
        np.testing.assert_allclose(after[-1].q, HOME, atol=1e-6)
        st = server.status()
        assert st.counters["backend.fault"] == 0 and st.source == "hold"  # held until someone engages again
        # The operator takes control again and drives the new simulation. The anchors are counted before the
        # engage (held, nothing anchors): read after it, the first tick may already have anchored (a loaded
        # machine, the test thread late after the reply) and no second anchor would ever come.
        anchors = server.status().counters["clutch.anchors"]
        assert c.request("engage").ok
        wait_following(server, after=anchors)
        src.position = P0 + np.array([0.0, 0.0, -0.16])
        wait_for(lambda: rec.states and np.linalg.norm(flange_position(rec.states[-1].q) - flange_position(HOME))
                 > 0.05, what="the new simulation driven")


def test_an_episode_being_recorded_is_stopped_as_a_failure_when_the_simulator_restarts(tmp_path):
    """A restarted simulation teleports the robot to HOME: the episode must not go on as if nothing happened."""
    from teleserver.recording.recorder import RecorderConfig

    with teleop(layout="split", recorder=RecorderConfig(directory=tmp_path)) as (server, session, rec, port):
        assert server.recorder.start("pick_place", "op").ok
        rec.wait_ticks(5)
        os.kill(server.driver.pid, signal.SIGKILL)
        wait_for(lambda: server.status().counters.get("backend.restarts", 0) == 1, SPAWN_WAIT_S, "a restart")
        wait_for(lambda: not server.recorder.recording, what="the episode stopped")
        last = server.recorder._last
        assert last is not None and last["label"] == "failure", last
        assert list(tmp_path.glob("**/*.mcap"))


def test_stalled_simulator_holds_and_recovers_or_is_restarted():
    """SIGSTOP: the child writes no state. The server holds with the reason 'stalled'; a stall that ends before
    backend_restart_after_s leaves the same child (control held), a longer one gets it restarted."""
    fast = SimProcessConfig(stall_timeout_s=0.3, worker=WorkerConfig(sim=SimDriverConfig(cameras=())))
    with teleop(layout="split", sim_process=fast, backend_restart_after_s=1.0) as (server, session, rec, port):
        pid = server.driver.pid
        rec.wait_ticks(5)
        os.kill(pid, signal.SIGSTOP)
        try:
            wait_for(lambda: server.status().counters.get("backend.fault") == 1, what="the stall seen")
            assert f"simulator process (pid {pid}) stalled" in server.status().message
        finally:
            os.kill(pid, signal.SIGCONT)
        wait_for(lambda: server.status().counters.get("backend.fault") == 0, what="the stall over")
        counters = server.status().counters
        if counters.get("backend.restarts", 0) == 0:  # it resumed within the second: the same child goes on
            assert counters["backend.recovered"] >= 1 and server.driver.pid == pid
        # A stall longer than backend_restart_after_s: killed and replaced.
        pid = server.driver.pid
        restarts = server.status().counters.get("backend.restarts", 0)
        os.kill(pid, signal.SIGSTOP)
        wait_for(lambda: server.status().counters.get("backend.restarts", 0) > restarts, SPAWN_WAIT_S, "a restart")
        assert gone(pid) and server.driver.pid != pid
        rec.wait_ticks(5)
        assert server.status().counters["backend.fault"] == 0


def test_the_child_never_outlives_a_killed_parent():
    """SIGKILL of the process that started the simulator (no clean-up at all): the child sees its control
    connection close (and its parent change) and exits."""
    parent = textwrap.dedent("""
        import sys, time
        import teleserver
        from teleserver.drivers.sim import SimDriverConfig
        from teleserver.drivers.sim_process import SimProcessConfig, SimProcessDriver, WorkerConfig
        d = SimProcessDriver(SimProcessConfig(worker=WorkerConfig(sim=SimDriverConfig(cameras=()))))
        d.connect()
        print(d.pid, flush=True)
        time.sleep(3600)
    """)
    proc = subprocess.Popen([sys.executable, "-c", parent], stdout=subprocess.PIPE, text=True)
    try:
        child = int(proc.stdout.readline())
        assert not gone(child)
        proc.kill()
        proc.wait(30)
        wait_for(lambda: gone(child), what="the orphaned simulator exiting")
    finally:
        proc.kill()


def _children(pid: int) -> set[int]:
    """Every descendant of pid (from /proc/<pid>/task/*/children)."""
    out: set[int] = set()
    todo = [pid]
    while todo:
        p = todo.pop()
        try:
            for task in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{task}/children") as f:
                    kids = {int(k) for k in f.read().split()}
                todo += list(kids - out)
                out |= kids
        except FileNotFoundError:
            pass
    return out


def test_serve_lists_its_processes_and_ctrl_c_stops_them_all():
    """`teleserver serve` (split layout, cameras, the viewer): its start-up lines name each process and thread;
    SIGINT to its process group (Ctrl-C in a terminal) stops the server, the simulator and the viewer."""
    port, viewer_port = free_port(), free_port()
    proc = subprocess.Popen([sys.executable, "-m", "teleserver", "serve", "--port", str(port), "--camera-size",
                             "120x160", "--viewer-port", str(viewer_port), "--print-every", "3600"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines: list[str] = []
    try:
        deadline = time.monotonic() + SPAWN_WAIT_S
        while not any("viewer on http" in line for line in lines):
            assert time.monotonic() < deadline and proc.poll() is None, "".join(lines)
            lines.append(proc.stdout.readline())
        text = "".join(lines)
        for what in ("process teleserver", "thread teleserver-tick: the 120 Hz tick", "process simulator",
                     "thread sim-physics", "thread sim-cameras", "real-time: tick thread"):
            assert what in text, text
        kids = wait_for(lambda: len(k := _children(proc.pid)) >= 2 and k, what="the simulator and the viewer")
        t0 = time.monotonic()
        os.killpg(proc.pid, signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
        stopped_s = time.monotonic() - t0
        assert proc.returncode == 0, out
        assert "teleserver: stopped" in out
        wait_for(lambda: all(gone(k) for k in kids), what="every child gone")
        print(f"serve stopped in {stopped_s:.2f} s")  # the 5 s contract: measured, not asserted (a loaded machine)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)


def test_a_stall_is_judged_only_over_time_the_control_process_was_looking():
    """On the driver's own clock (injected): a child that writes nothing while the control process checks every
    tick is stalled after stall_timeout_s; but when the control process itself did not run for longer than half
    of it (a paused VM, a loaded machine: then the child most likely did not run either), the child's silence
    over that gap is not counted, and the window starts again at the first check after it."""
    from teleserver.timing import FakeClock

    clock = FakeClock(start_ns=10**12)
    d = SimProcessDriver(SimProcessConfig(stall_timeout_s=0.15, worker=WorkerConfig(sim=SimDriverConfig(cameras=()))),
                         clock=clock)
    with d:
        os.kill(d.pid, signal.SIGSTOP)  # nothing new in the state slot from here on
        try:
            time.sleep(0.05)  # (a write in flight lands before the first check)
            assert d.fault() is None
            for _ in range(18):  # ticks of 8.3 ms: 150 ms of checking
                clock.advance(1 / 120)
                assert d.fault() is None
            clock.advance(1 / 120)
            fault = d.fault()
            assert fault is not None and not fault.fatal and "stalled" in fault.reason
            clock.advance(0.8)  # the control process was not scheduled for 0.8 s
            assert d.fault() is None  # no evidence over that gap: a new window
            for _ in range(17):
                clock.advance(1 / 120)
                assert d.fault() is None
            clock.advance(2 / 120)
            assert d.fault() is not None  # and stalled again after a full window of looking
        finally:
            os.kill(d.pid, signal.SIGCONT)
        wait_for(lambda: d.fault() is None, what="new states after SIGCONT")
