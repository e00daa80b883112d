"""The server's policy source over the wire, with a scripted worker in the test (no model): stale and out-of-order
chunks are ignored; invalid or undecodable chunks, no chunk in time and a worker lagging past its horizon hold,
with the reason in the status; release_hold resumes the policy without a jump.

Nothing here sleeps a fixed time and then asserts, or bounds a latency: the tests wait for set-points, holds and
counters, count ticks by the set-points' tick numbers, and show "nothing changes" over a number of ticks."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from clients.client import ClientConfig, TeleClient
from teleserver.control.arbitration import ArbiterConfig
from teleserver.control.policy_source import PolicySourceConfig
from teleserver.drivers.sim import SimDriver, SimDriverConfig
from teleproto.messages import Heartbeat, PolicyAction, RobotStateMsg, Sequencer, TwinSetpoint
from teleserver.robot.robot import HOME
from teleserver.server.app import TeleServer
from teleserver.server.config import ServerConfig
from teleserver.server.runner import ServerThread
from teleproto.session import client_default, open_session, server_default

sys.path.insert(0, str(Path(__file__).parent))
from test_teleop_e2e import MovableSource, Recorder, free_port, wait_for  # noqa: E402

pytestmark = pytest.mark.realtime  # retried once on failure (tests/conftest.py)

BLOCK = zenoh.CongestionControl.BLOCK  # put() drops on a full queue by default: these messages must arrive
K = 40  # actions per chunk at 50 Hz: a 0.78 s horizon
TARGET = HOME + np.eye(13)[0] * 0.1  # where the scripted policy sends joint 1 [rad]
ELSEWHERE = HOME - np.eye(13)[0] * 0.1  # what stale chunks would ask for


class ScriptedWorker:
    """A policy worker without a model: token, 10 Hz heartbeat, and (while streaming) one chunk holding TARGET per
    robot state, answering that state's timestamp, like policy serve. Every chunk goes through `put` (BLOCK:
    delivered), counted in `sent`; `pause()` returns once no streamed chunk is being sent any more."""

    def __init__(self, session, server: TeleServer, client_id: str = "raw-pol") -> None:
        self.session, self.keys, self.client_id = session, server.keys, client_id
        self.seq = Sequencer()
        self.states: list[int] = []  # state_t_ns seen
        self.streaming = threading.Event()
        self.sent = 0  # chunks put on the wire
        self.last_obs = 0  # the observation the newest streamed chunk answers
        self._inflight = 0  # streamed chunks being sent now
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._token = session.liveliness().declare_token(self.keys.liveliness("policy", client_id))
        self._sub = session.declare_subscriber(self.keys.robot_state, self._on_state)
        self._hb = threading.Thread(target=self._heartbeat, daemon=True)
        self._hb.start()

    def chunk(self, q: np.ndarray, obs_t_ns: int, seq: int | None = None) -> bytes:
        return PolicyAction(actions=np.tile(q, (K, 1)), dt_s=0.02, obs_t_ns=obs_t_ns, client_id=self.client_id,
                            seq=self.seq.next() if seq is None else seq).encode()

    def put(self, payload: bytes) -> None:
        self.session.put(self.keys.policy_action(self.client_id), payload, congestion_control=BLOCK)
        with self._lock:
            self.sent += 1

    def _on_state(self, sample) -> None:
        st = RobotStateMsg.decode(sample.payload.to_bytes())
        with self._lock:
            self.states.append(st.state_t_ns)
            streaming = self.streaming.is_set()
            self._inflight += streaming
        if streaming:
            try:
                self.put(self.chunk(TARGET, st.state_t_ns))
                self.last_obs = max(self.last_obs, st.state_t_ns)
            finally:
                with self._lock:
                    self._inflight -= 1

    def pause(self) -> None:
        """Stop streaming; return once no streamed chunk is on its way out of this worker."""
        with self._lock:
            self.streaming.clear()
        wait_for(lambda: self._inflight == 0, what="the worker's last chunk sent")

    def _heartbeat(self) -> None:
        seq = Sequencer()
        while not self._stop.wait(0.1):
            self.session.put(self.keys.heartbeat(self.client_id),
                             Heartbeat(client_id=self.client_id, role="policy", seq=seq.next()).encode())

    def newest_state(self) -> int:
        return wait_for(lambda: self.states and self.states[-1], what="a robot state")

    def close(self) -> None:
        self._stop.set()
        self._hb.join(2)
        self._sub.undeclare()
        self._token.undeclare()


def chunks_processed(server: TeleServer) -> int:
    """Action chunks the server has taken in: accepted, dropped (stale, expired, ...) or rejected."""
    c = server.status().counters
    return sum(v for k, v in c.items() if k == "received.policy_action"
               or k.startswith(("dropped.policy_action.", "rejected.policy_action.")))


def all_processed(server: TeleServer, w: ScriptedWorker) -> None:
    """Wait until the server has taken in every chunk the worker put on the wire (BLOCK: none is lost)."""
    wait_for(lambda: chunks_processed(server) >= w.sent, what=f"the server to take in all {w.sent} chunks")


def steps_ok(sps: list[TwinSetpoint], max_step: np.ndarray) -> bool:
    """Consecutive ticks (lost set-points skipped, not diffed) move at most max_step per joint."""
    return all((np.abs(b.q - a.q) <= max_step + 1e-9).all() for a, b in zip(sps, sps[1:]) if b.tick == a.tick + 1)


def give_policy_control(tool: TeleClient) -> None:
    """set_source policy, asked until the arbiter has heard the worker (its token or heartbeats) and accepts."""
    def ask():
        r = tool.request("set_source", "policy")
        return r is not None and r.ok and r.source == "policy"

    wait_for(ask, what="the policy handed control (the arbiter knows the worker)")


@contextmanager
def server_and_worker():
    port = free_port()
    cfg = ServerConfig(transport=server_default(port), publish_cameras=False,
                       arbiter=ArbiterConfig(silence_timeout_s=1.0),
                       # A generous horizon slack: the test pauses the stream (to count chunks exactly) for as long
                       # as a loaded machine takes, and the policy must keep control meanwhile.
                       policy=PolicySourceConfig(blend_s=0.3, first_chunk_timeout_s=0.5, horizon_slack_s=3.0),
                       sim=SimDriverConfig(mode="realtime", cameras=()))
    server = TeleServer(cfg, SimDriver(cfg.sim))
    with ServerThread(server):
        session = open_session(client_default(port))
        rec = Recorder(session, server.keys)
        w = ScriptedWorker(session, server)
        tool = TeleClient(ClientConfig(client_id="tool", print_hz=0, transport=client_default(port)),
                          MovableSource(), session=session)
        try:
            yield server, session, w, tool, rec
        finally:
            w.close()
            rec.close()
            session.close()


def on_target(rec: Recorder, source: str = "policy") -> TwinSetpoint:
    """Wait for a set-point of `source` exactly on TARGET."""
    return wait_for(lambda: (m := rec.last_setpoint()).source == source and np.abs(m.q - TARGET).max() < 1e-9
                    and m, what=f"a {source} set-point on the policy's target")


def test_stale_out_of_order_and_invalid_chunks():
    with server_and_worker() as (server, session, w, tool, rec):
        w.newest_state()
        max_step = server.safety.config.max_step()
        # The policy gets control but sends nothing: hold after the first-chunk timeout, saying why.
        give_policy_control(tool)
        wait_for(lambda: server.arbiter.state[0] == "hold", what="hold: no chunk")
        assert "no action chunk" in server.status().message
        # Chunks flow; release_hold resumes the policy and the set-point goes to its target.
        w.streaming.set()
        wait_for(lambda: server.status().counters.get("received.policy_action", 0) >= 1, what="chunks accepted")
        r = tool.request("release_hold")
        assert r is not None and r.ok and r.source == "policy", r
        on_target(rec)

        # Reordered on the wire (an older sequence number, created earlier), duplicated, and answering an older
        # observation with a fresh sequence number: all ignored, the set-point never leaves the target.
        w.pause()  # exact counts: no streamed chunk in flight (the newest one covers 0.78 s)
        all_processed(server, w)
        stale = lambda: server.status().counters.get("dropped.policy_action.stale", 0)  # noqa: E731
        stale_before = stale()
        t_stale = rec.last_tick()
        obs = w.newest_state()
        older = w.chunk(ELSEWHERE, obs + 1)
        newer = w.chunk(TARGET, obs + 2)
        for payload in (newer, older, newer, w.chunk(ELSEWHERE, w.states[-10])):
            w.put(payload)
        all_processed(server, w)
        assert stale() - stale_before == 3  # older, the duplicate of newer, the older observation; newer accepted
        w.streaming.set()
        during = rec.wait_ticks(30, after=t_stale)
        assert np.abs(np.array([m.q for m in during]) - TARGET).max() < 1e-9
        assert all(m.source == "policy" for m in during) and server.arbiter.state[0] == "policy"

        # A chunk that fails validation (a joint beyond its limit) from the policy in control: hold, with why.
        bad = TARGET.copy()
        bad[0] = 7.0
        w.put(w.chunk(bad, w.newest_state() + 10))
        wait_for(lambda: server.arbiter.state[0] == "hold", what="hold: invalid chunk")
        st = server.status()
        assert "invalid action chunk" in st.message and "outside its limits" in st.message, st.message
        assert st.counters["rejected.policy_action.invalid"] == 1
        first = rec.wait_source("hold")
        held = rec.wait_ticks(40, after=first.tick)
        assert all(m.source == "hold" for m in held)  # never resumes by itself, chunks flowing or not
        assert np.abs(np.array([m.q for m in held]) - first.q).max() == 0.0  # and holds still
        assert server.arbiter.state[0] == "hold"

        # release_hold resumes the policy: from the held set-point (no jump), back onto its target.
        t_resume = rec.last_tick()
        r = tool.request("release_hold")
        assert r is not None and r.ok and r.source == "policy", r
        on_target(rec)
        after = rec.after_tick(t_resume)
        assert any(m.source == "policy" for m in after) and steps_ok(after, max_step)

        # An undecodable chunk (NaN) while the policy is in control: counted, and hold.
        wire = msgpack.unpackb(w.chunk(TARGET, w.newest_state() + 20))
        wire["actions"][3][0] = float("nan")
        w.put(msgpack.packb(wire))
        wait_for(lambda: server.arbiter.state[0] == "hold", what="hold: NaN chunk")
        st = server.status()
        assert "undecodable action chunk" in st.message and st.counters["rejected.policy_action.NonFiniteValue"] == 1

        # The worker lags (alive, heartbeats flowing, no chunks): hold once the newest chunk's horizon is over,
        # and not before (the hold's tick comes after the newest chunk's last action + the horizon slack).
        assert tool.request("release_hold").ok
        wait_for(lambda: server.arbiter.state[0] == "policy", what="policy again")
        rec.wait_ticks(10, source="policy")
        t_stop = rec.last_tick()
        w.pause()
        all_processed(server, w)
        wait_for(lambda: server.arbiter.state[0] == "hold", what="hold: horizon exceeded")
        assert "horizon exceeded" in server.status().message
        assert server.status().counters["policy.horizon_exceeded"] >= 1
        first_hold = next(m for m in rec.wait_ticks(1, after=t_stop, source="hold") if m.source == "hold")
        horizon_end_ns = w.last_obs + round(((K - 1) * 0.02 + server.config.policy.horizon_slack_s) * 1e9)
        assert first_hold.t_ns >= horizon_end_ns, (first_hold.t_ns - horizon_end_ns) / 1e6


def test_temporal_ensembling_on_the_server_reaches_the_target():
    """With ensembling on, a steady policy still lands exactly on its target (weights sum to one)."""
    port = free_port()
    cfg = ServerConfig(transport=server_default(port), publish_cameras=False,
                       policy=PolicySourceConfig(blend_s=0.2, ensemble_m=0.01),
                       arbiter=ArbiterConfig(silence_timeout_s=1.0), sim=SimDriverConfig(mode="realtime", cameras=()))
    server = TeleServer(cfg, SimDriver(cfg.sim))
    with ServerThread(server):
        session = open_session(client_default(port))
        rec = Recorder(session, server.keys)
        w = ScriptedWorker(session, server)
        try:
            w.streaming.set()
            wait_for(lambda: server.status().counters.get("received.policy_action", 0) >= 1, what="chunks accepted")
            assert server.arbiter.request("tool", "set_source", "policy", time.time_ns()).ok
            on_target(rec)
        finally:
            w.close()
            rec.close()
            session.close()


def _control_cli(port: int, *args: str) -> subprocess.CompletedProcess:
    if "--timeout" not in args:
        args = (*args, "--timeout", "20")  # generous: a fresh session's first query on a loaded machine
    return subprocess.run([sys.executable, "-m", "teleserver", "control", *args, "--port", str(port)],
                          capture_output=True, text=True, timeout=120)


def test_teleserver_control_hands_the_operators_control_to_the_policy_and_back():
    """From a terminal beside the operator's running teleclient: `control policy` -> the policy drives (the client
    keeps running and stays the holder), `control operator` -> the operator drives again; `control status` shows
    it; with nobody answering, one clear line and exit 2."""
    with server_and_worker() as (server, session, w, tool, rec):
        port = int(server.config.transport.listen[0].rsplit(":", 1)[1])
        w.streaming.set()
        src = MovableSource()
        op = TeleClient(ClientConfig(client_id="op-1", print_hz=0, idle_release_s=0.5, transport=client_default(port)),
                        src)
        beats: list[Heartbeat] = []  # op-1's heartbeats: each is sent by its loop after that round's idle check
        hb_sub = session.declare_subscriber(server.keys.heartbeat("op-1"),
                                            lambda s: beats.append(Heartbeat.decode(s.payload.to_bytes())))
        stop = threading.Event()
        th = threading.Thread(target=op.run, args=(stop,), daemon=True)
        th.start()
        try:
            wait_for(lambda: server.arbiter.state[:2] == ("operator", "op-1"), what="op-1 engaged")
            r = _control_cli(port, "policy", "--client-id", "op-1")
            assert r.returncode == 0 and "control policy: ok" in r.stdout, r.stdout + r.stderr
            on_target(rec)
            assert server.arbiter.state[:2] == ("policy", "op-1") and op.engaged_control
            # (The client keeps control because the status says the policy drives: wait until it has heard so.)
            wait_for(lambda: (st := op.stats.last_status) is not None and st.source == "policy",
                     what="op-1 told by the status that the policy drives")
            src.silent = True  # the operator puts the headset down: the policy goes on
            t_silent = time.time_ns()
            # Two heartbeats from after 3 x idle_release_s: the round that sent the second one began after the first
            # was made, so its idle check saw the source silent for > idle_release_s (a client that disengaged would
            # have asked, and had its answer, before that heartbeat).
            wait_for(lambda: sum(b.t_ns > t_silent + 1.5e9 for b in list(beats)) >= 2,
                     what="op-1's loop running 1.5 s past the idle release time")
            assert server.arbiter.state[:2] == ("policy", "op-1") and op.engaged_control
            src.silent = False
            r = _control_cli(port, "status")
            assert r.returncode == 0 and r.stdout.startswith("source policy, holder op-1"), r.stdout + r.stderr
            r = _control_cli(port, "policy", "--client-id", "someone-else")  # not the holder: refused
            assert r.returncode == 1 and "refused" in r.stdout, r.stdout
            t_back = rec.last_tick()
            r = _control_cli(port, "operator", "--client-id", "op-1")
            assert r.returncode == 0 and "control operator: ok" in r.stdout, r.stdout + r.stderr
            assert server.arbiter.state[:2] == ("operator", "op-1")
            wait_for(lambda: any(m.source == "operator" and np.abs(m.q - TARGET).max() > 1e-3
                                 for m in rec.after_tick(t_back)), what="the operator driving away from the target")
            assert server.arbiter.state[:2] == ("operator", "op-1")
        finally:
            stop.set()
            th.join(10)
            hb_sub.undeclare()
    r = _control_cli(free_port(), "hold", "--timeout", "1")
    assert r.returncode == 2 and "no server answered" in r.stderr and "Traceback" not in r.stderr, r.stderr
