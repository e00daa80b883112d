"""The browser viewer of a running server or of a recording (`view`)."""

from __future__ import annotations

import argparse

from teleserver.commands.args import add_transport_args


def _cmd_view(args: argparse.Namespace) -> int:
    from teleserver.viewer.main import cli_view

    return cli_view(args)


def register(sub: argparse._SubParsersAction) -> None:
    """Add this group's sub-commands to the `teleserver` parser."""
    from teleserver.viewer.main import add_viewer_args  # argparse only, no viser import

    view = sub.add_parser("view", help="the browser viewer of a running server (or, with --recording, of a file)")
    add_viewer_args(view, "view")
    add_transport_args(view)
    view.set_defaults(func=_cmd_view)
