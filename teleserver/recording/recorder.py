"""The server's recorder: episodes started, labelled and stopped on request; every stream written off the event
loop by one thread, through a bounded queue.

`record()` is what the server's loops and Zenoh callbacks call: it never blocks (a full queue drops the item and
counts it). Start / stop / label run on the recorder thread too (file I/O off the loop, in order with the
messages) and their callers wait for the outcome. A write error (disk full, I/O error) stops the recording with
a clear reason; control is not affected.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import queue
import re
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Callable

from teleproto.messages import CameraFrameMsg, Message, RobotStateMsg
from teleserver.recording import topics as T
from teleserver.recording.schemas import RECORDING_SCHEMA_VERSION, compressed_image, frame_transforms, to_jsonable
from teleserver.recording.writer import EpisodeWriter

log = logging.getLogger(__name__)

LABELS = ("success", "failure", "unknown")


def _open_file(path: Path) -> BinaryIO:
    return open(path, "xb")  # never overwrite an existing recording


@dataclass(frozen=True)
class RecorderConfig:
    directory: Path = Path("recordings")
    queue_size: int = 8192  # items; ~20 s of all streams at their nominal rates
    chunk_size: int = 256 * 1024  # bytes per MCAP chunk: what a crash can lose from memory
    flush_period_s: float = 0.25
    tf_rate_hz: float = 30.0  # link poses for Foxglove's 3D panel, from the robot state (at most its rate)
    opener: Callable[[Path], BinaryIO] = _open_file  # the file boundary (tests inject failing files here)

    def __post_init__(self) -> None:
        if self.queue_size < 16:
            raise ValueError("queue_size must be >= 16")
        if not 4096 <= self.chunk_size <= 64 * 1024 * 1024:
            raise ValueError("chunk_size must be in [4 KiB, 64 MiB]")
        if not 0 < self.tf_rate_hz <= 1000:
            raise ValueError(f"tf_rate_hz must be in (0, 1000] Hz, got {self.tf_rate_hz}")


class Decimator:
    """Keeps items of a stream at `rate_hz` on average: every item of a stream at that rate whatever its jitter,
    one per period of a faster one.

    A grid of due times, as the paced loops that produce the stream keep (teleserver.timing.Pacer): an item is
    kept unless it is more than a period ahead of the next due time, and each kept item moves that time on by a
    period, so jitter spanning less than a period, and late items (a stalled loop catching up), lose nothing.
    An item more than `catch_up_s` behind restarts the grid at itself (no catching up after a silence). ("Keep
    once a full period passed since the last" dropped every early item: ~19 Hz of a jittered 30 Hz stream.)
    """

    def __init__(self, rate_hz: float, catch_up_s: float = 0.5) -> None:
        self.period_ns = round(1e9 / rate_hz)
        self._catch_up_ns = round(catch_up_s * 1e9)
        self._due_ns: int | None = None  # when the next item is due

    def keep(self, t_ns: int) -> bool:
        if self._due_ns is not None and t_ns < self._due_ns - self.period_ns:
            return False
        if self._due_ns is None or t_ns > self._due_ns + self._catch_up_ns:
            self._due_ns = t_ns
        self._due_ns += self.period_ns
        return True


@dataclass(frozen=True)
class RecorderOutcome:
    ok: bool
    reason: str
    recording: bool
    episode_id: str | None
    path: str
    counters: dict[str, int]


@dataclass
class _Episode:
    episode_id: str
    path: Path
    writer: EpisodeWriter
    started_ns: int
    task: str
    operator_id: str
    notes: str
    tf: Decimator
    label: str = "unknown"
    dropped: int = 0


class Recorder:
    def __init__(self, config: RecorderConfig, static_metadata: Callable[[], dict[str, dict[str, str]]],
                 urdf: str) -> None:
        """`static_metadata()` gives the robot / calibration / configuration / software entries of each file."""
        self.config = config
        self._static_metadata = static_metadata
        self._urdf = urdf
        self._queue: queue.Queue[tuple[Any, ...]] = queue.Queue(config.queue_size)
        self._episode: _Episode | None = None
        self._last: dict[str, Any] | None = None  # the last finished episode (for late labels)
        self._recording = False  # read without the lock by record(): a stale value only drops or skips one item
        self.dropped_total = 0
        self.errors = 0
        self.last_error = ""
        self.cpu_s = 0.0  # CPU time of the recorder thread so far (its share of a core, for benchmarks)
        self._counter = 0
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    # -- producers (any thread, never blocks) ----------------------------------------------------------------
    @property
    def recording(self) -> bool:
        return self._recording

    def record(self, topic: T.Topic, item: Message | dict[str, Any], log_time_ns: int | None = None) -> None:
        if not self._recording:
            return
        try:
            self._queue.put_nowait(("msg", topic, item, time.time_ns() if log_time_ns is None else log_time_ns))
        except queue.Full:
            self.dropped_total += 1
            ep = self._episode
            if ep is not None:
                ep.dropped += 1

    # -- requests (block the caller until the recorder thread has done them) ---------------------------------
    def _call(self, *op: Any, timeout_s: float = 5.0) -> RecorderOutcome:
        fut: Future[RecorderOutcome] = Future()
        try:
            self._queue.put(("op", fut, *op), timeout=timeout_s)
            return fut.result(timeout=timeout_s)
        except Exception as e:
            return RecorderOutcome(False, f"recorder did not answer: {e!r}", self._recording, None, "", {})

    def start(self, task: str = "pick_place", operator_id: str = "", notes: str = "", operator_group: str = "",
              conditions: dict[str, str] | None = None, t_ns: int | None = None) -> RecorderOutcome:
        """`operator_group` (skill group) and `conditions` (e.g. {"haptic_feedback": "on"}) go into the episode's
        metadata, so an analysis can group episodes by them. `t_ns` (here and in `label` / `stop`): the episode's
        time of the request [ns], default the wall clock when the recorder does it; a lockstep simulation passes
        its own time, as it does to `record`, so that every record of its file is on one clock."""
        return self._call("start", task, operator_id, notes, operator_group, dict(conditions or {}), t_ns)

    def stop(self, label: str | None = None, notes: str | None = None, t_ns: int | None = None) -> RecorderOutcome:
        return self._call("stop", label, notes, t_ns)

    def label(self, label: str | None, notes: str | None = None, t_ns: int | None = None) -> RecorderOutcome:
        return self._call("label", label, notes, t_ns)

    def status(self) -> RecorderOutcome:
        return self._call("status")

    def close(self) -> None:
        """Finish the current episode (if any) and stop the thread."""
        self._call("stop", None, None, None)
        self._queue.put(("quit",))
        self._thread.join(10)

    # -- the recorder thread ----------------------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            item = self._queue.get()
            self.cpu_s = time.thread_time()
            kind = item[0]
            if kind == "quit":
                return
            if kind == "op":
                fut, name, *args = item[1:]
                try:
                    fut.set_result(getattr(self, f"_do_{name}")(*args))
                except Exception as e:  # never kill the thread
                    log.exception("recorder %s failed", name)
                    fut.set_result(RecorderOutcome(False, f"{name} failed: {e!r}", self._recording, None, "", {}))
                continue
            ep = self._episode
            if ep is None:
                continue
            try:
                self._write(ep, *item[1:])
            except OSError as e:
                self._fail(ep, e)
            except (TypeError, ValueError) as e:  # a message that cannot be written: count, go on
                self.errors += 1
                self.last_error = f"unwritable message on {item[1].name}: {e!r}"

    def _write(self, ep: _Episode, topic: T.Topic, item: Any, log_ns: int) -> None:
        w = ep.writer
        if isinstance(item, CameraFrameMsg):
            w.write(topic, log_ns, compressed_image(item.capture_t_ns, item.camera, item.jpeg), item.capture_t_ns)
        elif isinstance(item, Message):
            w.write(topic, log_ns, to_jsonable(item.to_wire()), item.t_ns, type(item).__doc__ or "")
            if isinstance(item, RobotStateMsg) and ep.tf.keep(log_ns):
                w.write(T.TF, log_ns, _robot_transforms(item.state_t_ns, item.q), item.state_t_ns)
        else:
            w.write(topic, log_ns, to_jsonable(item))

    def _fail(self, ep: _Episode, e: OSError) -> None:
        self.errors += 1
        self.last_error = f"recording {ep.episode_id} stopped: write failed ({e.strerror or e}) on {ep.path}"
        log.error(self.last_error)
        ep.writer.abandon()
        self._finish_bookkeeping(ep, error=self.last_error)

    def _finish_bookkeeping(self, ep: _Episode, error: str = "") -> None:
        self._recording = False
        self._episode = None
        self._last = {"episode_id": ep.episode_id, "path": str(ep.path), "label": ep.label, "error": error}

    def _outcome(self, ok: bool, reason: str, ep: _Episode | None = None) -> RecorderOutcome:
        ep = ep or self._episode
        counters = {"written": ep.writer.messages, "dropped": ep.dropped} if ep else {}
        counters |= {"errors": self.errors, "dropped_total": self.dropped_total}
        return RecorderOutcome(ok, reason, self._recording, ep.episode_id if ep else
                               (self._last or {}).get("episode_id"), str(ep.path) if ep else
                               (self._last or {}).get("path", ""), counters)

    def _do_status(self) -> RecorderOutcome:
        if self._episode:
            return self._outcome(True, f"recording {self._episode.episode_id}")
        return self._outcome(True, self.last_error or "not recording")

    def _do_start(self, task: str, operator_id: str, notes: str, operator_group: str,
                  conditions: dict[str, str], t_ns: int | None) -> RecorderOutcome:
        if self._episode is not None:
            return self._outcome(False, f"already recording {self._episode.episode_id}; stop it first")
        if not re.fullmatch(r"[A-Za-z0-9_-]{1,64}", task):
            return self._outcome(False, f"task name {task!r} must match [A-Za-z0-9_-]{{1,64}}")
        now = time.time_ns() if t_ns is None else t_ns
        stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(now / 1e9))
        try:
            self.config.directory.mkdir(parents=True, exist_ok=True)
            while True:  # the next free name (another recorder may share the directory); "xb" never overwrites
                self._counter += 1
                episode_id = f"{stamp}-{task}-{self._counter:03d}"
                path = self.config.directory / f"{episode_id}.mcap"
                try:
                    stream = self.config.opener(path)
                    break
                except FileExistsError:
                    if self._counter > 10_000:
                        raise
            writer = EpisodeWriter(stream, path, self.config.chunk_size, self.config.flush_period_s)
            ep = _Episode(episode_id, path, writer, now, task, operator_id, notes, Decimator(self.config.tf_rate_hz))
            writer.metadata("episode", {**{k: str(v) for k, v in (conditions or {}).items()},
                                        "episode_id": episode_id, "task": task, "operator_id": operator_id,
                                        "operator_group": operator_group, "notes": notes, "started_ns": str(now),
                                        "recording_schema_version": str(RECORDING_SCHEMA_VERSION)})
            for name, data in self._static_metadata().items():
                writer.metadata(name, data)
            writer.attachment("robot.urdf", "application/xml", self._urdf.encode(), now)
            writer.write(T.ROBOT_DESCRIPTION, now, {"data": self._urdf})
            writer.write(T.EPISODE, now, {"event": "start", "episode_id": episode_id, "task": task,
                                          "operator_id": operator_id, "operator_group": operator_group,
                                          "notes": notes, "label": "unknown", **(conditions or {})})
            writer.flush()
        except OSError as e:
            self.errors += 1
            self.last_error = f"cannot start recording in {self.config.directory}: {e.strerror or e}"
            log.error(self.last_error)
            return self._outcome(False, self.last_error)
        self._episode = ep
        self._recording = True
        log.info("recording %s to %s", episode_id, path)
        return self._outcome(True, f"recording {episode_id}")

    def _do_label(self, label: str | None, notes: str | None, t_ns: int | None) -> RecorderOutcome:
        if label is not None and label not in LABELS:
            return self._outcome(False, f"label must be one of {LABELS}")
        ep = self._episode
        if ep is None:
            return self._outcome(False, "not recording (a finished file is not rewritten; label before stopping)")
        if label is not None:
            ep.label = label
        if notes is not None:
            ep.notes = notes
        try:
            ep.writer.write(T.EPISODE, time.time_ns() if t_ns is None else t_ns,
                            {"event": "label", "episode_id": ep.episode_id, "label": ep.label, "notes": ep.notes})
        except OSError as e:
            self._fail(ep, e)
            return self._outcome(False, self.last_error)
        return self._outcome(True, f"{ep.episode_id} labelled {ep.label}")

    def _do_stop(self, label: str | None, notes: str | None, t_ns: int | None) -> RecorderOutcome:
        ep = self._episode
        if ep is None:
            return self._outcome(False, "not recording")
        if label is not None:
            if label not in LABELS:
                return self._outcome(False, f"label must be one of {LABELS}")
            ep.label = label
        if notes is not None:
            ep.notes = notes
        now = time.time_ns() if t_ns is None else t_ns
        w = ep.writer
        try:
            w.write(T.EPISODE, now, {"event": "stop", "episode_id": ep.episode_id, "label": ep.label,
                                     "notes": ep.notes})
            # The counts are of every message record in the file, this stop event included (the file's summary
            # statistics say the same); metadata and attachments are not messages.
            w.metadata("episode_end", {"stopped_ns": str(now), "label": ep.label, "notes": ep.notes,
                                       "duration_s": f"{(now - ep.started_ns) / 1e9:.3f}",
                                       "messages": str(w.messages), "dropped": str(ep.dropped),
                                       "by_topic": json.dumps(w.by_topic, sort_keys=True)})
            w.finish()
        except OSError as e:
            self._fail(ep, e)
            return self._outcome(False, self.last_error, ep)
        self._finish_bookkeeping(ep)
        log.info("stopped %s (%d messages, %d dropped, %s)", ep.episode_id, w.messages, ep.dropped, ep.label)
        return self._outcome(True, f"saved {ep.episode_id} ({w.messages} messages, {ep.dropped} dropped, "
                                   f"label {ep.label})", ep)


def _robot_transforms(t_ns: int, q: Any) -> dict[str, Any]:
    from teleserver.robot.kinematics import link_poses
    from teleserver.robot.robot import ROBOT, full_joint_positions

    import numpy as np

    poses = link_poses(ROBOT, full_joint_positions(np.asarray(q, dtype=float)))
    return frame_transforms(t_ns, [("world", name, T) for name, T in poses.items()])


def config_metadata(config: Any) -> dict[str, str]:
    """A dataclass config as one metadata entry (JSON)."""
    return {"json": json.dumps(dataclasses.asdict(config), default=str, sort_keys=True)}


def robot_metadata(robot: str, driver: str, profile: Any) -> dict[str, str]:
    """The `robot` entry of a file: key prefix, description, driver, joint order, URDF digest, calibration."""
    from teleserver.robot.robot import JOINT_NAMES, ROBOT
    from teleserver.robot.urdf import to_urdf

    return {"name": robot, "description": ROBOT.name, "driver": driver, "joint_names": ",".join(JOINT_NAMES),
            "urdf_sha256": urdf_digest(to_urdf(ROBOT)), "calibration_profile": getattr(profile, "name", ""),
            "calibration_json": profile.to_json() if profile is not None else ""}


def urdf_digest(urdf: str) -> str:
    return hashlib.sha256(urdf.encode()).hexdigest()
