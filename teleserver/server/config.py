"""The server's configuration: one typed tree, validated at construction."""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from teleserver.control.arbitration import ArbiterConfig
from teleserver.control.peers import PeerTableConfig
from teleserver.control.policy_source import PolicySourceConfig
from teleserver.control.safety import SafetyConfig
from teleserver.drivers.sim import SimDriverConfig
from teleserver.realtime import RealtimeConfig
from teleserver.server.budget import BudgetConfig
from teleserver.recording.recorder import RecorderConfig
from teleproto.session import TransportConfig, server_default
from teleserver.twin.ik import TwinConfig
from teleserver.twin.mapping import ClutchConfig


@dataclass(frozen=True)
class ServerConfig:
    robot: str = "xarm7"  # key-expression prefix: tele/<robot>/...
    transport: TransportConfig = field(default_factory=server_default)
    rate_hz: float = 120.0  # twin / set-point tick
    state_rate_hz: float = 30.0  # robot state, haptics and camera publishing
    status_rate_hz: float = 1.0
    publish_cameras: bool = True
    jpeg_quality: int = 80
    arbiter: ArbiterConfig = field(default_factory=ArbiterConfig)
    policy: PolicySourceConfig = field(default_factory=PolicySourceConfig)  # chunks -> set-points, handover blend
    twin: TwinConfig = field(default_factory=TwinConfig)
    clutch: ClutchConfig = field(default_factory=ClutchConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    sim: SimDriverConfig = field(default_factory=SimDriverConfig)
    recorder: RecorderConfig = field(default_factory=RecorderConfig)
    peers: PeerTableConfig = field(default_factory=PeerTableConfig)  # client ids tracked at once, clock offsets
    # Glove feedback switch (a study condition): off still measures and records the forces, publishes duty 0.
    haptics_enabled: bool = True
    # Real-time service for the tick thread (SCHED_FIFO, memory locked, the collector between ticks). Off here, so
    # that a server embedded in another program (a test, a notebook) changes nothing process-wide; `teleserver
    # serve` asks for it ("auto").
    realtime: RealtimeConfig = field(default_factory=lambda: RealtimeConfig(mode="off"))
    # A backend process that stalled this long [s] is restarted (one that exited is restarted at once); only
    # drivers that are `restartable` (the simulation) are.
    backend_restart_after_s: float = 2.0
    # Control / recorder / scene queries per client id (the router cannot rate-limit queries: teleserver/server/
    # budget.py); over it a query is answered "refused" at once and counted as refused.rate_limit.<kind>.
    requests: BudgetConfig = field(default_factory=BudgetConfig)

    def __post_init__(self) -> None:
        if not re.fullmatch(r"[A-Za-z0-9_-]+", self.robot):
            raise ValueError(f"robot name {self.robot!r} must match [A-Za-z0-9_-]+ (it is a key-expression chunk)")
        if not 10 <= self.rate_hz <= 1000:
            raise ValueError(f"rate_hz must be in [10, 1000], got {self.rate_hz}")
        if not 1 <= self.state_rate_hz <= self.rate_hz:
            raise ValueError(f"state_rate_hz must be in [1, rate_hz], got {self.state_rate_hz}")
        if not 0.1 <= self.status_rate_hz <= 10:
            raise ValueError(f"status_rate_hz must be in [0.1, 10], got {self.status_rate_hz}")
        if not isinstance(self.haptics_enabled, bool):
            raise ValueError(f"haptics_enabled must be a bool, got {self.haptics_enabled!r}")
        if not 10 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in [10, 100], got {self.jpeg_quality}")
        if not 0.1 <= self.backend_restart_after_s <= 600:
            raise ValueError(f"backend_restart_after_s must be in [0.1, 600] s, got {self.backend_restart_after_s}")
        if abs(self.twin.rate_hz - self.rate_hz) > 1e-9 or abs(self.safety.rate_hz - self.rate_hz) > 1e-9:
            raise ValueError("twin.rate_hz and safety.rate_hz must equal rate_hz (their step bounds use it)")
