"""Zenoh session configuration with a safe default.

Default: an embedded peer on an explicit loopback endpoint, multicast scouting off: nothing leaves the machine and
no router is needed. `--listen` / `--connect` take Zenoh endpoints (`tcp/192.0.2.10:7447`, `tls/...`) for routers
and other machines; `--zenoh-config FILE` loads a full Zenoh configuration (JSON5), to which the explicit options are
then applied.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Literal

import zenoh

DEFAULT_PORT = 7447
DEFAULT_SERVER_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_PORT}"


@dataclass(frozen=True)
class TransportConfig:
    mode: Literal["peer", "client", "router"] = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    config_file: Path | None = None
    multicast_scouting: bool = False
    # transport/link/tx/lease [ms]: how fast a frozen (not closed) peer is declared gone (default 10 s in Zenoh).
    lease_ms: int | None = None
    # Listen on a non-loopback endpoint without TLS and access control anyway (exposure.py): off, such a
    # session refuses to open.
    insecure: bool = False
    # A deployment file that names a Zenoh file takes that file's endpoints (as `--zenoh-config` does), not the
    # defaults' loopback one; `listen` / `connect` in the same table still apply on top.
    SETTINGS_IMPLIES: ClassVar[dict[str, dict[str, tuple]]] = {"config_file": {"listen": (), "connect": ()}}

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client", "router"):
            raise ValueError(f"mode must be peer, client or router, got {self.mode!r}")
        for e in (*self.listen, *self.connect):
            if "/" not in e:
                raise ValueError(f"Zenoh endpoint {e!r} must look like proto/address:port, e.g. tcp/127.0.0.1:7447")
        if self.mode == "client" and not self.connect and self.config_file is None:
            raise ValueError("client mode needs --connect (a router or peer to talk to)")
        if self.lease_ms is not None and self.lease_ms < 100:
            raise ValueError("lease_ms must be >= 100")


def server_default(port: int = DEFAULT_PORT) -> TransportConfig:
    """The server: a peer listening on loopback only."""
    return TransportConfig(listen=(f"tcp/127.0.0.1:{port}",))


def client_default(port: int = DEFAULT_PORT) -> TransportConfig:
    """A client: a peer that connects to the server on loopback and listens only on loopback (ephemeral port)."""
    return TransportConfig(listen=("tcp/127.0.0.1:0",), connect=(f"tcp/127.0.0.1:{port}",), lease_ms=2000)


def zenoh_config(tc: TransportConfig) -> zenoh.Config:
    conf = zenoh.Config.from_file(str(tc.config_file)) if tc.config_file else zenoh.Config()
    if tc.config_file is None or tc.mode != "peer":
        conf.insert_json5("mode", json.dumps(tc.mode))
    if tc.listen or tc.config_file is None:
        conf.insert_json5("listen/endpoints", json.dumps(list(tc.listen)))
    if tc.connect or tc.config_file is None:
        conf.insert_json5("connect/endpoints", json.dumps(list(tc.connect)))
    if tc.config_file is None or not tc.multicast_scouting:
        conf.insert_json5("scouting/multicast/enabled", json.dumps(tc.multicast_scouting))
    if tc.lease_ms is not None:
        conf.insert_json5("transport/link/tx/lease", json.dumps(tc.lease_ms))
    return conf


class TransportError(ConnectionError):
    """A Zenoh session could not be opened (nothing listening, or a router that refused our credentials)."""


class ExposureRefused(TransportError):
    """The session would listen on the network without TLS and access control, and `insecure` is not set."""


def open_session(tc: TransportConfig) -> zenoh.Session:
    """Open a Zenoh session. Close it (or use `with`) or the interpreter hangs at exit on Zenoh's threads. With
    RUST_LOG set (e.g. `RUST_LOG=zenoh_transport=debug`), Zenoh's own log goes to stdout from then on.
    Raises TransportError (a ConnectionError) when it cannot connect, ExposureRefused (one) when it would
    listen on the network without TLS and access control (see teleproto.exposure)."""
    from teleproto.exposure import check

    if os.environ.get("RUST_LOG"):  # Zenoh's own log (zenoh-python prints it only once asked): RUST_LOG=debug
        zenoh.try_init_log_from_env()
    conf = zenoh_config(tc)
    try:
        check(conf, "this node", tc.insecure)
    except PermissionError as e:
        raise ExposureRefused(str(e)) from None
    try:
        return zenoh.open(conf)
    except zenoh.ZError as e:
        where = ", ".join(tc.connect) or (str(tc.config_file) if tc.config_file else "the configured endpoints")
        hint = (" (a secured router refuses wrong certificates and passwords: its output says why; "
                "docs/deployment.md)") if tc.config_file is not None else ""
        raise TransportError(f"could not open a Zenoh session via {where}: {e}{hint}") from e


def add_transport_args(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("Zenoh transport")
    g.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on (repeatable), e.g. tcp/0.0.0.0:7447 to accept other machines")
    g.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to (repeatable): a zenohd router or the server")
    g.add_argument("--mode", choices=("peer", "client", "router"), default="peer", help="Zenoh mode (default peer)")
    g.add_argument("--zenoh-config", type=Path, default=None, metavar="FILE",
                   help="a full Zenoh configuration file (JSON5); --listen/--connect/--mode still apply on top")
    g.add_argument("--port", type=int, default=DEFAULT_PORT,
                   help=f"loopback port of the default endpoint (default {DEFAULT_PORT})")
    g.add_argument("--insecure", action="store_true",
                   help="listen on a non-loopback endpoint without TLS and access control anyway (refused "
                        "otherwise: anyone on the network could then drive the robot)")


def transport_from_args(args: argparse.Namespace, role: Literal["server", "client"]) -> TransportConfig:
    base = server_default(args.port) if role == "server" else client_default(args.port)
    if args.zenoh_config is not None:
        base = TransportConfig(lease_ms=base.lease_ms)
    return TransportConfig(
        mode=args.mode,
        listen=tuple(args.listen) if args.listen else base.listen,
        connect=tuple(args.connect) if args.connect else base.connect,
        config_file=args.zenoh_config,
        lease_ms=base.lease_ms,
        insecure=bool(getattr(args, "insecure", False)),
    )
