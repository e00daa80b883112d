"""`teleserver serve`: the teleoperation server with its robot backend and the browser viewer."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from teleserver.commands.args import add_transport_args, camera_list, ensemble_weight, image_size


def _cmd_serve(args: argparse.Namespace) -> int:
    import asyncio
    import logging
    import signal

    from teleserver.control.arbitration import ArbiterConfig
    from teleserver.drivers.sim import SimDriverConfig
    from teleserver.recording.recorder import RecorderConfig
    from teleserver.server.app import TeleServer
    from teleserver.control.policy_source import PolicySourceConfig
    from teleserver.drivers.sim_process import SimProcessConfig, WorkerConfig
    from teleserver.realtime import RealtimeConfig
    from teleserver.server.config import ServerConfig
    from teleserver.server.layout import describe
    from teleserver.sim.scene import SceneConfig
    from teleproto.session import transport_from_args
    from teleserver.twin.mapping import ClutchConfig

    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    cameras = () if args.no_cameras else args.cameras
    scene = SceneConfig(camera_height=args.camera_size[0], camera_width=args.camera_size[1])
    config = ServerConfig(
        robot=args.robot,
        transport=transport_from_args(args, "server"),
        publish_cameras=not args.no_cameras,
        arbiter=ArbiterConfig(silence_timeout_s=args.silence_timeout,
                              policy_silence_timeout_s=args.policy_silence_timeout),
        clutch=ClutchConfig(scale=args.scale),
        sim=SimDriverConfig(mode="realtime", seed=args.seed, cameras=cameras, scene=scene),
        recorder=RecorderConfig(directory=args.record_dir),
        haptics_enabled=args.haptics == "on",
        policy=PolicySourceConfig(blend_s=args.policy_blend, ensemble_m=args.policy_ensemble),
        realtime=RealtimeConfig(mode=args.realtime, priority=args.realtime_priority),
    )
    from teleserver.drivers.composite import make_driver
    from teleserver.drivers.inspire import InspireConfig
    from teleserver.drivers.xarm import XArmConfig

    from teleserver.viewer.config import is_loopback_host

    if not args.no_viewer and not args.viewer_expose and not is_loopback_host(args.viewer_host):
        print(f"teleserver serve: --viewer-host {args.viewer_host} is not loopback: anyone who reaches the page can "
              "press its controls; add --viewer-expose to accept that (docs/viewer.md)", file=sys.stderr)
        return 2
    if args.backend.startswith("xarm") and not args.arm_ip:
        print("teleserver serve: --backend with a real xArm needs --arm-ip ADDRESS", file=sys.stderr)
        return 2
    driver = make_driver(args.backend, sim=config.sim,
                         arm=XArmConfig(ip=args.arm_ip, joint4=args.joint4, command_rate_hz=args.arm_rate),
                         hand=InspireConfig(port=args.hand_port, hand_id=args.hand_id, speed=args.hand_speed,
                                            force_threshold=args.hand_force),
                         profile=args.calibration, layout=args.layout,
                         sim_process=SimProcessConfig(worker=WorkerConfig(
                             jpeg_quality=config.jpeg_quality,
                             physics_priority=config.realtime.priority - 1 if args.realtime != "off" else None)))
    shaped = None
    if args.inject:  # latency / loss injection on named streams (docs/faults.md)
        from teleserver.faults.shaper import ShapedSession
        from teleserver.faults.spec import InjectSpecError, parse_inject
        from teleproto.session import open_session

        try:
            links = parse_inject(args.inject, seed=args.inject_seed)
        except InjectSpecError as e:
            print(f"teleserver serve: --inject: {e}", file=sys.stderr)
            return 2
        shaped = ShapedSession(open_session(config.transport), links, config.robot)
        print(f"teleserver: injecting {args.inject!r}", flush=True)
    server = TeleServer(config, driver, session=shaped)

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
        backend = f"simulation, seed {args.seed}" if args.backend == "sim" else args.backend
        print(f"teleserver: serving robot {config.robot!r} ({backend}) on {endpoints}; Ctrl-C stops", flush=True)
        for line in describe(server):
            print(f"teleserver: {line}", flush=True)
        viewer = _start_viewer(args, config)  # after the server is up: the viewer connects at once
        started = loop.time()
        try:
            while not runner.done():
                await asyncio.wait([runner], timeout=args.print_every)
                if runner.done() or (args.duration and loop.time() - started >= args.duration):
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


def _start_viewer(args: argparse.Namespace, config):
    """The browser viewer as a child process (its own interpreter: it never takes the control loop's GIL)."""
    if args.no_viewer:
        return None
    from teleserver.viewer.main import ViewerProcess

    extra = ["--zenoh-config", str(args.viewer_zenoh_config)] if args.viewer_zenoh_config else None
    viewer = ViewerProcess.for_server(robot=config.robot, transport=config.transport, host=args.viewer_host,
                                      port=args.viewer_port, cameras=config.publish_cameras, extra=extra,
                                      expose=args.viewer_expose).start()
    print(f"teleserver: viewer on http://{args.viewer_host}:{args.viewer_port}", flush=True)
    return viewer


def register(sub: argparse._SubParsersAction) -> None:
    """Add `serve` to the `teleserver` parser."""
    serve = sub.add_parser("serve", help="run the teleoperation server (simulated robot, embedded Zenoh peer)")
    serve.add_argument("--robot", default="xarm7", help="robot name: the key-expression prefix tele/<robot>/")
    serve.add_argument("--seed", type=int, default=0, help="scene seed: block pose and size")
    serve.add_argument("--no-cameras", action="store_true", help="do not render or publish cameras")
    serve.add_argument("--cameras", type=camera_list, default=("front", "wrist"),
                       help="simulation: comma-separated cameras to render and publish (default front,wrist)")
    serve.add_argument("--camera-size", type=image_size, default=(480, 640),
                       help="simulation: rendered HxW (default 480x640, the paper's; a policy trained on 240x320 "
                            "renders sees those best)")
    serve.add_argument("--scale", type=float, default=1.0, help="operator-to-robot translation scale")
    serve.add_argument("--silence-timeout", type=float, default=0.25,
                       help="hold when the controlling operator is silent this long [s] (default 0.25)")
    serve.add_argument("--policy-silence-timeout", type=float, default=1.0,
                       help="the same for a policy worker (its chunks' horizon is checked on its own) [s] "
                            "(default 1.0)")
    serve.add_argument("--policy-blend", type=float, default=0.5,
                       help="handover blend between operator and policy [s] (default 0.5; 0 switches at once)")
    serve.add_argument("--policy-ensemble", type=ensemble_weight, default=0.01, metavar="M|off",
                       help="temporal ensembling of the policy's chunks, weights exp(-M i) (default 0.01, ACT's); "
                            "off: the newest chunk drives")
    serve.add_argument("--layout", choices=("split", "inprocess"), default="split",
                       help="split (default): the simulation (physics, cameras, JPEG encoding) in a process of its "
                            "own, the control loop alone in this one; inprocess: all in one process")
    serve.add_argument("--realtime", choices=("auto", "off", "require"), default="auto",
                       help="SCHED_FIFO for the tick thread, memory locked, the garbage collector between ticks: "
                            "auto (default) where permitted (root or CAP_SYS_NICE), saying so once where not; "
                            "require: refuse to start without; off: normal priority")
    serve.add_argument("--realtime-priority", type=int, default=80,
                       help="SCHED_FIFO priority of the tick thread (2-99; the simulator's physics gets one less)")
    serve.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    serve.add_argument("--print-every", type=float, default=5.0, help="status line period [s]")
    from teleserver.drivers.composite import BACKENDS

    hw = serve.add_argument_group("robot backend (real hardware)")
    hw.add_argument("--backend", choices=BACKENDS, default="sim",
                    help="sim (default) | xarm+inspire | sim-arm+inspire | xarm+sim-hand")
    hw.add_argument("--arm-ip", default=None, help="the xArm controller's address (required with a real arm)")
    hw.add_argument("--joint4", choices=("current", "legacy"), default="current",
                    help="joint 4 range of the arm generation (see docs/hardware.md)")
    hw.add_argument("--arm-rate", type=float, default=100.0, help="servo command rate [Hz] (<= 250)")
    hw.add_argument("--hand-port", default="/dev/ttyUSB0", help="the Inspire hand's RS485 adapter")
    hw.add_argument("--hand-id", type=int, default=1)
    hw.add_argument("--hand-speed", type=int, default=1000, help="SPEED_SET 0..1000")
    hw.add_argument("--hand-force", type=int, default=500, help="FORCE_SET threshold 0..1000")
    hw.add_argument("--calibration", default=None,
                    help="force profile (name or JSON file) for a real hand (default inspire_rh56_table1)")
    serve.add_argument("--record-dir", type=Path, default=Path("recordings"),
                       help="where episodes are recorded (default ./recordings)")
    serve.add_argument("--haptics", choices=("on", "off"), default="on",
                       help="glove feedback (a study condition): off still measures and records the forces but "
                            "sends the glove nothing; `record ... --haptics on|off` switches it at run time")
    serve.add_argument("--inject", default=None, metavar="SPEC",
                       help="inject latency / loss, e.g. 'operator=150ms+-40ms,loss=5%%' (docs/faults.md)")
    serve.add_argument("--inject-seed", type=int, default=0)
    serve.add_argument("-v", "--verbose", action="store_true")
    from teleserver.viewer.main import add_viewer_args  # argparse only, no viser import

    add_viewer_args(serve, "serve")
    serve.add_argument("--viewer-zenoh-config", type=Path, default=None, metavar="FILE",
                       help="the viewer's own Zenoh configuration (its identity in a secured deployment; default: "
                            "the server's transport)")
    add_transport_args(serve)
    serve.set_defaults(func=_cmd_serve)
