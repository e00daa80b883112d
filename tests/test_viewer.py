"""The browser viewer without a browser: a real server (real-time simulation, cameras) and a scripted operator on
loopback, the viewer in-process (render steps driven by the test) or as a child process.

No fixed sleeps, no latency bounds, no arbiter internals: the tests wait for what the viewer must show, see the
viewer's token and heartbeats on the wire, and bound the render rate from above only (a paced loop never runs
faster than its rate; how close a loaded machine gets is not a test's business)."""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.realtime

pytest.importorskip("viser", reason="the viewer needs viser (pip install 'viser>=1.1.1,<1.2')")
pytest.importorskip("yourdfpy", reason="the viewer needs yourdfpy (pip install 'yourdfpy>=0.0.60,<0.1')")

import viser  # noqa: E402
import yourdfpy  # noqa: E402
from test_teleop_e2e import (P0, SPAWN_WAIT_S, WAIT_S, MovableSource, client, free_port, teleop,  # noqa: E402
                             wait_following, wait_for)

from teleproto.messages import Heartbeat  # noqa: E402
from teleserver.recording.reader import read_recording  # noqa: E402
from teleserver.recording.recorder import RecorderConfig  # noqa: E402
from teleserver.robot.robot import HOME  # noqa: E402
from teleserver.robot.urdf import packaged_urdf_path  # noqa: E402
from teleproto.session import TransportConfig, client_default  # noqa: E402
from teleserver.viewer import ViewerConfig  # noqa: E402
from teleserver.viewer.app import Viewer  # noqa: E402
from teleserver.viewer.live import LiveSource  # noqa: E402
from teleserver.viewer.main import ViewerProcess, viewer_transport_args  # noqa: E402
from teleserver.viewer.playback import RecordingSource  # noqa: E402
from teleserver.viewer.scene import UrdfModel  # noqa: E402
from teleserver.viewer.sources import SetpointHistory  # noqa: E402
from teleserver.viewer.tracking import tracking  # noqa: E402


def click(handle, value: str | None = None) -> None:
    """Press a button (or one option of a button group) the way viser does for a browser click: set the value,
    then call each on_click callback with a GuiEvent (viser runs them on its thread pool; here, inline)."""
    if value is not None:
        handle._impl.value = value
    for cb in handle._impl.update_cb:
        cb(viser.GuiEvent(client=None, client_id=None, target=handle))


REQUEST_TIMEOUT_S = 20.0  # the viewer's control / record queries: generous (a loaded machine answers late)


class Presence:
    """A client's liveliness token (seen appear and vanish) and heartbeats, as any peer sees them on the wire."""

    def __init__(self, session, keys, role: str, client_id: str) -> None:
        import zenoh

        self.alive: list[bool] = []
        self.beats: list[Heartbeat] = []
        self._subs = [
            session.liveliness().declare_subscriber(
                keys.liveliness(role, client_id), lambda s: self.alive.append(s.kind == zenoh.SampleKind.PUT),
                history=True),
            session.declare_subscriber(keys.heartbeat(client_id),
                                       lambda s: self.beats.append(Heartbeat.decode(s.payload.to_bytes()))),
        ]

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """Server with cameras and a recorder, an engaged scripted operator, and an in-process viewer (no render
    thread: tests call viewer.update()); the test's Zenoh session last."""
    rec_dir = tmp_path_factory.mktemp("recordings")
    with teleop(cameras=("front", "wrist"), recorder=RecorderConfig(directory=rec_dir)) as (
            server, session, rec, port), client(port, src := MovableSource(), client_id="operator-1"):
        wait_for(lambda: server.arbiter.state[1] == "operator-1", what="operator engaged")
        cfg = ViewerConfig(port=0, transport=client_default(port), client_id="viewer-test",
                           request_timeout_s=REQUEST_TIMEOUT_S)
        presence = Presence(session, server.keys, "viewer", "viewer-test")
        viewer = Viewer(cfg, LiveSource(cfg))
        viewer.start(render=False)
        try:
            yield server, rec, viewer, src, rec_dir, (session, presence)
        finally:
            viewer.close()
            presence.close()


def _step_until(viewer: Viewer, cond, timeout_s: float = WAIT_S, what: str = "condition"):
    def step():
        viewer.update()
        return cond()

    return wait_for(step, timeout_s=timeout_s, what=what)


def _ensure_operator(server, src) -> None:
    """operator-1 in control and its hands applied (the clutch anchored since any change: a hand moved before
    that would only be the new anchor)."""
    anchors = server.status().counters.get("clutch.anchors", 0)
    changed = src.silent or not src.engaged or server.arbiter.state[:2] != ("operator", "operator-1")
    src.silent, src.engaged = False, True
    if server.arbiter.state[0] == "hold":
        server.arbiter.request("operator-1", "release_hold", None, time.time_ns())
    wait_for(lambda: server.arbiter.state[:2] == ("operator", "operator-1"), what="operator back")
    if changed:
        wait_following(server, after=anchors)


# ------------------------------------------------------------------------------------------------ live viewer
def test_viewer_is_a_plain_client_with_a_viewer_token_and_heartbeats(live):
    server, rec, viewer, src, _, (session, presence) = live
    wait_for(lambda: presence.alive and presence.alive[-1], what="the viewer's liveliness token (role viewer)")
    # Heartbeats keep it fresh: they keep coming, as role "viewer", in sequence.
    n = len(presence.beats)
    wait_for(lambda: len(presence.beats) >= n + 4, what="4 more heartbeats")
    beats = list(presence.beats)
    assert all(b.role == "viewer" and b.client_id == "viewer-test" for b in beats)
    assert [b.seq for b in beats] == sorted(b.seq for b in beats) and len({b.seq for b in beats}) == len(beats)


def test_ghost_follows_setpoints_and_solid_robot_follows_states(live):
    server, rec, viewer, src, _, _ = live
    _ensure_operator(server, src)
    for u in np.linspace(0, 1, 30):  # move the operator's hand: the set-point and the robot move
        src.position = P0 + np.array([0.06, -0.04, -0.05]) * u
        time.sleep(1 / 60)
        viewer.update()
    sp = _step_until(viewer, lambda: not np.allclose((m := viewer.shown["setpoint"]).q, HOME, atol=1e-3) and m,
                     what="a moved set-point shown")  # it really moved
    np.testing.assert_allclose(viewer.scene.ghost.q, sp.q, atol=1e-9)
    _step_until(viewer, lambda: "**moving** `operator`" in viewer.panels.header.content,
                what="the header: the operator's hand moves the set-point")
    wait_for(lambda: any(m.seq == sp.seq and np.array_equal(m.q, sp.q) for _, m in list(rec.setpoints)),
             what="the shown set-point on the wire")  # what the wire carried
    # Hold freezes the set-point: every hold set-point is the same, and the ghost shows exactly that.
    t_hold = rec.last_tick()
    assert viewer.control("hold").ok
    held = next(m for m in rec.wait_ticks(1, after=t_hold, source="hold") if m.source == "hold")
    shown = _step_until(viewer, lambda: (m := viewer.shown["setpoint"]).source == "hold" and m,
                        what="a held set-point shown")
    np.testing.assert_array_equal(shown.q, held.q)
    assert held.driver == "still"
    _step_until(viewer, lambda: "**source** `hold`" in (h := viewer.panels.header.content)
                and "**moving** `still`" in h, what="the header: held, nothing moves the set-point")
    np.testing.assert_allclose(viewer.scene.ghost.q, held.q, atol=1e-9)
    np.testing.assert_allclose(viewer.scene.ghost.cfg, held.q[viewer.scene.ghost.order], atol=1e-9)
    # The measured robot: the newest state, with the block and basket at the reported poses.
    st = _step_until(viewer, lambda: viewer.shown.get("state"), what="a state shown")
    np.testing.assert_allclose(viewer.scene.measured.q, st.q, atol=1e-9)
    assert set(st.objects) == {"block", "basket"}
    np.testing.assert_allclose(viewer.scene.objects.block.position, st.objects["block"][:3], atol=1e-6)
    assert viewer.scene.objects.block.visible and viewer.scene.objects.basket.visible
    # Set-point -> feedback: at hold, the robot settles on the set-point (error well under a degree).
    _step_until(viewer, lambda: viewer.tracking is not None and viewer.tracking.error_rad < 0.02,
                what="the robot settled on the held set-point")
    _ensure_operator(server, src)


def test_cameras_arrive_as_jpeg_images(live):
    server, rec, viewer, src, _, _ = live
    _step_until(viewer, lambda: set(viewer.panels.cameras) == {"front", "wrist"}, what="two cameras")
    for name, handle in viewer.panels.cameras.items():
        assert handle._format == "jpeg" and handle._data[:2] == b"\xff\xd8"  # passed through, not re-encoded
        assert handle._data == viewer.shown[f"camera.{name}"].jpeg


def test_hold_button_holds_at_once_and_shows_the_reply(live):
    server, rec, viewer, src, _, _ = live
    _ensure_operator(server, src)
    click(viewer.panels.hold)
    assert server.arbiter.state[0] == "hold"  # acted before the callback returned
    assert viewer.last_control_reply is not None and viewer.last_control_reply.ok
    assert "hold: OK" in viewer.panels.control_reply.content
    assert "hold requested by viewer-test" in viewer.panels.control_reply.content
    click(viewer.panels.release)
    assert server.arbiter.state[:2] == ("operator", "operator-1")
    assert "release_hold: OK" in viewer.panels.control_reply.content


def test_a_refused_request_shows_the_reason(live):
    server, rec, viewer, src, _, _ = live
    _ensure_operator(server, src)
    click(viewer.panels.source, "policy")  # the operator holds control: refused, with the reason
    r = viewer.last_control_reply
    assert r is not None and not r.ok and r.holder == "operator-1"
    text = viewer.panels.control_reply.content
    assert "REFUSED" in text and "operator operator-1 holds control" in text
    assert server.arbiter.state[:2] == ("operator", "operator-1")


def test_record_buttons_create_a_labelled_recording(live):
    server, rec, viewer, src, rec_dir, _ = live
    viewer.panels.operator_id.value = "alice"
    viewer.panels.notes.value = "from the viewer"
    click(viewer.panels.episode, "start")
    r = viewer.last_record_reply
    assert r is not None and r.ok and r.recording, viewer.panels.record_reply.content
    assert "start: OK" in viewer.panels.record_reply.content and r.episode_id in viewer.panels.record_reply.content
    rec.wait_ticks(60)  # something recorded
    click(viewer.panels.label, "success")
    assert viewer.last_record_reply.ok
    click(viewer.panels.episode, "stop")
    r = viewer.last_record_reply
    assert r.ok and not r.recording
    click(viewer.panels.episode, "stop")  # nothing to stop now: refused, with the reason
    assert not viewer.last_record_reply.ok and "REFUSED" in viewer.panels.record_reply.content
    files = sorted(rec_dir.glob("*.mcap"))
    assert len(files) == 1 and str(files[0]) == r.path
    meta = read_recording(files[0], topics=set()).metadata
    assert meta["episode"]["operator_id"] == "alice" and "from the viewer" in meta["episode"]["notes"]
    assert meta["episode_end"]["label"] == "success"


def test_a_viewer_holding_control_gives_it_back_when_it_exits(live):
    server, rec, viewer, src, _, _ = live
    cfg = ViewerConfig(port=0, transport=viewer.config.transport, client_id="viewer-taker", cameras=False,
                       request_timeout_s=REQUEST_TIMEOUT_S)
    taker = Viewer(cfg, LiveSource(cfg)).start(render=False)
    try:
        # Nobody holds control after the disengage, until the operator's client asks again: the viewer takes it in
        # between (asked again if the client was quicker: that race is the setup's, not what is tested).
        def take():
            server.arbiter.request("operator-1", "disengage", None, time.time_ns())
            r = taker.control("set_source", "operator")
            return r is not None and r.ok and r.holder == "viewer-taker" and r

        take_reply = wait_for(take, what="the viewer holding control")
        assert take_reply.ok and server.arbiter.state[1] == "viewer-taker"
    finally:
        taker.close()
    wait_for(lambda: server.arbiter.state[1] != "viewer-taker", what="the viewer's control given back")
    wait_for(lambda: server.arbiter.state[:2] == ("operator", "operator-1"), what="the operator's client engaged again")


def test_render_thread_is_rate_limited_while_setpoints_come_at_120_hz(live):
    server, rec, viewer, src, _, _ = live
    cfg = ViewerConfig(port=0, transport=viewer.config.transport, client_id="viewer-rate", update_hz=20.0,
                       cameras=False)
    with Viewer(cfg, LiveSource(cfg)) as v:
        wait_for(lambda: v.updates >= 1 and v.source.counts().get("setpoint", 0) >= 1, what="the viewer running")
        n0, sp0, t0 = v.updates, v.source.counts()["setpoint"], time.monotonic()
        wait_for(lambda: v.updates >= n0 + 30 and v.source.counts()["setpoint"] >= sp0 + 240,
                 what="30 updates while 240 set-points came in")
        updates, wall = v.updates - n0, time.monotonic() - t0
    # At most update_hz, whatever the 120 Hz input: a paced loop never runs faster than its rate (one catch-up
    # step after a stall at most), however the machine schedules it.
    assert updates <= cfg.update_hz * wall + 2, (updates, wall)


# ------------------------------------------------------------------------------------------------ replay
def test_replay_seeks_and_shows_that_times_setpoint(live, tmp_path):
    server, rec, viewer, src, rec_dir, _ = live
    _ensure_operator(server, src)
    assert viewer.record("start").ok
    for u in np.linspace(0, 1, 90):  # 1.5 s of motion
        src.position = P0 + np.array([0.0, 0.05, -0.05]) * np.sin(np.pi * u)
        time.sleep(1 / 60)
    reply = viewer.record("stop", "failure")
    assert reply.ok
    clock = [100.0]
    source = RecordingSource(reply.path, clock=lambda: clock[0])
    rec_file = read_recording(reply.path, topics={"/twin/setpoint"})
    sps = rec_file.messages
    t_first = source.t0_ns
    pv = Viewer(ViewerConfig(port=0), source).start(render=False)  # this test drives the render steps
    try:
        assert pv.controls is None and pv.playback is source and pv.panels.timeline is not None
        for t in (0.9, 0.4, 1.2):  # out of order: seeking back works too
            pv.seek(t)
            pv.update()
            expected = [m for m in sps if m.log_time_ns - t_first <= round(t * 1e9)][-1]
            np.testing.assert_allclose(pv.scene.ghost.q, expected.data["q"], atol=1e-12)
            np.testing.assert_allclose(pv.scene.ghost.q, source.setpoint_at(t), atol=1e-12)
            assert pv.shown["setpoint"].tick == expected.data["tick"]
            assert abs(pv.panels.timeline.value - t) < 0.006
        # The timeline slider seeks like a user drag (its on_update callback).
        pv.panels.timeline.value = 0.5
        assert source.position_s == pytest.approx(0.5)
        # Play at 2x on the fake clock: 0.25 s later the position is 0.5 s further on.
        pv.set_speed(2.0)
        click(pv.panels.play_button)
        assert source.playing
        clock[0] += 0.25
        pv.update()
        assert source.position_s == pytest.approx(1.0, abs=1e-6)
        assert pv.panels.timeline.value == pytest.approx(1.0, abs=0.006)
        assert pv.panels.play_button.label == "Pause"
        clock[0] += 100.0  # past the end: stops there
        pv.update()
        assert not source.playing and source.position_s == pytest.approx(source.duration_s)
        _step_until(pv, lambda: {"front", "wrist"} <= set(pv.panels.cameras), what="recorded cameras shown")
    finally:
        pv.close()


# ------------------------------------------------------------------------------------------------ process
def test_viewer_child_process_joins_the_server_as_a_viewer(live):
    server, rec, viewer, src, _, (session, _) = live
    child = Presence(session, server.keys, "viewer", "viewer-proc")
    port = int(viewer.config.transport.connect[0].rsplit(":", 1)[1])
    proc = ViewerProcess.for_server(robot="xarm7", transport=TransportConfig(listen=(f"tcp/127.0.0.1:{port}",)),
                                    port=0, nice=0, extra=["--client-id", "viewer-proc"])
    proc.proc = subprocess.Popen(proc.command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines: list[str] = []
        threading.Thread(target=lambda: lines.extend(iter(proc.proc.stdout.readline, "")), daemon=True).start()
        url = wait_for(lambda: next((m.group(0) for ln in lines if (m := re.search(r"http://127\.0\.0\.1:\d+",
                                                                                    ln))), None),
                       timeout_s=SPAWN_WAIT_S, what="the viewer's URL")
        wait_for(lambda: child.alive and child.alive[-1], what="the child's liveliness token (role viewer)")
        wait_for(lambda: child.beats, what="the child's heartbeats")
        assert child.beats[0].role == "viewer"
        import urllib.request

        with urllib.request.urlopen(url, timeout=WAIT_S) as page:
            assert page.status == 200 and b"<html" in page.read(2000).lower()
    finally:
        assert proc.stop(timeout_s=WAIT_S) is not None
    wait_for(lambda: child.alive and not child.alive[-1], what="token gone on exit")
    child.close()


def test_the_viewer_child_stops_when_its_server_is_killed(tmp_path):
    """A server killed by SIGKILL cannot stop its viewer: the viewer notices it was re-parented and exits (it
    would otherwise hold the viewer port and a CPU share forever)."""
    parent = subprocess.Popen([sys.executable, "-c", textwrap.dedent("""
        import sys, time
        from teleproto.session import TransportConfig
        from teleserver.viewer.main import ViewerProcess
        v = ViewerProcess.for_server(robot="xarm7", transport=TransportConfig(listen=("tcp/127.0.0.1:9",)),
                                     port=0, nice=0).start()
        print(v.proc.pid, flush=True)
        time.sleep(600)
        """)], stdout=subprocess.PIPE, text=True)
    try:
        child = int(parent.stdout.readline())
        wait_for(lambda: Path(f"/proc/{child}/cmdline").exists() and b"teleserver.viewer" in
                 Path(f"/proc/{child}/cmdline").read_bytes(), timeout_s=SPAWN_WAIT_S, what="the viewer child")
        parent.kill()  # SIGKILL: no handler runs, nothing stops the child on the way out
        parent.wait(timeout=WAIT_S)
        wait_for(lambda: not Path(f"/proc/{child}").exists() or "Z" in Path(f"/proc/{child}/stat").read_text()
                 .split(")")[1].split()[0], timeout_s=SPAWN_WAIT_S, what="the orphaned viewer to exit")
    finally:
        parent.kill()


# ------------------------------------------------------------------------------------------------ units
def test_fast_pose_matches_viser_urdf_update_cfg():
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        fast, ref = UrdfModel(server, "/fast"), UrdfModel(server, "/ref")
        ref._fast = None  # the plain ViserUrdf.update_cfg path
        rng = np.random.default_rng(3)
        urdf = yourdfpy.URDF.load(str(packaged_urdf_path()))
        for _ in range(3):
            q = HOME + rng.uniform(-0.5, 0.5, 13)
            q[7:] = rng.uniform(0.0, 1.0, 6)
            fast.set_q(q)
            ref.set_q(q)
            urdf.update_cfg(fast.cfg)
            for f_fast, f_ref, joint in zip(fast.urdf._joint_frames, ref.urdf._joint_frames,
                                            fast.urdf._joint_map_values):
                w1, w2 = np.asarray(f_fast.wxyz), np.asarray(f_ref.wxyz)
                assert min(np.abs(w1 - w2).max(), np.abs(w1 + w2).max()) < 1e-9, joint.name
                np.testing.assert_allclose(f_fast.position, f_ref.position, atol=1e-12)
                T = urdf.get_transform(joint.child, joint.parent)
                np.testing.assert_allclose(f_fast.position, T[:3, 3], atol=1e-12)
        assert fast.sent > 0
        sent = fast.sent
        fast.set_q(q)  # unchanged: nothing re-sent
        assert fast.sent == sent
    finally:
        server.stop()


def test_tracking_finds_the_lag_of_a_delayed_robot():
    t = np.arange(0, 120) * int(1e9 / 120)  # 1 s of set-points at 120 Hz
    q = np.zeros((120, 13))
    q[:, 0] = np.sin(2 * np.pi * 0.5 * t / 1e9)  # a moving joint 1
    history = SetpointHistory(t, q)
    state_t = int(t[-1])
    measured = q[-1 - 6].copy()  # the robot is where the set-point was 6 ticks (50 ms) ago
    tr = tracking(history, state_t, measured)
    assert tr.lag_ms == pytest.approx(50.0, abs=0.1) and tr.residual_rad < 1e-12
    assert tr.error_rad == pytest.approx(abs(q[-1, 0] - measured[0]))
    at_rest = tracking(SetpointHistory(t, np.zeros((120, 13))), state_t, np.zeros(13))
    assert at_rest.lag_ms == 0.0 and at_rest.settled
    assert tracking(SetpointHistory.empty(), state_t, measured) is None


def test_config_is_validated_and_loopback_by_default():
    cfg = ViewerConfig()
    assert cfg.host == "127.0.0.1" and cfg.port == 8080 and cfg.is_loopback
    assert re.fullmatch(r"viewer-\d+", cfg.client_id)
    assert not ViewerConfig(host="0.0.0.0", expose=True).is_loopback
    with pytest.raises(ValueError, match="--viewer-expose"):  # exposing it must be asked for
        ViewerConfig(host="0.0.0.0")
    for bad in ({"update_hz": 0.5}, {"update_hz": 120}, {"ghost_alpha": 0.0}, {"ghost_color": (2.0, 0, 0)},
                {"port": 70000}, {"client_id": "no spaces"}, {"host": ""}, {"robot": "a/b"}):
        with pytest.raises(ValueError):
            ViewerConfig(**bad)


def test_viewer_connects_to_what_the_server_listens_on():
    assert viewer_transport_args(TransportConfig(listen=("tcp/0.0.0.0:7447",))) == [
        "--connect", "tcp/127.0.0.1:7447"]
    assert viewer_transport_args(TransportConfig(mode="client", connect=("tcp/10.0.0.2:7447",))) == [
        "--connect", "tcp/10.0.0.2:7447"]


def test_no_server_means_no_reply_shown():
    cfg = ViewerConfig(port=0, transport=client_default(free_port()), request_timeout_s=0.2, cameras=False,
                       client_id="viewer-alone")
    with Viewer(cfg, LiveSource(cfg)) as v:
        assert v.server.request_share_url() is None  # never a public tunnel
        assert v.control("hold") is None
        assert "no reply" in v.panels.control_reply.content
        v.panels.task.value = "not a name"  # a task must be a key-safe name: not sent, and said so
        assert v.record("start") is None and "not sent" in v.panels.record_reply.content
