"""Replaying a recording on Zenoh at its original timing (speed factor, loop, start / end times).

`teleserver replay FILE` publishes the server-side streams (set-point, robot state, haptics, cameras, status), so
viewers and tools see the episode as it happened; `teleclient --source replay` (clients/sources/replay.py) replays the operator's
hand into a live server, so a recorded operator drives the robot again. Messages are re-validated and re-stamped (t_ns = now,
so receivers' latency figures stay meaningful); sequence numbers are kept.
"""

from __future__ import annotations

import base64
import dataclasses
import io
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from teleproto.keys import Keys
from teleproto.messages import CameraFrameMsg, Message, ProtocolError, message_class
from teleserver.recording import topics as T
from teleserver.recording.reader import RecordedMessage, read_recording

# Recorded topic -> (key of the protocol, how to rebuild the message).
SERVER_TOPICS = (T.SETPOINT.name, T.ROBOT_STATE.name, T.HAPTICS.name, T.STATUS.name)


@dataclass(frozen=True)
class ReplayConfig:
    speed: float = 1.0  # 2.0 plays twice as fast
    loop: bool = False
    start_s: float = 0.0  # from the first message
    end_s: float | None = None
    cameras: bool = True

    def __post_init__(self) -> None:
        if not 0.01 <= self.speed <= 100:
            raise ValueError(f"speed must be in [0.01, 100], got {self.speed}")
        if self.start_s < 0 or (self.end_s is not None and self.end_s <= self.start_s):
            raise ValueError("need 0 <= start_s < end_s")


def _key(keys: Keys, topic: str) -> str:
    if topic == T.SETPOINT.name:
        return keys.setpoint
    if topic == T.ROBOT_STATE.name:
        return keys.robot_state
    if topic == T.HAPTICS.name:
        return keys.haptics
    if topic == T.STATUS.name:
        return keys.status
    if topic.startswith("/camera/"):
        return keys.camera(topic.split("/")[-1])
    raise KeyError(topic)


def rebuild(m: RecordedMessage) -> Message:
    """The protocol message a recorded JSON message came from, re-stamped now."""
    if m.topic.startswith("/camera/"):
        jpeg = base64.b64decode(m.data["data"])
        from PIL import Image

        w, h = Image.open(io.BytesIO(jpeg)).size  # reads the header only
        return CameraFrameMsg(camera=m.data["frame_id"], width=w, height=h, jpeg=jpeg,
                              capture_t_ns=time.time_ns())
    msg = message_class(m.data["type"]).from_wire(m.data)
    return dataclasses.replace(msg, t_ns=time.time_ns())


def schedule(path: str | Path, topics: set[str], config: ReplayConfig) -> list[tuple[float, RecordedMessage]]:
    """(seconds from the start of the replay, message), in time order, within [start_s, end_s]."""
    rec = read_recording(path, topics=topics)
    msgs = sorted(rec.messages, key=lambda m: m.log_time_ns)
    if not msgs:
        return []
    t0 = msgs[0].log_time_ns
    out = []
    for m in msgs:
        t = (m.log_time_ns - t0) / 1e9
        if t < config.start_s or (config.end_s is not None and t > config.end_s):
            continue
        out.append(((t - config.start_s) / config.speed, m))
    return out


@dataclass
class ReplayStats:
    published: int = 0
    rejected: int = 0
    loops: int = 0


def replay(session: zenoh.Session, keys: Keys, path: str | Path, config: ReplayConfig,
           stop: threading.Event) -> ReplayStats:
    """Publish the server-side streams of `path` at their timing until done (or `stop`)."""
    rec_topics = set(SERVER_TOPICS)
    if config.cameras:
        rec_topics |= {t for t in read_recording(path, topics=set()).channels if t.startswith("/camera/")}
    plan = schedule(path, rec_topics, config)
    pubs = {t: session.declare_publisher(_key(keys, t)) for t in rec_topics}
    stats = ReplayStats()
    try:
        while not stop.is_set():
            start = time.perf_counter()
            for offset, m in plan:
                delay = start + offset - time.perf_counter()
                if delay > 0 and stop.wait(delay):
                    return stats
                try:
                    pubs[m.topic].put(rebuild(m).encode())
                    stats.published += 1
                except (ProtocolError, KeyError, ValueError):
                    stats.rejected += 1
            stats.loops += 1
            if not config.loop:
                break
    finally:
        for p in pubs.values():
            p.undeclare()
    return stats
