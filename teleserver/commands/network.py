"""The network around the server: a Zenoh router (`router`), the deployment's certificates and rules
(`certs`), a fault-injecting proxy (`fault-proxy`)."""

from __future__ import annotations

import argparse
from pathlib import Path



def _cmd_fault_proxy(args: argparse.Namespace) -> int:
    if args.kind == "udp":
        from teleserver.faults.udp_proxy import main as proxy_main
    else:
        from teleserver.faults.tcp_proxy import main as proxy_main
    return proxy_main(args.rest)


def _cmd_router(args: argparse.Namespace) -> int:
    from teleserver.security.router import main as router_main

    return router_main(args.config, args.listen, not args.no_denial_report, args.status_every, args.duration,
                       insecure=args.insecure)


def _cmd_certs(args: argparse.Namespace) -> int:
    from teleserver.security.cli import certs_main

    return certs_main(args)


def register(sub: argparse._SubParsersAction) -> None:
    """Add this group's sub-commands to the `teleserver` parser."""
    rt = sub.add_parser("router", help="a Zenoh router in this process (where zenohd is not installed), with "
                                       "TLS, authentication and access control from a config file")
    rt.add_argument("--config", type=Path, default=None, metavar="FILE",
                    help="Zenoh configuration (JSON5), e.g. deploy/router/router.json5 from `teleserver certs init`")
    rt.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                    help="listen here instead (repeatable; default without --config: tcp/127.0.0.1:7447)")
    rt.add_argument("--no-denial-report", action="store_true",
                    help="do not read Zenoh's access-control log to report refused traffic")
    rt.add_argument("--status-every", type=float, default=10.0, help="print denial counts this often [s]")
    rt.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    rt.add_argument("--insecure", action="store_true",
                    help="listen on a non-loopback endpoint without TLS and access control anyway (refused "
                         "otherwise: anyone on the network could then drive the robot)")
    rt.set_defaults(func=_cmd_router)

    from teleserver.security.cli import add_certs_parser  # argparse only

    add_certs_parser(sub).set_defaults(func=_cmd_certs)

    fp = sub.add_parser("fault-proxy", help="a loopback UDP / TCP proxy that delays, drops, duplicates, reorders "
                                           "(UDP) or delays, throttles and cuts (TCP) Zenoh links")
    fp.add_argument("kind", choices=("udp", "tcp"))
    fp.add_argument("rest", nargs=argparse.REMAINDER, help="the proxy's own options (see --help after the kind)")
    fp.set_defaults(func=_cmd_fault_proxy)
