"""A deployment bundle: a CA, one certificate + key + Zenoh configuration per identity, the router's user
dictionary and configuration with access control, in one folder (`teleserver certs init`).

    deploy/
      deployment.json          what was generated (no secrets); `teleserver certs add` reads it
      ca/ca.pem, ca/ca.key     the CA: keep ca.key off the robots and operator machines
      router/                  router.json5, router.pem/.key, users.txt (user:password), ca.pem
      <identity>/              <identity>.json5, <identity>.pem/.key, ca.pem: copy this folder to that machine

Configuration files refer to files by absolute path: `mount_path` writes them as seen where the folder is
mounted (e.g. /deploy in the containers of docker/compose.yaml).
"""

from __future__ import annotations

import json
import secrets
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path

from teleproto.keys import Keys
from teleserver.security.acl import access_control
from teleserver.security.ca import CertificateAuthority, CertSpec
from teleserver.security.limits import RateLimits, interceptors
from teleserver.security.roles import Identity, check_names
from teleserver.security.zconfig import TlsFiles, node_config, router_config, write_config

MANIFEST = "deployment.json"
MANIFEST_VERSION = 1
DEFAULT_IDENTITIES = (Identity("operator", "operator"), Identity("policy", "policy"), Identity("viewer", "viewer"),
                      Identity("recorder", "recorder"), Identity("server", "server"))
ROUTER_NAME = "router"


@dataclass(frozen=True)
class DeploymentSpec:
    """What to generate.

    robot: the key prefix tele/<robot>/ the rules cover. router_hosts: names and addresses nodes dial the router
    by (its certificate's subject alternative names; the first is written into every node's config).
    port: the router's port. listen_host: the address the router listens on (0.0.0.0: every interface; it only
    accepts TLS, authenticated identities). mtls: identities present certificates (ACL by common name).
    usrpwd: identities also log in with a generated password (ACL by username). tls False (plain TCP) is only
    for a trusted network: identities are then told apart by username alone and nothing is encrypted.
    """

    robot: str = "xarm7"
    router_hosts: tuple[str, ...] = ("localhost", "127.0.0.1")
    port: int = 7447
    listen_host: str = "0.0.0.0"
    identities: tuple[Identity, ...] = DEFAULT_IDENTITIES
    tls: bool = True
    mtls: bool = True
    usrpwd: bool = True
    validity_days: int = 825
    mount_path: str | None = None
    lease_ms: int = 2000

    def __post_init__(self) -> None:
        Keys(self.robot)  # validates the name
        if not self.router_hosts:
            raise ValueError("router_hosts: at least one name or address the nodes dial the router by")
        if not 1 <= self.port <= 65535:
            raise ValueError(f"port must be in [1, 65535], got {self.port}")
        names = [i.name for i in self.identities]
        if len(set(names)) != len(names) or ROUTER_NAME in names or "ca" in names:
            raise ValueError(f"identity names must be unique and not 'router' or 'ca', got {names}")
        check_names(names)
        if self.mtls and not self.tls:
            raise ValueError("mtls needs tls")
        if not (self.mtls or self.usrpwd):
            raise ValueError("identities must authenticate: mtls and/or usrpwd")
        if self.mount_path is not None and not self.mount_path.startswith("/"):
            raise ValueError(f"mount_path must be absolute, got {self.mount_path!r}")

    @property
    def proto(self) -> str:
        return "tls" if self.tls else "tcp"

    @property
    def connect_endpoint(self) -> str:
        host = self.router_hosts[0]
        host = f"[{host}]" if ":" in host else host
        return f"{self.proto}/{host}:{self.port}"

    @property
    def listen_endpoint(self) -> str:
        host = f"[{self.listen_host}]" if ":" in self.listen_host else self.listen_host
        return f"{self.proto}/{host}:{self.port}"


@dataclass(frozen=True)
class Deployment:
    """The generated folder: `config(name)` is an identity's Zenoh configuration, `router_config` the router's."""

    folder: Path
    spec: DeploymentSpec
    passwords: dict[str, str] = field(default_factory=dict, repr=False)

    @property
    def router_config(self) -> Path:
        return self.folder / ROUTER_NAME / f"{ROUTER_NAME}.json5"

    def config(self, name: str) -> Path:
        if name not in {i.name for i in self.spec.identities}:
            raise KeyError(f"no identity {name!r} in {self.folder}; have {[i.name for i in self.spec.identities]}")
        return self.folder / name / f"{name}.json5"


def _is_ip(host: str) -> bool:
    import ipaddress

    try:
        ipaddress.ip_address(host)
        return True
    except ValueError:
        return False


def _seen(folder: Path, spec: DeploymentSpec, path: Path) -> str:
    """A path as the node reading the config sees it."""
    if spec.mount_path is None:
        return str(path.resolve())
    return str(Path(spec.mount_path) / path.relative_to(folder))


def _write_node(folder: Path, spec: DeploymentSpec, ca: CertificateAuthority | None, ident: Identity,
                password: str | None) -> None:
    d = folder / ident.name
    d.mkdir(parents=True, exist_ok=True)
    tls = None
    if spec.tls:
        assert ca is not None
        shutil.copyfile(ca.cert_path, d / "ca.pem")
        cert = ca.issue(CertSpec(ident.name, validity_days=spec.validity_days), d) if spec.mtls else None
        tls = TlsFiles(root_ca=_seen(folder, spec, d / "ca.pem"),
                       certificate=_seen(folder, spec, cert.certificate) if cert else None,
                       private_key=_seen(folder, spec, cert.private_key) if cert else None, mtls=spec.mtls)
    conf = node_config((spec.connect_endpoint,), tls, user=ident.name if password else None, password=password,
                       lease_ms=spec.lease_ms, identity=(ident.name, ident.role))
    write_config(conf, d / f"{ident.name}.json5", secret=password is not None,
                 comment=f"Zenoh configuration of {ident.name!r} (role {ident.role}) for robot {spec.robot!r}.\n"
                         f"Use: --zenoh-config {_seen(folder, spec, d / f'{ident.name}.json5')}")


def _write_router(folder: Path, spec: DeploymentSpec, ca: CertificateAuthority | None,
                  passwords: dict[str, str]) -> None:
    d = folder / ROUTER_NAME
    d.mkdir(parents=True, exist_ok=True)
    tls = None
    if spec.tls:
        assert ca is not None
        shutil.copyfile(ca.cert_path, d / "ca.pem")
        dns = tuple(h for h in spec.router_hosts if not _is_ip(h))
        ips = tuple(h for h in spec.router_hosts if _is_ip(h))
        cert = ca.issue(CertSpec(ROUTER_NAME, dns_names=dns, ip_addresses=ips, validity_days=spec.validity_days), d)
        tls = TlsFiles(root_ca=_seen(folder, spec, d / "ca.pem"), certificate=_seen(folder, spec, cert.certificate),
                       private_key=_seen(folder, spec, cert.private_key), mtls=spec.mtls)
    users = None
    if spec.usrpwd:
        users_path = d / "users.txt"
        write_config({}, users_path, secret=True)  # creates it 0600 before the secrets go in
        users_path.write_text("".join(f"{n}:{p}\n" for n, p in passwords.items()))
        users = _seen(folder, spec, users_path)
    acl = access_control(spec.identities, Keys(spec.robot), by_certificate=spec.mtls, by_username=spec.usrpwd)
    limits = interceptors(RateLimits(), Keys(spec.robot))
    write_config(router_config((spec.listen_endpoint,), tls, users_file=users, access_control=acl,
                               interceptors=limits),
                 d / f"{ROUTER_NAME}.json5",
                 comment=f"The Zenoh router of robot {spec.robot!r}: {spec.proto}"
                         f"{', mutual TLS' if spec.mtls else ''}{', user/password' if spec.usrpwd else ''}, "
                         "access control (default deny), per-session rate and size limits.\n"
                         f"Use: teleserver router --config {_seen(folder, spec, d / f'{ROUTER_NAME}.json5')}")


def _manifest(spec: DeploymentSpec) -> dict:
    d = asdict(spec)
    d["identities"] = [{"name": i.name, "role": i.role} for i in spec.identities]
    d["router_hosts"] = list(spec.router_hosts)
    return {"version": MANIFEST_VERSION, "spec": d}


def load_spec(folder: Path) -> DeploymentSpec:
    path = Path(folder) / MANIFEST
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: `teleserver certs init {folder}` creates a deployment")
    data = json.loads(path.read_text())
    if data.get("version") != MANIFEST_VERSION:
        raise ValueError(f"{path}: unsupported version {data.get('version')!r} (expected {MANIFEST_VERSION})")
    s = dict(data["spec"])
    s["identities"] = tuple(Identity(i["name"], i["role"]) for i in s["identities"])
    s["router_hosts"] = tuple(s["router_hosts"])
    return DeploymentSpec(**s)


def create(spec: DeploymentSpec, folder: Path, overwrite: bool = False) -> Deployment:
    """Generate a deployment into `folder` (refuses a folder that already holds one unless `overwrite`)."""
    folder = Path(folder)
    if (folder / MANIFEST).exists() and not overwrite:
        raise FileExistsError(f"{folder} already holds a deployment (use `certs add` to add identities, "
                              "or --overwrite to start over with a new CA)")
    folder.mkdir(parents=True, exist_ok=True)
    ca = CertificateAuthority.create(folder / "ca", validity_days=max(spec.validity_days, 1)) if spec.tls else None
    passwords = {i.name: secrets.token_urlsafe(24) for i in spec.identities} if spec.usrpwd else {}
    for ident in spec.identities:
        _write_node(folder, spec, ca, ident, passwords.get(ident.name))
    _write_router(folder, spec, ca, passwords)
    (folder / MANIFEST).write_text(json.dumps(_manifest(spec), indent=2) + "\n")
    return Deployment(folder, spec, passwords)


def _read_users(path: Path) -> dict[str, str]:
    users = {}
    for line in path.read_text().splitlines():
        name, sep, pw = line.partition(":")
        if sep:
            users[name] = pw
    return users


def add_identity(folder: Path, ident: Identity) -> Deployment:
    """Add one identity to an existing deployment (same CA): its folder, and the router's users and rules.
    The router must be restarted to load the new rules."""
    folder = Path(folder)
    spec = load_spec(folder)
    if ident.name in {i.name for i in spec.identities} or ident.name in (ROUTER_NAME, "ca"):
        raise ValueError(f"identity {ident.name!r} exists already (or is reserved)")
    spec = DeploymentSpec(**{**asdict(spec), "identities": (*spec.identities, ident)})
    ca = CertificateAuthority.load(folder / "ca") if spec.tls else None
    passwords = _read_users(folder / ROUTER_NAME / "users.txt") if spec.usrpwd else {}
    if spec.usrpwd:
        passwords[ident.name] = secrets.token_urlsafe(24)
    _write_node(folder, spec, ca, ident, passwords.get(ident.name))
    _write_router(folder, spec, ca, passwords)  # a fresh router certificate too: same CA, nodes trust it
    (folder / MANIFEST).write_text(json.dumps(_manifest(spec), indent=2) + "\n")
    return Deployment(folder, spec, passwords)


def remove_identity(folder: Path, name: str) -> Deployment:
    """Withdraw an identity: out of the router's users and rules (its certificate, still signed by the CA, then
    matches no subject and its password no user, so the router refuses it) and its folder deleted here.
    The router must be restarted to load the new rules."""
    folder = Path(folder)
    spec = load_spec(folder)
    if name not in {i.name for i in spec.identities}:
        raise ValueError(f"no identity {name!r} in {folder}; have {[i.name for i in spec.identities]}")
    spec = DeploymentSpec(**{**asdict(spec), "identities": tuple(i for i in spec.identities if i.name != name)})
    ca = CertificateAuthority.load(folder / "ca") if spec.tls else None
    passwords = _read_users(folder / ROUTER_NAME / "users.txt") if spec.usrpwd else {}
    passwords.pop(name, None)
    _write_router(folder, spec, ca, passwords)
    shutil.rmtree(folder / name, ignore_errors=True)
    (folder / MANIFEST).write_text(json.dumps(_manifest(spec), indent=2) + "\n")
    return Deployment(folder, spec, passwords)
