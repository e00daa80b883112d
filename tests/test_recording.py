"""Recorder -> MCAP -> reader round trips, Foxglove schemas, crash recovery, write errors.

No fixed sleeps and no rate-times-window counts: the tests wait for what must happen (the recorder's own answers
come in queue order, after everything recorded before them), and count what was published while recording."""

from __future__ import annotations

import base64
import io
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from PIL import Image

from teleproto.messages import (CameraFrameMsg, HapticCommand, OperatorHand, RobotStateMsg, ServerStatus,
                                          TwinSetpoint)
from teleserver.provenance import provenance
from teleserver.recording import topics as T
from teleserver.recording.reader import read_recording, recover
from teleserver.recording.recorder import Recorder, RecorderConfig
from teleserver.robot.robot import HOME, ROBOT
from teleserver.robot.urdf import to_urdf

pytestmark = pytest.mark.realtime

URDF = to_urdf(ROBOT)


def wait_for(cond, timeout_s: float = 30.0, what: str = "condition"):
    from test_teleop_e2e import wait_for as wait

    return wait(cond, timeout_s, what)


SPAWN_WAIT_S = 90.0  # a child interpreter importing numpy, mcap, ... on a loaded machine


def jpeg(color=(200, 30, 30)) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", (64, 48), color).save(buf, format="JPEG")
    return buf.getvalue()


def samples(k: int) -> list[tuple[T.Topic, object]]:
    q = HOME + 0.001 * k
    return [
        (T.OPERATOR_HAND, OperatorHand(client_id="op", operator_id="alice", engaged=True, frame="openxr",
                                       wrist_position=[0.0, 1.1, -0.3 - 0.001 * k],
                                       wrist_quaternion=[0, 0, 0, 1], flexion=np.full(5, 0.1), thumb_abduction=0.5,
                                       seq=k)),
        (T.SETPOINT, TwinSetpoint(q=q, source="operator", tick=k, flange_position=[0.4, 0, 0.4],
                                  flange_quaternion=[0, 1, 0, 0], seq=k)),
        (T.ROBOT_STATE, RobotStateMsg(q=q, dq=np.zeros(13), motor_values=np.arange(6.0), fingertip_forces=np.full(5, 0.2),
                                      state_t_ns=1_000 + k, contact_forces=np.full(5, 0.2), seq=k)),
        (T.HAPTICS, HapticCommand(forces=np.full(5, 0.2), duty=np.full(5, 0.28), state_t_ns=1_000 + k, seq=k)),
        (T.camera_topic("front"), CameraFrameMsg(camera="front", width=64, height=48, jpeg=jpeg(), capture_t_ns=2_000 + k,
                                                 seq=k)),
        (T.CONTROL, {"source": "operator", "holder": "op", "reason": "op engaged"}),
        (T.STATUS, ServerStatus(source="operator", holder="op", rates_hz={"tick": 120.0},
                                latencies_ms={"tick_lateness_p99": 1.0}, counters={"rejected": 0}, message="ok")),
    ]


def make_recorder(tmp_path: Path, **kw) -> Recorder:
    meta = lambda: {"robot": {"name": "xarm7", "calibration": "sim_inspire"}, "software": {"teleserver": "test"}}  # noqa
    return Recorder(RecorderConfig(directory=tmp_path, **kw), meta, URDF)


def test_every_stream_round_trips(tmp_path):
    r = make_recorder(tmp_path)
    out = r.start(task="pick_place", operator_id="alice", notes="first")
    assert out.ok and out.recording and out.path.endswith(".mcap")
    sent = []
    for k in range(20):
        for topic, msg in samples(k):
            r.record(topic, msg, log_time_ns=10_000 + 100 * k)
            sent.append((topic, msg))
    assert r.label("success", "clean grasp").ok
    done = r.stop()
    assert done.ok and not done.recording and done.counters["dropped"] == 0
    r.close()

    rec = read_recording(done.path)
    assert rec.complete and not rec.truncated_error
    assert rec.metadata["episode"]["operator_id"] == "alice"
    assert rec.metadata["episode_end"]["label"] == "success" and rec.metadata["episode_end"]["notes"] == "clean grasp"
    assert rec.metadata["robot"]["calibration"] == "sim_inspire"
    assert rec.attachments["robot.urdf"].decode() == URDF
    assert rec.topic(T.ROBOT_DESCRIPTION.name)[0].data["data"] == URDF
    for topic in (T.OPERATOR_HAND, T.SETPOINT, T.ROBOT_STATE, T.HAPTICS, T.STATUS):
        got = rec.topic(topic.name)
        want = [m for t, m in sent if t is topic]
        assert len(got) == len(want) == 20
        for g, w in zip(got, want):
            assert type(w).from_wire(g.data) == w  # the JSON is the protocol map: it decodes back exactly
    cams = rec.topic("/camera/front")
    assert len(cams) == 20 and base64.b64decode(cams[0].data["data"]) == jpeg()
    assert cams[0].data["timestamp"] == {"sec": 0, "nsec": 2_000}
    assert rec.topic(T.CONTROL.name)[0].data["holder"] == "op"
    events = [m.data["event"] for m in rec.topic(T.EPISODE.name)]
    assert events == ["start", "label", "stop"]
    # The seeking reader (what Foxglove uses) reads it too, with an index.
    with open(done.path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count == len(rec.messages)


def test_foxglove_well_known_schemas(tmp_path):
    r = make_recorder(tmp_path)
    r.start()
    for topic, msg in samples(0):
        r.record(topic, msg)
    path = r.stop().path
    r.close()
    rec = read_recording(path)
    assert rec.channels["/camera/front"] == "foxglove.CompressedImage"
    assert rec.channels["/tf"] == "foxglove.FrameTransforms"
    img = rec.schemas["foxglove.CompressedImage"]["properties"]
    assert set(img) == {"timestamp", "frame_id", "data", "format"}
    assert img["data"]["contentEncoding"] == "base64"
    tf = rec.schemas["foxglove.FrameTransforms"]["properties"]["transforms"]["items"]["properties"]
    assert set(tf) == {"timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"}
    assert set(tf["rotation"]["properties"]) == {"x", "y", "z", "w"}
    transforms = rec.topic("/tf")[0].data["transforms"]
    frames = {t["child_frame_id"]: t for t in transforms}
    assert {"link_base", "link1", "link_eef", "hand_base", "index_intermediate_link"} <= set(frames)
    eef = frames["link_eef"]["translation"]
    from teleserver.robot.kinematics import xarm7_dh_flange

    np.testing.assert_allclose([eef["x"], eef["y"], eef["z"]], xarm7_dh_flange((HOME)[:7])[:3, 3], atol=1e-5)
    # Our own channels carry JSON schemas with a title and the message's documentation.
    assert rec.schemas["teleop.TwinSetpoint"]["properties"]["q"]["type"] == "array"
    assert "joint target" in rec.schemas["teleop.TwinSetpoint"]["description"]


def test_requests_are_checked(tmp_path):
    r = make_recorder(tmp_path)
    assert not r.stop().ok
    assert "not recording" in r.label("success").reason
    bad = r.start(task="a/b")
    assert not bad.ok and "task name" in bad.reason and not bad.recording
    assert r.start().ok
    out = r.start()
    assert not out.ok and "already recording" in out.reason
    assert not r.label("great").ok
    assert r.stop("failure").ok
    r.close()
    with pytest.raises(ValueError):
        RecorderConfig(queue_size=1)


def test_a_full_queue_drops_and_counts(tmp_path):
    r = make_recorder(tmp_path, queue_size=16)
    r.start()
    big = samples(0)[4][1]
    for _ in range(2000):
        r.record(T.camera_topic("front"), big)
    out = r.stop()
    r.close()
    assert out.ok and out.counters["dropped_total"] > 0 and out.counters["written"] + out.counters["dropped_total"] >= 2000


def test_disk_full_stops_the_recording_cleanly(tmp_path):
    """/dev/full: every write fails with ENOSPC, as on a full disk."""
    r = make_recorder(tmp_path, opener=lambda p: open("/dev/full", "wb"), chunk_size=4096)
    out = r.start()
    if out.ok:  # the header may sit in a buffer: the failure then comes with the first flushed chunk
        for k in range(200):
            for topic, msg in samples(k):
                r.record(topic, msg)
        out = wait_for(lambda: (st := r.status()).ok and not st.recording and st, what="the recording stopped")
    assert not out.recording
    assert "No space left" in r.last_error and r.errors >= 1
    assert r.status().ok  # the recorder thread is alive and answers
    r.close()


# A crash loses what is not in a finished chunk: with 64 KiB chunks and >= 2.2 KiB per sample (samples()), at most
# 29 samples. The writer prints k once the recorder has written sample k (a status request is answered in queue
# order, after every message recorded before it), so the bound holds however far the recorder thread lags.
CHUNK = 64 * 1024
WRITER_SCRIPT = textwrap.dedent("""
    import sys, time, numpy as np
    from pathlib import Path
    sys.path.insert(0, {tests!r})
    from test_recording import CHUNK, make_recorder, samples
    r = make_recorder(Path({dir!r}), chunk_size=CHUNK)
    r.start()
    k = 0
    t0 = time.monotonic()
    while True:
        for topic, msg in samples(k):
            r.record(topic, msg, log_time_ns=int(1e9 * (time.monotonic() - t0)) + 1)
        if k % 30 == 0 and r.status().ok:
            print(k, flush=True)
        k += 1
        time.sleep(1 / 30)
""")


def test_kill_9_mid_episode_loses_under_a_second_and_recovers(tmp_path):
    """Under a second of this test's samples at 30 Hz: at most one 64 KiB chunk (29 samples) is lost."""
    proc = subprocess.Popen([sys.executable, "-c", WRITER_SCRIPT.format(tests=str(Path(__file__).parent),
                                                                        dir=str(tmp_path))],
                            stdout=subprocess.PIPE, text=True)
    written: list[int] = []
    reader = threading.Thread(target=lambda: written.extend(int(ln) for ln in proc.stdout), daemon=True)
    reader.start()
    try:
        wait_for(lambda: written and written[-1] >= 120, timeout_s=SPAWN_WAIT_S, what="120 samples written")
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    last = written[-1]
    (path,) = tmp_path.glob("*.mcap")
    broken = read_recording(path)
    assert not broken.complete and broken.truncated_error
    report = recover(path)
    fixed = read_recording(report.output)
    assert fixed.complete and report.messages == len(fixed.messages) - 0
    states = fixed.topic(T.ROBOT_STATE.name)
    # Sample `last` was written before the kill: at most one chunk (< 30 samples) before it may be missing. The
    # writer sleeps 1/30 s a sample, so the 90 or more kept span at least 3 s of its clock.
    duration_s = states[-1].log_time_ns / 1e9
    assert len(states) >= last - 30 and duration_s > 2.5
    ks = [m.data["seq"] for m in states]
    assert ks == list(range(len(ks)))  # nothing missing in the middle
    assert fixed.metadata["recovery"]["was_complete"] == "False"
    with open(report.output, "rb") as f:
        assert make_reader(f).get_summary() is not None


class SlowToClose:
    """A recording file whose close() waits until the test lets it (`closing` is set meanwhile): finishing the
    episode takes as long as the test wants, on the recorder's thread."""

    def __init__(self, path: Path) -> None:
        self._f = open(path, "xb")  # as the recorder's own opener: never overwrite
        self.closing = threading.Event()
        self.may_close = threading.Event()

    def close(self) -> None:
        self.closing.set()
        self.may_close.wait(30)
        self._f.close()

    def __getattr__(self, name: str):
        return getattr(self._f, name)


def test_server_records_a_teleoperated_episode(tmp_path):
    """Server (cameras on) + operator; record start / label / stop over Zenoh, then read the file back: every
    set-point, state, frame, hand and status published while recording is in it."""
    from test_teleop_e2e import MovableSource, client, teleop

    from teleserver.recording.client import request_record
    from teleserver.recording.recorder import RecorderConfig

    files: list[SlowToClose] = []
    cfg = RecorderConfig(directory=tmp_path, opener=lambda p: files.append(SlowToClose(p)) or files[-1])
    with teleop(cameras=("front", "wrist"), recorder=cfg) as (server, session, rec, port):
        frames: dict[str, int] = {}
        cams = session.declare_subscriber(server.keys.camera_any, lambda s: frames.__setitem__(
            str(s.key_expr).rsplit("/", 1)[-1], frames.get(str(s.key_expr).rsplit("/", 1)[-1], 0) + 1))
        with client(port, MovableSource()):
            wait_for(lambda: server.arbiter.state[1] == "operator-1", what="engage")
            r = request_record(session, server.keys, "viewer", "start", operator_id="alice", notes="demo 1")
            assert r is not None and r.ok and r.recording, r
            # Published from now on = recorded: wait for enough of each stream (counted, not timed).
            # The server's tick, not the newest set-point received (that may lag it): every later one is recorded.
            tick0, states0, status0 = server.core.tick, len(rec.states), len(rec.status)
            hands0 = server.status().counters.get("received.operator_hand", 0)
            frames0 = dict(frames)
            rec.wait_ticks(264, after=tick0)
            wait_for(lambda: len(rec.states) - states0 >= 90 and len(rec.status) > status0
                     and all(frames.get(c, 0) - frames0.get(c, 0) >= 21 for c in ("front", "wrist"))
                     and server.status().counters.get("received.operator_hand", 0) - hands0 >= 150,
                     what="90 states, a status, 21 frames of each camera and 150 hands while recording")
            hands = server.status().counters.get("received.operator_hand", 0) - hands0
            assert request_record(session, server.keys, "viewer", "label", label="success").ok
            assert server.arbiter.request("viewer", "hold", None, time.time_ns()).ok  # an intervention
            rec.wait_source("hold")
            # The tick keeps running while the file is finished (on the recorder's thread): held at close().
            stopping: list = []
            stopper = threading.Thread(target=lambda: stopping.append(
                request_record(session, server.keys, "viewer", "stop", notes="good", timeout_s=60.0)), daemon=True)
            stopper.start()
            wait_for(files[0].closing.is_set, what="the recorder finishing the file")
            rec.wait_ticks(6)
            files[0].may_close.set()
            stopper.join(60)
            (done,) = stopping
            assert done is not None and done.ok and not done.recording and done.counters["dropped"] == 0, done
        refused = request_record(session, server.keys, "viewer", "stop")
        assert not refused.ok and "not recording" in refused.reason
        cams.undeclare()
    rec = read_recording(done.path)
    assert rec.complete
    n = {t: len(rec.topic(t)) for t in rec.topics}
    ticks = [m.data["tick"] for m in rec.topic("/twin/setpoint")]
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks))) and len(ticks) >= 264  # every tick
    seqs = [m.data["seq"] for m in rec.topic("/robot/state")]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))) and len(seqs) >= 90  # every state
    assert abs(n["/glove/haptics"] - n["/robot/state"]) <= 1
    assert n["/camera/front"] >= 21 and n["/camera/wrist"] >= 21
    assert n["/operator/hand"] >= hands
    assert n["/tf"] > 20 and n["/server/status"] >= 1 and n["/robot_description"] == 1
    reasons = [m.data["reason"] for m in rec.topic("/control/events")]
    assert any("hold requested by viewer" in x for x in reasons)
    meta = rec.metadata
    assert meta["episode"]["operator_id"] == "alice" and meta["episode_end"]["label"] == "success"
    assert meta["episode_end"]["notes"] == "good"
    assert meta["robot"]["calibration_profile"] == "sim_inspire" and "joint1" in meta["robot"]["joint_names"]
    assert json.loads(meta["config"]["json"])["rate_hz"] == 120.0
    assert "mujoco" in meta["software"] and meta["software"]["protocol_schema_version"] == "2"
    assert meta["software"].get("git_commit") == provenance().get("git_commit")  # the code that recorded it
    img = np.asarray(Image.open(io.BytesIO(base64.b64decode(rec.topic("/camera/front")[-1].data["data"]))))
    assert img.shape == (480, 640, 3)


def test_a_failing_disk_stops_recording_and_control_goes_on(tmp_path):
    from test_teleop_e2e import teleop

    from teleserver.recording.client import request_record

    cfg = RecorderConfig(directory=tmp_path, opener=lambda p: open("/dev/full", "wb"), chunk_size=4096)
    with teleop(recorder=cfg) as (server, session, rec, port):
        r = request_record(session, server.keys, "viewer", "start")
        assert r is not None
        wait_for(lambda: not server.recorder.recording and server.recorder.errors >= 1,
                 what="the recording to stop on ENOSPC")
        assert "No space left" in server.recorder.last_error
        rec.wait_ticks(30)  # control keeps ticking
        st = server.status()
        assert st.counters["recorder.errors"] >= 1 and "No space left" in st.message
