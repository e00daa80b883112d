"""No accidental exposure: a node (server, router, client) that listens on a non-loopback endpoint without TLS and
access control lets anyone who reaches the port drive the robot as anyone. It refuses to start unless told
`--insecure` (TransportConfig.insecure, RouterConfig.insecure), and then says so in one line. Loopback (the
default everywhere) stays frictionless."""

from __future__ import annotations

import ipaddress
import json
import sys
from dataclasses import dataclass

LOCAL_PROTOCOLS = ("unixsock-stream", "unixpipe")  # no network at all
SECURE_PROTOCOLS = ("tls", "quic")
CONSEQUENCE = ("anyone who reaches it can drive the robot as any client, stop it, take control and read every "
               "stream")


def _host(endpoint: str) -> tuple[str, str]:
    """(protocol, host) of a Zenoh endpoint `proto/host:port[?..][#..]` (host without brackets)."""
    proto, _, rest = endpoint.partition("/")
    address = rest.split("#", 1)[0].split("?", 1)[0]
    if address.startswith("["):
        return proto, address[1:].split("]", 1)[0]
    return proto, address.rsplit(":", 1)[0] if ":" in address else address


def is_loopback(endpoint: str) -> bool:
    """True for an endpoint only this machine can reach (127.0.0.0/8, ::1, localhost, a unix socket)."""
    proto, host = _host(endpoint)
    if proto in LOCAL_PROTOCOLS:
        return True
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name or an interface: reachable from the network as far as we know


@dataclass(frozen=True)
class Exposure:
    """What a configuration exposes: the non-loopback listen endpoints, and whether every one of them is TLS (or
    QUIC) with access control on. `secure` False with endpoints is what --insecure is for."""

    endpoints: tuple[str, ...]
    secure: bool

    def refusal(self, what: str) -> str:
        return (f"{what} would listen on {', '.join(self.endpoints)} without TLS and access control: {CONSEQUENCE}. "
                "Use a secured router (teleserver certs init; docs/deployment.md), listen on loopback, or pass "
                "--insecure if the network is yours alone")

    def warning(self, what: str) -> str:
        return (f"{what}: WARNING --insecure: listening on {', '.join(self.endpoints)} without TLS and access "
                f"control: {CONSEQUENCE}")


def exposure(conf) -> Exposure:
    """The exposure of a zenoh.Config (its listen endpoints, TLS and access-control sections)."""
    get = lambda key: json.loads(conf.get_json(key) or "null")  # noqa: E731
    listen = get("listen/endpoints") or []
    if isinstance(listen, dict):  # per-mode lists: {router: [...], peer: [...]}
        listen = listen.get(get("mode") or "peer", [])
    if (get("mode") or "peer") == "client":
        listen = []  # a Zenoh client never listens
    open_ = tuple(e for e in listen if not is_loopback(str(e)))
    acl = get("access_control") or {}
    secure = bool(acl.get("enabled")) and all(_host(e)[0] in SECURE_PROTOCOLS for e in open_)
    return Exposure(open_, secure)


def check(conf, what: str, insecure: bool) -> None:
    """Raise PermissionError (refusal()) when `conf` exposes the node without TLS and access control and
    `insecure` is not set; with `insecure`, print warning() to stderr (one line) and go on."""
    ex = exposure(conf)
    if not ex.endpoints or ex.secure:
        return
    if not insecure:
        raise PermissionError(ex.refusal(what))
    print(ex.warning(what), file=sys.stderr, flush=True)
