"""The live source: an ordinary Zenoh client of a running server, with no special powers.

Threads:
- Zenoh's callback threads run `_on_*`: decode + validate, drop stale samples by sequence number, put the message
  into a latest-value slot (and the set-point into a short history). Nothing heavy: no JPEG decoding, no viser.
- A heartbeat thread publishes a Heartbeat (role "viewer") at `heartbeat_hz`; the liveliness token
  `alive/viewer/<client_id>` is declared for as long as the source runs.
- `control` / `record` block on one Zenoh query (up to `request_timeout_s`): viser's callback pool calls them.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Callable, TypeVar

import numpy as np
import zenoh

from teleproto.keys import Keys, parse_key
from teleproto.messages import (CameraFrameMsg, ControlReply, ControlRequest, HapticCommand, Heartbeat,
                                          Message, ProtocolError, RecordReply, RobotStateMsg, SequenceTracker,
                                          Sequencer, ServerStatus, TwinSetpoint)
from teleserver.recording.client import request_record
from teleserver.timing import SYSTEM_CLOCK, Clock, Pacer
from teleproto.session import open_session
from teleproto.slots import Counters, LatestSlot
from teleserver.viewer.config import ViewerConfig
from teleserver.viewer.sources import SetpointHistory, Snapshot, ViewerSource

log = logging.getLogger(__name__)
M = TypeVar("M", bound=Message)
_HISTORY_LEN = 600  # set-points kept for the lag measure: 5 s at 120 Hz


class LiveSource(ViewerSource):
    """Newest set-point, robot state, haptics, status and camera frames of `tele/<robot>/`, plus control requests.

    `session`: an open Zenoh session to share (tests); by default the source opens its own from
    `config.transport` on `start()` and closes it on `close()`. `clock`: the heartbeat thread's pacing (a FakeClock
    in tests); reception timestamps stay on the wall clock, like the slots' own.
    """

    kind = "live"

    def __init__(self, config: ViewerConfig, session: zenoh.Session | None = None, clock: Clock = SYSTEM_CLOCK) -> None:
        self.config = config
        self.clock = clock
        self.client_id = config.client_id
        self.keys = Keys(config.robot)
        self._session = session
        self._owns_session = session is None
        self._decls: list[object] = []
        self._token: object | None = None
        self._stop = threading.Event()
        self._hb_thread: threading.Thread | None = None
        self._started = False
        self._reply_holder: str | None = None  # the holder named in the last control reply
        self._lock = threading.Lock()  # trackers, history, camera slots
        self._trackers: dict[str, SequenceTracker] = {}
        self._history: deque[tuple[int, np.ndarray]] = deque(maxlen=_HISTORY_LEN)
        self.setpoint: LatestSlot[TwinSetpoint] = LatestSlot()
        self.state: LatestSlot[RobotStateMsg] = LatestSlot()
        self.haptics: LatestSlot[HapticCommand] = LatestSlot()
        self.status: LatestSlot[ServerStatus] = LatestSlot()
        self.cameras: dict[str, LatestSlot[CameraFrameMsg]] = {}
        self.counters = Counters()  # received.<stream>, rejected.<stream>, stale.<stream>

    # -- lifecycle ---------------------------------------------------------------------------------------------
    def start(self) -> None:
        if self._started:
            return
        self._started = True
        if self._session is None:
            self._session = open_session(self.config.transport)
        s, k = self._session, self.keys
        self._token = s.liveliness().declare_token(k.liveliness("viewer", self.client_id))
        self._hb_pub = s.declare_publisher(k.heartbeat(self.client_id))
        self._decls = [
            s.declare_subscriber(k.setpoint, self._on_setpoint),
            s.declare_subscriber(k.robot_state, self._handler("state", RobotStateMsg, self.state)),
            s.declare_subscriber(k.haptics, self._handler("haptics", HapticCommand, self.haptics)),
            s.declare_subscriber(k.status, self._handler("status", ServerStatus, self.status)),
        ]
        if self.config.cameras:
            self._decls.append(s.declare_subscriber(k.camera_any, self._on_camera))
        self._hb_thread = threading.Thread(target=self._heartbeat_loop, name="viewer-heartbeat", daemon=True)
        self._hb_thread.start()

    def close(self) -> None:
        if not self._started or self._stop.is_set():
            return
        self._stop.set()
        if self._hb_thread is not None:
            self._hb_thread.join(2.0)
        try:
            st = self.status.latest()
            if self.client_id in (self._reply_holder, st.value.holder if st else None):
                self.control("disengage")  # never leave a departed viewer holding control
        finally:
            for d in self._decls:
                d.undeclare()  # type: ignore[attr-defined]
            self._hb_pub.undeclare()
            if self._token is not None:
                self._token.undeclare()  # type: ignore[attr-defined]
            if self._owns_session and self._session is not None:
                self._session.close()
                self._session = None

    # -- Zenoh callbacks (Zenoh's threads: decode, check, hand off; never block) ---------------------------------
    def _fresh(self, stream: str, msg: Message) -> bool:
        """Newer than the last accepted message of this stream (reordered / duplicated samples are dropped)."""
        with self._lock:
            fresh = self._trackers.setdefault(stream, SequenceTracker()).observe(msg.seq, msg.t_ns)
        if not fresh:
            self.counters.add(f"stale.{stream}")
        return fresh

    def _decode(self, stream: str, cls: type[M], sample: zenoh.Sample) -> M | None:
        try:
            msg = cls.decode(sample.payload.to_bytes())
        except ProtocolError as e:
            self.counters.add(f"rejected.{stream}")
            log.debug("dropped %s: %s", stream, e)
            return None
        if not self._fresh(stream, msg):
            return None
        self.counters.add(f"received.{stream}")
        return msg

    def _handler(self, stream: str, cls: type[M], slot: LatestSlot[M]) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            msg = self._decode(stream, cls, sample)
            if msg is not None:
                slot.put(msg)

        return on_sample

    def _on_setpoint(self, sample: zenoh.Sample) -> None:
        msg = self._decode("setpoint", TwinSetpoint, sample)
        if msg is None:
            return
        self.setpoint.put(msg)
        with self._lock:
            self._history.append((time.time_ns(), msg.q))

    def _on_camera(self, sample: zenoh.Sample) -> None:
        info = parse_key(str(sample.key_expr))
        msg = self._decode(f"camera.{info.args[0] if info and info.args else '?'}", CameraFrameMsg, sample)
        if msg is None:
            return
        if info is None or not info.args or info.args[0] != msg.camera:
            self.counters.add("rejected.camera")  # the key's camera and the payload's must agree
            return
        with self._lock:
            slot = self.cameras.get(msg.camera)
            if slot is None:
                slot = self.cameras[msg.camera] = LatestSlot()
        slot.put(msg)

    # -- heartbeat (its own thread) ----------------------------------------------------------------------------
    def _heartbeat_loop(self) -> None:
        seq, pacer = Sequencer(), Pacer(self.config.heartbeat_hz, self.clock)
        while not self._stop.is_set():
            try:
                self._hb_pub.put(Heartbeat(client_id=self.client_id, role="viewer", seq=seq.next()).encode())
            except Exception:  # a closing session: the loop ends with the stop event
                log.debug("heartbeat failed", exc_info=True)
            pacer.wait(self._stop)

    # -- render thread ---------------------------------------------------------------------------------------
    def snapshot(self) -> Snapshot:
        with self._lock:
            cams = {name: item for name, slot in self.cameras.items() if (item := slot.latest()) is not None}
        return Snapshot(setpoint=self.setpoint.latest(), state=self.state.latest(), haptics=self.haptics.latest(),
                        status=self.status.latest(), cameras=cams)

    def setpoint_history(self, window_s: float) -> SetpointHistory:
        with self._lock:
            items = list(self._history)
        if not items:
            return SetpointHistory.empty()
        t = np.fromiter((t for t, _ in items), dtype=np.int64, count=len(items))
        keep = t >= t[-1] - int(window_s * 1e9)
        return SetpointHistory(t[keep], np.array([q for (_, q), k in zip(items, keep) if k]))

    def counts(self) -> dict[str, int]:
        return {k.removeprefix("received."): v for k, v in self.counters.snapshot().items()
                if k.startswith("received.")}

    # -- requests (blocking: viser's callback threads or tests) --------------------------------------------------
    def control(self, action: str, source: str | None = None, operator_id: str = "") -> ControlReply | None:
        """Send a ControlRequest; the server's ControlReply, or None if no server answered in time."""
        if self._session is None:
            raise RuntimeError("LiveSource.start() first")
        req = ControlRequest(client_id=self.client_id, operator_id=operator_id or self.config.operator_id,
                             action=action, source=source)
        for reply in self._session.get(self.keys.control(self.client_id), payload=req.encode(),
                                       timeout=self.config.request_timeout_s):
            if reply.ok is None:
                continue
            try:
                r = ControlReply.decode(reply.ok.payload.to_bytes())
            except ProtocolError:
                self.counters.add("rejected.control_reply")
                continue
            self._reply_holder = r.holder
            return r
        return None

    def record(self, action: str, *, label: str | None = None, operator_id: str = "", notes: str = "",
               task: str = "pick_place") -> RecordReply | None:
        """Send a RecordRequest; the server's RecordReply, or None if no server answered in time."""
        if self._session is None:
            raise RuntimeError("LiveSource.start() first")
        return request_record(self._session, self.keys, self.client_id, action, label=label,
                              operator_id=operator_id, notes=notes, task=task,
                              timeout_s=self.config.request_timeout_s)
