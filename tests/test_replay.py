"""Replay: server streams re-published at their timing; a recorded operator drives a fresh server again."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from teleserver.protocol.keys import Keys
from teleserver.protocol.messages import CameraFrameMsg, RobotStateMsg, TwinSetpoint
from teleserver.recording.recorder import RecorderConfig
from teleserver.recording.replay import ReplayConfig, ReplaySource, replay
from teleserver.transport.session import client_default, open_session, server_default

from test_dataset import record_known
from test_teleop_e2e import MovableSource, P0, client, free_port, teleop, wait_for

pytestmark = pytest.mark.realtime  # retried once on failure (tests/conftest.py)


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
        time.sleep(0.5)  # let the sessions connect
        t0 = time.monotonic()
        stats = replay(pub_session, keys, path, ReplayConfig(speed=2.0), threading.Event())
        wall = time.monotonic() - t0
        time.sleep(0.2)
        for s in subs:
            s.undeclare()
    assert stats.rejected == 0 and stats.published == 120 + 30 + 30
    assert 0.4 < wall < 0.8  # 1 s of recording at 2x
    assert len(got["sp"]) == 120 and len(got["state"]) == 30 and len(got["cam"]) == 30
    ticks = [m.tick for _, m in got["sp"]]
    assert ticks == list(range(120))  # order and content kept
    assert [m.q[0] for _, m in got["state"]] == pytest.approx([k / 30 for k in range(30)])
    assert got["cam"][0][1].width == 32 and got["cam"][0][1].jpeg[:2] == b"\xff\xd8"
    # Re-stamped: t_ns is the replay's clock, so receivers' latencies make sense.
    assert abs(got["sp"][-1][1].t_ns - time.time_ns()) < 2e9


def test_a_recorded_operator_drives_the_robot_again(tmp_path):
    from teleserver.recording.client import request_record

    # 1. Record an operator moving the hand 6 cm forward and 4 cm up.
    with teleop(recorder=RecorderConfig(directory=tmp_path)) as (server, session, rec, port):
        with client(port, src := MovableSource()):
            wait_for(lambda: server.arbiter.state[1] == "operator-1", what="engage")
            time.sleep(0.3)
            assert request_record(session, server.keys, "t", "start").ok
            time.sleep(0.3)
            for u in np.linspace(0, 1, 60):
                src.position = P0 + (3 * u**2 - 2 * u**3) * np.array([0.0, 0.04, -0.06])
                time.sleep(1 / 60)
            time.sleep(1.0)
            done = request_record(session, server.keys, "t", "stop", label="success")
            final = rec.last_setpoint().flange_position.copy()
    assert ReplaySource(done.path).duration > 1.5
    # 2. A fresh server; the recorded operator replays through teleclient.
    with teleop() as (server, session, rec, port):
        proc = subprocess.Popen([sys.executable, "-m", "clients.teleclient", "--source", "replay", "--file",
                                 done.path, "--port", str(port), "--quiet", "--client-id", "replayed"],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            wait_for(lambda: server.arbiter.state[1] == "replayed", timeout_s=20, what="replayed operator engaged")
            wait_for(lambda: np.linalg.norm(rec.last_setpoint().flange_position - final) < 2e-3, timeout_s=10,
                     what="the replayed motion to end where the original did")
        finally:
            proc.kill()
            proc.wait()
