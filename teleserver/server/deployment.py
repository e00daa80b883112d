"""What `teleserver serve` runs, as one typed tree: the server, its robot backend, the browser viewer beside it, and
the command's own options. A deployment file (`teleserver serve --config FILE.toml`) is this tree in TOML, with
tables `[server]` (and its sub-tables), `[backend]`, `[viewer]`, `[run]`; `teleserver config show` prints it."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from teleserver.drivers.registry import BackendConfig
from teleserver.realtime import RealtimeConfig
from teleserver.server.config import ServerConfig
from teleserver.viewer.config import DEFAULT_HTTP_PORT


def _served() -> ServerConfig:
    # A server run as a command asks for real-time service ("auto"); embedded in a program it stays off.
    return ServerConfig(realtime=RealtimeConfig(mode="auto"))


@dataclass(frozen=True)
class ViewerOptions:
    """The browser viewer `serve` starts as a child process (its own interpreter: it never takes the control
    loop's GIL). It connects to the server with the server's transport unless `zenoh_config` gives its own."""

    enabled: bool = True
    host: str = "127.0.0.1"  # this machine only; another address also needs expose
    port: int = DEFAULT_HTTP_PORT  # a port in use is skipped
    # Allow a host that is not loopback: the page has no login, so anyone who reaches it can press its controls.
    expose: bool = False
    zenoh_config: Path | None = None  # the viewer's own identity in a secured deployment


@dataclass(frozen=True)
class RunOptions:
    """How the command runs: status lines, a time limit, fault injection (docs/faults.md)."""

    duration_s: float | None = None  # stop after this long; none: until Ctrl-C / SIGTERM
    print_every_s: float = 5.0  # status line period
    verbose: bool = False
    inject: str = ""  # latency / loss on named streams, e.g. "operator=150ms+-40ms,loss=5%"; "": none
    inject_seed: int = 0

    def __post_init__(self) -> None:
        if self.duration_s is not None and not self.duration_s > 0:
            raise ValueError(f"duration_s must be > 0 s (or none), got {self.duration_s}")
        if not self.print_every_s > 0:
            raise ValueError(f"print_every_s must be > 0 s, got {self.print_every_s}")


@dataclass(frozen=True)
class ServeConfig:
    server: ServerConfig = field(default_factory=_served)
    backend: BackendConfig = field(default_factory=BackendConfig)
    viewer: ViewerOptions = field(default_factory=ViewerOptions)
    run: RunOptions = field(default_factory=RunOptions)

    def effective_server(self) -> ServerConfig:
        """The server as it runs: a server that publishes no cameras has the simulation render none."""
        if self.server.publish_cameras:
            return self.server
        return dataclasses.replace(self.server, sim=dataclasses.replace(self.server.sim, cameras=()))
