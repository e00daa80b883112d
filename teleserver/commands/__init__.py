"""The `teleserver` command's groups, one module each, every module registering its own sub-commands."""

from __future__ import annotations

import argparse

from teleserver.commands import config, control, network, recordings, robot, serve, viewer

GROUPS = (serve, config, viewer, control, recordings, robot, network)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="teleserver", description="Haptic-ACT teleoperation server")
    sub = p.add_subparsers(dest="command", required=True)
    for group in GROUPS:
        group.register(sub)
    return p
