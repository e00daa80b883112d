"""The browser viewer (viser): the set-point twin as a ghost beside the measured robot, the scene objects, the
cameras, fingertip forces and glove duty, rates and latencies, and the same controls as any client (hold, source,
recording). It runs as its own process (`teleserver view`, started by `teleserver serve`), a plain Zenoh client;
`teleserver view --recording FILE` plays a recording instead, without Zenoh.

Modules: `config` (ViewerConfig), `sources` (the source interface), `live` (Zenoh), `playback` (recordings),
`tracking` (set-point -> feedback), `scene` (robots and objects), `panels` (GUI), `app` (Viewer, render thread),
`main` (command line, the child process of `serve`).

Importing this package does not import viser; `Viewer`, `LiveSource` and `RecordingSource` are loaded on first use.
"""

from __future__ import annotations

from typing import Any

from teleserver.viewer.config import DEFAULT_HTTP_PORT, ViewerConfig, is_loopback_host
from teleserver.viewer.main import ViewerProcess, add_viewer_args, cli_view, replay_viewer_main, view_main

_LAZY = {"Viewer": "teleserver.viewer.app", "LiveSource": "teleserver.viewer.live",
         "RecordingSource": "teleserver.viewer.playback"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'teleserver.viewer' has no attribute {name!r}")


__all__ = ["DEFAULT_HTTP_PORT", "LiveSource", "RecordingSource", "Viewer", "ViewerConfig", "ViewerProcess",
           "add_viewer_args", "cli_view", "is_loopback_host", "replay_viewer_main", "view_main"]
