"""`teleserver serve`: the teleoperation server with its robot backend and the browser viewer.

Every option is a field of `ServeConfig` (teleserver/server/deployment.py): `--config FILE.toml` loads a deployment
file, the flags below override it, `--show-config` prints the result. The flags are generated from the table
`FLAGS` (a flag names the fields it sets; its type, choices and default come from the dataclasses).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from teleserver.settings.types import camera_list, ensemble_weight, image_size, on_off
from teleserver.server.deployment import ServeConfig
from teleserver.settings import Flag, SettingsError, add_flags, apply_flags, dump_config, flag, load_config
from teleserver.settings.transport import transport_flags

GENERAL = [
    flag("--robot", "server.robot", "robot name: the key-expression prefix tele/<robot>/"),
    flag("--seed", "server.sim.seed", "scene seed: block pose and size"),
    flag("--no-cameras", "server.publish_cameras", "do not render or publish cameras", const=False),
    flag("--cameras", "server.sim.cameras", "simulation: comma-separated cameras to render and publish",
         type=camera_list),
    flag("--camera-size", ("server.sim.scene.camera_height", "server.sim.scene.camera_width"),
         "simulation: rendered HxW (480x640 is the paper's; a policy trained on 240x320 renders sees those best)",
         type=image_size, show=lambda v: f"{v[0]}x{v[1]}", metavar="HxW"),
    flag("--scale", "server.clutch.scale", "operator-to-robot translation scale"),
    flag("--silence-timeout", "server.arbiter.silence_timeout_s",
         "hold when the controlling operator is silent this long [s]"),
    flag("--policy-silence-timeout", "server.arbiter.policy_silence_timeout_s",
         "the same for a policy worker (its chunks' horizon is checked on its own) [s]"),
    flag("--policy-blend", "server.policy.blend_s",
         "handover blend between operator and policy [s] (0 switches at once)"),
    flag("--policy-ensemble", "server.policy.ensemble_m", "temporal ensembling of the policy's chunks, weights "
         "exp(-M i) (0.01 is ACT's); off: the newest chunk drives", type=ensemble_weight, metavar="M|off"),
    flag("--layout", "backend.layout", "split: the simulation (physics, cameras, JPEG encoding) in a process of "
         "its own, the control loop alone in this one; inprocess: all in one process"),
    flag("--realtime", "server.realtime.mode", "SCHED_FIFO for the tick thread, memory locked, the garbage "
         "collector between ticks: auto where permitted (root or CAP_SYS_NICE), saying so once where not; "
         "require: refuse to start without; off: normal priority"),
    flag("--realtime-priority", "server.realtime.priority",
         "SCHED_FIFO priority of the tick thread (2-99; the simulator's physics gets one less)"),
    flag("--record-dir", "server.recorder.directory", "where episodes are recorded"),
    flag("--haptics", "server.haptics_enabled", "glove feedback (a study condition): off still measures and "
         "records the forces but sends the glove nothing; `record ... --haptics on|off` switches it at run time",
         type=on_off, metavar="on|off"),
    flag("--duration", "run.duration_s", "stop after this many seconds"),
    flag("--print-every", "run.print_every_s", "status line period [s]"),
    flag("--inject", "run.inject", "inject latency / loss, e.g. 'operator=150ms+-40ms,loss=5%' (docs/faults.md)",
         metavar="SPEC"),
    flag("--inject-seed", "run.inject_seed", "seed of the injected faults"),
    flag(("-v", "--verbose"), "run.verbose", "log at INFO", const=True),
]
HARDWARE = [
    flag("--backend", "backend.kind", "sim | xarm+inspire | sim-arm+inspire | xarm+sim-hand"),
    flag("--arm-ip", "backend.arm.ip", "the xArm controller's address (required with a real arm)"),
    flag("--joint4", "backend.arm.joint4", "joint 4 range of the arm generation: current | legacy "
         "(docs/hardware.md)"),
    flag("--arm-rate", "backend.arm.command_rate_hz", "servo command rate [Hz] (<= 250)"),
    flag("--hand-port", "backend.hand.port", "the Inspire hand's RS485 adapter"),
    flag("--hand-id", "backend.hand.hand_id", "the hand's bus id"),
    flag("--hand-speed", "backend.hand.speed", "SPEED_SET 0..1000"),
    flag("--hand-force", "backend.hand.force_threshold", "FORCE_SET threshold 0..1000"),
    flag("--calibration", "backend.calibration",
         "force profile (name or JSON file) for a real hand; none: inspire_rh56_table1"),
]
VIEWER = [
    flag("--no-viewer", "viewer.enabled", "do not start the browser viewer process", const=False),
    flag("--viewer-host", "viewer.host", "address the viewer page listens on (127.0.0.1: this machine only); "
         "another address (0.0.0.0) also needs --viewer-expose"),
    flag("--viewer-port", "viewer.port", "HTTP port of the viewer page (a port in use is skipped)"),
    flag("--viewer-expose", "viewer.expose", "allow a --viewer-host that is not loopback: the page has no login, "
         "so anyone who reaches it can press HOLD, switch sources and start recordings", const=True),
    flag("--viewer-zenoh-config", "viewer.zenoh_config", "the viewer's own Zenoh configuration (its identity in "
         "a secured deployment; none: the server's transport)", metavar="FILE"),
]
TRANSPORT = transport_flags("server.transport", "server")
FLAGS: list[Flag] = GENERAL + HARDWARE + VIEWER + TRANSPORT


def add_config_args(parser: argparse.ArgumentParser) -> None:
    """--config / --show-config and every flag of FLAGS, in their groups."""
    defaults = ServeConfig()
    parser.add_argument("--config", type=Path, default=None, metavar="FILE.toml",
                        help="a deployment file (configs/*.toml); the flags below override it")
    parser.add_argument("--show-config", action="store_true",
                        help="print the effective configuration (file, flags, defaults) as TOML and exit")
    add_flags(parser, GENERAL, ServeConfig, defaults)
    add_flags(parser.add_argument_group("robot backend (real hardware)"), HARDWARE, ServeConfig, defaults)
    add_flags(parser.add_argument_group("browser viewer"), VIEWER, ServeConfig, defaults)
    add_flags(parser.add_argument_group("Zenoh transport"), TRANSPORT, ServeConfig, defaults)


def config_from_args(args: argparse.Namespace) -> ServeConfig:
    """The file's configuration (or the defaults) with the flags given applied (SettingsError: one line)."""
    cfg = load_config(ServeConfig(), args.config) if args.config is not None else ServeConfig()
    return apply_flags(cfg, FLAGS, args)


def show(cfg: ServeConfig, source: Path | None) -> str:
    origin = f"{source}, the flags given, the defaults" if source else "the flags given, the defaults"
    return dump_config(cfg, f"teleserver serve: the effective configuration ({origin}).\n"
                            "`teleserver serve --config FILE` loads it back unchanged; \"none\" stands for no value.")


def effective_or_error(args: argparse.Namespace, prog: str) -> ServeConfig | None:
    """The configuration `args` give, or None after printing why not (one line, `prog: ...`)."""
    try:
        return config_from_args(args)
    except SettingsError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return None


def _cmd_serve(args: argparse.Namespace) -> int:
    import asyncio
    import logging
    import signal

    from teleserver.drivers import registry
    from teleserver.drivers.sim_process import SimProcessConfig, WorkerConfig
    from teleserver.server.app import TeleServer
    from teleserver.server.layout import describe
    from teleserver.viewer.config import is_loopback_host

    cfg = effective_or_error(args, "teleserver serve")
    if cfg is None:
        return 2
    if args.show_config:
        sys.stdout.write(show(cfg, args.config))
        return 0
    logging.basicConfig(level=logging.INFO if cfg.run.verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    import faulthandler

    try:  # `kill -USR1 PID`: every thread's stack, to stderr
        faulthandler.register(signal.SIGUSR1, all_threads=True)
    except (ValueError, OSError):  # a stderr with no file descriptor (serve called in-process, output captured)
        pass
    config = cfg.effective_server()
    if cfg.viewer.enabled and not cfg.viewer.expose and not is_loopback_host(cfg.viewer.host):
        print(f"teleserver serve: --viewer-host {cfg.viewer.host} is not loopback: anyone who reaches the page can "
              "press its controls; add --viewer-expose to accept that (docs/viewer.md)", file=sys.stderr)
        return 2
    driver = registry.build(cfg.backend, sim=config.sim, sim_process=SimProcessConfig(worker=WorkerConfig(
        jpeg_quality=config.jpeg_quality,
        physics_priority=config.realtime.priority - 1 if config.realtime.mode != "off" else None,
        lock_memory=config.realtime.mode != "off" and config.realtime.lock_memory)))
    shaped = None
    if cfg.run.inject:  # latency / loss injection on named streams (docs/faults.md)
        from teleproto.session import open_session
        from teleserver.faults.shaper import ShapedSession
        from teleserver.faults.spec import InjectSpecError, parse_inject

        try:
            links = parse_inject(cfg.run.inject, seed=cfg.run.inject_seed)
        except InjectSpecError as e:
            print(f"teleserver serve: --inject: {e}", file=sys.stderr)
            return 2
        shaped = ShapedSession(open_session(config.transport), links, config.robot)
        print(f"teleserver: injecting {cfg.run.inject!r}", flush=True)
    server = TeleServer(config, driver, session=shaped)
    if args.config is not None:
        print(f"teleserver: configuration {args.config}", flush=True)

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        runner = asyncio.create_task(server.run(stop))
        started = asyncio.create_task(server.started.wait())
        await asyncio.wait([runner, started], return_when=asyncio.FIRST_COMPLETED)
        if runner.done():  # it failed before serving (a driver that cannot connect, a port in use, ...)
            started.cancel()
            e = runner.exception()
            raise SystemExit(f"teleserver serve: {e}" if isinstance(e, PermissionError | ConnectionError) and
                             "without TLS" in str(e) else f"teleserver serve: could not start: {e!r}")
        endpoints = ", ".join(config.transport.listen or config.transport.connect) or str(config.transport.config_file)
        backend = f"simulation, seed {config.sim.seed}" if cfg.backend.kind == "sim" else cfg.backend.kind
        print(f"teleserver: serving robot {config.robot!r} ({backend}) on {endpoints}; Ctrl-C stops", flush=True)
        for line in describe(server):
            print(f"teleserver: {line}", flush=True)
        viewer = _start_viewer(cfg, config)  # after the server is up: the viewer connects at once
        started = loop.time()
        try:
            while not runner.done():
                await asyncio.wait([runner], timeout=cfg.run.print_every_s)
                if runner.done() or (cfg.run.duration_s and loop.time() - started >= cfg.run.duration_s):
                    break
                st = server.status()
                lat = st.latencies_ms
                print(f"teleserver: source={st.source} holder={st.holder} tick={st.rates_hz['tick']:.0f}Hz "
                      f"state={st.rates_hz['state']:.0f}Hz hand={st.rates_hz['operator_hand']:.0f}Hz "
                      f"lateness p99={_ms(lat.get('tick_lateness_p99'))} "
                      f"op->cmd p50={_ms(lat.get('operator_to_command_p50'))} "
                      f"rejected={st.counters.get('rejected', 0)} | {st.message}", flush=True)
        finally:
            if viewer is not None:
                await asyncio.to_thread(viewer.stop)
        stop.set()
        await runner
        print("teleserver: stopped", flush=True)

    try:
        asyncio.run(main())
    finally:
        if shaped is not None:
            shaped.close()
    return 0


def _ms(value: float | None) -> str:
    """A latency for a status line: '1.23ms', or '-' before there is a figure."""
    return "-" if value is None or value != value else f"{value:.2f}ms"


def _start_viewer(cfg: ServeConfig, config):
    """The browser viewer as a child process (its own interpreter: it never takes the control loop's GIL)."""
    if not cfg.viewer.enabled:
        return None
    from teleserver.viewer.main import ViewerProcess

    v = cfg.viewer
    extra = ["--zenoh-config", str(v.zenoh_config)] if v.zenoh_config else None
    viewer = ViewerProcess.for_server(robot=config.robot, transport=config.transport, host=v.host, port=v.port,
                                      cameras=config.publish_cameras, extra=extra, expose=v.expose).start()
    print(f"teleserver: viewer on http://{v.host}:{v.port}", flush=True)
    return viewer




def register(sub: argparse._SubParsersAction) -> None:
    """Add `serve` to the `teleserver` parser."""
    serve = sub.add_parser("serve", help="run the teleoperation server (simulated robot, embedded Zenoh peer)",
                           description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_args(serve)
    serve.set_defaults(func=_cmd_serve)
