"""The viewer's configuration: one frozen dataclass, validated at construction."""

from __future__ import annotations

import ipaddress
import os
from dataclasses import dataclass, field

from teleproto.keys import validate_name
from teleproto.session import TransportConfig, client_default

DEFAULT_HTTP_PORT = 8080


def _default_client_id() -> str:
    return f"viewer-{os.getpid()}"


def is_loopback_host(host: str) -> bool:
    """True for `localhost` and loopback addresses (127.0.0.0/8, ::1): nobody else can reach the page."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class ViewerConfig:
    """What the browser viewer shows and where it listens.

    host / port: the HTTP + websocket address of the page. Loopback by default: anyone who can reach the page can
    press its controls (HOLD, source, recording), so a host that is not loopback (e.g. "0.0.0.0") needs
    `expose=True` (the `--viewer-expose` flag), said out loud. Port 0
    picks a free port (tests); a port in use is skipped upwards by viser (the URL printed / `Viewer.url` says which).
    update_hz: at most this many scene / GUI updates per second are pushed to browsers (newest values, batched).
    ghost_color (r, g, b in [0, 1]) and ghost_alpha (opacity in (0, 1]): the set-point twin's look.
    client_id: the viewer's name on the wire (liveliness token `alive/viewer/<id>`, heartbeats, requests).
    identity: (name, role) of the deployment identity its Zenoh configuration belongs to (`teleserver certs`
    writes it: security.zconfig.identity_of), None unsecured. With an identity the client id must be one of its
    own (`<name>` or `<name>-*`: the router refuses any other), and unless the role is `operator` the viewer is
    read-only: the router would refuse its HOLD, source and recording requests, so it hides none of the state but
    disables those buttons and says why. With an operator identity of its own it acts.
    """

    robot: str = "xarm7"
    host: str = "127.0.0.1"
    port: int = DEFAULT_HTTP_PORT
    update_hz: float = 30.0  # Hz
    ghost_color: tuple[float, float, float] = (0.25, 0.6, 1.0)
    ghost_alpha: float = 0.35
    client_id: str = field(default_factory=_default_client_id)
    operator_id: str = ""  # sent with control requests (who pressed); the GUI's field overrides it for recordings
    heartbeat_hz: float = 10.0  # Hz, like every client
    request_timeout_s: float = 1.0  # s, control / record queries (no reply: no server)
    cameras: bool = True  # subscribe to and show camera/<name>
    force_window_s: float = 10.0  # s of fingertip-force history in the plot
    force_full_scale_n: float = 10.0  # N at which a force bar is full
    tracking_window_s: float = 1.0  # s of set-point history searched for the set-point -> feedback lag
    transport: TransportConfig = field(default_factory=client_default)
    expose: bool = False  # allow a host that is not loopback (the page has no login: docs/viewer.md)
    identity: tuple[str, str] | None = None

    def __post_init__(self) -> None:
        validate_name(self.robot, "robot name")
        validate_name(self.client_id, "client id")
        if self.identity is not None:
            from teleserver.security.roles import may_speak_as

            name, role = self.identity
            if not may_speak_as(name, self.client_id):
                raise ValueError(f"client id {self.client_id!r} is not one of identity {name!r}'s own ids ({name}, "
                                 f"{name}-*): the router would refuse everything it sends (role {role})")
        if not self.host:
            raise ValueError("host must not be empty (use 127.0.0.1 for this machine only)")
        if not self.expose and not is_loopback_host(self.host):
            raise ValueError(f"viewer host {self.host!r} is not loopback: anyone who reaches the page can press "
                             "HOLD, switch the source and start recordings; pass --viewer-expose to accept that "
                             "(or use an SSH tunnel, docs/viewer.md)")
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port must be in [0, 65535] (0: any free port), got {self.port}")
        if not 1.0 <= self.update_hz <= 60.0:
            raise ValueError(f"update_hz must be in [1, 60] (browsers get at most ~60 Hz), got {self.update_hz}")
        if len(self.ghost_color) != 3 or not all(0.0 <= c <= 1.0 for c in self.ghost_color):
            raise ValueError(f"ghost_color must be 3 values in [0, 1], got {self.ghost_color}")
        if not 0.0 < self.ghost_alpha <= 1.0:
            raise ValueError(f"ghost_alpha must be in (0, 1], got {self.ghost_alpha}")
        if not 1.0 <= self.heartbeat_hz <= 50.0:
            raise ValueError(f"heartbeat_hz must be in [1, 50], got {self.heartbeat_hz}")
        if not 0.05 <= self.request_timeout_s <= 30.0:
            raise ValueError(f"request_timeout_s must be in [0.05, 30], got {self.request_timeout_s}")
        if len(self.operator_id) > 128:
            raise ValueError("operator_id must be at most 128 characters")
        for name in ("force_window_s", "force_full_scale_n", "tracking_window_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")

    @property
    def is_loopback(self) -> bool:
        return is_loopback_host(self.host)

    @property
    def read_only(self) -> bool:
        """A secured deployment's identity that may not send control or recording requests (not an operator)."""
        return self.identity is not None and self.identity[1] != "operator"

    def read_only_reason(self) -> str:
        if self.identity is None or not self.read_only:
            return ""
        name, role = self.identity
        return (f"read-only: identity {name!r} (role {role}) may not send control or recording requests in this "
                "secured deployment; run the viewer with an operator identity's --zenoh-config to act")

    @property
    def ghost_rgba(self) -> tuple[float, float, float, float]:
        return (*self.ghost_color, self.ghost_alpha)
