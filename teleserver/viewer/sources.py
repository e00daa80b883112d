"""Where the viewer's data comes from: the common interface of the live (Zenoh) and recording (playback) sources.

A source holds the newest value of each stream (latest wins) and hands the render thread a `Snapshot`; the render
thread applies only what changed since the last one (`Stamped.count` goes up whenever a stream's value changes).
`Stamped.received_ns` is on the source's clock: the viewer's wall clock when a live sample arrived, the recording's
log time in playback. Live sources can also be asked for control (`Controls`); recordings can be played (`Playback`).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import Mapping, Protocol, runtime_checkable

import numpy as np

from teleproto.messages import (CameraFrameMsg, ControlReply, HapticCommand, RecordReply, RobotStateMsg,
                                          ServerStatus, TwinSetpoint)
from teleserver.robot.robot import N_JOINTS
from teleproto.slots import Stamped


@dataclass(frozen=True)
class Snapshot:
    """The newest value of every stream (None: nothing yet), as the render thread sees it."""

    setpoint: Stamped[TwinSetpoint] | None = None
    state: Stamped[RobotStateMsg] | None = None
    haptics: Stamped[HapticCommand] | None = None
    status: Stamped[ServerStatus] | None = None
    cameras: Mapping[str, Stamped[CameraFrameMsg]] = field(default_factory=dict)


@dataclass(frozen=True)
class SetpointHistory:
    """Recent set-points for the set-point -> feedback measure: t_ns (n,) on the source's clock, q (n, 13) rad."""

    t_ns: np.ndarray
    q: np.ndarray

    @classmethod
    def empty(cls) -> "SetpointHistory":
        return cls(np.zeros(0, dtype=np.int64), np.zeros((0, N_JOINTS)))


class ViewerSource(abc.ABC):
    """The data a viewer shows. `snapshot` and `setpoint_history` are called from the viewer's render thread."""

    kind: str = "source"

    def start(self) -> None:
        """Begin delivering (open sessions, subscribe). Idempotent."""

    @abc.abstractmethod
    def snapshot(self) -> Snapshot: ...

    @abc.abstractmethod
    def setpoint_history(self, window_s: float) -> SetpointHistory:
        """The set-points of the last `window_s` seconds up to the newest, oldest first."""

    def counts(self) -> dict[str, int]:
        """Messages received (live) or stepped through (playback) per stream, for the viewer's rates."""
        return {}

    def close(self) -> None:
        """Stop delivering and release resources. Idempotent."""


@runtime_checkable
class Controls(Protocol):
    """Requests a viewer can send (live only): the same ControlRequest / RecordRequest queries as any client.
    Blocking (one Zenoh query, up to the request timeout): call them off the render thread. None: no server."""

    client_id: str

    def control(self, action: str, source: str | None = None, operator_id: str = "") -> ControlReply | None: ...

    def record(self, action: str, *, label: str | None = None, operator_id: str = "", notes: str = "",
               task: str = "pick_place") -> RecordReply | None: ...


@runtime_checkable
class Playback(Protocol):
    """A recording's playback clock: positions in seconds from the recording's first message."""

    @property
    def duration_s(self) -> float: ...

    @property
    def position_s(self) -> float: ...

    @property
    def playing(self) -> bool: ...

    @property
    def speed(self) -> float: ...

    def play(self) -> None: ...

    def pause(self) -> None: ...

    def seek(self, position_s: float) -> None: ...

    def set_speed(self, speed: float) -> None: ...
