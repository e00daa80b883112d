"""The robot and the simulation on their own: the scripted demo, force calibration, the URDF and the MJCF."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from teleserver.commands.args import emit


def _cmd_sim_demo(args: argparse.Namespace) -> int:
    from teleserver.sim.demo import DemoConfig, run

    return run(DemoConfig(duration_s=args.duration, seed=args.seed, cameras=not args.no_cameras,
                          frames_dir=args.frames))


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from teleserver.haptics.fit import calibrate_main

    try:
        calibrate_main(args.csv, args.name, args.output, base=args.base)
    except (ValueError, OSError) as e:  # a bad CSV names its lines
        print(f"teleserver calibrate: {e}", file=sys.stderr)
        return 2
    return 0


def _cmd_urdf(args: argparse.Namespace) -> int:
    from teleserver.robot.robot import ROBOT
    from teleserver.robot.urdf import packaged_urdf_path, to_urdf

    if args.path:
        print(packaged_urdf_path())
        return 0
    return emit(to_urdf(ROBOT), args.output)


def _cmd_mjcf(args: argparse.Namespace) -> int:
    from teleserver.sim.scene import BlockSpec, SceneConfig, scene_xml

    cfg = SceneConfig()
    text = scene_xml(cfg, BlockSpec.sample(args.seed, cfg.block))
    return emit(text, args.output, f" (view it: python -m mujoco.viewer --mjcf={args.output})")


def register(sub: argparse._SubParsersAction) -> None:
    """Add this group's sub-commands to the `teleserver` parser."""
    demo = sub.add_parser("sim-demo", help="run the simulated robot in real time with a scripted motion")
    demo.add_argument("--duration", type=float, default=12.0, help="seconds (default 12)")
    demo.add_argument("--seed", type=int, default=0, help="scene seed: block pose and size")
    demo.add_argument("--no-cameras", action="store_true", help="do not render the cameras")
    demo.add_argument("--frames", type=Path, default=None, help="write the last camera frames as PNG here")
    demo.set_defaults(func=_cmd_sim_demo)

    cal = sub.add_parser("calibrate", help="fit a motor value -> force profile from force-gauge measurements")
    cal.add_argument("csv", type=Path, help="CSV with header finger,motor_value,force_n")
    cal.add_argument("--name", required=True, help="profile name")
    cal.add_argument("-o", "--output", type=Path, default=None, help="profile JSON to write (default NAME.json)")
    cal.add_argument("--base", default="inspire_rh56_table1", help="profile whose rows unmeasured fingers keep")
    cal.set_defaults(func=_cmd_calibrate)

    urdf = sub.add_parser("urdf", help="print (or write) the robot's URDF")
    urdf.add_argument("-o", "--output", help="write to this file instead of stdout")
    urdf.add_argument("--path", action="store_true", help="print the path of the packaged URDF file")
    urdf.set_defaults(func=_cmd_urdf)

    mjcf = sub.add_parser("mjcf", help="print (or write) the MuJoCo scene XML")
    mjcf.add_argument("-o", "--output", help="write to this file instead of stdout")
    mjcf.add_argument("--seed", type=int, default=0)
    mjcf.set_defaults(func=_cmd_mjcf)
