"""Test helpers for the WebXR page: headless Chromium on the page (trusting the self-signed certificate) with a
DevTools-protocol `evaluate`, and key frames for the page's scripted XR stand-in (sim-xr.js) from synthetic hands.
"""

from __future__ import annotations

import json
import math
import time

import numpy as np

from clients.webxr import synthetic
from teleserver.viewer.headless import HeadlessChromium


class PageBrowser(HeadlessChromium):
    """HeadlessChromium with the DevTools protocol, trusting the page's self-signed certificate, and
    `evaluate(js)` returning the value of a JS expression (promises awaited)."""

    def __init__(self, url: str, user_data_dir, **kw) -> None:
        super().__init__(url, user_data_dir, devtools=True, **kw)
        self._ws = None
        self._id = 0

    @property
    def command(self) -> list[str]:
        cmd = super().command
        return [*cmd[:-1], "--ignore-certificate-errors", "--disable-quic", cmd[-1]]

    def evaluate(self, expression: str, timeout_s: float = 20.0):
        from websockets.sync.client import connect

        if self._ws is None:
            self._ws = connect(self.page_ws_url(timeout_s), max_size=None, open_timeout=timeout_s)
        self._id += 1
        self._ws.send(json.dumps({"id": self._id, "method": "Runtime.evaluate",
                                  "params": {"expression": expression, "returnByValue": True,
                                             "awaitPromise": True}}))
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            reply = json.loads(self._ws.recv(timeout=max(0.1, end - time.monotonic())))
            if reply.get("id") != self._id:
                continue
            result = reply.get("result", {})
            if "exceptionDetails" in result:
                raise RuntimeError(f"page exception: {result['exceptionDetails']}")
            return result.get("result", {}).get("value")
        raise TimeoutError(f"no answer to {expression[:80]!r}")

    def wait_js(self, expression: str, timeout_s: float = 20.0, what: str = ""):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            value = self.evaluate(expression)
            if value:
                return value
            time.sleep(0.05)
        raise AssertionError(f"timed out waiting for {what or expression}; log: {list(self.log)[-5:]}")

    def play(self, key_frames: list[dict]) -> None:
        """Replace the stand-in's script (times from now)."""
        self.evaluate(f"window.webxrSim.play({json.dumps(key_frames)}); true")

    def close(self, timeout_s: float = 5.0) -> None:
        if self._ws is not None:
            try:
                self._ws.close()
            except Exception:
                pass
            self._ws = None
        super().close(timeout_s)


def yaw_quat(angle_rad: float, axis=(0.0, 1.0, 0.0)) -> list[float]:
    """Quaternion (x, y, z, w) of a rotation by angle about axis."""
    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    s = math.sin(angle_rad / 2)
    return [a[0] * s, a[1] * s, a[2] * s, math.cos(angle_rad / 2)]


def hand_input(shape, position, quaternion=(0, 0, 0, 1), left: bool = False) -> dict:
    joints = synthetic.hand_joints(shape, position, quaternion, left=left)
    return {"kind": "hand", "joints": [round(float(x), 6) for x in joints.reshape(-1)]}


LEFT_AT = (-0.25, 1.0, -0.3)  # the left hand, out of the way, in the XR frame [m]


def pinch_hold(t0: float, right: dict, hold_s: float = 1.0) -> list[dict]:
    """Key frames: the left hand open for 0.2 s from t0, then pinching for hold_s (toggles the clutch once), then
    open again; the right hand stays at `right`."""
    open_l = hand_input(synthetic.open_hand(), LEFT_AT, left=True)
    pinch_l = hand_input(synthetic.pinch(), LEFT_AT, left=True)
    t1 = t0 + 0.2
    return [{"t": t0, "right": right, "left": open_l}, {"t": t1, "right": right, "left": open_l},
            {"t": t1 + 0.01, "right": right, "left": pinch_l}, {"t": t1 + hold_s, "right": right, "left": pinch_l},
            {"t": t1 + hold_s + 0.01, "right": right, "left": open_l}]
