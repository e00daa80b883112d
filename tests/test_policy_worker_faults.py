"""The server's policy source over the wire, with a scripted worker in the test (no model): stale and out-of-order
chunks are ignored; invalid or undecodable chunks, no chunk in time and a worker lagging past its horizon hold,
with the reason in the status; release_hold resumes the policy without a jump."""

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

from clients.teleclient import ClientConfig, TeleClient
from teleserver.control.arbitration import ArbiterConfig
from teleserver.control.policy_source import PolicySourceConfig
from teleserver.drivers.sim import SimDriver, SimDriverConfig
from teleserver.protocol.messages import Heartbeat, PolicyAction, RobotStateMsg, Sequencer, TwinSetpoint
from teleserver.robot.robot import HOME
from teleserver.server.app import TeleServer
from teleserver.server.config import ServerConfig
from teleserver.server.runner import ServerThread
from teleserver.transport.session import client_default, open_session, server_default

sys.path.insert(0, str(Path(__file__).parent))
from test_teleop_e2e import MovableSource, free_port, wait_for  # noqa: E402

pytestmark = pytest.mark.realtime  # retried once on failure (tests/conftest.py)

BLOCK = zenoh.CongestionControl.BLOCK  # put() drops on a full queue by default: these messages must arrive
K = 40  # actions per chunk at 50 Hz: a 0.78 s horizon
TARGET = HOME + np.eye(13)[0] * 0.1  # where the scripted policy sends joint 1 [rad]
ELSEWHERE = HOME - np.eye(13)[0] * 0.1  # what stale chunks would ask for


class ScriptedWorker:
    """A policy worker without a model: token, 10 Hz heartbeat, and (while streaming) one chunk holding TARGET per
    robot state, answering that state's timestamp, like policy serve."""

    def __init__(self, session, server: TeleServer, client_id: str = "raw-pol") -> None:
        self.session, self.keys, self.client_id = session, server.keys, client_id
        self.seq = Sequencer()
        self.states: list[int] = []  # state_t_ns seen
        self.streaming = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._token = session.liveliness().declare_token(self.keys.liveliness("policy", client_id))
        self._sub = session.declare_subscriber(self.keys.robot_state, self._on_state)
        self._hb = threading.Thread(target=self._heartbeat, daemon=True)
        self._hb.start()

    def chunk(self, q: np.ndarray, obs_t_ns: int, seq: int | None = None) -> bytes:
        return PolicyAction(actions=np.tile(q, (K, 1)), dt_s=0.02, obs_t_ns=obs_t_ns, client_id=self.client_id,
                            seq=self.seq.next() if seq is None else seq).encode()

    def _on_state(self, sample) -> None:
        st = RobotStateMsg.decode(sample.payload.to_bytes())
        with self._lock:
            self.states.append(st.state_t_ns)
        if self.streaming.is_set():
            self.session.put(self.keys.policy_action, self.chunk(TARGET, st.state_t_ns))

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


@contextmanager
def server_and_worker():
    port = free_port()
    cfg = ServerConfig(transport=server_default(port), publish_cameras=False,
                       arbiter=ArbiterConfig(silence_timeout_s=1.0),
                       policy=PolicySourceConfig(blend_s=0.3, first_chunk_timeout_s=0.5),
                       sim=SimDriverConfig(mode="realtime", cameras=()))
    server = TeleServer(cfg, SimDriver(cfg.sim))
    with ServerThread(server):
        session = open_session(client_default(port))
        setpoints: list[TwinSetpoint] = []
        sub = session.declare_subscriber(server.keys.setpoint,
                                         lambda s: setpoints.append(TwinSetpoint.decode(s.payload.to_bytes())))
        w = ScriptedWorker(session, server)
        tool = TeleClient(ClientConfig(client_id="tool", print_hz=0, transport=client_default(port)),
                          MovableSource(), session=session)
        try:
            yield server, session, w, tool, setpoints
        finally:
            w.close()
            sub.undeclare()
            session.close()


def q_since(setpoints: list[TwinSetpoint], t_ns: int) -> np.ndarray:
    return np.array([m.q for m in list(setpoints) if m.t_ns >= t_ns])


def test_stale_out_of_order_and_invalid_chunks():
    with server_and_worker() as (server, session, w, tool, setpoints):
        k = server.keys
        w.newest_state()
        time.sleep(0.5)  # the arbiter hears the worker's heartbeats
        # The policy gets control but sends nothing: hold after the first-chunk timeout, saying why.
        r = tool.request("set_source", "policy")
        assert r is not None and r.ok, r
        wait_for(lambda: server.arbiter.state[0] == "hold", timeout_s=3, what="hold: no chunk")
        assert "no action chunk" in server.status().message
        # Chunks flow; release_hold resumes the policy and the set-point goes to its target.
        w.streaming.set()
        wait_for(lambda: server.policy_sources.get("raw-pol") is not None, what="chunks")
        r = tool.request("release_hold")
        assert r is not None and r.ok and r.source == "policy", r
        wait_for(lambda: setpoints and np.abs(setpoints[-1].q - TARGET).max() < 1e-9, timeout_s=5,
                 what="the set-point on the policy's target")

        # Reordered on the wire (an older sequence number, created earlier), duplicated, and answering an older
        # observation with a fresh sequence number: all ignored, the set-point never leaves the target.
        w.streaming.clear()  # (pause the stream: exact counts; the newest chunk covers 0.78 s)
        time.sleep(0.05)
        stale_before = server.counters.get("dropped.policy_action.stale")
        t_stale = time.time_ns()
        obs = w.newest_state()
        older = w.chunk(ELSEWHERE, obs + 1)
        newer = w.chunk(TARGET, obs + 2)
        for payload in (newer, older, newer, w.chunk(ELSEWHERE, w.states[-10])):
            session.put(k.policy_action, payload, congestion_control=BLOCK)
        wait_for(lambda: server.counters.get("dropped.policy_action.stale") - stale_before >= 3, timeout_s=2,
                 what="3 stale chunks counted")
        w.streaming.set()
        time.sleep(0.3)
        assert server.counters.get("dropped.policy_action.stale") - stale_before == 3
        during = q_since(setpoints, t_stale)
        assert len(during) > 20 and np.abs(during - TARGET).max() < 1e-9
        assert server.arbiter.state[0] == "policy"

        # A chunk that fails validation (a joint beyond its limit) from the policy in control: hold, with why.
        bad = TARGET.copy()
        bad[0] = 7.0
        session.put(k.policy_action, w.chunk(bad, w.newest_state() + 10), congestion_control=BLOCK)
        wait_for(lambda: server.arbiter.state[0] == "hold", timeout_s=3, what="hold: invalid chunk")
        st = server.status()
        assert "invalid action chunk" in st.message and "outside its limits" in st.message, st.message
        assert st.counters["rejected.policy_action.invalid"] == 1
        held = setpoints[-1].q.copy()
        time.sleep(0.3)
        assert np.abs(q_since(setpoints, time.time_ns() - int(0.2e9)) - held).max() == 0.0
        assert server.arbiter.state[0] == "hold"  # never resumes by itself

        # release_hold resumes the policy: from the held set-point (no jump), back onto its target.
        t_resume = time.time_ns()
        r = tool.request("release_hold")
        assert r is not None and r.ok and r.source == "policy", r
        wait_for(lambda: server.arbiter.state[0] == "policy", what="policy again")
        time.sleep(0.5)
        after = q_since(setpoints, t_resume)
        assert np.abs(np.diff(after, axis=0)).max() <= server.safety.config.max_step().max() + 1e-9
        assert np.abs(after[-1] - TARGET).max() < 1e-9

        # An undecodable chunk (NaN) while the policy is in control: counted, and hold.
        wire = msgpack.unpackb(w.chunk(TARGET, w.newest_state() + 20))
        wire["actions"][3][0] = float("nan")
        session.put(k.policy_action, msgpack.packb(wire), congestion_control=BLOCK)
        wait_for(lambda: server.arbiter.state[0] == "hold", timeout_s=3, what="hold: NaN chunk")
        st = server.status()
        assert "undecodable action chunk" in st.message and st.counters["rejected.policy_action.NonFiniteValue"] == 1

        # The worker lags (alive, heartbeats flowing, no chunks): hold once the newest chunk's horizon is over.
        assert tool.request("release_hold").ok
        wait_for(lambda: server.arbiter.state[0] == "policy", what="policy again")
        time.sleep(0.3)
        w.streaming.clear()
        t_stop = time.monotonic()
        wait_for(lambda: server.arbiter.state[0] == "hold", timeout_s=5, what="hold: horizon exceeded")
        assert time.monotonic() - t_stop < 0.78 + 0.1 + 1.0  # horizon + slack + a gross margin for VM stalls
        assert "horizon exceeded" in server.status().message
        assert server.status().counters["policy.horizon_exceeded"] >= 1


def test_temporal_ensembling_on_the_server_reaches_the_target():
    """With ensembling on, a steady policy still lands exactly on its target (weights sum to one)."""
    port = free_port()
    cfg = ServerConfig(transport=server_default(port), publish_cameras=False,
                       policy=PolicySourceConfig(blend_s=0.2, ensemble_m=0.01),
                       arbiter=ArbiterConfig(silence_timeout_s=1.0), sim=SimDriverConfig(mode="realtime", cameras=()))
    server = TeleServer(cfg, SimDriver(cfg.sim))
    with ServerThread(server):
        session = open_session(client_default(port))
        w = ScriptedWorker(session, server)
        try:
            w.streaming.set()
            wait_for(lambda: server.policy_sources.get("raw-pol") is not None, what="chunks")
            assert server.arbiter.request("tool", "set_source", "policy", time.time_ns()).ok
            wait_for(lambda: np.abs(server.command - TARGET).max() < 1e-9, timeout_s=5, what="on the target")
        finally:
            w.close()
            session.close()


def _control_cli(port: int, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "teleserver", "control", *args, "--port", str(port)],
                          capture_output=True, text=True, timeout=60)


def test_teleserver_control_hands_the_operators_control_to_the_policy_and_back():
    """From a terminal beside the operator's running teleclient: `control policy` -> the policy drives (the client
    keeps running and stays the holder), `control operator` -> the operator drives again; `control status` shows
    it; with nobody answering, one clear line and exit 2."""
    with server_and_worker() as (server, session, w, tool, setpoints):
        port = int(server.config.transport.listen[0].rsplit(":", 1)[1])
        w.streaming.set()
        src = MovableSource()
        op = TeleClient(ClientConfig(client_id="op-1", print_hz=0, idle_release_s=0.5, transport=client_default(port)),
                        src)
        stop = threading.Event()
        th = threading.Thread(target=op.run, args=(stop,), daemon=True)
        th.start()
        try:
            wait_for(lambda: server.arbiter.state[:2] == ("operator", "op-1"), timeout_s=10, what="op-1 engaged")
            r = _control_cli(port, "policy", "--client-id", "op-1")
            assert r.returncode == 0 and "control policy: ok" in r.stdout, r.stdout + r.stderr
            wait_for(lambda: setpoints and np.abs(setpoints[-1].q - TARGET).max() < 1e-9, timeout_s=5,
                     what="the policy driving")
            assert server.arbiter.state[:2] == ("policy", "op-1") and op.engaged_control
            src.silent = True  # the operator puts the headset down: the policy goes on
            time.sleep(1.5)
            assert server.arbiter.state[:2] == ("policy", "op-1") and op.engaged_control
            src.silent = False
            r = _control_cli(port, "status")
            assert r.returncode == 0 and r.stdout.startswith("source policy, holder op-1"), r.stdout + r.stderr
            r = _control_cli(port, "policy", "--client-id", "someone-else")  # not the holder: refused
            assert r.returncode == 1 and "refused" in r.stdout, r.stdout
            r = _control_cli(port, "operator", "--client-id", "op-1")
            assert r.returncode == 0 and "control operator: ok" in r.stdout, r.stdout + r.stderr
            t_back = time.time_ns()
            time.sleep(0.5)
            assert server.arbiter.state[:2] == ("operator", "op-1")
            assert np.abs(q_since(setpoints, t_back) - TARGET).max() > 1e-3  # no longer the policy's target
        finally:
            stop.set()
            th.join(10)
    r = _control_cli(free_port(), "hold", "--timeout", "1")
    assert r.returncode == 2 and "no server answered" in r.stderr and "Traceback" not in r.stderr, r.stderr
