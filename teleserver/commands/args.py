"""Helpers shared by the command groups."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def emit(text: str, output: str | None, note: str = "") -> int:
    """Write `text` to `output`, or to stdout when no file is given."""
    if output:
        Path(output).write_text(text)
        print(f"wrote {output}{note}", file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0


def add_transport_args(parser: argparse.ArgumentParser) -> None:
    from teleproto.session import add_transport_args as add

    add(parser)
