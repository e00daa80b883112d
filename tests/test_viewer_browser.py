"""The viewer in a real browser: headless Chromium (software WebGL) loads the page served on 127.0.0.1.

Skipped where Debian's `chromium` is not installed (`apt-get install chromium`; or set CHROMIUM=/path/to/it).
The capture goes over the DevTools protocol (see teleserver/viewer/headless.py for why not `--screenshot
--virtual-time-budget`), repeated until the page shows what it must (software WebGL renders slowly, and more slowly
on a loaded machine): no fixed wait.
The scene is fed by an in-memory source (fixed set-point, state, forces, status and two solid-colour camera
frames), so the page shows something known without a simulator competing for the CPU.
"""

from __future__ import annotations

import io
import time

import numpy as np
import pytest

pytest.importorskip("viser", reason="the viewer needs viser (pip install 'viser>=1.1.1,<1.2')")

from PIL import Image  # noqa: E402

from teleproto.messages import (CameraFrameMsg, HapticCommand, RobotStateMsg,  # noqa: E402
                                          ServerStatus, TwinSetpoint)
from teleserver.robot.robot import HOME  # noqa: E402
from teleproto.slots import Stamped  # noqa: E402
from teleserver.viewer import ViewerConfig  # noqa: E402
from teleserver.viewer.app import Viewer  # noqa: E402
from teleserver.viewer.headless import HeadlessChromium, find_chromium  # noqa: E402
from teleserver.viewer.sources import SetpointHistory, Snapshot, ViewerSource  # noqa: E402
from test_teleop_e2e import SPAWN_WAIT_S, WAIT_S, wait_for  # noqa: E402

CHROMIUM = find_chromium()
pytestmark = [pytest.mark.realtime,
              pytest.mark.skipif(CHROMIUM is None, reason="no Chromium at /usr/bin/chromium (Debian: apt-get install "
                                                          "chromium; or set CHROMIUM=/path/to/chrome)")]
FRONT_RGB = (40, 90, 160)  # the fake front camera's colour


def _jpeg(rgb: tuple[int, int, int]) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", (320, 240), rgb).save(buf, format="JPEG", quality=90)
    return buf.getvalue()


class StillSource(ViewerSource):
    """One fixed frame of everything: the set-point twin bent forward, the measured robot at home."""

    kind = "still"

    def __init__(self) -> None:
        now = time.time_ns()
        self.q_set = HOME.copy()
        self.q_set[[1, 3]] += (0.4, -0.35)
        cams = {name: Stamped(CameraFrameMsg(camera=name, width=320, height=240, jpeg=_jpeg(rgb),
                                             capture_t_ns=now), now, 1)
                for name, rgb in (("front", FRONT_RGB), ("wrist", (170, 100, 40)))}
        forces = np.array([1.0, 2.5, 4.0, 0.0, 8.0])
        self._snap = Snapshot(
            setpoint=Stamped(TwinSetpoint(q=self.q_set, source="operator", tick=1, flange_position=[0.4, 0, 0.3],
                                          flange_quaternion=[1, 0, 0, 0]), now, 1),
            state=Stamped(RobotStateMsg(q=HOME, dq=np.zeros(13), motor_values=np.zeros(6), fingertip_forces=forces,
                                        state_t_ns=now, objects={"block": np.array([0.45, -0.06, 0.02, 1, 0, 0, 0]),
                                                                 "basket": np.array([0.42, 0.26, 0, 1, 0, 0, 0])}),
                          now, 1),
            haptics=Stamped(HapticCommand(forces=forces, duty=forces / 10, state_t_ns=now), now, 1),
            status=Stamped(ServerStatus(source="operator", holder="operator-1", rates_hz={"tick": 120.0},
                                        latencies_ms={}, counters={}, message="operator-1 engaged"), now, 1),
            cameras=cams)

    def snapshot(self) -> Snapshot:
        return self._snap

    def setpoint_history(self, window_s: float) -> SetpointHistory:
        return SetpointHistory(np.array([self._snap.setpoint.received_ns]), self.q_set[None])


def check_page(png: bytes) -> None:
    """What the rendered page must show (raises AssertionError saying what is missing)."""
    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    h, w, _ = img.shape
    # (a) not blank: varied pixels, many colours (a blank or error page is one or two colours).
    assert img.std() > 20, img.std()
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 500
    # The 3D view (between the camera panel and the control panel) has content, not a flat background.
    scene = img[h // 4: 3 * h // 4, int(0.4 * w): int(0.7 * w)]
    assert scene.std() > 10 and len(np.unique(scene.reshape(-1, 3), axis=0)) > 100
    # The front camera's frame is on screen (its solid colour fills its image element).
    near_front = (np.abs(img - np.array(FRONT_RGB)).max(axis=2) < 20).sum()
    assert near_front > 10_000, near_front


def shows_the_page(png: bytes) -> bool:
    try:
        check_page(png)
    except AssertionError:
        return False
    return True


def test_headless_chromium_renders_the_viewer_and_is_seen_as_a_client(tmp_path):
    with Viewer(ViewerConfig(port=0, host="127.0.0.1"), StillSource()) as viewer:
        assert viewer.url.startswith("http://127.0.0.1:")
        assert len(viewer.server.get_clients()) == 0
        with HeadlessChromium(viewer.url, tmp_path / "profile", window=(1280, 800), devtools=True) as browser:
            # (b) the viewer sees the browser connect
            wait_for(lambda: len(viewer.server.get_clients()) >= 1 or not browser.alive(), SPAWN_WAIT_S,
                     "the browser to connect")
            assert len(viewer.server.get_clients()) == 1, list(browser.log)[-10:]
            # Captures until the page shows what it must (the scene and the camera panel rendered).
            shots: list[bytes] = []
            try:
                wait_for(lambda: (shots.append(browser.screenshot()), shows_the_page(shots[-1]))[1], SPAWN_WAIT_S,
                         "the rendered page")
            except AssertionError:
                pass  # (the checks below say what is missing)
            png = shots[-1]
        (tmp_path / "viewer.png").write_bytes(png)
        # and leave when it closes
        wait_for(lambda: not viewer.server.get_clients(), WAIT_S, "the browser's connection to go")
        assert len(viewer.server.get_clients()) == 0
    check_page(png)
