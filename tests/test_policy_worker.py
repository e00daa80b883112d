"""The policy worker end to end: a tiny trained checkpoint served by `policy serve` (a real process) drives the
realtime-simulated robot through the server over Zenoh on loopback; the operator takes back control without a
jump; a killed worker leads to hold. The set-points are compared with the chunks the worker published.

No fixed sleeps, no wall-clock bounds: the tests wait for set-points (counted in ticks), and every bound on the
set-points holds however the machine schedules the server: time bounds use the set-points' own stamps (each no
earlier than its tick's start), step bounds count ticks."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.realtime

torch = pytest.importorskip("torch")

from clients.client import ClientConfig, TeleClient  # noqa: E402
from policy.act.config import ModelConfig, PolicyConfig, TrainConfig  # noqa: E402
from policy.act.train import train  # noqa: E402
from policy.dataset import DatasetConfig, EpisodeData, load_episodes  # noqa: E402
from teleserver.control.arbitration import ArbiterConfig  # noqa: E402
from teleserver.control.blend import smoothstep  # noqa: E402
from teleserver.control.policy_source import PolicySourceConfig, sample_chunk  # noqa: E402
from teleserver.drivers.sim import SimDriver, SimDriverConfig  # noqa: E402
from teleproto.messages import PolicyAction, TwinSetpoint  # noqa: E402
from teleserver.recording import topics  # noqa: E402
from teleserver.recording.reader import read_recording  # noqa: E402
from teleserver.recording.recorder import RecorderConfig  # noqa: E402
from teleserver.robot.robot import HOME, joint_limits  # noqa: E402
from teleserver.server.app import TeleServer  # noqa: E402
from teleserver.server.config import ServerConfig  # noqa: E402
from teleserver.server.runner import ServerThread  # noqa: E402
from teleserver.sim.scene import SceneConfig  # noqa: E402
from teleproto.session import client_default, open_session, server_default  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from test_teleop_e2e import SPAWN_WAIT_S, MovableSource, Recorder, client, free_port, wait_for  # noqa: E402

RATE_HZ = 50.0  # the policy's rate
CHUNK = 30  # 0.6 s of actions: the horizon the server allows a chunk
BLEND_S = 0.5
IMAGE = (48, 64)
MOVED = np.array([0.35, 0.0, 0.0, -0.25, 0.0, 0.0, 0.0, 0.0, 0.0, 0.8, 0.8, 0.0, 0.0])  # where the demo goes [rad]


def demo_episode(n: int = 100) -> EpisodeData:
    """From HOME toward HOME + MOVED (joint 1, joint 4, index, middle), actions leading the state by 0.1 s: a policy
    trained on it moves the robot away from HOME."""
    t = np.arange(n) / RATE_HZ
    u = smoothstep_array(np.arange(n) / (n - 1))
    q = HOME + u[:, None] * MOVED
    actions = q[np.minimum(np.arange(n) + 5, n - 1)]
    img = np.full((n, *IMAGE, 3), 128, dtype=np.uint8)
    return EpisodeData("demo", Path("demo"), "success", "pick_place", "test", t, q, np.zeros((n, 5)), actions,
                       {"front": img})


def smoothstep_array(u: np.ndarray) -> np.ndarray:
    return np.array([smoothstep(x) for x in u])


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("policy")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the machine is shared: one core for a model this small
    model = ModelConfig(image_size=IMAGE, hidden=32, ff=64, heads=2, enc_layers=1, dec_layers=1, latent=4,
                        chunk=CHUNK, dropout=0.0, pretrained=False)
    cfg = PolicyConfig(model, TrainConfig(lr=2e-3, lr_backbone=2e-3, batch_size=8, epochs=15, kl_weight=1e-2,
                                          val_fraction=0.0, checkpoint_every=1000, device="cpu"), rate_hz=RATE_HZ)
    try:
        train(None, out, cfg, progress=False, episodes=[demo_episode()] * 8)
    finally:
        torch.set_num_threads(threads)
    return out / "last.pt"


@contextmanager
def policy_server(tmp_path: Path, silence_timeout_s: float = 1.0, **policy_kw):
    """The server on the realtime simulator with a small front camera (the tiny policy needs no more), recording
    into tmp_path; silence timeout 1 s as in test_teleop_e2e (the shared VM stalls processes at times). The chunk
    queue (not the default ensembling), so that each set-point can be traced to one published chunk; the ensembling
    weights are tested in test_policy_source.py, and test_scene_live.py drives the task with the default."""
    policy_kw.setdefault("ensemble_m", None)
    port = free_port()
    sim = SimDriverConfig(mode="realtime", cameras=("front",), scene=SceneConfig(camera_height=96, camera_width=128))
    cfg = ServerConfig(transport=server_default(port), arbiter=ArbiterConfig(silence_timeout_s=silence_timeout_s),
                       policy=PolicySourceConfig(blend_s=BLEND_S, **policy_kw), sim=sim,
                       recorder=RecorderConfig(directory=tmp_path))
    server = TeleServer(cfg, SimDriver(cfg.sim))
    with ServerThread(server):
        session = open_session(client_default(port))
        wire = Wire(session, server)
        try:
            yield server, session, wire, port
        finally:
            wire.close()
            session.close()


class Wire(Recorder):
    """What the test sees on the wire: set-points, states and status (test_teleop_e2e.Recorder: tick counting),
    and the worker's chunks."""

    def __init__(self, session, server: TeleServer) -> None:
        super().__init__(session, server.keys)
        self.chunks: list[PolicyAction] = []
        self._subs.append(session.declare_subscriber(
            server.keys.policy_action_any, lambda s: self._add(self.chunks, PolicyAction.decode(s.payload.to_bytes()))))

    def all(self) -> list[TwinSetpoint]:
        with self._lock:
            return [m for _, m in self.setpoints]

    def chunk_list(self) -> list[PolicyAction]:
        with self._lock:
            return list(self.chunks)

    def last(self) -> TwinSetpoint:
        return self.last_setpoint()


@contextmanager
def worker(checkpoint: Path, port: int, client_id: str = "policy-t"):
    proc = subprocess.Popen([sys.executable, "-m", "policy.cli", "serve", "--checkpoint", str(checkpoint), "--port",
                             str(port), "--client-id", client_id, "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)


def wait_for_chunks(server: TeleServer, proc: subprocess.Popen, n: int = 5) -> None:
    """Until the server has accepted n chunks (its status counters; one worker per test)."""
    def ready():
        if proc.poll() is not None:
            raise AssertionError(f"the worker exited ({proc.returncode}): {proc.stdout.read()}")
        return server.status().counters.get("received.policy_action", 0) >= n
    wait_for(ready, timeout_s=2 * SPAWN_WAIT_S, what="chunks from the worker (it imports torch: slow on a loaded "
                                                       "machine)")


def tick_steps(sps: list[TwinSetpoint]) -> np.ndarray:
    """(n, 13) |q change| [rad] between consecutive ticks (set-points lost on the wire are skipped, not diffed)."""
    return np.array([np.abs(b.q - a.q) for a, b in zip(sps, sps[1:]) if b.tick == a.tick + 1])


def follows_a_chunk(prev: TwinSetpoint, sp: TwinSetpoint, chunks: list[PolicyAction], max_step: np.ndarray,
                    tol: float) -> bool:
    """The set-point is, within tol [rad], one of the chunks covering its time (the server's newest one when it
    ticked: which one that was depends on when the chunks arrived, so any chunk answering an observation before
    the tick and reaching past it) interpolated at its time, through the safety filter (joint limits, then at most
    max_step from the previous tick's set-point)."""
    lim = joint_limits()
    for c in chunks:
        if not c.obs_t_ns <= sp.t_ns <= c.obs_t_ns + (len(c.actions) - 1) * c.dt_s * 1e9:
            continue
        want = np.clip(sample_chunk(c.actions, c.dt_s, c.obs_t_ns, sp.t_ns), lim.lower, lim.upper)
        if np.abs(np.clip(want, prev.q - max_step, prev.q + max_step) - sp.q).max() < tol:
            return True
    return False


def test_policy_drives_the_robot_and_the_operator_takes_back_control_without_a_jump(checkpoint, tmp_path):
    limits = joint_limits()
    with policy_server(tmp_path) as (server, session, wire, port), \
            client(port, MovableSource(), client_id="op-1") as op, worker(checkpoint, port) as proc:
        wait_for(lambda: server.arbiter.state[:2] == ("operator", "op-1"), what="op-1 engaged")
        wait_for_chunks(server, proc)
        assert server.recorder.start("pick_place", "tester").ok
        wire.wait_ticks(30, source="operator")  # operator set-points in the recording before the handover
        max_step = server.safety.config.max_step()  # (13,) [rad] per tick
        # Operator -> policy.
        r = op.request("set_source", "policy")
        assert r is not None and r.ok and r.source == "policy", r

        def policy_run():
            sps = wire.all()
            first = next((i for i, m in enumerate(sps) if m.source == "policy"), None)
            if first is None:
                return None
            t_blended = sps[first].t_ns + int((BLEND_S + 0.05) * 1e9)  # the blend starts at or after that tick
            driven = [m for m in sps[first:] if m.source == "policy" and m.t_ns > t_blended]
            return len(driven) > 100 and (sps, first, driven)

        after, first, driven = wait_for(policy_run, what="100 policy set-points after the blend")
        assert first >= 1 and after[first - 1].source == "operator"
        q0 = after[first - 1].q  # the last operator set-point received
        # No jump: the first policy tick starts the blend at the current set-point (if the set-point just before it
        # was lost on the wire, the operator still moved that tick: within its step bound).
        gap0 = after[first].tick - after[first - 1].tick
        assert gap0 >= 1
        assert np.abs(after[first].q - q0).max() <= (gap0 - 1) * max_step.max() + 1e-9
        assert (tick_steps(after[first - 1:]) <= max_step + 1e-9).all()
        # After the blend the set-points are the policy's chunks, interpolated in time, through the safety filter.
        pairs = [(a, b) for a, b in zip(driven, driven[1:]) if b.tick == a.tick + 1]
        chunks = wire.chunk_list()
        matched = np.mean([follows_a_chunk(a, b, chunks, max_step, 2e-3) for a, b in pairs])
        assert matched > 0.9, matched
        moved = np.abs(driven[-1].q - q0).max()
        assert moved > 0.03, f"the policy barely moved the set-point ({moved:.3f} rad)"
        assert (driven[-1].q >= limits.lower - 1e-9).all() and (driven[-1].q <= limits.upper + 1e-9).all()
        # The measured robot follows the set-point (the arm, within a gross tracking bound, once it has caught up).
        wait_for(lambda: np.abs(server.driver.read_state().q[:7] - wire.last().q[:7]).max() < 0.05,
                 what="the measured arm near the set-point")
        lat = server.status().latencies_ms
        assert lat.get("policy_obs_to_setpoint_p50", 0) > 0

        # Policy -> operator: the holder engages again, at any moment.
        t_take = wire.last_tick()
        r = op.request("engage")
        assert r is not None and r.ok and r.source == "operator" and r.holder == "op-1", r

        def handed_back():
            sps = wire.all()
            k = next((i for i in range(len(sps) - 1, 0, -1) if sps[i].source == "operator"
                      and sps[i - 1].source == "policy" and sps[i].tick > t_take), None)
            if k is None:
                return None
            op_sps = sps[k:]
            done = op_sps[-1].t_ns > op_sps[0].t_ns + int((BLEND_S + 0.1) * 1e9)  # the blend is over
            a, b = op_sps[-2:] if len(op_sps) >= 2 else (None, None)
            settled = a is not None and b.tick == a.tick + 1 and np.abs(b.q[7:] - a.q[7:]).max() < 1e-12
            return done and settled and (sps, k)  # the hand has reached the glove's flexion

        around, k = wait_for(handed_back, what="the handover to the operator, its blend over and the hand settled")
        last_policy, op_sps = around[k - 1], around[k:]
        q_hand_over = last_policy.q
        gap = op_sps[0].tick - last_policy.tick  # > 1 when a set-point was dropped on the wire (DROP, under load)
        assert gap >= 1
        # The first operator tick starts exactly where the policy left it (if the last policy tick's message was
        # lost, the policy still moved that tick: within its step bound).
        tol = (gap - 1) * max_step.max() + 1e-9
        assert np.abs(op_sps[0].q - q_hand_over).max() < tol
        assert all(m.source == "operator" for m in op_sps)
        assert (tick_steps(around[k - 1:]) <= max_step + 1e-9).all()
        # Within the blend the set-point moves at most w(t) of the way to the operator's: |q - q_handover| <=
        # w(t) min(d, (j + 1) max_step) at the j-th operator tick (the twin's hand slews toward the glove's flexion
        # at most one safe step per tick). t is bounded from above by the set-points' own stamps: the blend starts
        # at a tick after the last policy set-point was stamped, and a set-point is stamped no earlier than its
        # tick started. So the bound holds however late or bunched the ticks ran.
        d = np.abs(op_sps[-1].q - q_hand_over)
        for m in op_sps:
            if (m.t_ns - op_sps[0].t_ns) / 1e9 > 0.25:
                break
            t_up = (m.t_ns - last_policy.t_ns) / 1e9
            j = m.tick - op_sps[0].tick
            bound = smoothstep(t_up / BLEND_S) * np.minimum(d, (j + 1) * max_step) + 1e-3 + tol
            assert (np.abs(m.q - q_hand_over) <= bound).all(), (t_up, j, np.abs(m.q - q_hand_over), bound)
        assert d[7:].max() > 0.05, "the hand should move from the policy's pose to the glove's"
        stop = server.recorder.stop("success")
        assert stop.ok

    # The recording marks the interventions (who had control, when it changed) and holds the policy's chunks.
    rec = read_recording(stop.path)
    changes = [m.data for m in rec.topic(topics.CONTROL.name)]
    sources = [c["source"] for c in changes]
    assert "policy" in sources and sources[-1] == "operator", changes
    assert "taking over from policy policy-t" in changes[-1]["reason"]
    assert len(rec.topic(topics.POLICY_ACTION.name)) > 20
    assert {m.data["source"] for m in rec.topic(topics.SETPOINT.name)} >= {"operator", "policy"}
    # DAgger: the file as `policy train --corrections` reads it (labels=(): kept only as a corrected rollout): the
    # steps the operator's hand moved are expert; the policy's are not, nor the handover blend after the take-over.
    (ep,) = load_episodes([stop.path], DatasetConfig(cameras=(), labels=(), corrections=True))
    assert ep.drivers is not None and (ep.drivers == "handover").any()
    assert (ep.sources == "policy").any() and not ep.expert[ep.sources == "policy"].any()
    np.testing.assert_array_equal(ep.expert, ep.drivers == "operator")
    assert ep.expert[-1] and not ep.expert[ep.drivers == "handover"].any()
    assert ep.expert.sum() < (ep.sources == "operator").sum()  # the blend's steps are the operator's source


def test_a_killed_worker_leads_to_hold_within_the_timeout(checkpoint, tmp_path):
    with policy_server(tmp_path, silence_timeout_s=0.25) as (server, session, wire, port), \
            worker(checkpoint, port, client_id="policy-k") as proc:
        wait_for_chunks(server, proc)
        # Nobody holds control: a tool (here the test, as the viewer would) hands it to the policy.
        tool = TeleClient(ClientConfig(client_id="tool", print_hz=0, transport=client_default(port)), MovableSource(),
                          session=session)
        r = tool.request("set_source", "policy")
        assert r is not None and r.ok and r.source == "policy", r
        wire.wait_ticks(30, source="policy")
        assert server.arbiter.state[0] == "policy"
        # Killed: its token vanishes (and its chunks and heartbeats stop). How soon the server holds is the arbiter's
        # and the policy source's rule (unit-tested on injected times); here: it holds, saying why, and stays.
        os.kill(proc.pid, signal.SIGKILL)
        wait_for(lambda: server.arbiter.state[0] == "hold", what="hold after the kill")
        reason = server.status().message
        assert "policy-k" in reason and any(w in reason for w in ("vanished", "silent", "horizon")), reason
        first = wire.wait_source("hold")
        held = wire.wait_ticks(60, after=first.tick)
        assert all(m.source == "hold" for m in held)
        np.testing.assert_array_equal(np.array([m.q for m in held]), np.broadcast_to(first.q, (len(held), 13)))
        # It never resumes by itself, and cannot be resumed: the worker is gone.
        r = tool.request("release_hold")
        assert r is not None and not r.ok


def test_serve_without_a_checkpoint_says_so(tmp_path):
    out = subprocess.run([sys.executable, "-m", "policy.cli", "serve", "--checkpoint", str(tmp_path / "none.pt")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "no checkpoint" in out.stderr, out


def test_worker_config_validation():
    from policy.worker import WorkerConfig

    with pytest.raises(ValueError, match="client_id"):
        WorkerConfig(Path("x.pt"), client_id="bad/id")
    with pytest.raises(ValueError, match="max_rate_hz"):
        WorkerConfig(Path("x.pt"), max_rate_hz=0)
    assert dataclasses.replace(WorkerConfig(Path("x.pt")), threads=2).threads == 2
