"""Zenoh configuration files (JSON5) for the router and for each node of a deployment.

Every node is a Zenoh *client* of the router: clients only talk to the router, never to each other, so every
message passes the router's access control. Multicast scouting is off everywhere. Key names follow Zenoh 1.x
(`transport/link/tls/*`, `transport/auth/usrpwd/*`, `access_control`).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class TlsFiles:
    """PEM paths as the node that reads the config sees them. mtls: present `certificate` / `private_key` and
    require the peer's (the router asks every client for a certificate signed by `root_ca`)."""

    root_ca: str
    certificate: str | None = None
    private_key: str | None = None
    mtls: bool = True

    def __post_init__(self) -> None:
        if (self.certificate is None) != (self.private_key is None):
            raise ValueError("certificate and private_key go together")
        if self.mtls and self.certificate is None:
            raise ValueError("mutual TLS needs this node's certificate and private key")


def _check_endpoints(endpoints: tuple[str, ...], what: str) -> None:
    if not endpoints:
        raise ValueError(f"{what}: at least one endpoint is needed")
    for e in endpoints:
        if "/" not in e or ":" not in e:
            raise ValueError(f"{what}: endpoint {e!r} must look like proto/host:port, e.g. tls/192.0.2.10:7447")


def router_config(listen: tuple[str, ...], tls: TlsFiles | None, *, users_file: str | None = None,
                  access_control: dict | None = None, interceptors: dict | None = None) -> dict:
    """The router: listens on `listen` (TLS endpoints when `tls` is given: plain TCP is then refused), checks
    usernames against `users_file` (`user:password` lines), applies `access_control` and the rate / size limits
    `interceptors` (limits.interceptors: `downsampling` and `low_pass_filter` sections)."""
    _check_endpoints(listen, "router listen")
    if tls is not None and any(not e.startswith(("tls/", "quic/")) for e in listen):
        raise ValueError(f"with TLS, the router listens on tls/ (or quic/) endpoints only, got {list(listen)}")
    conf: dict = {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        # Nobody reads or writes the router's admin space (@/...) from the network (ACL denies it too).
        "adminspace": {"enabled": False, "permissions": {"read": False, "write": False}},
    }
    if tls is not None:
        conf["transport"] = {"link": {
            "protocols": sorted({e.split("/", 1)[0] for e in listen}),
            "tls": {"root_ca_certificate": tls.root_ca, "listen_certificate": tls.certificate,
                    "listen_private_key": tls.private_key, "enable_mtls": tls.mtls,
                    "close_link_on_expiration": True}}}
    if users_file is not None:
        conf.setdefault("transport", {})["auth"] = {"usrpwd": {"dictionary_file": users_file}}
    if access_control is not None:
        conf["access_control"] = access_control
    if interceptors is not None:
        conf.update(interceptors)
    return conf


def node_config(connect: tuple[str, ...], tls: TlsFiles | None, *, user: str | None = None,
                password: str | None = None, lease_ms: int = 2000, identity: tuple[str, str] | None = None) -> dict:
    """A node (server, client shim, policy worker, viewer, recorder): a Zenoh client of the router at `connect`.
    lease_ms: how fast the router declares this node gone when it freezes (the arbiter's liveliness).
    identity: (name, role), written as Zenoh `metadata` (`{"teleserver": {"identity", "role"}}`) so that a
    node knows which client ids it may use and whether it may act (see identity_of)."""
    _check_endpoints(connect, "connect")
    if (user is None) != (password is None):
        raise ValueError("user and password go together")
    conf: dict = {
        "mode": "client",
        "connect": {"endpoints": list(connect)},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tx": {"lease": lease_ms}}},
    }
    if tls is not None:
        link_tls: dict = {"root_ca_certificate": tls.root_ca, "enable_mtls": tls.mtls, "verify_name_on_connect": True}
        if tls.certificate is not None:
            link_tls.update(connect_certificate=tls.certificate, connect_private_key=tls.private_key)
        conf["transport"]["link"]["tls"] = link_tls
    if user is not None:
        conf["transport"]["auth"] = {"usrpwd": {"user": user, "password": password}}
    if identity is not None:
        conf["metadata"] = {"teleserver": {"identity": identity[0], "role": identity[1]}}
    return conf


def check_client_id(path: Path | str | None, client_id: str) -> None:
    """Raise ValueError when the configuration at `path` belongs to a deployment identity and `client_id` is not
    one of its own (`<name>`, `<name>-*`): the router would refuse everything sent under it."""
    ident = identity_of(path)
    if ident is None:
        return
    from teleserver.security.roles import may_speak_as

    name, role = ident
    if not may_speak_as(name, client_id):
        raise ValueError(f"client id {client_id!r} is not one of identity {name!r}'s own ids ({name}, {name}-*: "
                         f"role {role}); the router would refuse everything sent under it: use --client-id {name}-1")


def own_client_id(path: Path | str | None, default: str) -> str:
    """`default`, or, under a deployment identity whose own ids it is not, `<identity>-<default>` (one of them)."""
    ident = identity_of(path)
    if ident is None:
        return default
    from teleserver.security.roles import may_speak_as

    return default if may_speak_as(ident[0], default) else f"{ident[0]}-{default}"


def identity_of(path: Path | str | None) -> tuple[str, str] | None:
    """(identity name, role) from a node configuration `teleserver certs` wrote (its `metadata`), or None
    (no file, or a configuration without it: an unsecured or hand-written one). Raises ValueError on a file that
    is not JSON5 it can read."""
    if path is None:
        return None
    import zenoh

    try:
        meta = json.loads(zenoh.Config.from_file(str(path)).get_json("metadata") or "null")
    except (zenoh.ZError, ValueError) as e:
        raise ValueError(f"cannot read the Zenoh configuration {path}: {e}") from None
    t = meta.get("teleserver") if isinstance(meta, dict) else None
    if not isinstance(t, dict) or not isinstance(t.get("identity"), str) or not isinstance(t.get("role"), str):
        return None
    return t["identity"], t["role"]


def write_config(conf: dict, path: Path, comment: str = "", secret: bool = False) -> Path:
    """Write `conf` as JSON5 (JSON plus a comment header). secret: mode 0600 (it holds a password)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    head = "".join(f"// {line}\n" for line in comment.splitlines())
    text = head + json.dumps(conf, indent=2) + "\n"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if secret else 0o644)
    with os.fdopen(fd, "w") as f:
        os.fchmod(f.fileno(), 0o600 if secret else 0o644)  # also when the file already existed
        f.write(text)
    return path
