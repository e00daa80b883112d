"""The robot driver contract: every backend (MuJoCo simulation, the real xArm7 + Inspire hand) implements it.

In the spirit of LeRobot's `Robot`: connect / disconnect (context manager), `send_target` returns what was actually
applied, `read_state` and `read_cameras` return typed, timestamped values. The 13-vector order is
`teleserver.robot.robot.JOINT_NAMES`: 7 arm joints, then thumb yaw, thumb pitch, index, middle, ring, pinky [rad].
`send_target`, `read_state` and `read_cameras` must return quickly (no I/O waits): slow hardware I/O belongs on the
driver's own threads. Drivers say in their docstring which methods are thread-safe.
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from teleserver.robot.robot import FINGERS, HAND_JOINT_NAMES, JOINT_NAMES


def join_threads(stop: threading.Event, threads: list[threading.Thread], timeout_s: float) -> list[str]:
    """Set `stop`, join each of `threads` for up to `timeout_s`; the names of those still alive."""
    stop.set()
    for t in threads:
        t.join(timeout=timeout_s)
    return [t.name for t in threads if t.is_alive()]


class DriverError(RuntimeError):
    """The backend failed (not connected, connection lost, hardware fault)."""


class TargetError(ValueError):
    """A joint target was rejected (wrong shape, non-finite, or out of range in strict mode); nothing was sent."""


@dataclass(frozen=True)
class Pose:
    position: np.ndarray  # (3,) m, world frame
    quaternion: np.ndarray  # (4,) w, x, y, z


@dataclass(frozen=True)
class AppliedTarget:
    """What the driver actually commanded after validation."""

    q: np.ndarray  # (13,) rad
    clamped: np.ndarray  # (13,) bool: entries moved into the joint limits
    timestamp_ns: int

    @property
    def was_clamped(self) -> bool:
        return bool(self.clamped.any())

    def clamped_joints(self) -> list[str]:
        return [n for n, c in zip(JOINT_NAMES, self.clamped) if c]


@dataclass(frozen=True)
class RobotState:
    """One feedback sample.

    fingertip_forces are what the haptics and the policy use: the hand's motor values through the hand's
    calibration profile, on every backend. contact_forces is the simulator's ground truth (None on hardware).
    """

    timestamp_ns: int  # wall clock (time.time_ns) in real time; simulation time in lockstep
    q: np.ndarray  # (13,) rad
    dq: np.ndarray  # (13,) rad/s
    motor_values: np.ndarray  # (6,) hand FORCE_ACT readings, HAND_JOINT_NAMES order (not register order)
    fingertip_forces: np.ndarray  # (5,) N, FINGERS order, >= 0
    contact_forces: np.ndarray | None = None  # (5,) N, simulation only
    objects: dict[str, Pose] = field(default_factory=dict)  # simulation ground truth (block, basket)
    sim_time: float | None = None  # s, simulation only

    def __post_init__(self) -> None:
        for name, shape in (("q", (len(JOINT_NAMES),)), ("dq", (len(JOINT_NAMES),)),
                            ("motor_values", (len(HAND_JOINT_NAMES),)), ("fingertip_forces", (len(FINGERS),))):
            if np.shape(getattr(self, name)) != shape:
                raise ValueError(f"RobotState.{name} must have shape {shape}, got {np.shape(getattr(self, name))}")


@dataclass(frozen=True)
class CameraFrame:
    camera: str
    timestamp_ns: int  # when the scene was captured (same clock as RobotState.timestamp_ns)
    rgb: np.ndarray  # (H, W, 3) uint8

    def to_jpeg(self, quality: int) -> bytes:
        """The frame as JPEG (what the server publishes on camera/<name>)."""
        import io

        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(self.rgb).save(buf, format="JPEG", quality=quality)
        return buf.getvalue()


@dataclass(frozen=True)
class EncodedFrame:
    """A camera frame as JPEG, encoded where it was rendered (the simulator process)."""

    camera: str
    timestamp_ns: int  # capture (the clock of RobotState.timestamp_ns)
    width: int
    height: int
    jpeg: bytes


@runtime_checkable
class SceneControl(Protocol):
    """What a simulation offers besides the robot: a new episode of the task, and the episode's score so far.
    Both return a SceneStatus (teleserver.drivers.sim): seed, block, simulated time, the task check."""

    def reset_scene(self, seed: int | None = None, task: str | None = None) -> Any:
        """The robot at HOME, the block drawn from `seed` (None: the next seed), of task variant `task` (None: the
        current one; teleserver.sim.task); blocks until done."""

    def scene_status(self) -> Any: ...


@dataclass(frozen=True)
class BackendFault:
    """Why a driver cannot be commanded now: a backend process died (`fatal`) or stalled (it may recover)."""

    reason: str  # names the process and why, e.g. "simulator process (pid 123) exited (killed by signal 9)"
    fatal: bool  # the backend is gone: only `restart` brings it back


class RobotDriver(ABC):
    """The contract between the server and a robot backend. Besides the abstract calls the server uses only what
    is declared here, each with a default a backend overrides where it has more to say: `name`, `profile`,
    `health`, `counters`, `read_jpeg_frames`, `scene`, `fault`, `restart`."""

    joint_names: tuple[str, ...] = JOINT_NAMES
    # Whether `restart` may bring a faulted backend back with the robot somewhere new (a simulation: the scene at
    # HOME). Real hardware never restarts by itself.
    restartable: bool = False
    # The motor value -> N table the fingertip forces come from (a ForceProfile), recorded with every episode.
    profile: Any = None

    @property
    def name(self) -> str:
        """What the status and the recordings call this backend."""
        return type(self).__name__

    def health(self) -> dict[str, str]:
        """Status lines of the backend's parts for the server status ({"arm": ..., "hand": ...}); non-blocking."""
        return {}

    def counters(self) -> dict[str, int]:
        """Integer counters of the backend for the server status (published as driver.<name>); non-blocking."""
        return {}

    def read_jpeg_frames(self) -> dict[str, EncodedFrame] | None:
        """The newest frames already JPEG-encoded by the backend, or None: the server encodes read_cameras()."""
        return None

    def scene(self) -> SceneControl | None:
        """The simulation's scene control, or None for a backend with no scene to reset or score."""
        return None

    @property
    @abstractmethod
    def camera_names(self) -> tuple[str, ...]: ...

    @property
    @abstractmethod
    def is_connected(self) -> bool: ...

    @abstractmethod
    def connect(self) -> None: ...

    @abstractmethod
    def disconnect(self) -> None: ...

    @abstractmethod
    def send_target(self, q: np.ndarray) -> AppliedTarget:
        """Command a 13-joint position target [rad]. Raises TargetError and applies nothing on bad input."""

    @abstractmethod
    def read_state(self) -> RobotState: ...

    @abstractmethod
    def read_cameras(self) -> dict[str, CameraFrame]:
        """Newest frame of each camera (may be empty right after connect)."""

    def fault(self) -> BackendFault | None:
        """Why the robot backend cannot be commanded now, or None. Never blocks (the tick calls it every period).
        In-process drivers report faults by raising from their calls instead."""
        return None

    def restart(self) -> None:
        """Bring a faulted backend back (only where `restartable`)."""
        raise NotImplementedError(f"{type(self).__name__} cannot be restarted")

    def __enter__(self) -> "RobotDriver":
        self.connect()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.disconnect()
