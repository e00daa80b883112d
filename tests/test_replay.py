"""Replay: server streams re-published at their timing; a recorded operator drives a fresh server again.

No fixed sleeps, no upper bounds on wall time: "at their timing" is checked as "never early" (each message arrives
no sooner than its offset in the recording, divided by the speed), which holds however late the replay runs."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from teleproto.keys import Keys
from teleproto.messages import CameraFrameMsg, RobotStateMsg, TwinSetpoint
from teleserver.recording.recorder import RecorderConfig
from clients.sources.replay import ReplaySource
from teleserver.recording.replay import ReplayConfig, replay
from teleproto.session import client_default, open_session, server_default

from test_dataset import record_known
from test_teleop_e2e import (R_XR_TO_ROBOT, SPAWN_WAIT_S, MovableSource, P0, client, free_port, teleop,
                             wait_following, wait_for)

pytestmark = pytest.mark.realtime


def test_replay_republishes_at_the_original_timing(tmp_path):
    path = record_known(tmp_path, seconds=1.0)
    port = free_port()
    keys = Keys("replay")
    got: dict[str, list[tuple[float, object]]] = {"sp": [], "state": [], "cam": []}
    with open_session(server_default(port)) as pub_session, open_session(client_default(port)) as sub_session:
        subs = [
            sub_session.declare_subscriber(keys.setpoint, lambda s: got["sp"].append(
                (time.monotonic(), TwinSetpoint.decode(s.payload.to_bytes())))),
            sub_session.declare_subscriber(keys.robot_state, lambda s: got["state"].append(
                (time.monotonic(), RobotStateMsg.decode(s.payload.to_bytes())))),
            sub_session.declare_subscriber(keys.camera_any, lambda s: got["cam"].append(
                (time.monotonic(), CameraFrameMsg.decode(s.payload.to_bytes())))),
        ]
        # The replay's first messages would go nowhere before the subscriptions are known on its side.
        probes = [pub_session.declare_publisher(k) for k in (keys.setpoint, keys.robot_state, keys.camera("front"))]
        wait_for(lambda: all(p.matching_status.matching for p in probes), what="the subscriptions matched")
        for p in probes:
            p.undeclare()
        t0, t0_ns = time.monotonic(), time.time_ns()
        stats = replay(pub_session, keys, path, ReplayConfig(speed=2.0), threading.Event())
        wall = time.monotonic() - t0
        wait_for(lambda: (len(got["sp"]), len(got["state"]), len(got["cam"])) == (120, 30, 30),
                 what="every replayed message")
        for s in subs:
            s.undeclare()
    assert stats.rejected == 0 and stats.published == 120 + 30 + 30
    assert wall >= 119 / 120 / 2  # 1 s of recording at 2x: never faster (slower only on a slow machine)
    # At the original timing, never early: set-point k was recorded k / 120 s after the first message.
    for k, (t_rx, m) in enumerate(got["sp"]):
        assert t_rx - t0 >= k / 120 / 2 - 1e-3, (k, t_rx - t0)
    ticks = [m.tick for _, m in got["sp"]]
    assert ticks == list(range(120))  # order and content kept
    assert [m.q[0] for _, m in got["state"]] == pytest.approx([k / 30 for k in range(30)])
    assert got["cam"][0][1].width == 32 and got["cam"][0][1].jpeg[:2] == b"\xff\xd8"
    # Re-stamped: t_ns is the replay's clock (when it published), so receivers' latencies make sense.
    assert all(t0_ns <= m.t_ns <= time.time_ns() for _, m in got["sp"])


def test_a_recorded_operator_drives_the_robot_again(tmp_path):
    from teleserver.recording.client import request_record

    # 1. Record an operator moving the hand 6 cm forward and 4 cm up.
    delta_xr = np.array([0.0, 0.04, -0.06])
    with teleop(recorder=RecorderConfig(directory=tmp_path)) as (server, session, rec, port):
        with client(port, src := MovableSource()):
            wait_for(lambda: server.arbiter.state[1] == "operator-1", what="engage")
            wait_following(server)
            anchor = rec.wait_source("operator").flange_position.copy()
            assert request_record(session, server.keys, "t", "start").ok
            # The hand still for the first 2 s of the recording (ticks are paced: >= 2 s): the replayed client's
            # first hands that the server applies, whenever they come, are still ones.
            rec.wait_ticks(240)
            for u in np.linspace(0, 1, 60):  # (>= 1 s: the pace of the stimulus)
                src.position = P0 + (3 * u**2 - 2 * u**3) * delta_xr
                time.sleep(1 / 60)
            expected = anchor + R_XR_TO_ROBOT @ delta_xr
            wait_for(lambda: np.linalg.norm(rec.last_setpoint().flange_position - expected) < 1e-3,
                     what="the twin at the end of the move")
            rec.wait_ticks(60)  # and still there for a while (>= 0.5 s)
            done = request_record(session, server.keys, "t", "stop", label="success")
            final = rec.last_setpoint().flange_position.copy()
    assert ReplaySource(done.path).duration > 1.5
    # 2. A fresh server; the recorded operator replays through teleclient. Control is handed to it before it
    #    starts (--no-engage): its first hand, the recording's first, anchors the clutch, however long the client
    #    takes to start (a client engaging by itself would anchor wherever the replay was once its engage came back).
    with teleop() as (server, session, rec, port):
        assert server.arbiter.request("replayed", "engage", None, time.time_ns()).ok
        proc = subprocess.Popen([sys.executable, "-m", "clients.teleclient", "--source", "replay", "--file",
                                 done.path, "--port", str(port), "--quiet", "--client-id", "replayed", "--no-engage"],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            wait_for(lambda: np.linalg.norm(rec.last_setpoint().flange_position - final) < 2e-3,
                     timeout_s=SPAWN_WAIT_S, what="the replayed motion to end where the original did")
            assert server.arbiter.state[1] == "replayed"
        finally:
            proc.kill()
            proc.wait()
