"""`policy serve`: a trained ACT / Haptic-ACT policy (or, `--scripted`, the scripted demonstrator) as a Zenoh
client that can drive the robot.

The worker answers every observation the server publishes with an action chunk; the server decides whether those
chunks drive the robot (`set_source policy`, see teleserver.control.policy_source) and takes control back on any
fault. Threads (nothing slow runs on Zenoh's threads or the main loop):
- Zenoh's threads decode robot states and camera JPEG messages into latest-value slots (bad ones are counted and
  dropped) and wake the inference thread.
- The inference thread, once a state and a frame of each camera the model uses are all newer than those of its
  last answer, takes the newest of each, decodes the JPEGs, runs one forward pass and publishes a PolicyAction:
  the chunk (k, 13) [rad], dt_s = 1 / the policy's rate, obs_t_ns = the state's state_t_ns (the server's clock,
  echoed back). Observations that arrive while it is busy supersede each other: it always answers the newest.
- The main thread holds the liveliness token (role "policy": the server holds at once when it vanishes), sends
  the 10 Hz heartbeat and prints a status line.
"""

from __future__ import annotations

import dataclasses
import io
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import zenoh

from teleproto.keys import Keys, validate_name
from teleproto.messages import (MAX_ACTION_CHUNK, CameraFrameMsg, Heartbeat, PolicyAction, ProtocolError,
                                          RobotStateMsg, Sequencer)
from teleserver.timing import Pacer
from teleproto.session import TransportConfig, client_default, open_session
from teleproto.slots import Counters, LatestSlot

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class WorkerConfig:
    """checkpoint: a `policy train` checkpoint (.pt). max_rate_hz: forward passes per second at most (one per new
    observation, the server's state rate is 30 Hz). threads: torch CPU threads (1 by default: the machine is
    shared with the server and its simulator). max_frame_age_s: a camera frame captured longer than this before
    the state is not used (the worker waits for a fresh one rather than act on a stale image)."""

    checkpoint: Path | None = None  # the worker needs this or `scripted`
    robot: str = "xarm7"
    client_id: str = "policy-1"
    transport: TransportConfig = field(default_factory=client_default)
    max_rate_hz: float = 30.0
    heartbeat_hz: float = 10.0
    threads: int = 1
    device: str = "cpu"
    max_frame_age_s: float = 0.5
    print_hz: float = 0.0  # status line rate (0: quiet)
    answers_path: Path | None = None  # at exit, write the last answers here as JSON lines (benchmarks)
    scripted: bool = False  # serve the scripted demonstrator instead of a checkpoint (simulation only)

    def __post_init__(self) -> None:
        if self.checkpoint is not None and self.scripted:
            raise ValueError("give a checkpoint or scripted=True, not both")
        validate_name(self.client_id, "client_id")
        validate_name(self.robot, "robot name")
        if not (math.isfinite(self.max_rate_hz) and 0.1 <= self.max_rate_hz <= 1000):
            raise ValueError(f"max_rate_hz must be in [0.1, 1000], got {self.max_rate_hz}")
        if not 1 <= self.heartbeat_hz <= 100:
            raise ValueError(f"heartbeat_hz must be in [1, 100], got {self.heartbeat_hz}")
        if not 1 <= self.threads <= 256:
            raise ValueError(f"threads must be in [1, 256], got {self.threads}")
        if not 0.01 <= self.max_frame_age_s <= 60:
            raise ValueError(f"max_frame_age_s must be in [0.01, 60] s, got {self.max_frame_age_s}")
        if self.print_hz < 0:
            raise ValueError("print_hz must be >= 0")


@dataclass(frozen=True)
class Answer:
    """One published chunk: the observation it answers, the frames it used and how long the forward pass took."""

    obs_t_ns: int  # RobotStateMsg.state_t_ns
    frame_t_ns: dict[str, int]  # camera -> CameraFrameMsg.capture_t_ns of the frame used
    query_ms: float
    published_ns: int  # time.time_ns() at publication


def decode_jpeg(data: bytes) -> np.ndarray:
    """(H, W, 3) uint8 RGB from JPEG bytes; raises ValueError on a broken image."""
    from PIL import Image

    try:
        with Image.open(io.BytesIO(data)) as img:
            return np.asarray(img.convert("RGB"))
    except Exception as e:  # PIL raises several types for broken data
        raise ValueError(f"undecodable JPEG: {e}") from e


class Planner(Protocol):
    """What answers an observation with a chunk: a trained checkpoint, or the scripted demonstrator."""

    description: str  # for the log
    cameras: tuple[str, ...]  # the camera frames an answer needs
    chunk: int  # actions per chunk
    dt_s: float  # their spacing [s]

    def attach(self, session: zenoh.Session, keys: Keys) -> None: ...

    def answer(self, state: RobotStateMsg, images: dict[str, np.ndarray]) -> np.ndarray | None: ...


class CheckpointPlanner:
    """A `policy train` checkpoint: one forward pass per answer."""

    def __init__(self, checkpoint: Path, device: str, threads: int) -> None:
        from policy.act.inference import InferenceConfig, PolicyRunner

        self.runner = PolicyRunner(checkpoint, InferenceConfig(device=device, threads=threads))
        r = self.runner
        self.cameras, self.chunk, self.dt_s = r.cameras, r.chunk, 1.0 / r.cfg.rate_hz
        self.description = f"{r.checkpoint} ({r.name}, chunk {r.chunk} at {r.cfg.rate_hz:.0f} Hz)"

    def attach(self, session: zenoh.Session, keys: Keys) -> None:
        pass

    def answer(self, state: RobotStateMsg, images: dict[str, np.ndarray]) -> np.ndarray:
        chunk = self.runner.query(state.q, state.fingertip_forces, images)
        self.runner.query_s.clear()  # the worker times each answer itself
        return chunk


class PolicyWorker:
    def __init__(self, config: WorkerConfig, session: zenoh.Session | None = None) -> None:
        self.config = config
        self.keys = Keys(config.robot)
        if config.scripted:
            from policy.scripted_planner import ScriptedPlanner

            self.planner: Planner = ScriptedPlanner(client_id=config.client_id)
        elif config.checkpoint is None:
            raise ValueError("give a checkpoint or scripted=True (exactly one)")
        else:
            self.planner = CheckpointPlanner(config.checkpoint, config.device, config.threads)
        if self.planner.chunk > MAX_ACTION_CHUNK:
            raise ValueError(f"the policy's chunk ({self.planner.chunk}) exceeds the protocol's {MAX_ACTION_CHUNK}")
        self._session = session
        self._owns_session = session is None
        self._state: LatestSlot[RobotStateMsg] = LatestSlot()
        self._frames: dict[str, LatestSlot[CameraFrameMsg]] = {c: LatestSlot() for c in self.planner.cameras}
        self._wake = threading.Event()  # a state or a frame arrived
        self._last_obs_ns = -1  # state_t_ns of the last answered state
        self._last_frame_ns: dict[str, int] = {}  # camera -> capture_t_ns of the frame in the last answer
        self._seq = Sequencer()
        self.counters = Counters()
        self.answers: deque[Answer] = deque(maxlen=10_000)  # the latest ones (benchmarks, tests)
        self.ready = threading.Event()  # declared and subscribed

    # -- Zenoh callbacks (Zenoh's threads: decode, hand over, return) -----------------------------------------
    def _on_state(self, sample: zenoh.Sample) -> None:
        try:
            self._state.put(RobotStateMsg.decode(sample.payload.to_bytes()))
        except ProtocolError as e:
            self.counters.add(f"rejected.robot_state.{type(e).__name__}")
            return
        self.counters.add("received.robot_state")
        self._wake.set()

    def _on_frame(self, sample: zenoh.Sample) -> None:
        try:
            frame = CameraFrameMsg.decode(sample.payload.to_bytes())
        except ProtocolError as e:
            self.counters.add(f"rejected.camera.{type(e).__name__}")
            return
        slot = self._frames.get(frame.camera)
        if slot is not None:
            slot.put(frame)
            self.counters.add("received.camera")
            self._wake.set()

    # -- the inference thread ----------------------------------------------------------------------------------
    def _observation(self) -> tuple[RobotStateMsg, dict[str, CameraFrameMsg]] | None:
        """The newest state and the newest frame of each camera, once all are newer than the last answer's.

        The server publishes each 30 Hz cycle's state before its JPEGs: answering the state at once would use the
        previous cycle's frames (33 ms older); waiting for the frames that follow answers with the fresh ones.
        None (nothing to answer yet) otherwise; a missing camera or a frame older than max_frame_age_s is counted.
        """
        got = self._state.latest()
        if got is None or got.value.state_t_ns <= self._last_obs_ns:
            return None
        state = got.value
        frames = {}
        for cam, slot in self._frames.items():
            f = slot.latest()
            if f is None:
                self.counters.add(f"waiting.camera.{cam}")
                return None
            if f.value.capture_t_ns <= self._last_frame_ns.get(cam, -1):
                return None  # this cycle's frame is on its way
            if state.state_t_ns - f.value.capture_t_ns > self.config.max_frame_age_s * 1e9:
                self.counters.add(f"waiting.stale_frame.{cam}")
                return None
            frames[cam] = f.value
        self._last_obs_ns = state.state_t_ns
        self._last_frame_ns = {c: f.capture_t_ns for c, f in frames.items()}
        return state, frames

    def _answer(self, pub: zenoh.Publisher, state: RobotStateMsg, frames: dict[str, CameraFrameMsg]) -> None:
        images = {c: decode_jpeg(f.jpeg) for c, f in frames.items()}
        t0 = time.perf_counter()
        chunk = self.planner.answer(state, images)
        query_ms = (time.perf_counter() - t0) * 1e3
        if chunk is None:  # the scripted planner without a scene, or past its episode
            self.counters.add("waiting.no_episode")
            return
        try:
            msg = PolicyAction(actions=chunk, dt_s=self.planner.dt_s, obs_t_ns=state.state_t_ns,
                               client_id=self.config.client_id, seq=self._seq.next())
        except ProtocolError as e:  # e.g. a non-finite output: never send it (the server holds on the horizon)
            self.counters.add("errors.invalid_output")
            log.warning("policy output not sent: %s", e)
            return
        pub.put(msg.encode())
        self.counters.add("published")
        self.answers.append(Answer(state.state_t_ns, {c: f.capture_t_ns for c, f in frames.items()}, query_ms,
                                   time.time_ns()))

    def _inference_loop(self, pub: zenoh.Publisher, stop: threading.Event) -> None:
        min_period = 1.0 / self.config.max_rate_hz
        last = -math.inf
        while not stop.is_set():
            if not self._wake.wait(0.1):
                continue
            self._wake.clear()
            rest = last + min_period - time.perf_counter()
            if rest > 0 and stop.wait(rest):  # rate cap; the newest state after the wait is answered
                break
            obs = self._observation()
            if obs is None:
                continue
            last = time.perf_counter()
            try:
                self._answer(pub, *obs)
            except Exception as e:  # a bad frame or a model error: count, say it, go on with the next observation
                self.counters.add(f"errors.{type(e).__name__}")
                log.warning("inference failed: %s", e)

    # -- lifecycle ---------------------------------------------------------------------------------------------
    def run(self, stop: threading.Event, duration_s: float | None = None) -> dict[str, int]:
        """Serve until `stop` is set (or duration_s passed); returns the counters."""
        cfg, k = self.config, self.keys
        if self._session is None:
            self._session = open_session(cfg.transport)
        s = self._session
        decls: list = []
        inference: threading.Thread | None = None
        done = threading.Event()
        try:
            decls.append(s.liveliness().declare_token(k.liveliness("policy", cfg.client_id)))
            pub = s.declare_publisher(k.policy_action(cfg.client_id),
                                      congestion_control=zenoh.CongestionControl.DROP,
                                      priority=zenoh.Priority.REAL_TIME, express=True)
            hb_pub = s.declare_publisher(k.heartbeat(cfg.client_id))
            decls += [pub, hb_pub, s.declare_subscriber(k.robot_state, self._on_state)]
            decls += [s.declare_subscriber(k.camera(c), self._on_frame) for c in self.planner.cameras]
            self.planner.attach(s, k)
            inference = threading.Thread(target=self._inference_loop, args=(pub, done), name="policy-inference",
                                         daemon=True)
            inference.start()
            self.ready.set()
            log.info("policy %s, cameras %s, serving as %s on %s", self.planner.description,
                     ",".join(self.planner.cameras) or "none", cfg.client_id, k.prefix)
            hb_seq = Sequencer()
            t0 = time.monotonic()
            next_print = t0
            pacer = Pacer(cfg.heartbeat_hz)
            while not stop.is_set():
                now = time.monotonic()
                if duration_s is not None and now - t0 >= duration_s:
                    break
                hb_pub.put(Heartbeat(client_id=cfg.client_id, role="policy", seq=hb_seq.next()).encode())
                if cfg.print_hz > 0 and now >= next_print:
                    next_print = now + 1.0 / cfg.print_hz
                    print(self.status_line(), flush=True)
                pacer.wait(stop)
        finally:
            done.set()
            if inference is not None:
                inference.join(10)
            for d in reversed(decls):
                d.undeclare()
            if self._owns_session and self._session is not None:
                self._session.close()
                self._session = None
            if cfg.answers_path is not None:
                self.write_answers(cfg.answers_path)
        return self.counters.snapshot()

    def write_answers(self, path: Path) -> None:
        """The kept answers as JSON lines: obs_t_ns, frame_t_ns {camera: ns}, query_ms, published_ns."""
        import json

        lines = [json.dumps(dataclasses.asdict(a)) for a in list(self.answers)]
        Path(path).write_text("".join(f"{line}\n" for line in lines))

    def status_line(self) -> str:
        c = self.counters.snapshot()
        recent = list(self.answers)[-30:]
        q_ms = np.median([a.query_ms for a in recent]) if recent else float("nan")
        waiting = sum(v for n, v in c.items() if n.startswith("waiting."))
        errors = sum(v for n, v in c.items() if n.startswith("errors."))
        return (f"policy {self.config.client_id}: states {c.get('received.robot_state', 0)} frames "
                f"{c.get('received.camera', 0)} chunks {c.get('published', 0)} (forward pass {q_ms:.0f} ms) "
                f"waiting {waiting} errors {errors}")


__all__ = ["Answer", "CheckpointPlanner", "Planner", "PolicyWorker", "WorkerConfig", "decode_jpeg"]
