"""The `teleserver` command."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _cmd_sim_demo(args: argparse.Namespace) -> int:
    from teleserver.sim.demo import DemoConfig, run

    return run(DemoConfig(duration_s=args.duration, seed=args.seed, cameras=not args.no_cameras,
                          frames_dir=args.frames))


def _cmd_urdf(args: argparse.Namespace) -> int:
    from teleserver.robot.robot import ROBOT
    from teleserver.robot.urdf import packaged_urdf_path, to_urdf

    if args.path:
        print(packaged_urdf_path())
        return 0
    text = to_urdf(ROBOT)
    if args.output:
        Path(args.output).write_text(text)
        print(f"wrote {args.output}", file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0


def _cmd_mjcf(args: argparse.Namespace) -> int:
    from teleserver.sim.scene import BlockSpec, SceneConfig, scene_xml

    cfg = SceneConfig()
    text = scene_xml(cfg, BlockSpec.sample(args.seed, cfg.block))
    if args.output:
        Path(args.output).write_text(text)
        print(f"wrote {args.output} (view it: python -m mujoco.viewer --mjcf={args.output})", file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="teleserver", description="Haptic-ACT teleoperation server")
    sub = p.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("sim-demo", help="run the simulated robot in real time with a scripted motion")
    demo.add_argument("--duration", type=float, default=12.0, help="seconds (default 12)")
    demo.add_argument("--seed", type=int, default=0, help="scene seed: block pose and size")
    demo.add_argument("--no-cameras", action="store_true", help="do not render the cameras")
    demo.add_argument("--frames", type=Path, default=None, help="write the last camera frames as PNG here")
    demo.set_defaults(func=_cmd_sim_demo)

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
