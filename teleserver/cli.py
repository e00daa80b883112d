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
    from teleserver.drivers.sim import SimDriver, SimDriverConfig
    from teleserver.recording.recorder import RecorderConfig
    from teleserver.server.app import TeleServer
    from teleserver.server.config import ServerConfig
    from teleserver.sim.scene import CAMERAS
    from teleserver.transport.session import transport_from_args
    from teleserver.twin.mapping import ClutchConfig

    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    cameras = () if args.no_cameras else CAMERAS
    config = ServerConfig(
        robot=args.robot,
        transport=transport_from_args(args, "server"),
        publish_cameras=not args.no_cameras,
        arbiter=ArbiterConfig(silence_timeout_s=args.silence_timeout),
        clutch=ClutchConfig(scale=args.scale),
        sim=SimDriverConfig(mode="realtime", seed=args.seed, cameras=cameras),
        recorder=RecorderConfig(directory=args.record_dir),
    )
    server = TeleServer(config, SimDriver(config.sim))

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        runner = asyncio.create_task(server.run(stop))
        await server.started.wait()
        endpoints = ", ".join(config.transport.listen or config.transport.connect)
        print(f"teleserver: serving robot {config.robot!r} (simulation, seed {args.seed}) on {endpoints}; "
              f"Ctrl-C stops", flush=True)
        started = loop.time()
        while not runner.done():
            await asyncio.wait([runner], timeout=args.print_every)
            if runner.done() or (args.duration and loop.time() - started >= args.duration):
                break
            st = server.status()
            lat = st.latencies_ms
            print(f"teleserver: source={st.source} holder={st.holder} tick={st.rates_hz['tick']:.0f}Hz "
                  f"state={st.rates_hz['state']:.0f}Hz hand={st.rates_hz['operator_hand']:.0f}Hz "
                  f"lateness p99={lat.get('tick_lateness_p99', float('nan')):.2f}ms "
                  f"op->cmd p50={lat.get('operator_to_command_p50', float('nan')):.2f}ms "
                  f"rejected={st.counters.get('rejected', 0)} | {st.message}", flush=True)
        stop.set()
        await runner
        print("teleserver: stopped", flush=True)

    asyncio.run(main())
    return 0


def _cmd_record(args: argparse.Namespace) -> int:
    from teleserver.protocol.keys import Keys
    from teleserver.recording.client import request_record
    from teleserver.transport.session import open_session, transport_from_args

    with open_session(transport_from_args(args, "client")) as session:
        reply = request_record(session, Keys(args.robot), args.client_id, args.action, label=args.label,
                               operator_id=args.operator_id, notes=args.notes or "", task=args.task)
    if reply is None:
        print("record: no server answered (is `teleserver serve` running on this port / router?)", file=sys.stderr)
        return 2
    state = f"recording {reply.episode_id}" if reply.recording else "not recording"
    print(f"record {args.action}: {'ok' if reply.ok else 'refused'}: {reply.reason} [{state}] {reply.path}")
    return 0 if reply.ok else 1


def _cmd_recover(args: argparse.Namespace) -> int:
    from teleserver.recording.reader import recover

    report = recover(args.file, args.output)
    state = "was complete" if report.was_complete else f"was truncated ({report.truncated_error})"
    print(f"recover: {report.source} {state}; wrote {report.messages} messages to {report.output}")
    for topic, n in sorted(report.topics.items()):
        print(f"  {topic}: {n}")
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    import signal
    import threading

    from teleserver.protocol.keys import Keys
    from teleserver.recording.replay import ReplayConfig, replay
    from teleserver.transport.session import open_session, transport_from_args

    config = ReplayConfig(speed=args.speed, loop=args.loop, start_s=args.start, end_s=args.end,
                          cameras=not args.no_cameras)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    print(f"replay: {args.file} on tele/{args.robot}/ at {args.speed}x{' (loop)' if args.loop else ''}; Ctrl-C stops",
          flush=True)
    with open_session(transport_from_args(args, "server")) as session:
        stats = replay(session, Keys(args.robot), args.file, config, stop)
    print(f"replay: published {stats.published} messages ({stats.rejected} rejected, {stats.loops} loops)")
    return 0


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
    serve.add_argument("--scale", type=float, default=1.0, help="operator-to-robot translation scale")
    serve.add_argument("--silence-timeout", type=float, default=0.25,
                       help="hold when the controlling source is silent this long [s] (default 0.25)")
    serve.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    serve.add_argument("--print-every", type=float, default=5.0, help="status line period [s]")
    serve.add_argument("--record-dir", type=Path, default=Path("recordings"),
                       help="where episodes are recorded (default ./recordings)")
    serve.add_argument("-v", "--verbose", action="store_true")
    add_transport_args(serve)
    serve.set_defaults(func=_cmd_serve)

    record = sub.add_parser("record", help="ask a running server to start / stop / label a recorded episode")
    record.add_argument("action", choices=("start", "stop", "label", "status"))
    record.add_argument("--label", choices=("success", "failure", "unknown"), default=None)
    record.add_argument("--notes", default=None, help="free text stored with the episode")
    record.add_argument("--operator-id", default="", help="who demonstrates (start)")
    record.add_argument("--task", default="pick_place", help="task name (start)")
    record.add_argument("--robot", default="xarm7")
    record.add_argument("--client-id", default="recorder-cli")
    add_transport_args(record)
    record.set_defaults(func=_cmd_record)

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
    add_transport_args(rp)
    rp.set_defaults(func=_cmd_replay)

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
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
