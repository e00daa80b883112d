"""The simulated scene through the live server: `scene reset` (held, robot at HOME, the block drawn from the seed,
the twin reset without a jump), the live task score, and `policy live-eval` with `policy serve --scripted` (the
scripted demonstrator as a policy worker over Zenoh): the whole deployed path (chunks at 30 Hz, 120 Hz
interpolation, ensembling, blend, safety filter, realtime physics) picks and places the block, and the server's
score says so.

No fixed sleeps and no wall-clock upper bounds: the tests wait for set-points (counted in ticks), states and
replies. The realtime simulation never runs ahead of the wall clock (it can only fall behind, or skip time after
a stall): the checks that mix simulated steps (task events) with wall-clock samples (forces) only use that."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from policy.evaluate import EvalConfig, evaluate
from policy.live_eval import LiveEvalConfig, LiveEvalError, live_evaluate, write_report
from policy.worker import PolicyWorker, WorkerConfig
from teleserver.drivers.sim import SimDriver, SimDriverConfig
from teleproto.messages import Heartbeat, SceneReply
from teleserver.robot.robot import HOME
from teleserver.sim.client import request_scene
from teleserver.sim.scene import BlockSpec, SceneConfig
from teleproto.session import client_default

sys.path.insert(0, str(Path(__file__).parent))
from test_teleop_e2e import WAIT_S, MovableSource, client, teleop, wait_following, wait_for  # noqa: E402

pytestmark = pytest.mark.realtime

# How long past the worker's newest chunk the server keeps its last action before it holds (the deployment: 0.1 s).
# These tests are about the deployed path, not about a worker that hangs (tests/test_policy_source.py): this shared
# VM stalls whole processes at times, once for ~1.1 s (a nice-19 training and two CPU burners beside the suite),
# which held the arm mid-episode with the scripted worker's 1 s chunks.
STALL_TOLERANT_SLACK_S = 1.0


@contextmanager
def scripted_worker(port: int, client_id: str = "demo-pol"):
    """`policy serve --scripted`'s worker, in a thread of the test."""
    worker = PolicyWorker(WorkerConfig(None, scripted=True, client_id=client_id, transport=client_default(port)))
    stop = threading.Event()
    t = threading.Thread(target=worker.run, args=(stop,), daemon=True)
    t.start()
    try:
        assert worker.ready.wait(WAIT_S), "the worker did not start"
        yield worker
    finally:
        stop.set()
        t.join(10)


def test_scene_reset_holds_puts_robot_and_block_back_and_the_twin_does_not_jump():
    seed = 1003
    block = BlockSpec.sample(seed, SceneConfig().block)
    with teleop() as (server, session, rec, port):
        src = MovableSource()
        with client(port, src):
            wait_for(lambda: server.arbiter.state[1] == "operator-1", what="operator-1 engaged")
            wait_following(server)
            src.position = src.position + np.array([0.0, 0.06, -0.05])  # the operator moves the arm away
            wait_for(lambda: np.abs(rec.last_setpoint().q - HOME).max() > 0.05, what="the arm to move")
            wait_for(lambda: rec.states and np.abs(rec.states[-1].q - HOME).max() > 0.05, what="the robot away")
            t_reset = rec.last_tick()
            reply = request_scene(session, server.keys, "operator-1", "reset", seed, timeout_s=2 * WAIT_S)
            assert reply is not None and reply.ok, reply
            assert reply.seed == seed and reply.elapsed_s < 0.5 and not reply.success and reply.events == {}
            np.testing.assert_allclose(reply.block, [block.x, block.y, block.yaw, block.half_size])
            st = server.arbiter.state
            assert st[0] == "hold" and "operator-1" in st[2]
            # The new scene: the robot at HOME, the block where the seed puts it, the set-point at HOME at once.
            state = wait_for(lambda: rec.states and np.abs(rec.states[-1].q - HOME).max() < 1e-3
                             and rec.states[-1], what="a state at HOME")
            np.testing.assert_allclose(state.objects["block"][:2], [block.x, block.y], atol=1e-3)
            t_done = rec.last_tick()
            rec.wait_ticks(36, after=t_done)
            after = [m.q for m in rec.after_tick(t_reset)]
            moved = [i for i, q in enumerate(after) if np.abs(q - HOME).max() < 1e-9]
            assert moved, "the set-point never went to HOME"
            settled = np.array(after[moved[0]:])
            assert np.abs(settled - HOME).max() < 1e-9  # held there, nothing of the old scene comes back
            # The operator takes control again: from the new set-point, no jump.
            t_engage = rec.last_tick()
            reply = server.arbiter.request("operator-1", "release_hold", None, time.time_ns())
            assert reply.ok, reply
            sps = rec.wait_ticks(60, after=t_engage, source="operator")
            steps = max(np.abs(b.q - a.q).max() for a, b in zip(sps, sps[1:]) if b.tick == a.tick + 1)
            assert steps < 0.05, f"a jump of {steps:.3f} rad after the reset"
        status = wait_for(lambda: (st := request_scene(session, server.keys, "viewer-1", "status")) is not None
                          and st.elapsed_s > 0.8 and st, what="the episode clock past 0.8 s")
        assert status.ok and status.seed == seed
        assert server.counters.snapshot()["scene.resets"] == 1


def test_scene_requests_refused_clearly(tmp_path):
    class NoScene(SimDriver):  # a driver without a scene (the real robot's)
        def scene(self):  # the driver contract's answer for a backend with no scene
            return None
        name = "xarm7+inspire"

    from teleserver.recording.recorder import RecorderConfig

    with teleop(recorder=RecorderConfig(directory=tmp_path)) as (server, session, rec, port):
        from teleproto.messages import SceneRequest
        from teleproto.query import first_reply

        bad = first_reply(session, server.keys.scene_reset("x"), Heartbeat(client_id="x", role="other"), SceneReply,
                          WAIT_S)
        assert bad is not None and not bad.ok and "invalid request" in bad.reason
        assert server.counters.snapshot()["rejected.scene.WrongType"] == 1
        # A reset on the status key (the one every role may query) is refused: resets are for operators.
        wrong = first_reply(session, server.keys.scene_status("pol"), SceneRequest(client_id="pol", action="reset"),
                            SceneReply, WAIT_S)
        assert wrong is not None and not wrong.ok and "resets go to" in wrong.reason
        # Nobody resets the scene under the operator holding control, or in the middle of a recording.
        with client(port, MovableSource()):
            wait_for(lambda: server.arbiter.state[1] == "operator-1", what="operator-1 engaged")
            other = request_scene(session, server.keys, "operator-2", "reset", 5)
            assert not other.ok and "operator-1 holds control" in other.reason
            assert server.recorder.start("pick_place", "alice", "", "", {}).ok
            rec_busy = request_scene(session, server.keys, "operator-1", "reset", 5)
            assert not rec_busy.ok and "being recorded" in rec_busy.reason
            server.recorder.stop("unknown", None)
        assert server.counters.snapshot().get("scene.resets", 0) == 0
    from teleserver.server.app import TeleServer
    from teleserver.server.config import ServerConfig
    from teleserver.server.runner import ServerThread
    from teleproto.session import client_default, open_session, server_default
    from test_teleop_e2e import free_port

    p = free_port()
    cfg = ServerConfig(transport=server_default(p), publish_cameras=False,
                       sim=SimDriverConfig(mode="realtime", cameras=()))
    with ServerThread(TeleServer(cfg, NoScene(cfg.sim))) as _, open_session(client_default(p)) as s:
        reply = request_scene(s, server.keys, "operator-1", "reset", 3)
        assert reply is not None and not reply.ok and "no scene" in reply.reason
    with open_session(client_default(free_port())) as s:  # nobody there
        with pytest.raises(LiveEvalError, match="no server answered"):
            live_evaluate(s, LiveEvalConfig(seeds=(1,), timeout_s=0.5), log=lambda _: None)


def test_live_eval_of_the_scripted_demonstrator_through_the_server(tmp_path):
    """The deployed path picks and places the block and the server scores it, recording the episode labelled with
    the score (rollouts as data); then the CLI's report files."""
    from policy.dataset import DatasetConfig, load_episodes
    from teleserver.recording.recorder import RecorderConfig

    from teleserver.control.policy_source import PolicySourceConfig

    with teleop(recorder=RecorderConfig(directory=tmp_path / "rollouts"),
                policy=PolicySourceConfig(horizon_slack_s=STALL_TOLERANT_SLACK_S)) as (server, session, rec, port):
        lines: list[str] = []
        with scripted_worker(port) as worker:
            # The policy is driving an episode when live-eval resets the scene for the next one: nothing of the
            # old episode (chunks planned for it) may reach the new one.
            assert request_scene(session, server.keys, "operator-1", "reset", 999).ok
            from teleserver.control.client import request_control

            assert request_control(session, server.keys, "operator-1", "set_source", "policy").ok
            wait_for(lambda: np.abs(rec.last_setpoint().q - HOME).max() > 0.02, what="the scripted worker driving")
            assert server.arbiter.state[0] == "policy"
            t0 = time.monotonic()
            result = live_evaluate(session, LiveEvalConfig(seeds=(1000,), settle_s=0.3, timeout_s=WAIT_S,
                                                           record=True), log=lines.append)
            wall_s = time.monotonic() - t0
            vanished = server.counters.snapshot().get("liveliness.vanished", 0)
        # (the worker is gone: its token has vanished at the server, so nobody can hand control to a policy now)
        wait_for(lambda: server.counters.snapshot().get("liveliness.vanished", 0) > vanished, what="the worker gone")
        assert server.counters.snapshot()["scene.resets"] == 2 and worker.planner.episodes >= 2
        (ep,) = result.episodes
        assert ep.success, f"{ep.result}; events {ep.events}"
        assert {"grasp", "lift", "release"} <= set(ep.events) and "drop" not in ep.events
        assert ep.events["grasp"] < ep.events["lift"] < ep.events["release"] <= 400
        assert "demo-pol" in ep.control, ep.control  # the handover named the worker that drove
        # The rollout as a training episode: one file, labelled with the server's score, the policy as operator.
        (recorded,) = load_episodes(tmp_path / "rollouts", DatasetConfig(cameras=(), labels=None))
        assert str(recorded.path) == ep.recording and recorded.label == "success" and recorded.task == "pick_place"
        assert len(recorded.q) > 100
        assert server.arbiter.state[0] == "hold"  # left held
        assert worker.counters.snapshot()["published"] > 0
        assert lines and "SUCCESS" in lines[0]
        # The fingertip forces of the episode, at 50 Hz of wall time from the reset: contact from the grasp to the
        # release. The episode lasts at least the settle time + 8 s and at most the whole live_evaluate call.
        f = np.array(ep.forces_n)
        assert f.shape[1] == 5 and 8.0 * 50 <= len(f) <= wall_s * 50 + 1
        total = f.sum(1)
        # Sample i (wall time i / 50 s) shows the simulation at or before i / 50 s of simulated time (it never runs
        # ahead): everything before the grasp's step (30 steps' slack) is before the grasp.
        assert total[:ep.events["grasp"] - 30].max() < 0.05  # nothing touched before the grasp
        # While carried: the simulation is at most `lag` behind (what it lags at the end, + one catch-up of 0.25 s),
        # so samples from lift + lag to release show the carried block; a machine that kept up makes that all of it.
        lag_s = max(0.0, len(f) / 50 - ep.elapsed_s) + 0.25 + 0.1
        carried = total[ep.events["lift"] + int(50 * lag_s):ep.events["release"] - 30]
        assert total[ep.events["lift"]:].max() > 0.5  # held at some point after the lift, whatever the lag
        if len(carried) >= 10:
            assert np.median(carried) > 0.5  # held while carried
        md = write_report(result, tmp_path / "live", ["policy", "live-eval", "-n", "1"])
        assert "1/1 episodes succeeded" in md.read_text()
        # The live run as a group of `policy eval`: the same grasp-phase statistics as lockstep rollouts.
        report = evaluate([], None, tmp_path / "eval", EvalConfig(episodes=1, scripted=False,
                                                                  live=(tmp_path / "live" / "results.json",)))
        (g,) = report["data"]["groups"]
        assert g["name"] == "live" and g["successes"] == 1 and g["episodes"] == 1
        (means,) = g["episode_mean_force_n"]
        assert 0.05 < sum(means) < 20 and all(m >= 0 for m in means)
        # The command line: without a policy worker the handover is refused, one line, exit 2.
        out = subprocess.run([sys.executable, "-m", "policy.cli", "live-eval", "-n", "1", "--port", str(port),
                              "--out", str(tmp_path / "cli")], capture_output=True, text=True, timeout=60)
        assert out.returncode == 2, out
        assert "did not hand control to the policy" in out.stderr and len(out.stderr.strip().splitlines()) == 1
