"""The simulator in a process of its own, behind the RobotDriver contract (the control process's side).

The control process (the 120 Hz tick, Zenoh I/O, safety, arbitration, haptics) must not share its GIL and its
cores with MuJoCo's physics, camera rendering and JPEG encoding: `SimProcessDriver` starts
`teleserver.drivers.sim_worker` as a child process and talks to it through three shared-memory latest-value slots
(teleserver.ipc.slot: no lock, no thread, a few microseconds per call on this side) and one control connection:

    target slot  (this side writes, 13 float64 + time)  -> the physics thread applies the newest at its next step
    state slot   (the child writes at state_rate_hz)    -> read_state()
    frames slot  (the child writes JPEG frames, 30 Hz)  -> read_jpeg_frames() (published by the server, no
                                                           encoding here); read_cameras() decodes them
    control      (requests: reset_scene, scene_status, info, stop; one at a time, with a timeout)

Faults: `fault()` says whether the child died (its exit code) or stalled (no new state for `stall_timeout_s`);
the server holds at once and says which process and why, then `restart()` starts a fresh simulation (the scene at
HOME, as after a scene reset). The child never outlives this process: it exits when the control connection
closes or its parent changes (a SIGKILL of the server included), and `disconnect()` stops it within 5 s.
"""

from __future__ import annotations

import dataclasses
import io
import logging
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

import msgpack
import numpy as np

from teleserver.drivers.base import (
    EncodedFrame,
    AppliedTarget, BackendFault, CameraFrame, DriverError, Pose, RobotDriver, RobotState,
)
from teleserver.drivers.sim import SceneStatus, SimDriverConfig, SimStats
from teleserver.drivers.target import validate_target
from teleserver.haptics.calibration import ForceProfile, load_profile
from teleserver.ipc.slot import SharedSlot
from teleserver.robot.robot import JOINT_NAMES, joint_limits
from teleserver.timing import SYSTEM_CLOCK, Clock

log = logging.getLogger(__name__)

N_JOINTS = len(JOINT_NAMES)
_TARGET = struct.Struct(f"<q{N_JOINTS}d")
TARGET_CAPACITY = _TARGET.size
STATE_CAPACITY = 4096  # bytes: one encoded RobotState (about 700)


@dataclass(frozen=True)
class WorkerConfig:
    """What the simulator process is started with (sent over the control connection)."""

    sim: SimDriverConfig = field(default_factory=SimDriverConfig)
    jpeg_quality: int = 80
    state_rate_hz: float = 500.0  # state slot writes [Hz] (every physics step): a state read is at most 2 ms old
    physics_priority: int | None = None  # SCHED_FIFO priority of the physics thread; None: normal
    # Niceness of the renderer's threads (Mesa's llvmpipe rasterisers, one per core): software rendering of two
    # 480x640 cameras takes about a core of this 2-core machine, and must yield to the control process, its Zenoh
    # I/O and the physics. 0: as the rest.
    camera_nice: int = 10
    # mlockall in the simulator process too (where permitted): a real-time physics thread that page-faults on a
    # library page evicted by heavy disk I/O elsewhere waits for the disk, and the server sees a stall.
    lock_memory: bool = False


@dataclass(frozen=True)
class SimProcessConfig:
    worker: WorkerConfig = field(default_factory=WorkerConfig)
    stall_timeout_s: float = 0.15  # no new state for this long: the process is stalled (the server holds)
    start_timeout_s: float = 60.0  # the child's start-up (imports, MuJoCo, the first state)
    request_timeout_s: float = 15.0  # a reset builds a new simulation (~0.1-1 s)
    frames_capacity: int = 4 << 20  # bytes for one set of JPEG frames

    def __post_init__(self) -> None:
        if not 0 <= self.worker.camera_nice <= 19:
            raise ValueError(f"camera_nice must be in [0, 19], got {self.worker.camera_nice}")
        if self.worker.sim.mode != "realtime":
            raise ValueError("the simulator process runs the realtime simulation (lockstep runs in the caller)")
        if not 0.02 <= self.stall_timeout_s <= 10:
            raise ValueError(f"stall_timeout_s must be in [0.02, 10] s, got {self.stall_timeout_s}")
        if self.worker.state_rate_hz * self.stall_timeout_s < 4:
            raise ValueError("state_rate_hz * stall_timeout_s must be >= 4 (a stall is several missed states)")


# -- the slots' contents ------------------------------------------------------------------------------------------
def encode_target(q: np.ndarray, t_ns: int) -> bytes:
    return _TARGET.pack(t_ns, *np.asarray(q, dtype=float))


def decode_target(data: bytes) -> np.ndarray | None:
    if len(data) != _TARGET.size:
        return None
    q = np.array(_TARGET.unpack(data)[1:])
    return q if np.isfinite(q).all() else None


def _arr(a: np.ndarray | None) -> bytes | None:
    return None if a is None else np.ascontiguousarray(a, dtype="<f8").tobytes()


def encode_state(s: RobotState, stats: SimStats) -> bytes:
    return msgpack.packb({
        "t": s.timestamp_ns, "q": _arr(s.q), "dq": _arr(s.dq), "mv": _arr(s.motor_values),
        "ff": _arr(s.fingertip_forces), "cf": _arr(s.contact_forces), "st": s.sim_time,
        "obj": {n: _arr(np.concatenate([p.position, p.quaternion])) for n, p in s.objects.items()},
        "stats": dataclasses.asdict(stats),
    })


def decode_state(data: bytes) -> tuple[RobotState, dict[str, Any]]:
    m = msgpack.unpackb(data)
    f = lambda b: None if b is None else np.frombuffer(b, dtype="<f8").copy()  # noqa: E731
    objects = {n: Pose(v[:3], v[3:]) for n, v in ((n, f(b)) for n, b in m["obj"].items())}
    state = RobotState(timestamp_ns=m["t"], q=f(m["q"]), dq=f(m["dq"]), motor_values=f(m["mv"]),
                       fingertip_forces=f(m["ff"]), contact_forces=f(m["cf"]), objects=objects, sim_time=m["st"])
    return state, m["stats"]


def encode_frames(frames: dict[str, tuple[int, int, int, bytes]]) -> bytes:
    return msgpack.packb({n: list(v) for n, v in frames.items()})


def decode_frames(data: bytes) -> dict[str, EncodedFrame]:
    return {n: EncodedFrame(n, int(t), int(w), int(h), bytes(j)) for n, (t, w, h, j) in msgpack.unpackb(data).items()}


# -- the control process's side ---------------------------------------------------------------------------------------
class SimProcessDriver(RobotDriver):
    """The realtime simulation in a child process. `send_target`, `read_state`, `read_jpeg_frames`, `fault` are
    thread-safe and never wait for the child; `reset_scene`, `scene_status`, `info` and `restart` are requests
    (serialised, each with a timeout)."""

    name = "sim (own process)"
    restartable = True  # a fresh simulation starts at HOME: the server resets its twin there (as a scene reset)

    def __init__(self, config: SimProcessConfig | None = None, clock: Clock = SYSTEM_CLOCK) -> None:
        self.process_config = config or SimProcessConfig()
        self.clock = clock
        self._limits = joint_limits()
        self.profile: ForceProfile = load_profile(self.config.calibration)
        self._proc: subprocess.Popen | None = None
        self._conn: Connection | None = None
        self._slots: tuple[SharedSlot, SharedSlot, SharedSlot] | None = None
        self._lifecycle = threading.Lock()
        self._request_lock = threading.Lock()
        self._req_id = 0
        self._frames_after_ns = 0  # frames captured before a reset belong to the old scene
        self._state_version = 0  # of the state decoded last
        self._seen_version = 0  # the state slot's version when fault() last saw it change
        self._state_seen_ns = 0  # monotonic [ns] of that change
        self._checked_ns = 0  # monotonic [ns] of the last fault() call
        self._last_state: tuple[RobotState, dict[str, Any]] | None = None
        self._read_lock = threading.Lock()
        self.restarts = 0
        self.pid: int | None = None
        self.last_exit: str = ""

    # -- RobotDriver ------------------------------------------------------------------------------------------
    @property
    def config(self) -> SimDriverConfig:
        return self.process_config.worker.sim

    @property
    def camera_names(self) -> tuple[str, ...]:
        return self.config.cameras

    @property
    def is_connected(self) -> bool:
        return self._proc is not None

    def connect(self) -> None:
        with self._lifecycle:
            if self._proc is None:
                self._start()

    def disconnect(self) -> None:
        with self._lifecycle:
            self._stop()

    def send_target(self, q: np.ndarray) -> AppliedTarget:
        slots = self._slots
        if slots is None:
            raise DriverError("simulator process is not running (use connect() or a with block)")
        target, clamped = validate_target(q, self._limits, self.config.out_of_range)
        now = self.clock.time_ns()
        slots[0].write(encode_target(target, now))
        return AppliedTarget(target, clamped, now)

    def read_state(self) -> RobotState:
        why = self.fault()
        if why is not None:
            raise DriverError(why.reason)
        got = self._read_state()
        if got is None:
            raise DriverError("simulator process has written no state yet")
        return got[0]

    def read_cameras(self) -> dict[str, CameraFrame]:
        """The newest frames decoded (the contract's RGB arrays; the server publishes the JPEGs as they are)."""
        from PIL import Image

        return {n: CameraFrame(n, f.timestamp_ns, np.asarray(Image.open(io.BytesIO(f.jpeg)).convert("RGB")))
                for n, f in self.read_jpeg_frames().items()}

    def read_jpeg_frames(self) -> dict[str, EncodedFrame]:
        """The newest JPEG frame of each camera (captured after the last reset)."""
        slots = self._slots
        if slots is None:
            raise DriverError("simulator process is not running")
        got = slots[2].read()
        if got is None:
            return {}
        return {n: f for n, f in decode_frames(got[1]).items() if f.timestamp_ns >= self._frames_after_ns}

    # -- the task's scene ----------------------------------------------------------------------------------------
    def scene(self) -> "SimProcessDriver":
        return self

    def reset_scene(self, seed: int | None = None, task: str | None = None) -> SceneStatus:
        self._frames_after_ns = self.clock.time_ns()
        return self._request("reset", (seed, task))

    def scene_status(self) -> SceneStatus:
        return self._request("scene_status", None)

    def info(self) -> dict[str, Any]:
        """pid, the physics thread's scheduling, camera errors (a request)."""
        return self._request("info", None)

    # -- faults -------------------------------------------------------------------------------------------------
    def fault(self) -> BackendFault | None:
        """Why the simulator cannot be driven now (it exited: fatal; it wrote no state for stall_timeout_s: a stall,
        which may end), or None. Microseconds: one poll of the child and one read of the state slot's version."""
        proc = self._proc
        if proc is None:
            return BackendFault("simulator process is not running", fatal=True)
        code = proc.poll()
        if code is not None:
            how = f"killed by signal {-code}" if code < 0 else f"exit code {code}"
            return BackendFault(f"simulator process (pid {proc.pid}) exited ({how})", fatal=True)
        slots = self._slots
        now = self.clock.monotonic_ns()
        if slots is not None and (v := slots[1].version) != self._seen_version:  # a version, not a decode
            self._seen_version, self._state_seen_ns = v, now
        elif now - self._checked_ns > self.process_config.stall_timeout_s * 0.5e9:
            # This process did not look for over half the timeout (it was not scheduled: a paused VM, a loaded
            # machine): the child's silence over that time is no evidence (it was most likely not scheduled
            # either), so its window starts again now. Checked every tick, a real stall is seen in the timeout.
            self._state_seen_ns = now
        self._checked_ns = now
        stalled_ns = now - self._state_seen_ns
        if stalled_ns > self.process_config.stall_timeout_s * 1e9:
            return BackendFault(f"simulator process (pid {proc.pid}) stalled: no state for {stalled_ns / 1e9:.2f} s",
                                fatal=False)
        return None

    def restart(self) -> None:
        """A fresh simulator process (the scene at HOME, the current seed); the old one is killed first."""
        with self._lifecycle:
            self._stop()
            self.restarts += 1
            self._frames_after_ns = self.clock.time_ns()
            self._start()

    def counters(self) -> dict[str, int]:
        """For the server status (as driver.*): the child's physics counters and this side's."""
        got = self._last_state
        stats = got[1] if got is not None else {}
        out = {f"sim.{k}": int(v) for k, v in stats.items() if isinstance(v, (int, float))}
        out["sim.process_restarts"] = self.restarts
        if self._slots is not None:
            out["sim.torn_reads"] = sum(s.torn_reads for s in self._slots)
        return out

    # -- internals ------------------------------------------------------------------------------------------------
    def _read_state(self) -> tuple[RobotState, dict[str, Any]] | None:
        slots = self._slots
        if slots is None:
            return None
        with self._read_lock:
            got = slots[1].read()
            if got is None:
                return None
            version, data = got
            if version != self._state_version or self._last_state is None:
                self._last_state = decode_state(data)
                self._state_version = version
            return self._last_state

    def _request(self, op: str, arg: Any) -> Any:
        with self._request_lock:
            conn, proc = self._conn, self._proc
            if conn is None or proc is None:
                raise DriverError("simulator process is not running")
            self._req_id += 1
            rid = self._req_id
            try:
                conn.send((rid, op, arg))
                deadline = time.monotonic() + self.process_config.request_timeout_s
                while True:
                    left = deadline - time.monotonic()
                    if left <= 0 or not conn.poll(min(left, 0.5)):
                        if proc.poll() is not None:
                            f = self.fault()
                            raise DriverError(f.reason if f else "simulator process exited")
                        if left <= 0:
                            raise DriverError(f"simulator process did not answer {op!r} within "
                                              f"{self.process_config.request_timeout_s:g} s")
                        continue
                    got_id, status, out = conn.recv()
                    if got_id == rid:  # an answer to a request that timed out earlier is dropped
                        break
            except (EOFError, OSError) as e:
                raise DriverError(f"simulator process connection lost during {op!r}: {e}") from e
            if status != "ok":
                raise DriverError(f"simulator process: {out}")
            return out

    def _start(self) -> None:
        cfg = self.process_config
        slots = (SharedSlot.create(TARGET_CAPACITY), SharedSlot.create(STATE_CAPACITY),
                 SharedSlot.create(cfg.frames_capacity))
        ours, theirs = socket.socketpair()
        fds = [theirs.fileno(), *(s.fd for s in slots)]
        for fd in fds:
            os.set_inheritable(fd, True)
        cmd = [sys.executable, "-m", "teleserver.drivers.sim_worker", "--control", str(fds[0]),
               "--target", str(fds[1]), "--state", str(fds[2]), "--frames", str(fds[3]),
               "--frames-capacity", str(cfg.frames_capacity), "--state-capacity", str(STATE_CAPACITY),
               "--parent", str(os.getpid())]
        try:
            proc = subprocess.Popen(cmd, pass_fds=fds, stdin=subprocess.DEVNULL)
        except OSError as e:
            for s in slots:
                s.close()
            ours.close()
            theirs.close()
            raise DriverError(f"cannot start the simulator process: {e}") from e
        theirs.close()
        conn = Connection(os.dup(ours.fileno()))
        ours.close()
        self._proc, self._conn, self._slots = proc, conn, slots
        self.pid = proc.pid
        try:
            conn.send(cfg.worker)
            deadline = time.monotonic() + cfg.start_timeout_s
            while not conn.poll(0.2):
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise DriverError(f"simulator process did not start within {cfg.start_timeout_s:g} s "
                                      f"(exit code {proc.poll()})")
            _, status, out = conn.recv()
            if status != "ready":
                raise DriverError(str(out))
        except (DriverError, EOFError, OSError) as e:
            self._stop()
            raise DriverError(f"simulator process failed to start: {e}") from e
        self._state_version, self._last_state = 0, None
        self._seen_version, self._state_seen_ns = slots[1].version, self.clock.monotonic_ns()
        self._checked_ns = self._state_seen_ns
        self._read_state()
        log.info("simulator process started (pid %d)", proc.pid)

    def _stop(self) -> None:
        proc, conn, slots = self._proc, self._conn, self._slots
        self._proc = self._conn = None
        self._slots = None
        if proc is not None:
            if proc.poll() is None and conn is not None:
                try:
                    with self._request_lock:
                        conn.send((0, "stop", None))
                except OSError:
                    pass
            try:
                proc.wait(3.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(2.0)
            code = proc.returncode
            self.last_exit = f"pid {proc.pid} exit code {code}"
        if conn is not None:
            conn.close()
        if slots is not None:
            for s in slots:
                s.close()


__all__ = ["EncodedFrame", "SimProcessConfig", "SimProcessDriver", "WorkerConfig"]
