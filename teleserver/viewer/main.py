"""Command line of the viewer (`teleserver view`, `python -m teleserver.viewer`) and the child process that
`teleserver serve` starts.

    teleserver view [--viewer-host 127.0.0.1] [--viewer-port 8080] [--robot xarm7] [--port 7447 | --connect ...]
    teleserver view --recording FILE.mcap [--speed 1] [--loop] [--start 0]     # playback, no Zenoh
    teleserver replay FILE --viewer                                             # the same, from replay
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

from teleserver.security.zconfig import identity_of
from teleproto.session import TransportConfig
from teleserver.viewer.config import DEFAULT_HTTP_PORT, ViewerConfig
from teleserver.viewer.sources import ViewerSource
from teleserver.stop_signals import stop_on


def add_viewer_args(parser: argparse.ArgumentParser, mode: Literal["view", "serve", "replay"] = "view") -> None:
    """The viewer's options for `teleserver view` (all), `serve` (--no-viewer, --viewer-host, --viewer-port) or
    `replay` (--viewer, --viewer-host, --viewer-port)."""
    g = parser.add_argument_group("browser viewer")
    if mode == "serve":
        g.add_argument("--no-viewer", action="store_true", help="do not start the browser viewer process")
    if mode == "replay":
        g.add_argument("--viewer", action="store_true",
                       help="show the recording in the browser viewer (play / pause / seek) instead of publishing it")
    g.add_argument("--viewer-host", default="127.0.0.1",
                   help="address the viewer page listens on (default 127.0.0.1: this machine only). Another "
                        "address (0.0.0.0) also needs --viewer-expose")
    g.add_argument("--viewer-expose", action="store_true",
                   help="allow a --viewer-host that is not loopback: the page has no login, so anyone who reaches "
                        "it can press HOLD, switch sources and start recordings")
    g.add_argument("--viewer-port", type=int, default=DEFAULT_HTTP_PORT,
                   help=f"HTTP port of the viewer page (default {DEFAULT_HTTP_PORT}; a port in use is skipped)")
    if mode != "view":
        return
    g.add_argument("--robot", default="xarm7", help="robot name: the key prefix tele/<robot>/")
    g.add_argument("--recording", type=Path, default=None,
                   help="play this recording (.mcap) in the viewer instead of connecting to a server")
    g.add_argument("--speed", type=float, default=1.0, help="playback speed (with --recording)")
    g.add_argument("--loop", action="store_true", help="start over at the end (with --recording)")
    g.add_argument("--start", type=float, default=0.0, help="playback start [s] (with --recording)")
    g.add_argument("--paused", action="store_true", help="do not start playing at once (with --recording)")
    g.add_argument("--update-hz", type=float, default=30.0, help="scene / GUI update rate limit (default 30)")
    g.add_argument("--client-id", default=None, help="the viewer's client id (default viewer-<pid>)")
    g.add_argument("--no-cameras", action="store_true", help="do not subscribe to / show the cameras")
    g.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    g.add_argument("--stats-every", type=float, default=0.0,
                   help="print the viewer's update rate and inputs every N seconds (0: never)")
    g.add_argument("--nice", type=int, default=0,
                   help="lower this process's CPU priority by N (serve starts the viewer with 10)")
    g.add_argument("--parent", type=int, default=None, metavar="PID",
                   help="stop when process PID is no longer this one's parent (serve passes its own: a server "
                        "killed by SIGKILL leaves no viewer behind)")


def config_from_args(args: argparse.Namespace, transport: TransportConfig | None = None) -> ViewerConfig:
    cfg = ViewerConfig(robot=getattr(args, "robot", "xarm7"), host=args.viewer_host, port=args.viewer_port,
                       update_hz=getattr(args, "update_hz", 30.0), cameras=not getattr(args, "no_cameras", False),
                       expose=getattr(args, "viewer_expose", False))
    ident = identity_of(transport.config_file) if transport is not None else None
    if ident is not None:  # a deployment's identity: its own client ids only, read-only unless an operator
        cfg = replace(cfg, identity=ident, client_id=getattr(args, "client_id", None) or f"{ident[0]}-{os.getpid()}")
    elif getattr(args, "client_id", None):
        cfg = replace(cfg, client_id=args.client_id)
    if transport is not None:
        cfg = replace(cfg, transport=transport)
    return cfg


def exposure_warning(config: ViewerConfig) -> str | None:
    if config.is_loopback:
        return None
    return (f"viewer: WARNING: listening on {config.host}, not loopback: anyone who can reach port {config.port} "
            "can press HOLD, switch the control source and start or stop recordings")


def run(config: ViewerConfig, source: ViewerSource, stop: threading.Event, duration_s: float | None = None,
        stats_every_s: float = 0.0) -> int:
    """Serve the viewer of `source` until `stop` (or `duration_s`); prints the URL and, if asked, stats lines."""
    from teleserver.viewer.app import Viewer

    warning = exposure_warning(config)
    if warning:
        print(warning, file=sys.stderr, flush=True)
    with Viewer(config, source) as viewer:
        what = f"tele/{config.robot}/" if source.kind == "live" else str(getattr(source, "path", source.kind))
        print(f"viewer: {source.kind} view of {what} on {viewer.url}", flush=True)
        t0 = next_stats = time.monotonic()
        while not stop.is_set():
            now = time.monotonic()
            if duration_s is not None and now - t0 >= duration_s:
                break
            if stats_every_s > 0 and now >= next_stats:
                next_stats += stats_every_s
                s = viewer.stats()
                print("viewer-stats " + " ".join(f"{k}={v:.2f}" for k, v in sorted(s.items())), flush=True)
            stop.wait(0.1)
        if stats_every_s > 0:
            s = viewer.stats()
            print("viewer-stats " + " ".join(f"{k}={v:.2f}" for k, v in sorted(s.items())), flush=True)
    return 0


def _stop_on_signals() -> threading.Event:
    stop = threading.Event()
    stop_on(stop, signal.SIGINT, signal.SIGTERM)
    return stop


def _stop_with_parent(stop: threading.Event, parent: int, period_s: float = 0.5) -> None:
    """Set `stop` once `parent` is no longer this process's parent (it exited, even by SIGKILL: we are
    re-parented), checked every `period_s` on a daemon thread."""

    def watch() -> None:
        while not stop.wait(period_s):
            if os.getppid() != parent:
                print(f"teleserver view: the server (pid {parent}) is gone; stopping", file=sys.stderr, flush=True)
                stop.set()

    threading.Thread(target=watch, name="viewer-parent-watch", daemon=True).start()


def view_main(args: argparse.Namespace, transport: TransportConfig | None = None) -> int:
    """`teleserver view`: live (a Zenoh client of the server, `transport`) or, with --recording, playback."""
    if args.nice:
        os.nice(args.nice)
    try:
        config = config_from_args(args, transport)
    except ValueError as e:  # e.g. a host that is not loopback without --viewer-expose
        print(f"teleserver view: {e}", file=sys.stderr)
        return 2
    stop = _stop_on_signals()
    if args.parent is not None:
        _stop_with_parent(stop, args.parent)
    source: ViewerSource
    if args.recording is not None:
        from teleserver.viewer.playback import RecordingSource

        source = RecordingSource(args.recording, speed=args.speed, loop=args.loop, start_s=args.start,
                                 autoplay=not args.paused, cameras=config.cameras)
    else:
        from teleserver.viewer.live import LiveSource

        source = LiveSource(config)
    return run(config, source, stop, args.duration, args.stats_every)


def cli_view(args: argparse.Namespace) -> int:
    """The body of `teleserver view` (args from add_viewer_args + add_transport_args)."""
    from teleproto.session import transport_from_args

    return view_main(args, None if args.recording else transport_from_args(args, "client"))


def replay_viewer_main(args: argparse.Namespace) -> int:
    """The body of `teleserver replay FILE --viewer`: the file in the browser viewer, no Zenoh. Uses the replay
    command's file, speed, loop, start and no_cameras options and --viewer-host / --viewer-port."""
    from teleserver.viewer.playback import RecordingSource

    try:
        config = ViewerConfig(robot="replay", host=args.viewer_host, port=args.viewer_port,
                              cameras=not getattr(args, "no_cameras", False), expose=args.viewer_expose)
    except ValueError as e:
        print(f"teleserver replay: {e}", file=sys.stderr)
        return 2
    stop = _stop_on_signals()
    source = RecordingSource(args.file, speed=args.speed, loop=args.loop, start_s=args.start, autoplay=True,
                             cameras=config.cameras)
    print(f"replay: {args.file} ({source.duration_s:.1f} s) in the viewer; Ctrl-C stops", flush=True)
    return run(config, source, stop)


def build_parser() -> argparse.ArgumentParser:
    from teleproto.session import add_transport_args

    p = argparse.ArgumentParser(prog="teleserver view", description="browser viewer of a teleserver (viser)")
    add_viewer_args(p)
    add_transport_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    return cli_view(build_parser().parse_args(argv))


# -- the viewer as a child process of `teleserver serve` -------------------------------------------------------------
def _loopback(endpoint: str) -> str:
    """A server listen endpoint as a client on this machine reaches it (0.0.0.0 / [::] -> loopback)."""
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    host = {"0.0.0.0": "127.0.0.1", "[::]": "[::1]", "": "127.0.0.1"}.get(host, host)
    return f"{proto}/{host}:{port}"


def viewer_transport_args(server: TransportConfig) -> list[str]:
    """Zenoh options for a viewer next to a server with transport `server`: connect to what it listens on (on
    loopback), or to the same router / config it uses."""
    if server.config_file is not None:
        return ["--zenoh-config", str(server.config_file)]
    if server.mode == "client" or not server.listen:
        return [a for e in server.connect for a in ("--connect", e)]
    endpoints = [_loopback(e) for e in server.listen if not e.endswith(":0")]
    return [a for e in endpoints for a in ("--connect", e)]


@dataclass
class ViewerProcess:
    """`python -m teleserver.viewer ...` as a child process (its own interpreter: no GIL shared with control).

    `args`: the viewer's command-line options. `start()` launches it, `stop()` asks it to quit (SIGTERM), then
    kills it after `timeout_s`. Its output goes to this process's stdout / stderr.
    """

    args: list[str]
    python: str = sys.executable
    proc: subprocess.Popen | None = field(default=None, init=False)

    @classmethod
    def for_server(cls, *, robot: str, transport: TransportConfig, host: str = "127.0.0.1",
                   port: int = DEFAULT_HTTP_PORT, cameras: bool = True, nice: int = 10,
                   extra: list[str] | None = None, expose: bool = False) -> "ViewerProcess":
        args = ["--robot", robot, "--viewer-host", host, "--viewer-port", str(port), "--nice", str(nice),
                "--parent", str(os.getpid()),
                *viewer_transport_args(transport), *([] if cameras else ["--no-cameras"]),
                *(["--viewer-expose"] if expose else []), *(extra or [])]
        return cls(args)

    @property
    def command(self) -> list[str]:
        return [self.python, "-m", "teleserver.viewer", *self.args]

    def start(self) -> "ViewerProcess":
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(self.command, env=env)
        return self

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout_s: float = 5.0) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout_s)
        return self.proc.returncode

    def __enter__(self) -> "ViewerProcess":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
