"""The WebXR page in headless Chromium, driven by its scripted XR stand-in (`?sim=1`: synthetic XRHand joints and
controllers through the same frame code a headset runs), talking to the real shim (HTTPS + WSS on loopback), which
feeds a real server over Zenoh: robot-frame targets checked numerically, a dropped link, a reconnection.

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
from teleserver.protocol.keys import Keys
from teleserver.protocol.messages import CameraFrameMsg, HapticCommand, OperatorHand, ServerStatus
from teleserver.transport.session import client_default, open_session, server_default
from teleserver.viewer.headless import find_chromium
from test_teleop_e2e import R_XR_TO_ROBOT, client, free_port, teleop, wait_for
from webxr_page import LEFT_AT, PageBrowser, hand_input, pinch_hold, yaw_quat

pytestmark = [pytest.mark.realtime,  # retried once on failure (tests/conftest.py)
              pytest.mark.skipif(find_chromium() is None, reason="no Chromium (Debian: apt-get install chromium; "
                                                                 "or set CHROMIUM=/path/to/chrome)")]
P0 = np.array([0.0, 1.1, -0.35])  # the right wrist in the XR frame [m]
CAMERA_RGB = (30, 160, 60)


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
        self._sub = session.declare_subscriber(keys.operator_hand, self._add)

    def _add(self, sample) -> None:
        with self._lock:
            self.msgs.append(OperatorHand.decode(sample.payload.to_bytes()))

    def last(self) -> OperatorHand:
        with self._lock:
            return self.msgs[-1]

    def close(self) -> None:
        self._sub.undeclare()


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
    with teleop() as (server, session, rec, port):
        src = _source(tmp_path)
        proxy = TcpProxy(upstream_port=src.server.port).start()  # the "Wi-Fi" between headset and shim
        hands = HandLog(session, server.keys)
        try:
            with client(port, src), PageBrowser(_page_url(proxy.port, src), tmp_path / "profile",
                                                window=(900, 800)) as page:
                page.wait_js("window.webxrApp && window.webxrApp.state.connected", timeout_s=60, what="page link")
                time.sleep(0.5)
                assert server.arbiter.state[:2] == ("hold", None)  # no hand yet: the client has not asked for control
                # Engage with a left pinch-and-hold; the robot does not move on engaging.
                before = rec.last_setpoint().flange_position.copy()
                page.play(pinch_hold(0.0, right0))
                wait_for(lambda: server.arbiter.state[1] == "operator-1", timeout_s=10, what="control")
                wait_for(lambda: src.gesture.engaged, timeout_s=10, what="pinch engages")
                wait_for(lambda: hands.msgs and hands.last().engaged, what="engaged on the wire")
                time.sleep(0.5)
                anchor = rec.last_setpoint()
                assert np.linalg.norm(anchor.flange_position - before) < 1e-3
                # Move the hand: the set-point follows, in robot axes, position and orientation.
                page.play([{"t": 0, "right": right0, "left": open_l}, {"t": 1.0, "right": right1, "left": open_l}])
                time.sleep(3.0)
                sp = rec.last_setpoint()
                expected = anchor.flange_position + R_XR_TO_ROBOT @ d1  # (0.06, 0.04, 0.05)
                assert np.linalg.norm(sp.flange_position - expected) < 2e-3, (sp.flange_position, expected)
                R = R_XR_TO_ROBOT
                turn = R @ _rot_xr(q1) @ _rot_xr(q0).T @ R.T  # the hand's turn, in robot axes
                err = _angle_deg(_rot_setpoint(sp.flange_quaternion), turn @ _rot_setpoint(anchor.flange_quaternion))
                assert err < 1.5, err
                # What went on the wire: the wrist pose in the XR frame, page-computed flexion, a recent timestamp.
                m = hands.last()
                assert m.frame == "openxr" and m.engaged
                np.testing.assert_allclose(m.wrist_position, P0 + d1, atol=1e-4)
                assert _angle_deg(_rot_xr(m.wrist_quaternion), _rot_xr(q1)) < 0.1
                pts = np.array(right1["joints"]).reshape(25, 7)[:, :3]
                np.testing.assert_allclose(m.flexion, handmath.flexion(pts), atol=0.01)
                assert 0.4 < m.flexion[1] < 0.6
                assert 0 <= time.time_ns() - m.t_ns < 1e9
                assert sp.q[9] == pytest.approx(m.flexion[1] * 1.47, abs=0.05)  # index finger joint [rad]
                # Cut the link (both ends reset, reconnections refused); the hand keeps moving meanwhile.
                frozen = rec.last_setpoint().flange_position.copy()
                proxy.cut_all()
                proxy.refuse(True)
                page.play([{"t": 0, "right": right1, "left": open_l}, {"t": 1.0, "right": right2, "left": open_l}])
                wait_for(lambda: not src.connected, timeout_s=5, what="the shim sees the drop")
                time.sleep(1.5)
                held = [s.flange_position for s in rec.setpoints_since(time.monotonic() - 1.0)]
                assert held and max(np.linalg.norm(p - frozen) for p in held) < 1e-3  # the server holds
                assert not hands.last().engaged
                assert page.evaluate("window.webxrApp.state.connected") is False
                # The link comes back: the page reconnects by itself, still disengaged; nothing moves.
                proxy.refuse(False)
                wait_for(lambda: src.stats.connects == 2, timeout_s=15, what="the page reconnects")
                time.sleep(0.5)
                assert not src.gesture.engaged
                assert np.linalg.norm(rec.last_setpoint().flange_position - frozen) < 1e-3
                # Engage again where the hand is now: no jump; then motion is relative to here.
                t_engage = time.monotonic()
                page.play(pinch_hold(0.0, right2))
                wait_for(lambda: src.gesture.engaged, timeout_s=10, what="engaged again")
                time.sleep(0.7)
                after = [s.flange_position for s in rec.setpoints_since(t_engage)]
                assert after and max(np.linalg.norm(p - frozen) for p in after) < 1e-3
                d3 = np.array([0.0, 0.04, 0.0])  # 4 cm up
                right3 = hand_input(half, np.array(right2["joints"][:3]) + d3, q1)
                page.play([{"t": 0, "right": right2, "left": open_l}, {"t": 0.5, "right": right3, "left": open_l}])
                time.sleep(2.0)
                expected = frozen + R_XR_TO_ROBOT @ d3
                assert np.linalg.norm(rec.last_setpoint().flange_position - expected) < 2e-3
                assert page.evaluate("window.webxrApp.stats.errors.length") == 0
        finally:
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
            page.wait_js("window.webxrApp && window.webxrApp.state.connected", timeout_s=60, what="page link")
            page.play([{"t": 0, "right": released, "left": None}, {"t": 0.3, "right": released, "left": None},
                       {"t": 0.31, "right": squeezed, "left": None}])
            wait_for(lambda: (s := src.sample(0)) is not None and s.engaged, timeout_s=10, what="grip engages")
            time.sleep(0.5)
            s = src.sample(0)
            np.testing.assert_allclose(s.wrist_position, pose[:3], atol=1e-4)
            np.testing.assert_allclose(s.flexion, 0.3, atol=0.01)  # the trigger closes every finger
            assert src.mode == "controller"
            page.wait_js("window.webxrApp.state.control === 'operator/op-x' && window.webxrApp.state.engaged",
                         what="status on the page")
            page.wait_js("window.webxrApp.renderer.stats.cameraUploads > 0", what="camera on the panel")
            assert page.evaluate("document.getElementById('camera').naturalWidth") == 320
            assert page.evaluate("window.webxrApp.state.forces") == forces
            pulses = page.wait_js("window.webxrSim.sources['right-controller'].pulses", what="vibration")
            assert pulses[-1][0] == pytest.approx(0.6) and pulses[-1][1] > 0
            assert page.evaluate("window.webxrApp.state.mode") == "controller"
            time.sleep(0.5)  # a few rendered frames with the camera texture
            png = page.screenshot()
            rect = page.evaluate("(() => { const r = document.getElementById('view').getBoundingClientRect();"
                                 " return [r.left, r.top, r.width, r.height]; })()")
            grip_off = [{"t": 0, "right": dict(released, grip=0.0), "left": None}]
            page.play(grip_off)
            wait_for(lambda: not src.sample(0).engaged, what="grip released disengages")
        (tmp_path / "page.png").write_bytes(png)
        img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
        x, y, w, h = (int(v) for v in rect)
        view = img[y:y + h, x:x + w]
        on_panel = (np.abs(view - np.array(CAMERA_RGB)).max(axis=2) < 25).sum()
        # The camera panel as the WebGL view renders it (~140 x 105 px from the stand-in's viewpoint), not the <img>.
        assert on_panel > 8_000, on_panel
        assert src.stats.camera_frames > 0 and src.stats.haptics > 0
    finally:
        stop.set()
        feeder.join(2)
        src.close()
        shim.close()
        robot.close()
