"""The Zenoh transport's flags (`--port`, `--zenoh-config`, `--listen`, `--connect`, `--mode`, `--insecure`) for a
TransportConfig at `path` in a command's configuration tree, as every command that opens a session has them."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from teleproto.session import DEFAULT_PORT
from teleserver.settings.flags import Flag, flag


def _port(text: str) -> int:
    port = int(text)
    if not 0 <= port <= 65535:
        raise ValueError(f"port {port} is not in [0, 65535]")
    return port


def transport_flags(path: str, role: Literal["server", "client"]) -> list[Flag]:
    """`--port N` is the loopback endpoint the server listens on (a client connects to); `--zenoh-config FILE`
    takes the endpoints from the file (--listen / --connect still apply on top). Order matters: later flags win."""
    endpoint = f"{path}.listen" if role == "server" else f"{path}.connect"
    return [
        flag("--port", endpoint, f"loopback port of the default endpoint (default {DEFAULT_PORT}; sets {endpoint})",
             type=lambda t: (f"tcp/127.0.0.1:{_port(t)}",), metavar="PORT"),
        flag("--zenoh-config", (f"{path}.config_file", f"{path}.listen", f"{path}.connect"),
             "a full Zenoh configuration file (JSON5); --listen/--connect/--mode still apply on top",
             type=lambda t: (Path(t), (), ()), metavar="FILE"),
        flag("--listen", f"{path}.listen", "Zenoh endpoint to listen on (repeatable), e.g. tcp/0.0.0.0:7447 to "
             "accept other machines", append=True, metavar="ENDPOINT"),
        flag("--connect", f"{path}.connect", "Zenoh endpoint to connect to (repeatable): a zenohd router or the "
             "server", append=True, metavar="ENDPOINT"),
        flag("--mode", f"{path}.mode", "Zenoh mode"),
        flag("--insecure", f"{path}.insecure", "listen on a non-loopback endpoint without TLS and access control "
             "anyway (refused otherwise: anyone on the network could then drive the robot)", const=True),
    ]
