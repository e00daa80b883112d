"""The WebXR page in headless Chromium, driven by its scripted XR stand-in (`?sim=1`: synthetic XRHand joints and
controllers through the same frame code a headset runs), talking to the real shim (HTTPS + WSS on loopback), which
feeds a real server over Zenoh: robot-frame targets checked numerically, a dropped link, a reconnection.

No fixed sleeps: the tests wait for what the page, the shim and the server must show (generously: a headless
browser on a loaded machine is slow, and stalls), and check "nothing moves" over a number of ticks once the
evidence that it could have (frames from the page, heartbeats from the client) is in.

Skipped where Chromium is not installed (Debian: apt-get install chromium; or set CHROMIUM=/path/to/chrome).
"""

from __future__ import annotations

import io
import math
import threading
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from clients.sources.webxr import WebXRSource, WebXRSourceConfig
from clients.webxr import hand as handmath
from clients.webxr import synthetic
from clients.webxr.server import WebXRServerConfig
from teleserver.faults.tcp_proxy import TcpProxy
from teleproto.keys import Keys
from teleproto.messages import CameraFrameMsg, HapticCommand, Heartbeat, OperatorHand, ServerStatus
from teleproto.session import client_default, open_session, server_default
from teleserver.viewer.headless import find_chromium
from test_teleop_e2e import SPAWN_WAIT_S, WAIT_S, R_XR_TO_ROBOT, client, free_port, teleop, wait_following, wait_for
from webxr_page import LEFT_AT, PageBrowser, hand_input, pinch_hold, yaw_quat

pytestmark = [pytest.mark.realtime,
              pytest.mark.skipif(find_chromium() is None, reason="no Chromium (Debian: apt-get install chromium; "
                                                                 "or set CHROMIUM=/path/to/chrome)")]
P0 = np.array([0.0, 1.1, -0.35])  # the right wrist in the XR frame [m]
CAMERA_RGB = (30, 160, 60)
# The left pinch is held (in the page's script) until the test has seen it engage: the gesture needs 0.6 s of
# pinching frames, and a browser stalled by a loaded machine may render no frame in a 1 s pinch at all. One long
# pinch toggles once; the next script (left hand open) releases it.
PINCH_S = 120.0
# A headless browser rendering in software on a loaded machine stalls for hundreds of ms: frames that old are
# still this test's hand (the age rules themselves are test_webxr_server's), and the server's freshness window
# (the silence timeout) is as generous, so that a stall does not re-anchor the clutch in the middle of a move.
STALE_S = 3.0


def _rot_xr(q_xyzw) -> np.ndarray:
    return Rotation.from_quat(q_xyzw).as_matrix()


def _rot_setpoint(q_wxyz) -> np.ndarray:
    w, x, y, z = q_wxyz
    return Rotation.from_quat([x, y, z, w]).as_matrix()


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return math.degrees(Rotation.from_matrix(Ra @ Rb.T).magnitude())


def _source(tmp_path, **kw) -> WebXRSource:
    return WebXRSource(WebXRSourceConfig(server=WebXRServerConfig(port=0, cert_dir=str(tmp_path / "cert")), **kw))


def _page_url(port: int, src: WebXRSource) -> str:
    return f"https://127.0.0.1:{port}/?token={src.server.token}&sim=1"


class HandLog:
    """The OperatorHand messages on the wire."""

    def __init__(self, session, keys: Keys) -> None:
        self.msgs: list[OperatorHand] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(keys.operator_hand_any, self._add)

    def _add(self, sample) -> None:
        with self._lock:
            self.msgs.append(OperatorHand.decode(sample.payload.to_bytes()))

    def last(self) -> OperatorHand:
        with self._lock:
            return self.msgs[-1]

    def close(self) -> None:
        self._sub.undeclare()


class Beats:
    """A client's heartbeats on the wire (each sent by its loop after that round's control checks)."""

    def __init__(self, session, keys: Keys, client_id: str) -> None:
        self.n = 0
        self._sub = session.declare_subscriber(keys.heartbeat(client_id), self._on)

    def _on(self, sample) -> None:
        Heartbeat.decode(sample.payload.to_bytes())
        self.n += 1

    def close(self) -> None:
        self._sub.undeclare()


def within(sps, where: np.ndarray, tol: float) -> bool:
    return bool(sps) and max(np.linalg.norm(m.flange_position - where) for m in sps) < tol


def settled(rec, hands: HandLog) -> np.ndarray:
    """The flange position once the twin has stopped moving while fresh, unchanged hands drive it: 30 consecutive
    ticks driven by the operator within 1e-6 m, during which at least 5 engaged hands were sent, all within 1e-7
    of the last one's pose. It converges on its target over the last millimetres, which a 2 mm 'reached' check
    does not wait for; and stillness alone can be a pause (a browser or shim starved of CPU sends nothing for a
    while, and the twin moves on when its hands resume)."""
    def still():
        sps = rec.after_tick(rec.last_tick() - 30)
        if len(sps) < 30 or any(b.tick != a.tick + 1 for a, b in zip(sps, sps[1:])):
            return False
        if any(sp.driver != "operator" for sp in sps):
            return False
        if max(np.linalg.norm(m.flange_position - sps[-1].flange_position) for m in sps) >= 1e-6:
            return False
        with hands._lock:
            recent = [h for h in hands.msgs if h.t_ns >= sps[0].t_ns]
        last = recent[-1] if recent else None
        same = last is not None and all(
            h.engaged and np.abs(h.wrist_position - last.wrist_position).max() < 1e-7
            and np.abs(h.wrist_quaternion - last.wrist_quaternion).max() < 1e-7 for h in recent)
        return len(recent) >= 5 and same and sps[-1]
    return wait_for(still, what="the twin settled").flange_position.copy()


def armed(src: WebXRSource, n: int = 10) -> None:
    """Wait for n more frames from the page in hand mode: the gesture is armed once it has seen the left hand open
    (after a (re)connection or a change of input mode nothing toggles before that)."""
    frames = src.stats.frames
    wait_for(lambda: src.mode == "hands" and src.stats.frames >= frames + n, what=f"{n} hand frames from the page")


def test_page_drives_the_robot_and_a_dropped_link_holds_then_reconnects_without_a_jump(tmp_path):
    open_l = hand_input(synthetic.open_hand(), LEFT_AT, left=True)
    q0 = yaw_quat(0.0)
    right0 = hand_input(synthetic.open_hand(), P0, q0)
    # The move: 6 cm forward, 4 cm left, 5 cm up in robot axes; 20 deg yaw left then 10 deg pitch up; fingers
    # half closed.
    d1 = np.array([-0.04, 0.05, -0.06])  # XR: left, up, forward
    q1 = (Rotation.from_rotvec([0, math.radians(20), 0]) * Rotation.from_rotvec([math.radians(10), 0, 0])).as_quat()
    half = synthetic.blend(synthetic.open_hand(), synthetic.fist(), 0.5)
    right1 = hand_input(half, P0 + d1, q1)
    right2 = hand_input(half, P0 + d1 + np.array([0.10, -0.08, 0.05]), q1)  # where the hand goes while cut off
    with teleop(silence_timeout_s=STALE_S) as (server, session, rec, port):
        src = _source(tmp_path, max_age_s=STALE_S)
        proxy = TcpProxy(upstream_port=src.server.port).start()  # the "Wi-Fi" between headset and shim
        hands = HandLog(session, server.keys)
        beats = Beats(session, server.keys, "operator-1")
        try:
            with client(port, src), PageBrowser(_page_url(proxy.port, src), tmp_path / "profile",
                                                window=(900, 800)) as page:
                page.wait_js("window.webxrApp && window.webxrApp.state.connected", timeout_s=SPAWN_WAIT_S,
                             what="page link")
                # No hand yet: the client has not asked for control (5 rounds of its loop, a heartbeat each).
                n = beats.n
                wait_for(lambda: beats.n >= n + 5, what="the client's heartbeats")
                assert server.arbiter.state[:2] == ("hold", None)
                # Engage with a left pinch-and-hold; the robot does not move on engaging.
                before = rec.last_setpoint().flange_position.copy()
                page.play([{"t": 0, "right": right0, "left": open_l}])
                armed(src)
                page.play(pinch_hold(0.0, right0, hold_s=PINCH_S))
                wait_for(lambda: server.arbiter.state[1] == "operator-1", what="control")
                wait_for(lambda: src.gesture.engaged, what="pinch engages")
                wait_for(lambda: hands.msgs and hands.last().engaged, what="engaged on the wire")
                wait_following(server)
                anchor = rec.wait_source("operator")
                assert np.linalg.norm(anchor.flange_position - before) < 1e-3
                # Move the hand: the set-point follows, in robot axes, position and orientation.
                t_move_ns = time.time_ns()
                page.play([{"t": 0, "right": right0, "left": open_l}, {"t": 1.0, "right": right1, "left": open_l}])
                expected = anchor.flange_position + R_XR_TO_ROBOT @ d1  # (0.06, 0.04, 0.05)
                R = R_XR_TO_ROBOT
                turn = R @ _rot_xr(q1) @ _rot_xr(q0).T @ R.T  # the hand's turn, in robot axes

                def turn_err(sp) -> float:
                    return _angle_deg(_rot_setpoint(sp.flange_quaternion), turn @ _rot_setpoint(
                        anchor.flange_quaternion))

                wait_for(lambda: (sp := rec.last_setpoint()) and np.linalg.norm(sp.flange_position - expected) < 2e-3
                         and turn_err(sp) < 1.5, what="the set-point on the moved hand")
                # What went on the wire: the wrist pose in the XR frame, page-computed flexion, a timestamp on this
                # machine's clock (the page's, moved by the shim's offset: from after the move began, not later
                # than now).
                pts = np.array(right1["joints"]).reshape(25, 7)[:, :3]
                m = wait_for(lambda: (m := hands.last()) and np.abs(m.wrist_position - (P0 + d1)).max() < 1e-4
                             and _angle_deg(_rot_xr(m.wrist_quaternion), _rot_xr(q1)) < 0.1
                             and np.abs(m.flexion - handmath.flexion(pts)).max() < 0.01 and m,
                             what="the hand on the wire at the moved pose (smoothed)")
                assert m.frame == "openxr" and m.engaged
                assert 0.4 < m.flexion[1] < 0.6
                assert t_move_ns <= m.t_ns <= time.time_ns()
                wait_for(lambda: abs(rec.last_setpoint().q[9] - m.flexion[1] * 1.47) < 0.05,
                         what="the index finger joint [rad] on the flexion")
                # Cut the link (both ends reset, reconnections refused); the hand keeps moving meanwhile.
                frozen = settled(rec, hands)
                proxy.cut_all()
                proxy.refuse(True)
                page.play([{"t": 0, "right": right1, "left": open_l}, {"t": 1.0, "right": right2, "left": open_l}])
                wait_for(lambda: not src.connected, what="the shim sees the drop")
                t_cut = rec.last_tick()
                assert within(rec.wait_ticks(120, after=t_cut), frozen, 1e-3)  # the server holds
                wait_for(lambda: not hands.last().engaged, what="disengaged on the wire")
                page.wait_js("window.webxrApp.state.connected === false", timeout_s=WAIT_S, what="the page's drop")
                # The link comes back: the page reconnects by itself, still disengaged; nothing moves.
                proxy.refuse(False)
                wait_for(lambda: src.stats.connects == 2, timeout_s=2 * WAIT_S, what="the page reconnects")
                armed(src, 30)  # (and the gesture is armed again: the left hand is open in these frames)
                t_back = rec.last_tick()
                assert not src.gesture.engaged
                assert within(rec.wait_ticks(30, after=t_back), frozen, 1e-3)
                # Engage again where the hand is now: no jump; then motion is relative to here.
                t_engage = rec.last_tick()
                anchors = server.status().counters.get("clutch.anchors", 0)
                page.play(pinch_hold(0.0, right2, hold_s=PINCH_S))
                wait_for(lambda: src.gesture.engaged, what="engaged again")
                wait_following(server, after=anchors)
                assert within(rec.wait_ticks(60, after=t_engage, source="operator"), frozen, 1e-3)
                d3 = np.array([0.0, 0.04, 0.0])  # 4 cm up
                right3 = hand_input(half, np.array(right2["joints"][:3]) + d3, q1)
                page.play([{"t": 0, "right": right2, "left": open_l}, {"t": 0.5, "right": right3, "left": open_l}])
                expected = frozen + R_XR_TO_ROBOT @ d3
                wait_for(lambda: np.linalg.norm(rec.last_setpoint().flange_position - expected) < 2e-3,
                         what="the set-point 4 cm up")
                assert page.evaluate("window.webxrApp.stats.errors.length") == 0
        finally:
            beats.close()
            hands.close()
            proxy.stop()
            src.close()


def _jpeg(rgb) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (320, 240), rgb).save(buf, format="JPEG", quality=90)
    return buf.getvalue()


def test_page_shows_camera_status_forces_and_vibrates_the_controller(tmp_path):
    """Controllers as the fallback input; the robot side is a Zenoh peer publishing camera, haptics and status."""
    from PIL import Image

    port = free_port()
    robot = open_session(server_default(port))
    shim = open_session(client_default(port))
    keys = Keys()
    src = _source(tmp_path)
    stop = threading.Event()
    forces, duty = [0.0, 6.0, 0.0, 0.0, 0.0], [0.0, 0.6, 0.0, 0.0, 0.0]

    def robot_side() -> None:
        jpeg, now = _jpeg(CAMERA_RGB), time.time_ns()
        while not stop.is_set():
            robot.put(keys.camera("front"), CameraFrameMsg(camera="front", width=320, height=240, jpeg=jpeg,
                                                           capture_t_ns=now).encode())
            robot.put(keys.haptics, HapticCommand(forces=forces, duty=duty, state_t_ns=time.time_ns()).encode())
            robot.put(keys.status, ServerStatus(source="operator", holder="op-x", rates_hz={}, latencies_ms={},
                                                counters={}, message="op-x engaged").encode())
            stop.wait(1 / 15)

    feeder = threading.Thread(target=robot_side, daemon=True)
    try:
        src.attach(shim, keys)
        feeder.start()
        pose = [0.1, 1.0, -0.3, *yaw_quat(0.3)]
        released = {"kind": "controller", "pose": pose, "trigger": 0.3, "grip": 0.0}
        squeezed = dict(released, grip=1.0)
        with PageBrowser(_page_url(src.server.port, src), tmp_path / "profile", window=(900, 800)) as page:
            page.wait_js("window.webxrApp && window.webxrApp.state.connected", timeout_s=SPAWN_WAIT_S,
                         what="page link")
            page.play([{"t": 0, "right": released, "left": None}])  # released first: that arms the grip
            frames = src.stats.frames
            wait_for(lambda: src.mode == "controller" and src.stats.frames >= frames + 10, what="controller frames")
            page.play([{"t": 0, "right": released, "left": None}, {"t": 0.3, "right": released, "left": None},
                       {"t": 0.31, "right": squeezed, "left": None}])
            wait_for(lambda: (s := src.sample(0)) is not None and s.engaged, what="grip engages")
            s = wait_for(lambda: (s := src.sample(0)) is not None and np.abs(s.wrist_position - pose[:3]).max() < 1e-4
                         and np.abs(s.flexion - 0.3).max() < 0.01 and s, what="the smoothed pose on the controller")
            np.testing.assert_allclose(s.flexion, 0.3, atol=0.01)  # the trigger closes every finger
            assert src.mode == "controller"
            page.wait_js("window.webxrApp.state.control === 'operator/op-x' && window.webxrApp.state.engaged",
                         timeout_s=WAIT_S, what="status on the page")
            page.wait_js("window.webxrApp.renderer.stats.cameraUploads > 0", timeout_s=WAIT_S,
                         what="camera on the panel")
            # Each frame gives the <img> a new blob URL, and its naturalWidth is 0 until that one has decoded: wait
            # for a decoded frame rather than read it at an instant that may fall between two.
            page.wait_js("document.getElementById('camera').naturalWidth === 320", timeout_s=WAIT_S,
                         what="a decoded camera frame of the right size")
            assert page.evaluate("window.webxrApp.state.forces") == forces
            pulses = page.wait_js("window.webxrSim.sources['right-controller'].pulses", timeout_s=WAIT_S,
                                  what="vibration")
            assert pulses[-1][0] == pytest.approx(0.6) and pulses[-1][1] > 0
            assert page.evaluate("window.webxrApp.state.mode") == "controller"
            rect = page.evaluate("(() => { const r = document.getElementById('view').getBoundingClientRect();"
                                 " return [r.left, r.top, r.width, r.height]; })()")
            x, y, w, h = (int(v) for v in rect)

            def on_panel(png: bytes) -> int:
                img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
                view = img[y:y + h, x:x + w]
                return int((np.abs(view - np.array(CAMERA_RGB)).max(axis=2) < 25).sum())

            # Captures until the WebGL view shows the camera texture (rendered frames: slow in software).
            shots: list[bytes] = []
            try:
                wait_for(lambda: (shots.append(page.screenshot()), on_panel(shots[-1]) > 8_000)[1], WAIT_S,
                         "the camera panel rendered")
            except AssertionError:
                pass  # (the check below says how much is missing)
            png = shots[-1]
            grip_off = [{"t": 0, "right": dict(released, grip=0.0), "left": None}]
            page.play(grip_off)
            wait_for(lambda: not src.sample(0).engaged, what="grip released disengages")
        (tmp_path / "page.png").write_bytes(png)
        # The camera panel as the WebGL view renders it (~140 x 105 px from the stand-in's viewpoint), not the <img>.
        assert on_panel(png) > 8_000, on_panel(png)
        assert src.stats.camera_frames > 0 and src.stats.haptics > 0
    finally:
        stop.set()
        feeder.join(2)
        src.close()
        shim.close()
        robot.close()
