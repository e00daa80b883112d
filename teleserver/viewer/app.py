"""The Viewer: a viser server showing one source (live Zenoh or a recording), updated by one render thread.

Threads:
- the render thread (`start()`; tests call `update()` themselves) runs at `update_hz`: it takes the source's
  newest values, applies only what changed to the scene and the GUI, all inside one `server.atomic()` batch.
  A burst of 120 Hz set-points therefore costs one ghost update per frame, and viser drops superseded updates.
- viser's thread pool runs the button callbacks, which call `control` / `record` / `play` / `seek` here.
- the source's own threads (Zenoh callbacks, heartbeat) only fill latest-value slots.
The viewer is meant to run in its own process (`teleserver view`, spawned by `teleserver serve`), so none of this
competes with the server's control loop for the GIL.
"""

from __future__ import annotations

import contextlib
import io
import logging
import threading
from collections import deque

import viser

from teleproto.messages import ControlReply, Message, ProtocolError, RecordReply, ServerStatus
from teleserver.server.stats import RateMeter, Rolling
from teleserver.timing import SYSTEM_CLOCK, Clock, Pacer
from teleproto.slots import Stamped
from teleserver.viewer.config import ViewerConfig
from teleserver.viewer.panels import ViewerPanels, format_control_reply, format_record_reply
from teleserver.viewer.scene import RobotScene
from teleserver.viewer.sources import Controls, Playback, ViewerSource
from teleserver.viewer.tracking import Tracking, tracking

log = logging.getLogger(__name__)
_TEXT_HZ = 4.0  # status / header markdown refresh rate
_RATE_WINDOW_S = 2.0


def _no_share_url(*_: object, **__: object) -> None:
    """Replaces ViserServer.request_share_url: a browser's share request must never open a public tunnel."""
    log.warning("viewer: share-URL request ignored (the viewer is never exposed through a public tunnel)")
    return None


class Viewer:
    """The browser viewer of one `source`. `server`: an existing ViserServer to draw into (else one is made on
    config.host:config.port). Use as a context manager, or `start()` / `close()`. `clock`: the render thread's
    pacing and the viewer's own rates and update costs (a FakeClock in tests)."""

    def __init__(self, config: ViewerConfig, source: ViewerSource, server: viser.ViserServer | None = None,
                 clock: Clock = SYSTEM_CLOCK) -> None:
        self.config = config
        self.clock = clock
        self.source = source
        if server is None:
            with contextlib.redirect_stdout(io.StringIO()):  # viser's banner; `url` (and `teleserver view`) say it
                server = viser.ViserServer(host=config.host, port=config.port, verbose=False)
        self.server = server
        self.server.request_share_url = _no_share_url  # type: ignore[method-assign]
        self.controls: Controls | None = source if isinstance(source, Controls) else None
        self.playback: Playback | None = source if isinstance(source, Playback) else None
        self.scene = RobotScene(self.server, config)
        self.panels = ViewerPanels(self.server, config, self, controls=self.controls is not None,
                                   playback=self.playback)
        self._applied: dict[str, int] = {}  # stream -> Stamped.count last applied
        self._camera_order: dict[str, int] = {}
        self.tracking: Tracking | None = None
        self.shown: dict[str, Message] = {}  # stream -> the message the scene / GUI shows now
        self.last_control_reply: ControlReply | None = None
        self.last_record_reply: RecordReply | None = None
        self.updates = 0  # render steps that pushed something
        self.update_ms = Rolling(600)
        self._update_rate = RateMeter(_RATE_WINDOW_S)
        self._counts: deque[tuple[float, dict[str, int]]] = deque()
        self._stats_lock = threading.Lock()
        self._text_next = 0.0
        self._status: ServerStatus | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False

    @property
    def url(self) -> str:
        return f"http://{self.config.host}:{self.server.get_port()}"

    # -- lifecycle ------------------------------------------------------------------------------------------------
    def start(self, render: bool = True) -> "Viewer":
        """Start the source and (unless `render` is False: tests call `update()` themselves) the render thread."""
        self.source.start()
        if render and self._thread is None:
            self._thread = threading.Thread(target=self._render_loop, name="viewer-render", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        try:
            self.source.close()
        finally:
            self.server.stop()

    def __enter__(self) -> "Viewer":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _render_loop(self) -> None:
        pacer = Pacer(self.config.update_hz, self.clock)  # resynchronises when it falls a whole period behind
        while not self._stop.is_set():
            try:
                self.update()
            except Exception:  # a bad frame must not stop the viewer
                log.exception("viewer update failed")
            pacer.wait(self._stop)

    # -- one render step (the render thread) ----------------------------------------------------------------------
    def _new(self, stream: str, item: Stamped | None) -> bool:
        if item is None or self._applied.get(stream) == item.count:
            return False
        self._applied[stream] = item.count
        return True

    def update(self) -> bool:
        """Apply the source's newest values to the scene and GUI (one batch). True if anything was sent."""
        t0_ns = self.clock.monotonic_ns()
        snap = self.source.snapshot()
        now = self.clock.monotonic_ns() * 1e-9
        sent = False
        with self.server.atomic():
            sp, st, hp = snap.setpoint, snap.state, snap.haptics
            if self._new("setpoint", sp):
                assert sp is not None
                self.scene.set_setpoint(sp.value.q, sp.value.flange_position, sp.value.flange_quaternion)
                self.shown["setpoint"] = sp.value
                sent = True
            hand = False
            if self._new("state", st):
                assert st is not None
                self.scene.set_measured(st.value.q, st.value.objects)
                self.shown["state"] = st.value
                self.tracking = tracking(self.source.setpoint_history(self.config.tracking_window_s),
                                         st.received_ns, st.value.q) or self.tracking
                self.panels.add_forces(st.received_ns / 1e9, st.value.fingertip_forces, now)
                hand = sent = True
            if self._new("haptics", hp):
                assert hp is not None
                self.shown["haptics"] = hp.value
                hand = sent = True
            if hand:
                self.panels.show_hand(None if st is None else st.value.fingertip_forces,
                                      None if hp is None else hp.value.duty)
            for name, frame in snap.cameras.items():
                if self._new(f"camera.{name}", frame):
                    self.panels.show_camera(frame.value, self._order_of)
                    self.shown[f"camera.{name}"] = frame.value
                    sent = True
            self._status = None if snap.status is None else snap.status.value
            if now >= self._text_next:
                self._text_next = now + 1.0 / _TEXT_HZ
                shown = self.shown.get("setpoint")
                self.panels.show_header(self._status, None if shown is None else shown.driver)
                self.panels.show_status(self._status, self.tracking, self.stats())
            if self.playback is not None:
                self.panels.show_playback(self.playback)
        if sent:
            self.updates += 1
            self._update_rate.tick(now)
            self.update_ms.add((self.clock.monotonic_ns() - t0_ns) * 1e-6)
        return sent

    def _order_of(self, camera: str) -> int:
        """Cameras in a stable order: front, wrist, then others by first appearance."""
        preferred = {"front": 0, "wrist": 1}
        return self._camera_order.setdefault(camera, preferred.get(camera, 2 + len(self._camera_order)))

    def stats(self) -> dict[str, float]:
        """The viewer's own figures: update rate and cost, input rates (2 s window), connected browsers."""
        now = self.clock.monotonic_ns() * 1e-9
        counts = self.source.counts()
        with self._stats_lock:  # the render thread and a stats printer may both ask
            self._counts.append((now, counts))
            while len(self._counts) > 2 and self._counts[1][0] <= now - _RATE_WINDOW_S:
                self._counts.popleft()
            t_old, old = self._counts[0]
        dt = now - t_old
        out: dict[str, float] = {"update_hz": self._update_rate.rate(now), "updates": float(self.updates),
                                 "clients": float(len(self.server.get_clients()))}
        out |= {f"update_ms_{k}": v for k, v in self.update_ms.percentiles().items()}
        for stream, n in counts.items():
            out[f"{stream}_hz"] = (n - old.get(stream, 0)) / dt if dt > 0 else float("nan")
        return out

    # -- actions (viser's callback threads, or tests) ---------------------------------------------------------------
    def control(self, action: str, source: str | None = None) -> ControlReply | None:
        """Send a ControlRequest as this viewer; the reply (also shown in the Control folder)."""
        if self.controls is None:
            raise RuntimeError("control requests need a live source")
        label = action if source is None else f"{action} {source}"
        if self.config.read_only:  # the buttons are disabled; a call from code is not sent either
            self.panels.show_control_reply(f"**{label}: not sent** - {self.config.read_only_reason()}")
            return None
        operator_id = self.panels.recording_fields()[0]
        reply = None
        try:
            reply = self.controls.control(action, source, operator_id)
            text = format_control_reply(label, reply, self.config.request_timeout_s)
        except (ProtocolError, ValueError) as e:  # e.g. an operator id that is too long
            text = f"**{label}: not sent** - {e}"
        except Exception as e:  # a closed session: say so instead of failing silently in the pool
            log.exception("control request failed")
            text = f"**{label}: failed** - {type(e).__name__}: {e}"
        self.last_control_reply = reply
        self.panels.show_control_reply(text)
        return reply

    def record(self, action: str, label: str | None = None) -> RecordReply | None:
        """Send a RecordRequest (start / stop / label / status) with the Recording folder's fields."""
        if self.controls is None:
            raise RuntimeError("record requests need a live source")
        operator_id, task, notes = self.panels.recording_fields()
        title = action if label is None else f"{action} {label}"
        if self.config.read_only:
            self.panels.show_record_reply(f"**{title}: not sent** - {self.config.read_only_reason()}")
            return None
        reply = None
        try:
            reply = self.controls.record(action, label=label, operator_id=operator_id, notes=notes, task=task)
            text = format_record_reply(title, reply, self.config.request_timeout_s)
        except (ProtocolError, ValueError) as e:  # a task name with spaces, notes too long, ...
            text = f"**{title}: not sent** - {e}"
        except Exception as e:
            log.exception("record request failed")
            text = f"**{title}: failed** - {type(e).__name__}: {e}"
        self.last_record_reply = reply
        self.panels.show_record_reply(text)
        return reply

    def _playback(self) -> Playback:
        if self.playback is None:
            raise RuntimeError("playback controls need a recording source")
        return self.playback

    def play(self) -> None:
        self._playback().play()

    def pause(self) -> None:
        self._playback().pause()

    def seek(self, position_s: float) -> None:
        self._playback().seek(position_s)

    def set_speed(self, speed: float) -> None:
        self._playback().set_speed(speed)
