"""`teleserver certs init|add|remove|show`: create a deployment bundle (CA, certificates, passwords, Zenoh configs
with access control), add an identity to it, withdraw one, or list what it holds."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from teleserver.security.roles import ROLES


def _identity(text: str):
    from teleserver.security.roles import Identity

    name, sep, role = text.partition(":")
    try:
        return Identity(name, role if sep else name)  # type: ignore[arg-type]
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"{text!r}: {e} (expected NAME:ROLE, roles: {', '.join(ROLES)})") from None


def add_certs_parser(sub) -> argparse.ArgumentParser:
    c = sub.add_parser("certs", help="create a deployment: a CA, a certificate + Zenoh config per identity, and "
                                     "the router's config with access control (docs/deployment.md)")
    csub = c.add_subparsers(dest="certs_command", required=True)
    init = csub.add_parser("init", help="create a new deployment folder (a new CA)")
    init.add_argument("folder", type=Path)
    init.add_argument("--robot", default="xarm7", help="key prefix tele/<robot>/ the rules cover")
    init.add_argument("--router-host", action="append", default=None, metavar="HOST",
                      help="a name or address nodes dial the router by (repeatable; the first goes into every "
                           "node's config; default: localhost and 127.0.0.1)")
    init.add_argument("--port", type=int, default=7447, help="the router's port (default 7447)")
    init.add_argument("--listen-host", default="0.0.0.0",
                      help="address the router listens on (default 0.0.0.0; it accepts only authenticated TLS)")
    init.add_argument("--identity", action="append", type=_identity, default=None, metavar="NAME:ROLE",
                      help="an identity (repeatable; default: operator, policy, viewer, recorder, server, each "
                           f"with the role of its name). Roles: {', '.join(ROLES)}")
    init.add_argument("--no-mtls", action="store_true",
                      help="TLS without client certificates: identities are told apart by username only")
    init.add_argument("--no-password", action="store_true",
                      help="no user/password: identities are told apart by certificate only")
    init.add_argument("--plain-tcp", action="store_true",
                      help="no TLS at all (trusted networks only: nothing is encrypted; implies --no-mtls)")
    init.add_argument("--validity-days", type=int, default=825)
    init.add_argument("--mount-path", default=None, metavar="DIR",
                      help="write paths as seen where this folder is mounted (e.g. /deploy in docker/compose.yaml)")
    init.add_argument("--overwrite", action="store_true", help="replace an existing deployment (a new CA)")
    init.add_argument("--exist-ok", action="store_true",
                      help="leave an existing deployment in FOLDER as it is and succeed (scripts, compose)")
    add = csub.add_parser("add", help="add an identity to an existing deployment (restart the router afterwards)")
    add.add_argument("folder", type=Path)
    add.add_argument("identity", type=_identity, metavar="NAME:ROLE")
    rm = csub.add_parser("remove", help="withdraw an identity: the router then refuses it (restart the router)")
    rm.add_argument("folder", type=Path)
    rm.add_argument("name")
    show = csub.add_parser("show", help="list a deployment's identities, roles and files")
    show.add_argument("folder", type=Path)
    return c


def _print(dep) -> None:
    spec = dep.spec
    print(f"deployment {dep.folder}: robot {spec.robot!r}, router {spec.connect_endpoint} "
          f"(listens on {spec.listen_endpoint}; {'mutual TLS' if spec.mtls else 'TLS' if spec.tls else 'plain TCP'}"
          f"{', user/password' if spec.usrpwd else ''})")
    print(f"  router   : teleserver router --config {dep.router_config}")
    for i in spec.identities:
        print(f"  {i.name:9s}: role {i.role:8s} --zenoh-config {dep.config(i.name)}")
    print("Copy each identity's folder to its machine; keep ca/ca.key off the robots and operator machines.")


def certs_main(args: argparse.Namespace) -> int:
    from teleserver.security import deployment as dp

    try:
        if args.certs_command == "init" and args.exist_ok and (args.folder / dp.MANIFEST).is_file():
            dep = dp.Deployment(args.folder, dp.load_spec(args.folder))
            print(f"teleserver certs: {args.folder} already holds a deployment; left as it is")
        elif args.certs_command == "init":
            kw = {}
            if args.identity:
                kw["identities"] = tuple(args.identity)
            if args.router_host:
                kw["router_hosts"] = tuple(args.router_host)
            spec = dp.DeploymentSpec(robot=args.robot, port=args.port, listen_host=args.listen_host,
                                     tls=not args.plain_tcp, mtls=not (args.no_mtls or args.plain_tcp),
                                     usrpwd=not args.no_password, validity_days=args.validity_days,
                                     mount_path=args.mount_path, **kw)
            dep = dp.create(spec, args.folder, overwrite=args.overwrite)
        elif args.certs_command == "add":
            dep = dp.add_identity(args.folder, args.identity)
            print(f"added {args.identity.name!r} (role {args.identity.role}); restart the router to load its rules")
        elif args.certs_command == "remove":
            dep = dp.remove_identity(args.folder, args.name)
            print(f"removed {args.name!r}; restart the router to load the new rules")
        else:
            dep = dp.Deployment(args.folder, dp.load_spec(args.folder))
    except (ValueError, FileExistsError, FileNotFoundError) as e:
        print(f"teleserver certs: {e}", file=sys.stderr)
        return 2
    _print(dep)
    return 0
