"""End to end over real Zenoh on loopback: server (real-time simulation) + clients (in-process and separate
processes). Each test gets its own port.

These tests share a machine with other work: they never sleep a fixed time and then assert, and never bound a
latency or a rate by the wall clock. They wait (generously) for what must happen, and check what holds however the
machine schedules them: counts of ticks (from the set-points' tick numbers), set-points that are equal, counters
that moved. The timing rules themselves (silence timeouts, blends) are unit-tested on injected clocks
(test_arbitration.py, test_policy_source.py, ...)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager

import msgpack
import numpy as np
import pytest
import zenoh

from clients.client import ClientConfig, TeleClient
from teleserver.control.arbitration import ArbiterConfig
from teleserver.drivers.registry import make_driver
from teleserver.drivers.sim import SimDriverConfig
from teleserver.drivers.sim_process import SimProcessConfig
from teleproto.keys import Keys
from teleproto.messages import OperatorHand, RobotStateMsg, ServerStatus, TwinSetpoint
from teleserver.robot.kinematics import xarm7_dh_flange
from scenarios.harness import MovableSource  # one hand source for the suite (other tests import it here)
from teleserver.server.app import TeleServer
from teleserver.server.config import ServerConfig
from teleserver.server.runner import ServerThread
from teleproto.session import client_default, open_session, server_default

pytestmark = pytest.mark.realtime  # retried once on failure (tests/conftest.py)

R_XR_TO_ROBOT = np.array([[0, 0, -1], [-1, 0, 0], [0, 1, 0]], dtype=float)
P0 = np.array([0.0, 1.1, -0.35])  # OpenXR wrist position


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


WAIT_S = 30.0  # the default wait: a generous bound for a loaded machine, never a latency the test checks
SPAWN_WAIT_S = 90.0  # a child process (python -m ...) imports numpy, zenoh, ... before it does anything


def wait_for(cond, timeout_s: float = WAIT_S, what: str = "condition"):
    """Poll `cond` every 10 ms until it returns a true value (returned), or fail after `timeout_s` naming `what`."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = cond()
        if value:
            return value
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


def wait_following(server: TeleServer, after: int = 0, timeout_s: float = WAIT_S) -> int:
    """Wait until the server's clutch has anchored more than `after` times (status counter clutch.anchors): from
    then on the holder's hands move the twin (an engage alone does not: the clutch anchors at the first hand the
    server applies). A test must not move the hand before that, or the anchor is wherever the hand was then."""
    return wait_for(lambda: (n := server.status().counters.get("clutch.anchors", 0)) > after and n, timeout_s,
                    "the holder's hands applied (the clutch anchored)")


class Recorder:
    """Subscribes to set-points, robot states and status on the wire."""

    def __init__(self, session, keys: Keys) -> None:
        self.setpoints: list[tuple[float, TwinSetpoint]] = []
        self.states: list[RobotStateMsg] = []
        self.status: list[ServerStatus] = []
        self._lock = threading.Lock()
        self._subs = [
            session.declare_subscriber(keys.setpoint, lambda s: self._add(self.setpoints, (
                time.monotonic(), TwinSetpoint.decode(s.payload.to_bytes())))),
            session.declare_subscriber(keys.robot_state, lambda s: self._add(
                self.states, RobotStateMsg.decode(s.payload.to_bytes()))),
            session.declare_subscriber(keys.status, lambda s: self._add(
                self.status, ServerStatus.decode(s.payload.to_bytes()))),
        ]

    def _add(self, lst, item) -> None:
        with self._lock:
            lst.append(item)

    def last_setpoint(self) -> TwinSetpoint:
        return wait_for(lambda: self.setpoints and self.setpoints[-1][1], what="a set-point")

    def setpoints_since(self, t: float) -> list[TwinSetpoint]:
        with self._lock:
            return [m for (tm, m) in self.setpoints if tm >= t]

    def last_tick(self) -> int:
        """The tick number of the newest set-point received (waits for one)."""
        return self.last_setpoint().tick

    def after_tick(self, tick: int) -> list[TwinSetpoint]:
        """The set-points of ticks after `tick`, in arrival order (lost ones are missing)."""
        with self._lock:
            return [m for (_, m) in self.setpoints if m.tick > tick]

    def wait_ticks(self, n: int, after: int | None = None, source: str | None = None,
                   timeout_s: float = WAIT_S) -> list[TwinSetpoint]:
        """Wait until set-points of `n` ticks after tick `after` (default: the newest now) have arrived (of that
        source, if given); return all those received after `after`. Ticks, not seconds: a loaded machine makes
        the wait longer, not the count smaller."""
        after = self.last_tick() if after is None else after

        def enough():
            got = self.after_tick(after)
            return len([m for m in got if source is None or m.source == source]) >= n and got

        return wait_for(enough, timeout_s, f"{n} set-points{f' from {source}' if source else ''} after tick {after}")

    def wait_source(self, source: str, timeout_s: float = WAIT_S) -> TwinSetpoint:
        """The first set-point of `source` among those received after this call."""
        got = self.wait_ticks(1, source=source, timeout_s=timeout_s)
        return next(m for m in got if m.source == source)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


@contextmanager
def teleop(cameras: tuple[str, ...] = (), silence_timeout_s: float = 1.0, layout: str = "inprocess",
           sim_process: SimProcessConfig | None = None, **server_kw):
    """Server + a test session. Tests not about the silence timeout use 1 s: this shared VM stalls processes for
    up to ~300 ms at times, which would trip the 250 ms default in the middle of unrelated checks. `layout`
    "split": the simulation in a process of its own (teleserver.drivers.sim_process)."""
    port = free_port()
    if layout == "split" and sim_process is None:  # a loaded machine stalls processes for 100s of ms: not a fault
        sim_process = SimProcessConfig(stall_timeout_s=2.0)  # tests of stalls set their own
    cfg = ServerConfig(transport=server_default(port), publish_cameras=bool(cameras),
                       arbiter=ArbiterConfig(silence_timeout_s=silence_timeout_s),
                       sim=SimDriverConfig(mode="realtime", cameras=cameras), **server_kw)
    server = TeleServer(cfg, make_driver("sim", sim=cfg.sim, layout=layout, sim_process=sim_process))
    with ServerThread(server):
        session = open_session(client_default(port))
        rec = Recorder(session, server.keys)
        try:
            yield server, session, rec, port
        finally:
            rec.close()
            session.close()


@contextmanager
def client(port: int, source, client_id: str = "operator-1", rate_hz: float = 72.0):
    c = TeleClient(ClientConfig(client_id=client_id, rate_hz=rate_hz, print_hz=0, transport=client_default(port)),
                   source)
    stop = threading.Event()
    t = threading.Thread(target=c.run, args=(stop,), daemon=True)
    t.start()
    try:
        yield c
    finally:
        stop.set()
        t.join(5)


def flange_position(q: np.ndarray) -> np.ndarray:
    return xarm7_dh_flange(q[:7])[:3, 3]


@pytest.mark.parametrize("layout", ["inprocess", "split"])
def test_simulated_robot_follows_the_operator(layout):
    with teleop(layout=layout) as (server, session, rec, port), client(port, src := MovableSource()):
        wait_for(lambda: server.arbiter.state[1] == "operator-1", what="engage")
        wait_following(server)
        anchor = rec.wait_source("operator").flange_position.copy()  # the hand has not moved: the clutch's anchor
        delta_xr = np.array([0.05, -0.04, -0.06])  # right, down, forward in OpenXR
        for u in np.linspace(0, 1, 60):  # a smooth move (the pace of the stimulus: nothing is timed)
            src.position = P0 + (3 * u**2 - 2 * u**3) * delta_xr
            src.flexion = np.full(5, 0.5 * u)
            time.sleep(1 / 60)
        expected = anchor + R_XR_TO_ROBOT @ delta_xr  # (0.06 forward, -0.05 right, -0.04 down) in robot axes
        # The twin reaches the mapped target, and the measured robot the twin (once it has settled).
        sp = wait_for(lambda: (sp := rec.last_setpoint()).source == "operator"
                      and np.linalg.norm(sp.flange_position - expected) < 1e-3 and sp, what="the twin on the target")
        state = wait_for(lambda: rec.states and np.linalg.norm(flange_position((st := rec.states[-1]).q) - expected)
                         < 3e-3 and abs(st.q[9] - 0.5 * 1.47) < 0.05 and st, what="the robot on the twin")
        assert state.q[9] == pytest.approx(0.5 * 1.47, abs=0.05)  # index flexion 0.5
        assert sp.source == "operator"


def test_setpoint_ticks_at_120hz_whatever_the_client_does():
    """The tick is the server's own: set-points keep coming (tick after tick) with a 30 Hz client and with a stalled
    one, and never faster than 120 Hz (a paced loop: after a stall it resynchronises, it never bursts). How close
    to 120 Hz a loaded machine gets is benchmarks/teleop_benchmark.py's business, not a test's."""
    with teleop() as (server, session, rec, port), client(port, src := MovableSource(), rate_hz=30.0):
        wait_for(lambda: server.arbiter.state[1] == "operator-1", what="engage")
        rec.wait_source("operator")
        for phase in ("30 Hz client", "stalled client"):
            src.silent = phase == "stalled client"
            msgs = rec.wait_ticks(240)
            ticks = msgs[-1].tick - msgs[0].tick
            wall_s = (msgs[-1].t_ns - msgs[0].t_ns) / 1e9
            assert ticks <= 120 * wall_s + 3, (phase, ticks, wall_s)  # paced: at most one catch-up tick or two
            assert [m.tick for m in msgs] == sorted(m.tick for m in msgs)  # in order
        # Stalled: the set-point is frozen, not wandering (the last 120 ticks of the stalled phase).
        qs = np.array([m.q for m in msgs[-120:]])
        assert np.abs(qs - qs[-1]).max() < 1e-9


def _spawn_client(port: int, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "clients.teleclient", "--port", str(port), "--quiet", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )


def test_hold_on_silence_and_on_kill_then_reengage_without_a_jump():
    with teleop(silence_timeout_s=0.25) as (server, session, rec, port):
        proc = _spawn_client(port, "--client-id", "op-a")
        try:
            wait_for(lambda: server.arbiter.state[1] == "op-a", timeout_s=SPAWN_WAIT_S, what="op-a engaged")
            rec.wait_ticks(10, source="operator")  # op-a drives
            os.kill(proc.pid, signal.SIGSTOP)  # frozen: no messages, token still declared
            wait_for(lambda: server.arbiter.state[0] == "hold", what="hold on silence")
            assert "silent" in server.arbiter.state[2]
            # Hold keeps the last set-point: every hold tick publishes exactly the same one.
            first = rec.wait_source("hold")
            held = [m for m in rec.wait_ticks(40, after=first.tick, source="hold") if m.source == "hold"]
            assert server.arbiter.state[0] == "hold"
            np.testing.assert_array_equal(np.array([m.q for m in held]), np.broadcast_to(first.q, (len(held), 13)))
            # A second client takes over the silent holder's control; op-a wakes up (and is refused), then is
            # killed outright.
            with client(port, src := MovableSource(), client_id="op-b") as c:
                wait_for(lambda: server.arbiter.state[1] == "op-b", what="op-b engaged")
                ignored = server.status().counters.get("ignored.operator_hand_not_holder", 0)
                os.kill(proc.pid, signal.SIGCONT)
                wait_for(lambda: server.status().counters.get("ignored.operator_hand_not_holder", 0) >= ignored + 10,
                         what="op-a's hands arriving again (ignored: op-b holds control)")
                assert server.arbiter.state[:2] == ("operator", "op-b")
                vanished = server.status().counters.get("liveliness.vanished", 0)
                proc.kill()
                proc.wait(5)
                wait_for(lambda: server.status().counters.get("liveliness.vanished", 0) > vanished,
                         what="op-a's token vanishing")
                rec.wait_ticks(2)
                assert server.arbiter.state[:2] == ("operator", "op-b")  # op-a's death does not affect op-b
                # op-b: hold, move the hand elsewhere, then re-engage: the set-point must not jump.
                assert c.request("hold").ok
                before = rec.wait_source("hold").flange_position.copy()
                received = server.status().counters.get("received.operator_hand", 0)
                src.position = P0 + np.array([0.15, -0.1, 0.1])
                wait_for(lambda: server.status().counters.get("received.operator_hand", 0) >= received + 10,
                         what="the moved hand at the server")  # (the test passes either way; this makes it bite)
                t_engage = rec.last_tick()
                r = c.request("release_hold")
                assert r.ok and r.source == "operator", r
                after = rec.wait_ticks(60, after=t_engage, source="operator")
                assert max(np.linalg.norm(m.flange_position - before) for m in after) < 1e-3
        finally:
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGCONT)
                proc.kill()


def test_killed_operator_leads_to_hold():
    """A killed client (its token vanishes, its messages stop) makes the server hold. How soon is the arbiter's
    rule (test_arbitration.py, on injected times); here: it happens, for the right reason, and the robot holds."""
    with teleop(silence_timeout_s=0.25) as (server, session, rec, port):
        proc = _spawn_client(port, "--client-id", "op-k")
        try:
            wait_for(lambda: server.arbiter.state[1] == "op-k", timeout_s=SPAWN_WAIT_S, what="op-k engaged")
            rec.wait_ticks(10, source="operator")
            proc.kill()
            wait_for(lambda: server.arbiter.state[0] == "hold", what="hold on kill")
            rec.wait_source("hold")
            reason = server.arbiter.state[2]
            assert "vanished" in reason or "silent" in reason
        finally:
            proc.kill()


def test_arbitration_replies_over_the_wire():
    with teleop() as (server, session, rec, port), client(port, MovableSource(), client_id="alice") as alice:
        wait_for(lambda: server.arbiter.state[1] == "alice", what="alice engaged")
        bob = TeleClient(ClientConfig(client_id="bob", print_hz=0, transport=client_default(port)), MovableSource(),
                         session=session)
        r = bob.request("engage")
        assert r is not None and not r.ok and "alice holds control" in r.reason and r.holder == "alice"
        r = bob.request("set_source", "policy")
        assert not r.ok and "alice holds control" in r.reason
        r = bob.request("hold")
        assert r.ok and r.source == "hold"
        r = alice.request("release_hold")
        assert r.ok and r.source == "operator" and r.holder == "alice"
        r = alice.request("set_source", "policy")
        assert not r.ok and "no policy worker" in r.reason
        r = alice.request("disengage")
        assert r.ok and r.source == "hold" and r.holder is None
        wait_for(lambda: rec.status and rec.status[-1].source == "hold", what="status says hold")


def test_malformed_messages_are_counted_and_dropped(tmp_path):
    with teleop() as (server, session, rec, port), client(port, src := MovableSource()) as c:
        wait_for(lambda: server.arbiter.state[1] == "operator-1", what="engage")
        keys = server.keys
        good = OperatorHand(client_id="operator-1", operator_id="", engaged=True, frame="openxr",
                            wrist_position=P0, wrist_quaternion=[0, 0, 0, 1], flexion=np.zeros(5),
                            thumb_abduction=0.5).to_wire()
        nan = dict(good, wrist_position=[float("nan"), 1.0, 0.0])
        bad_payloads = {
            "MalformedMessage": [b"", b"\xc1\xc1garbage", b'{"json": true}', msgpack.packb([1, 2, 3]),
                                 msgpack.packb(dict(good, flexion=[0.1] * 4))],
            "VersionMismatch": [msgpack.packb(dict(good, v=99))],
            "WrongType": [msgpack.packb(dict(good, type="heartbeat"))],
            "NonFiniteValue": [msgpack.packb(nan)],
            "OutOfRange": [msgpack.packb(dict(good, flexion=[1.5, 0, 0, 0, 0]))],
            "OversizedMessage": [b"\x00" * 200_000],
        }
        tick0 = rec.last_tick()
        block = zenoh.CongestionControl.BLOCK  # put() drops on a full queue by default: the test needs delivery
        for payloads in bad_payloads.values():
            for p in payloads:
                session.put(keys.operator_hand("fuzz-1"), p, congestion_control=block)
                time.sleep(0.005)
        session.put(keys.heartbeat("operator-1"), b"\x93\x01\x02\x03", congestion_control=block)
        replies = list(session.get(keys.control("fuzz-1"), payload=b"not a request", timeout=2.0))
        assert replies and replies[0].ok is not None
        from teleproto.messages import ControlReply

        reply = ControlReply.decode(replies[0].ok.payload.to_bytes())
        assert not reply.ok and "invalid request" in reply.reason
        n_bad = sum(len(p) for p in bad_payloads.values()) + 2  # + the heartbeat and the control request
        counters = wait_for(lambda: (c := server.status().counters).get("rejected", 0) >= n_bad and c,
                            what="rejections counted")
        for kind, payloads in bad_payloads.items():
            assert counters.get(f"rejected.operator_hand.{kind}", 0) == len(payloads), (kind, counters)
        assert counters.get("rejected.heartbeat.MalformedMessage") == 1, counters
        assert counters.get("rejected.control.MalformedMessage", 0) + counters.get(
            "rejected.control.ValueError", 0) == 1
        # The loops kept running and the operator still drives the robot.
        rec.wait_ticks(20, after=tick0)
        assert server.arbiter.state[:2] == ("operator", "operator-1")
        wait_following(server)
        before = rec.last_setpoint().flange_position.copy()
        src.position = P0 + np.array([0.0, 0.05, 0.0])  # up 5 cm
        wait_for(lambda: abs(rec.last_setpoint().flange_position[2] - (before[2] + 0.05)) < 2e-3,
                 what="the set-point 5 cm up")


def test_cameras_and_haptics_are_published():
    from teleproto.messages import CameraFrameMsg, HapticCommand

    with teleop(cameras=("front", "wrist")) as (server, session, rec, port):
        frames, haptics = [], []
        subs = [session.declare_subscriber(server.keys.camera_any,
                                           lambda s: frames.append(CameraFrameMsg.decode(s.payload.to_bytes()))),
                session.declare_subscriber(server.keys.haptics,
                                           lambda s: haptics.append(HapticCommand.decode(s.payload.to_bytes())))]
        wait_for(lambda: {f.camera for f in list(frames)} == {"front", "wrist"} and len(haptics) > 30,
                 what="frames of both cameras and 30 haptic commands")
        for s in subs:
            s.undeclare()
        names = {f.camera for f in frames}
        assert names == {"front", "wrist"}
        f = frames[-1]
        assert (f.width, f.height) == (640, 480) and f.jpeg[:2] == b"\xff\xd8"
        from io import BytesIO

        from PIL import Image

        img = np.asarray(Image.open(BytesIO(f.jpeg)))
        assert img.shape == (480, 640, 3) and img.std() > 15
        assert len(haptics) > 30 and all(np.all(h.duty == 0) for h in haptics)  # nothing touched


def test_stale_operator_messages_are_ignored_by_sequence_number():
    """Duplicated and reordered hand messages: a late, older target must not undo a newer one."""
    with teleop() as (server, session, rec, port):
        keys = server.keys
        assert server.arbiter.request("raw-op", "engage", None, time.time_ns()).ok

        def hand(seq: int, y: float) -> bytes:
            return OperatorHand(client_id="raw-op", operator_id="", engaged=True, frame="openxr",
                                wrist_position=[0.0, y, -0.35], wrist_quaternion=[0, 0, 0, 1], flexion=np.zeros(5),
                                thumb_abduction=0.5, seq=seq).encode()

        stop = threading.Event()
        state = {"seq": 0, "y": 1.1}
        sent: list[bytes] = []  # every payload as it left the "headset" (created with its own t_ns)

        def stream() -> None:  # a 60 Hz operator (keeps the holder alive and anchors the clutch at y = 1.1)
            while not stop.is_set():
                state["seq"] += 1
                payload = hand(state["seq"], state["y"])
                sent.append(payload)
                session.put(keys.operator_hand("raw-op"), payload)
                time.sleep(1 / 60)

        t = threading.Thread(target=stream, daemon=True)
        t.start()
        try:
            wait_for(lambda: len(sent) >= 20, what="20 hands sent")
            wait_following(server)
            z0 = rec.wait_ticks(10, source="operator")[-1].flange_position[2]  # following, at y = 1.1
            old = list(sent[-20:-5])  # targets at y = 1.1, held back by the "network"
            state["y"] = 1.15  # up 5 cm from now on
            wait_for(lambda: abs(rec.last_setpoint().flange_position[2] - (z0 + 0.05)) < 2e-3,
                     what="the newer target applied")
            stale = lambda: server.status().counters.get("dropped.operator_hand.stale", 0)  # noqa: E731
            stale_before = stale()
            block = zenoh.CongestionControl.BLOCK  # put() drops on a full queue by default: these must arrive
            for late in old:  # the late (reordered) copies arrive now, each followed by a duplicate of the newest
                session.put(keys.operator_hand("raw-op"), late, congestion_control=block)
                session.put(keys.operator_hand("raw-op"), sent[-1], congestion_control=block)
            wait_for(lambda: stale() - stale_before >= 15 + 15, what="the late and duplicated hands dropped")
            rec.wait_ticks(5)  # set-points from after they were dropped
            assert rec.last_setpoint().flange_position[2] == pytest.approx(z0 + 0.05, abs=2e-3)
            st = server.status().counters
            assert st["seq.holder.reordered"] + st["seq.holder.duplicates"] >= 30
        finally:
            stop.set()
            t.join(2)
