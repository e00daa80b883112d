"""The `teleserver` command."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _cmd_sim_demo(args: argparse.Namespace) -> int:
    from teleserver.sim.demo import DemoConfig, run

    return run(DemoConfig(duration_s=args.duration, seed=args.seed, cameras=not args.no_cameras,
                          frames_dir=args.frames))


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
    from teleserver.transport.session import transport_from_args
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
        from teleserver.transport.session import open_session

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


def _cmd_view(args: argparse.Namespace) -> int:
    from teleserver.viewer.main import cli_view

    return cli_view(args)


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from teleserver.haptics.fit import calibrate_main

    try:
        calibrate_main(args.csv, args.name, args.output, base=args.base)
    except (ValueError, OSError) as e:  # a bad CSV names its lines
        print(f"teleserver calibrate: {e}", file=sys.stderr)
        return 2
    return 0


def _cmd_record(args: argparse.Namespace) -> int:
    from teleserver.protocol.keys import Keys
    from teleserver.recording.client import request_record
    from teleserver.transport.session import open_session, transport_from_args

    from teleserver.security.zconfig import check_client_id, own_client_id

    client_id = args.client_id or own_client_id(args.zenoh_config, "recorder-cli")
    check_client_id(args.zenoh_config, client_id)  # ValueError (one line from main): the router would refuse it
    with open_session(transport_from_args(args, "client")) as session:
        reply = request_record(session, Keys(args.robot), client_id, args.action, label=args.label,
                               operator_id=args.operator_id, notes=args.notes or "", task=args.task,
                               operator_group=args.operator_group, haptics=args.haptics)
    if reply is None:
        print("record: no server answered (is `teleserver serve` running on this port / router?)", file=sys.stderr)
        return 2
    state = f"recording {reply.episode_id}" if reply.recording else "not recording"
    print(f"record {args.action}: {'ok' if reply.ok else 'refused'}: {reply.reason} [{state}] {reply.path}")
    return 0 if reply.ok else 1


def _cmd_control(args: argparse.Namespace) -> int:
    from teleserver.control.client import VERBS, read_status, request_control
    from teleserver.protocol.keys import Keys
    from teleserver.transport.session import open_session, transport_from_args

    from teleserver.security.zconfig import check_client_id

    check_client_id(args.zenoh_config, args.client_id)  # ValueError (one line from main): the router would refuse it
    keys = Keys(args.robot)
    with open_session(transport_from_args(args, "client")) as session:
        if args.action == "status":
            st = read_status(session, keys, timeout_s=args.timeout)
            if st is None:
                print("control: no status from a server (is `teleserver serve` running on this port / router?)",
                      file=sys.stderr)
                return 2
            print(f"source {st.source}, holder {st.holder or '-'}: {st.message}")
            return 0
        action, source = VERBS[args.action]
        reply = request_control(session, keys, args.client_id, action, source, operator_id=args.operator_id,
                                timeout_s=args.timeout)
    if reply is None:
        print("control: no server answered (is `teleserver serve` running on this port / router?)", file=sys.stderr)
        return 2
    print(f"control {args.action}: {'ok' if reply.ok else 'refused'}: {reply.reason} "
          f"[source {reply.source}, holder {reply.holder or '-'}]")
    return 0 if reply.ok else 1


def _cmd_scene(args: argparse.Namespace) -> int:
    from teleserver.protocol.keys import Keys
    from teleserver.sim.client import describe, request_scene
    from teleserver.transport.session import open_session, transport_from_args

    from teleserver.security.zconfig import check_client_id

    check_client_id(args.zenoh_config, args.client_id)  # ValueError (one line from main): the router would refuse it
    with open_session(transport_from_args(args, "client")) as session:
        reply = request_scene(session, Keys(args.robot), args.client_id, args.action,
                              seed=args.seed if args.action == "reset" else None, timeout_s=args.timeout)
    if reply is None:
        print("scene: no server answered (is `teleserver serve` running on this port / router?)", file=sys.stderr)
        return 2
    print(f"scene {args.action}: {'ok' if reply.ok else 'refused'}: "
          + (f"{reply.reason}; " if reply.ok and args.action == "reset" else "") + describe(reply))
    return 0 if reply.ok else 1


def _cmd_analyze(args: argparse.Namespace) -> int:
    from teleserver.analysis.study import AnalysisConfig, StudyError, analyze_main

    try:
        cfg = AnalysisConfig(contact_threshold_n=args.contact_threshold, min_duration_s=args.min_contact,
                             labels=None if args.all_labels else tuple(args.labels), per=args.per)
        argv = ["teleserver", "analyze", *map(str, args.recordings), "-o", str(args.output),
                "--contact-threshold", f"{args.contact_threshold:g}", "--min-contact", f"{args.min_contact:g}",
                *(["--all-labels"] if args.all_labels else ["--labels", *args.labels]), "--per", args.per]
        return analyze_main(args.recordings, args.output, cfg, argv)
    except (StudyError, ValueError, OSError) as e:
        print(f"teleserver analyze: {e}", file=sys.stderr)
        return 2


def _cmd_recover(args: argparse.Namespace) -> int:
    from teleserver.recording.reader import recover

    report = recover(args.file, args.output)
    state = "was complete" if report.was_complete else f"was truncated ({report.truncated_error})"
    print(f"recover: {report.source} {state}; wrote {report.messages} messages to {report.output}")
    for topic, n in sorted(report.topics.items()):
        print(f"  {topic}: {n}")
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    if args.viewer:  # the file in the browser viewer (play / pause / seek), nothing published on Zenoh
        from teleserver.viewer.main import replay_viewer_main

        return replay_viewer_main(args)
    import signal

    from teleserver.stop_signals import stop_on
    import threading

    from teleserver.protocol.keys import Keys
    from teleserver.recording.replay import ReplayConfig, replay
    from teleserver.transport.session import open_session, transport_from_args

    config = ReplayConfig(speed=args.speed, loop=args.loop, start_s=args.start, end_s=args.end,
                          cameras=not args.no_cameras)
    stop = threading.Event()
    stop_on(stop, signal.SIGINT)
    print(f"replay: {args.file} on tele/{args.robot}/ at {args.speed}x{' (loop)' if args.loop else ''}; Ctrl-C stops",
          flush=True)
    with open_session(transport_from_args(args, "server")) as session:
        stats = replay(session, Keys(args.robot), args.file, config, stop)
    print(f"replay: published {stats.published} messages ({stats.rejected} rejected, {stats.loops} loops)")
    return 0


def image_size(text: str) -> tuple[int, int]:
    """An argparse type: "HEIGHTxWIDTH" in pixels, e.g. 240x320."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HEIGHTxWIDTH (e.g. 240x320), got {text!r}") from None
    if h < 16 or w < 16:
        raise argparse.ArgumentTypeError(f"{text}: at least 16x16")
    return h, w


def _camera_list(text: str) -> tuple[str, ...]:
    from teleserver.sim.scene import CAMERAS

    names = tuple(c for c in text.split(",") if c)
    unknown = [c for c in names if c not in CAMERAS]
    if not names or unknown:
        raise argparse.ArgumentTypeError(f"unknown cameras {unknown or text!r}; available: {','.join(CAMERAS)}")
    return names


def _ensemble(text: str) -> float | None:
    if text.lower() in ("off", "none"):
        return None
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a weight M >= 0 or off, got {text!r}") from None


def _nonneg_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def _task_name(text: str) -> tuple[str, str]:
    task, sep, instruction = text.partition("=")
    if not sep or not task or not instruction:
        raise argparse.ArgumentTypeError(f"expected TASK=INSTRUCTION, got {text!r}")
    return task, instruction


def _cmd_export_lerobot(args: argparse.Namespace) -> int:
    from policy.dataset import DatasetConfig
    from policy.lerobot_export import ExportError, export_folder

    config = DatasetConfig(rate_hz=args.rate, cameras=tuple(args.cameras),
                           image_size=tuple(args.image_size) if args.image_size else None,
                           labels=None if args.all_labels else tuple(args.labels),
                           tasks=tuple(args.tasks) if args.tasks else None)
    try:
        report = export_folder(args.recordings, args.output, config, robot_type=args.robot_type,
                               task_names=dict(args.task_name), overwrite=args.overwrite, vcodec=args.vcodec,
                               force_in_state=args.force_in_state)
    except (ExportError, FileExistsError) as e:
        print(f"export-lerobot: {e}", file=sys.stderr)
        return 1
    print(f"export-lerobot: {report.summary()}")
    return 0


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


def _cmd_urdf(args: argparse.Namespace) -> int:
    from teleserver.robot.robot import ROBOT
    from teleserver.robot.urdf import packaged_urdf_path, to_urdf

    if args.path:
        print(packaged_urdf_path())
        return 0
    return _emit(to_urdf(ROBOT), args.output)


def _cmd_mjcf(args: argparse.Namespace) -> int:
    from teleserver.sim.scene import BlockSpec, SceneConfig, scene_xml

    cfg = SceneConfig()
    text = scene_xml(cfg, BlockSpec.sample(args.seed, cfg.block))
    return _emit(text, args.output, f" (view it: python -m mujoco.viewer --mjcf={args.output})")


def _emit(text: str, output: str | None, note: str = "") -> int:
    """Write `text` to `output`, or to stdout when no file is given."""
    if output:
        Path(output).write_text(text)
        print(f"wrote {output}{note}", file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0


def add_transport_args(parser: argparse.ArgumentParser) -> None:
    from teleserver.transport.session import add_transport_args as add

    add(parser)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="teleserver", description="Haptic-ACT teleoperation server")
    sub = p.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("sim-demo", help="run the simulated robot in real time with a scripted motion")
    demo.add_argument("--duration", type=float, default=12.0, help="seconds (default 12)")
    demo.add_argument("--seed", type=int, default=0, help="scene seed: block pose and size")
    demo.add_argument("--no-cameras", action="store_true", help="do not render the cameras")
    demo.add_argument("--frames", type=Path, default=None, help="write the last camera frames as PNG here")
    demo.set_defaults(func=_cmd_sim_demo)

    serve = sub.add_parser("serve", help="run the teleoperation server (simulated robot, embedded Zenoh peer)")
    serve.add_argument("--robot", default="xarm7", help="robot name: the key-expression prefix tele/<robot>/")
    serve.add_argument("--seed", type=int, default=0, help="scene seed: block pose and size")
    serve.add_argument("--no-cameras", action="store_true", help="do not render or publish cameras")
    serve.add_argument("--cameras", type=_camera_list, default=("front", "wrist"),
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
    serve.add_argument("--policy-ensemble", type=_ensemble, default=0.01, metavar="M|off",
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

    view = sub.add_parser("view", help="the browser viewer of a running server (or, with --recording, of a file)")
    add_viewer_args(view, "view")
    add_transport_args(view)
    view.set_defaults(func=_cmd_view)

    cal = sub.add_parser("calibrate", help="fit a motor value -> force profile from force-gauge measurements")
    cal.add_argument("csv", type=Path, help="CSV with header finger,motor_value,force_n")
    cal.add_argument("--name", required=True, help="profile name")
    cal.add_argument("-o", "--output", type=Path, default=None, help="profile JSON to write (default NAME.json)")
    cal.add_argument("--base", default="inspire_rh56_table1", help="profile whose rows unmeasured fingers keep")
    cal.set_defaults(func=_cmd_calibrate)

    record = sub.add_parser("record", help="ask a running server to start / stop / label a recorded episode")
    record.add_argument("action", choices=("start", "stop", "label", "status"))
    record.add_argument("--label", choices=("success", "failure", "unknown"), default=None)
    record.add_argument("--notes", default=None, help="free text stored with the episode")
    record.add_argument("--operator-id", default="", help="who demonstrates (start)")
    record.add_argument("--task", default="pick_place", help="task name (start)")
    record.add_argument("--operator-group", default=None,
                        help="the operator's skill group, e.g. beginner | intermediate | expert (start)")
    record.add_argument("--haptics", choices=("on", "off"), default=None,
                        help="switch the server's glove feedback first (recorded with the episode on start)")
    record.add_argument("--robot", default="xarm7")
    record.add_argument("--client-id", default=None,
                        help="who asks (default recorder-cli; under a deployment identity N: N-recorder-cli)")
    add_transport_args(record)
    record.set_defaults(func=_cmd_record)

    ctl = sub.add_parser("control", help="switch a running server's source: hand control to the policy worker and "
                                         "take it back, hold, release the hold; or show who drives",
                         description="Acts as --client-id (the operator's own id by default, so that a terminal "
                                     "beside the operator's teleclient can hand its control to the policy and take "
                                     "it back). policy: the policy worker drives (needs `policy serve`); operator: "
                                     "the operator drives again (re-anchored); hold / release: stop and resume; "
                                     "disengage: give control up (a policy driving drives on; a running "
                                     "teleclient whose source gives hands asks for control again).")
    ctl.add_argument("action", choices=("policy", "operator", "hold", "release", "disengage", "status"))
    ctl.add_argument("--client-id", default="operator-1", help="whose control to switch (default operator-1, "
                                                               "teleclient's default)")
    ctl.add_argument("--operator-id", default="")
    ctl.add_argument("--robot", default="xarm7")
    ctl.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for the server [s]")
    add_transport_args(ctl)
    ctl.set_defaults(func=_cmd_control)

    scn = sub.add_parser("scene", help="simulation: reset the scene to a new episode of the task (robot at HOME, a "
                                       "block drawn from a seed) or score the episode so far",
                         description="reset: holds control, puts the robot at HOME and the block at the pose and size "
                                     "drawn from --seed (default: the next seed), and starts scoring a new episode "
                                     "of the pick-and-place task exactly as `policy eval` does (then `teleserver "
                                     "control policy` or `release`). status: the episode's score so far (success: "
                                     "the block rests in the basket, released, after a lift).")
    scn.add_argument("action", choices=("reset", "status"))
    scn.add_argument("--seed", type=_nonneg_int, default=None, help="the episode's seed (reset; default: next)")
    scn.add_argument("--client-id", default="operator-1", help="who asks (recorded with the reset)")
    scn.add_argument("--robot", default="xarm7")
    scn.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the server [s]")
    add_transport_args(scn)
    scn.set_defaults(func=_cmd_scene)

    an = sub.add_parser("analyze", help="fingertip force in the grasp phase by haptic condition and operator "
                                        "group: statistics, t-tests, plots, a Markdown + JSON report")
    an.add_argument("recordings", type=Path, nargs="+", help=".mcap episodes or folders of them")
    an.add_argument("-o", "--output", type=Path, required=True, help="the report folder to write")
    an.add_argument("--contact-threshold", type=float, default=0.05,
                    help="total fingertip force [N] above which the hand is in contact (default 0.05)")
    an.add_argument("--min-contact", type=float, default=0.2,
                    help="the grasp starts at the first contact lasting this long [s] (default 0.2)")
    an.add_argument("--labels", nargs="+", default=["success", "failure", "unknown"],
                    help="episode labels to include (default: all)")
    an.add_argument("--all-labels", action="store_true", help="include every episode whatever its label")
    an.add_argument("--per", choices=("episode", "sample"), default="episode",
                    help="unit of the tests: per-episode means (default, independent) or every sample")
    an.set_defaults(func=_cmd_analyze)

    recover = sub.add_parser("recover", help="rewrite a truncated recording (e.g. after a crash) into a valid file")
    recover.add_argument("file", type=Path)
    recover.add_argument("-o", "--output", type=Path, default=None, help="default: FILE.recovered.mcap")
    recover.set_defaults(func=_cmd_recover)

    rp = sub.add_parser("replay", help="re-publish a recording on Zenoh at its original timing")
    rp.add_argument("file", type=Path)
    rp.add_argument("--robot", default="replay",
                    help="key prefix tele/<robot>/ to publish under (default 'replay', apart from a live server)")
    rp.add_argument("--speed", type=float, default=1.0)
    rp.add_argument("--loop", action="store_true")
    rp.add_argument("--start", type=float, default=0.0, help="seconds from the start of the recording")
    rp.add_argument("--end", type=float, default=None)
    rp.add_argument("--no-cameras", action="store_true")
    add_viewer_args(rp, "replay")
    add_transport_args(rp)
    rp.set_defaults(func=_cmd_replay)

    ex = sub.add_parser("export-lerobot", help="export recorded episodes as a LeRobot v3.0 dataset")
    ex.add_argument("recordings", type=Path, help="a folder of .mcap recordings (or one file)")
    ex.add_argument("output", type=Path, help="the dataset folder to write")
    ex.add_argument("--rate", type=float, default=30.0, help="sampling rate = the dataset's fps, an integer")
    ex.add_argument("--cameras", nargs="*", default=["front"], help="cameras to export (none: no video)")
    ex.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"), default=None,
                    help="resize the frames (even numbers; default: as recorded)")
    ex.add_argument("--labels", nargs="+", default=["success"], help="episode labels to keep (default: success)")
    ex.add_argument("--all-labels", action="store_true", help="keep every episode whatever its label")
    ex.add_argument("--tasks", nargs="+", default=None, help="task ids to keep (default: all)")
    ex.add_argument("--task-name", type=_task_name, action="append", default=[], metavar="TASK=INSTRUCTION",
                    help="the language instruction stored for a task id (repeatable)")
    ex.add_argument("--robot-type", default="xarm7_inspire")
    ex.add_argument("--vcodec", default="auto", help="auto (AV1, else H.264, else MPEG-4), libsvtav1, h264, mpeg4")
    ex.add_argument("--force-in-state", action="store_true",
                    help="append the 5 fingertip forces to observation.state instead of observation.force")
    ex.add_argument("--overwrite", action="store_true", help="replace a previous LeRobot export in OUTPUT")
    ex.set_defaults(func=_cmd_export_lerobot)

    fp = sub.add_parser("fault-proxy", help="a loopback UDP / TCP proxy that delays, drops, duplicates, reorders "
                                           "(UDP) or delays, throttles and cuts (TCP) Zenoh links")
    fp.add_argument("kind", choices=("udp", "tcp"))
    fp.add_argument("rest", nargs=argparse.REMAINDER, help="the proxy's own options (see --help after the kind)")
    fp.set_defaults(func=_cmd_fault_proxy)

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

    urdf = sub.add_parser("urdf", help="print (or write) the robot's URDF")
    urdf.add_argument("-o", "--output", help="write to this file instead of stdout")
    urdf.add_argument("--path", action="store_true", help="print the path of the packaged URDF file")
    urdf.set_defaults(func=_cmd_urdf)

    mjcf = sub.add_parser("mjcf", help="print (or write) the MuJoCo scene XML")
    mjcf.add_argument("-o", "--output", help="write to this file instead of stdout")
    mjcf.add_argument("--seed", type=int, default=0)
    mjcf.set_defaults(func=_cmd_mjcf)
    return p


def main(argv: list[str] | None = None) -> int:
    from teleserver.transport.session import ExposureRefused

    args = build_parser().parse_args(argv)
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
