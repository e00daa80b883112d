"""WebXR headset source: the headset's browser opens the page this source serves (HTTPS), and streams hand joints
or controller poses over a WebSocket; the newest one becomes a `HandSample`.

Per page frame (on the WebXR server's thread):
- the right hand drives: its wrist joint (or the right controller's grip pose) is the wrist pose, in the session's
  reference space, which has OpenXR's axes (+X right, +Y up, -Z forward, metres): it goes out with frame "openxr"
  and the server applies the change of basis (`openxr_to_robot`) and the clutch, as for any headset client;
- finger flexion and thumb abduction from the 25 joints (clients.webxr.hand), or the trigger for every finger
  with a controller;
- the clutch from the gesture (left-hand pinch-and-hold toggles; controller grip is a dead-man switch);
- a low-pass on pose and fingers (clients.webxr.smoothing: a constant-velocity motion lags by tau, 30 ms);
- the sample's timestamp is the page's frame time moved onto this machine's clock (ping / pong offset).
A dropped WebSocket disengages at once (disengaged samples for `release_s`, then nothing: the server holds) and
resets the gesture, so after a reconnection the operator engages again and the server re-anchors: no jump. A page
that stops sending (a stalled link) is treated the same after `max_age_s`.
With `attach(session, keys)` (TeleClient calls it) the page also gets the robot's camera, haptics and status.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field, replace

import numpy as np
import zenoh

from clients.sources import HandSample
from clients.webxr import hand as handmath
from clients.webxr.gesture import EngageGesture, GestureConfig
from clients.webxr.messages import XRFrame
from clients.webxr.server import WebXRServer, WebXRServerConfig
from clients.webxr.smoothing import PoseSmoother, SmoothingConfig
from teleproto.keys import Keys, validate_name
from teleproto.messages import CameraFrameMsg, HapticCommand, ProtocolError, ServerStatus


@dataclass(frozen=True)
class WebXRSourceConfig:
    """max_age_s: a page frame older than this is stale; release_s: how long disengaged samples go out after a
    drop or a stall before the source goes silent; camera: the robot camera shown on the page's panel."""

    server: WebXRServerConfig = field(default_factory=WebXRServerConfig)
    hand: handmath.HandMathConfig = field(default_factory=handmath.HandMathConfig)
    smoothing: SmoothingConfig = field(default_factory=SmoothingConfig)
    gesture: GestureConfig = field(default_factory=GestureConfig)
    max_age_s: float = 0.25
    release_s: float = 0.5
    camera: str = "front"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_age_s) and 0.02 <= self.max_age_s <= 5):
            raise ValueError(f"max_age_s must be in [0.02, 5] s, got {self.max_age_s}")
        if not (math.isfinite(self.release_s) and 0 <= self.release_s <= 5):
            raise ValueError(f"release_s must be in [0, 5] s, got {self.release_s}")
        validate_name(self.camera, "camera")


@dataclass
class WebXRStats:
    frames: int = 0
    connects: int = 0
    disconnects: int = 0
    last_disconnect: str = ""
    haptics: int = 0
    camera_frames: int = 0
    rejected: int = 0  # malformed Zenoh messages (page messages are counted by the server's counters)


class WebXRSource:
    def __init__(self, config: WebXRSourceConfig | None = None) -> None:
        self.config = config or WebXRSourceConfig()
        self.stats = WebXRStats()
        self.gesture = EngageGesture(self.config.gesture)
        self._smoother = PoseSmoother(self.config.smoothing)
        self._lock = threading.Lock()
        self._latest: HandSample | None = None
        self._received_at = 0.0  # time.monotonic() of the newest frame
        self._release_until = 0.0  # after a drop: disengaged samples until then
        self._connected = False
        self.mode = "none"  # the right-hand input: "hands" | "controller" | "none" (never seen yet)
        self.tracked = False  # the right hand / controller is tracked in the newest frame
        self._t_s = 0.0
        self._status: ServerStatus | None = None
        self._haptic_latency_ms = math.nan
        self._subs: list = []
        self.server = WebXRServer(self.config.server, self).start()

    @property
    def url(self) -> str:
        return self.server.url

    @property
    def connected(self) -> bool:
        return self._connected

    # -- WebXRServer callbacks (its thread) ----------------------------------------------------------------
    def on_connect(self) -> None:
        with self._lock:
            self._connected = True
            self.stats.connects += 1
            self.gesture.reset()
            self._smoother.reset()

    def on_disconnect(self, reason: str) -> None:
        with self._lock:
            self._connected = False
            self.stats.disconnects += 1
            self.stats.last_disconnect = reason
            self.gesture.reset()
            self._smoother.reset()
            if self._latest is not None:
                self._latest = replace(self._latest, engaged=False)
            self._release_until = time.monotonic() + self.config.release_s

    def on_frame(self, frame: XRFrame, recv_ns: int, page_ns: int | None) -> None:
        t_ns = recv_ns if page_ns is None else min(page_ns, recv_ns)  # never in the future
        t_s = t_ns / 1e9
        right, left = frame.right, frame.left
        with self._lock:
            self.stats.frames += 1
            self._t_s = t_s
            if right is None:
                # Tracking lost: hold the robot (disengaged), keep the toggle for when the hand comes back (the
                # server re-anchors then: no jump). The left pinch still counts (it arms the gesture).
                self.tracked = False
                if self.mode == "hands":
                    left_pts = left.joints[:, :3] if left is not None and left.kind == "hand" else None
                    self.gesture.update_pinch(t_s, handmath.pinch_distance(left_pts) if left_pts is not None
                                              else None)
                if self._latest is not None:
                    self._latest = replace(self._latest, engaged=False)
                    self._received_at = time.monotonic()
                return
            self.tracked = True
            mode = "hands" if right.kind == "hand" else "controller"
            if mode != self.mode:  # another kind of input: engage deliberately again, do not blend across
                self.gesture.reset()
                self._smoother.reset()
                self.mode = mode
            if right.kind == "hand":
                pts = right.joints[:, :3]  # type: ignore[index]
                flex = handmath.flexion(pts, self.config.hand)
                abd = handmath.thumb_abduction(pts, self.config.hand)
                pinch = handmath.pinch_distance(left.joints[:, :3]) if left and left.kind == "hand" else None
                engaged = self.gesture.update_pinch(t_s, pinch)
            else:
                flex = np.full(5, right.trigger)
                abd = 0.6 + 0.3 * right.trigger  # toward opposition as the grasp closes
                engaged = self.gesture.update_grip(right.grip)
            wrist = right.wrist
            pos, quat, flex, abd = self._smoother.update(t_s, wrist[:3], wrist[3:], flex, abd)
            self._latest = HandSample(pos, quat, np.clip(flex, 0, 1), float(np.clip(abd, 0, 1)), engaged,
                                      "openxr", t_ns)
            self._received_at = time.monotonic()

    def page_status(self) -> dict:
        st = self._status
        with self._lock:
            engaged = bool(self._latest is not None and self._latest.engaged)
            pinch = self.gesture.progress(self._t_s)
        lat = st.latencies_ms.get("operator_to_command_p50") if st is not None else None
        mode = self.mode if self.tracked or self.mode == "none" else f"{self.mode} (not tracked)"
        return {"engaged": engaged, "mode": mode, "pinch": pinch,
                "control": f"{st.source}/{st.holder or '-'}" if st is not None else "no server status",
                "reason": st.message[:200] if st is not None else "",
                "haptic_latency_ms": None if math.isnan(self._haptic_latency_ms) else self._haptic_latency_ms,
                "operator_to_command_ms": lat}

    # -- HandSource ------------------------------------------------------------------------------------------
    def sample(self, t: float) -> HandSample | None:
        now = time.monotonic()
        with self._lock:
            s = self._latest
            if s is None:
                return None
            age = now - self._received_at
            if self._connected and age <= self.config.max_age_s:
                return s
            if not self._connected and now > self._release_until:
                return None
            if self._connected and age > self.config.max_age_s + self.config.release_s:
                return None
            return replace(s, engaged=False) if s.engaged else s

    def close(self) -> None:
        self.detach()
        self.server.stop()

    # -- feedback to the page (Zenoh's threads: hand over, never block) -------------------------------------
    def attach(self, session: zenoh.Session, keys: Keys) -> None:
        """Subscribe to the server's haptics, status and camera, and forward them to the page."""
        self._subs = [session.declare_subscriber(keys.haptics, self._on_haptics),
                      session.declare_subscriber(keys.status, self._on_status),
                      session.declare_subscriber(keys.camera(self.config.camera), self._on_camera)]

    def detach(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._subs = []

    def _on_haptics(self, sample: zenoh.Sample) -> None:
        try:
            h = HapticCommand.decode(sample.payload.to_bytes())
        except ProtocolError:
            self.stats.rejected += 1
            return
        self.stats.haptics += 1
        self._haptic_latency_ms = (time.time_ns() - h.state_t_ns) / 1e6
        self.server.push_haptics([round(float(x), 3) for x in h.forces], [round(float(x), 3) for x in h.duty])

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            self._status = ServerStatus.decode(sample.payload.to_bytes())
        except ProtocolError:
            self.stats.rejected += 1

    def _on_camera(self, sample: zenoh.Sample) -> None:
        try:
            f = CameraFrameMsg.decode(sample.payload.to_bytes())
        except ProtocolError:
            self.stats.rejected += 1
            return
        self.stats.camera_frames += 1
        self.server.push_camera(f.jpeg)
