"""The `teleserver` command: its sub-commands live in teleserver/commands/, one module per group."""

from __future__ import annotations

import sys

from teleserver.commands import build_parser


def main(argv: list[str] | None = None) -> int:
    from teleproto.session import ExposureRefused

    args = build_parser().parse_args(argv)
    from teleserver.realtime import drop_inherited_realtime

    drop_inherited_realtime("teleserver")
    from teleserver.provenance import provenance

    provenance()  # the code as it is now: what this run's recordings and reports name
    try:
        return int(args.func(args))
    except ExposureRefused as e:  # would listen on the network unsecured: one clear line
        print(f"teleserver {args.command}: {e}", file=sys.stderr)
        return 2
    except ValueError as e:  # a configuration value out of range (validated by the typed configs): one clear line
        if getattr(args, "verbose", False):
            raise
        print(f"teleserver {args.command}: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
