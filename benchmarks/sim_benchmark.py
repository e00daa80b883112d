"""Simulator speed: real-time factor without and with cameras, and camera frames per second.

    .venv/bin/python benchmarks/sim_benchmark.py [--seconds 10] [--repeats 5]

Prints medians over repeats (this machine is noisy). Real-time factor = simulated seconds per wall second in
lockstep (as fast as possible); with cameras, both cameras render at 30 Hz of simulated time at 480x640.
The realtime-mode section runs the threaded driver for --seconds and reports how closely it keeps the wall clock.
"""

from __future__ import annotations

import argparse
import statistics
import time

import teleserver  # noqa: F401  (MUJOCO_GL default)
import mujoco
import numpy as np

from teleserver.drivers.sim import SimDriver, SimDriverConfig
from teleserver.robot.robot import HOME
from teleserver.sim.physics import MujocoSim
from teleserver.sim.render import CameraRig
from teleserver.sim.scene import CAMERAS, SceneConfig


def moving_target(t: float) -> np.ndarray:
    q = HOME.copy()
    q[0] += 0.4 * np.sin(t)
    q[3] += 0.3 * np.sin(0.7 * t)
    q[9:] = 0.7 + 0.7 * np.sin(1.3 * t)
    return q


def rtf(seconds: float, cameras: tuple[str, ...], rate_hz: float = 30.0) -> float:
    sim = MujocoSim(SceneConfig(), seed=0)
    rig = CameraRig(sim.model, 480, 640, cameras) if cameras else None
    control_dt = 1.0 / rate_hz
    n_per = int(round(control_dt / sim.timestep))
    t0 = time.perf_counter()
    while sim.time < seconds:
        sim.set_target(moving_target(sim.time))
        sim.step(n_per)
        if rig is not None:
            rig.render_all(sim.data)
    wall = time.perf_counter() - t0
    if rig is not None:
        rig.close()
    return sim.time / wall


def camera_fps(frames: int = 200) -> float:
    sim = MujocoSim(SceneConfig(), seed=0)
    rig = CameraRig(sim.model, 480, 640, ("front",))
    rig.render(sim.data, "front")  # warm-up (shader compile, texture upload)
    t0 = time.perf_counter()
    for _ in range(frames):
        sim.step(1)
        mujoco.mj_forward(sim.model, sim.data)
        rig.render(sim.data, "front")
    fps = frames / (time.perf_counter() - t0)
    rig.close()
    return fps


def realtime_run(seconds: float) -> dict[str, float]:
    with SimDriver(SimDriverConfig(mode="realtime")) as d:
        time.sleep(0.5)
        s0, f0, t0 = d.read_state(), d.stats.frames, time.perf_counter()
        while (t := time.perf_counter() - t0) < seconds:
            d.send_target(moving_target(t))
            time.sleep(1 / 120)
        s1, wall = d.read_state(), time.perf_counter() - t0
        return {
            "rtf": (s1.sim_time - s0.sim_time) / wall,
            "physics_hz": (s1.sim_time - s0.sim_time) / d.sim.timestep / wall,
            "camera_fps_each": (d.stats.frames - f0) / wall / len(CAMERAS),
            "late_bursts": d.stats.late_bursts,
        }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per lockstep run")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    med = statistics.median
    no_cam = [rtf(args.seconds, ()) for _ in range(args.repeats)]
    print(f"lockstep real-time factor, no cameras:          median {med(no_cam):7.1f}x  (runs {[round(x, 1) for x in no_cam]})")
    cams = [rtf(min(args.seconds, 4.0), CAMERAS) for _ in range(args.repeats)]
    print(f"lockstep real-time factor, 2 cameras @30 Hz:    median {med(cams):7.2f}x  (runs {[round(x, 2) for x in cams]})")
    fps = [camera_fps() for _ in range(args.repeats)]
    print(f"one 480x640 camera:                             median {med(fps):7.1f} fps (runs {[round(x) for x in fps]})")
    rt = [realtime_run(args.seconds) for _ in range(min(args.repeats, 3))]
    print(
        "realtime driver, 2 cameras @30 Hz, 120 Hz targets: "
        f"rtf median {med(r['rtf'] for r in rt):.3f}, physics {med(r['physics_hz'] for r in rt):.0f} Hz, "
        f"camera {med(r['camera_fps_each'] for r in rt):.1f} fps each, stalls>0.25 s {[r['late_bursts'] for r in rt]}"
    )


if __name__ == "__main__":
    main()
