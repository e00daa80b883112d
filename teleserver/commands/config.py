"""`teleserver config show`: the effective deployment configuration as TOML (the same as `serve --show-config`)."""

from __future__ import annotations

import argparse
import sys


def _cmd_config(args: argparse.Namespace) -> int:
    from teleserver.commands.serve import effective_or_error, show

    cfg = effective_or_error(args, "teleserver config")
    if cfg is None:
        return 2
    sys.stdout.write(show(cfg, args.config))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add `config` to the `teleserver` parser."""
    from teleserver.commands.serve import add_config_args

    cfg = sub.add_parser("config", help="deployment files: print the effective configuration of `serve`")
    verbs = cfg.add_subparsers(dest="verb", required=True)
    show = verbs.add_parser("show", help="print the configuration `teleserver serve` would run with (a file, the "
                                         "flags given, the defaults) as TOML that loads back unchanged")
    add_config_args(show)
    show.set_defaults(func=_cmd_config)
