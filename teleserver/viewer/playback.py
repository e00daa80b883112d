"""The recording source: a recorded episode played back in the viewer, with no Zenoh at all.

The file is read once (`read_recording`, truncated files included); each stream becomes a time-sorted track.
The playback clock (position, speed, play / pause, seek) is driven from the GUI (viser's callback threads) and read
by the render thread, under one lock. A snapshot at position t holds, per stream, the last message logged at or
before t, rebuilt as its protocol message (`replay.rebuild`) only when the shown message changes.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from teleproto.messages import Message, ProtocolError
from teleserver.recording import topics as T
from teleserver.recording.reader import RecordedMessage, read_recording
from teleserver.recording.replay import SERVER_TOPICS, rebuild
from teleproto.slots import Stamped
from teleserver.viewer.sources import SetpointHistory, Snapshot, ViewerSource

SPEEDS = (0.1, 0.25, 0.5, 1.0, 2.0, 4.0)
_STREAM = {T.SETPOINT.name: "setpoint", T.ROBOT_STATE.name: "state", T.HAPTICS.name: "haptics",
           T.STATUS.name: "status"}


@dataclass
class _Track:
    """One recorded stream: log times [ns from the first message] (sorted) and messages; the one shown now and
    its version. The shown value's `received_ns` is its absolute log time."""

    t_ns: np.ndarray
    messages: list[RecordedMessage]
    shown: int = -1  # index of the message in the last snapshot (-1: none yet)
    version: int = 0  # +1 whenever `shown` changes, so the render thread re-applies it
    value: Stamped[Message] | None = None
    rejected: int = 0

    def at(self, t_ns: int) -> Stamped[Message] | None:
        i = int(np.searchsorted(self.t_ns, t_ns, side="right")) - 1
        if i < 0:
            self.shown, self.value = -1, None
            return None
        if i != self.shown:
            self.shown = i
            self.version += 1
            try:
                m = self.messages[i]
                self.value = Stamped(rebuild(m), m.log_time_ns, self.version)
            except (ProtocolError, KeyError, ValueError, OSError):
                self.rejected += 1  # keep showing the previous value
        return self.value


@dataclass
class _Clock:
    """Playback position in ns from the first message: position = anchor + (now - wall_anchor) * speed."""

    end_ns: int
    now: Callable[[], float]
    speed: float = 1.0
    loop: bool = False
    playing: bool = False
    anchor_ns: int = 0
    wall_anchor: float = field(default=0.0)

    def position(self) -> int:
        if not self.playing:
            return self.anchor_ns
        pos = self.anchor_ns + int((self.now() - self.wall_anchor) * self.speed * 1e9)
        if pos <= self.end_ns:
            return pos
        if self.loop and self.end_ns > 0:
            return pos % self.end_ns
        self.playing, self.anchor_ns = False, self.end_ns  # ran off the end: stop there
        return self.end_ns

    def rebase(self, anchor_ns: int) -> None:
        self.anchor_ns, self.wall_anchor = min(max(anchor_ns, 0), self.end_ns), self.now()


class RecordingSource(ViewerSource):
    """Plays `path` (a .mcap recording) at `speed`, paused at `start_s` until `play()` (or `autoplay`).

    Positions are seconds from the recording's first message (any stream). `clock`: a monotonic clock in s
    (tests pass a fake one).
    """

    kind = "recording"

    def __init__(self, path: str | Path, *, speed: float = 1.0, loop: bool = False, start_s: float = 0.0,
                 autoplay: bool = False, cameras: bool = True, clock: Callable[[], float] = time.monotonic) -> None:
        self.path = Path(path)
        topics = set(SERVER_TOPICS)
        if cameras:
            topics |= {t for t in read_recording(self.path, topics=set()).channels if t.startswith("/camera/")}
        rec = read_recording(self.path, topics=topics)
        if not rec.messages:
            raise ValueError(f"{self.path}: no set-point, state, haptics, status or camera messages to play")
        self.truncated_error = rec.truncated_error
        by_topic: dict[str, list[RecordedMessage]] = {}
        for m in sorted(rec.messages, key=lambda m: m.log_time_ns):
            by_topic.setdefault(m.topic, []).append(m)
        self.t0_ns = min(ms[0].log_time_ns for ms in by_topic.values())
        self._tracks = {topic: _Track(np.array([m.log_time_ns - self.t0_ns for m in ms], dtype=np.int64), ms)
                        for topic, ms in by_topic.items()}
        sp = by_topic.get(T.SETPOINT.name, [])
        self._sp_t = np.array([m.log_time_ns - self.t0_ns for m in sp], dtype=np.int64)
        self._sp_q = np.array([m.data["q"] for m in sp], dtype=float).reshape(len(sp), -1)
        end = max(int(tr.t_ns[-1]) for tr in self._tracks.values())
        self._lock = threading.Lock()
        self._clock = _Clock(end_ns=end, now=clock, speed=1.0, loop=loop)
        self.set_speed(speed)
        self.seek(start_s)
        if autoplay:
            self.play()

    # -- the Playback protocol (GUI threads, tests) -------------------------------------------------------------
    @property
    def duration_s(self) -> float:
        return self._clock.end_ns / 1e9

    @property
    def position_s(self) -> float:
        with self._lock:
            return self._clock.position() / 1e9

    @property
    def playing(self) -> bool:
        with self._lock:
            self._clock.position()  # may stop at the end
            return self._clock.playing

    @property
    def speed(self) -> float:
        return self._clock.speed

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(sorted(t.split("/")[-1] for t in self._tracks if t.startswith("/camera/")))

    def play(self) -> None:
        with self._lock:
            pos = self._clock.position()
            if pos >= self._clock.end_ns and not self._clock.loop:
                pos = 0  # play again from the start
            self._clock.rebase(pos)
            self._clock.playing = True

    def pause(self) -> None:
        with self._lock:
            self._clock.rebase(self._clock.position())
            self._clock.playing = False

    def seek(self, position_s: float) -> None:
        with self._lock:
            self._clock.rebase(int(round(position_s * 1e9)))

    def set_speed(self, speed: float) -> None:
        if not 0.01 <= speed <= 100:
            raise ValueError(f"speed must be in [0.01, 100], got {speed}")
        with self._lock:
            self._clock.rebase(self._clock.position())
            self._clock.speed = float(speed)

    # -- the render thread -----------------------------------------------------------------------------------
    def _position_ns(self) -> int:
        with self._lock:
            return self._clock.position()

    def snapshot(self) -> Snapshot:
        t = self._position_ns()
        tracks = self._tracks

        def at(topic: str):  # type: ignore[no-untyped-def]
            tr = tracks.get(topic)
            return None if tr is None else tr.at(t)

        cams = {}
        for topic in tracks:
            if topic.startswith("/camera/") and (item := at(topic)) is not None:
                cams[topic.split("/")[-1]] = item
        return Snapshot(setpoint=at(T.SETPOINT.name), state=at(T.ROBOT_STATE.name), haptics=at(T.HAPTICS.name),
                        status=at(T.STATUS.name), cameras=cams)  # type: ignore[arg-type]

    def setpoint_history(self, window_s: float) -> SetpointHistory:
        """Set-points logged in (position - window_s, position], on the recording's log clock (absolute ns)."""
        t = self._position_ns()
        hi = int(np.searchsorted(self._sp_t, t, side="right"))
        lo = int(np.searchsorted(self._sp_t, t - int(window_s * 1e9), side="right"))
        return SetpointHistory(self._sp_t[lo:hi] + self.t0_ns, self._sp_q[lo:hi])

    def setpoint_at(self, position_s: float) -> np.ndarray | None:
        """The recorded set-point q (13,) shown at `position_s` (the last one logged at or before it)."""
        i = int(np.searchsorted(self._sp_t, int(round(position_s * 1e9)), side="right")) - 1
        return None if i < 0 else self._sp_q[i].copy()

    def counts(self) -> dict[str, int]:
        """Messages stepped through per stream, named as the live source names them."""
        return {_STREAM.get(topic, topic.strip("/").replace("/", ".")): tr.version
                for topic, tr in self._tracks.items()}
