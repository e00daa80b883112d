"""`teleserver sim-demo`: the simulated robot in real time, driven through the driver interface.

A scripted reach-and-close motion in joint space while the physics and camera threads run, printing what a
server would see. The main job until the teleoperation server exists.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from teleserver.drivers.sim import SimDriver, SimDriverConfig
from teleserver.robot.robot import FINGERS, HOME
from teleserver.sim.scene import CAMERAS, SceneConfig

# Joint-space waypoints (arm from home, hand 6 DoF), each held for `_SEGMENT` seconds of a cosine blend.
_REACH = np.array([0.0, 0.25, 0.0, 1.35, 0.0, 1.1, 0.0])
_OPEN = np.zeros(6)
_CLOSED = np.array([1.3, 0.5, 1.0, 1.0, 1.0, 1.0])
_WAYPOINTS = [
    np.concatenate([HOME[:7], _OPEN]),
    np.concatenate([_REACH, _OPEN]),
    np.concatenate([_REACH, _CLOSED]),
    np.concatenate([HOME[:7], _CLOSED]),
    np.concatenate([HOME[:7], _OPEN]),
]
_SEGMENT = 2.0  # s


@dataclass(frozen=True)
class DemoConfig:
    duration_s: float = 12.0
    seed: int = 0
    cameras: bool = True
    frames_dir: Path | None = None
    rate_hz: float = 100.0  # target streaming rate, like the twin's set-points


def scripted_target(t: float) -> np.ndarray:
    """13-joint target at time t [s] (loops)."""
    k = len(_WAYPOINTS) - 1
    u = (t / _SEGMENT) % k
    i = int(u)
    a = 0.5 - 0.5 * np.cos(np.pi * (u - i))
    return (1 - a) * _WAYPOINTS[i] + a * _WAYPOINTS[i + 1]


def run(config: DemoConfig) -> int:
    cfg = SimDriverConfig(mode="realtime", seed=config.seed, scene=SceneConfig(),
                          cameras=CAMERAS if config.cameras else ())
    print(f"sim-demo: seed {config.seed}, {config.duration_s:.0f} s, cameras {list(cfg.cameras) or 'off'}")
    with SimDriver(cfg) as driver:
        start = time.perf_counter()
        sim_start = driver.read_state().sim_time or 0.0
        next_print = 0.0
        while (t := time.perf_counter() - start) < config.duration_s:
            driver.send_target(scripted_target(t))
            if t >= next_print:
                s = driver.read_state()
                rtf = ((s.sim_time or 0.0) - sim_start) / max(t, 1e-9)
                forces = " ".join(f"{f}={v:4.2f}" for f, v in zip(FINGERS, s.fingertip_forces))
                frames = driver.read_cameras()
                print(f"t={t:5.1f}s rtf={rtf:4.2f} q4={s.q[3]:+.3f} forces[N] {forces} frames={len(frames)}")
                next_print += 1.0
            time.sleep(1.0 / config.rate_hz)
        frames = driver.read_cameras()
        print(f"sim-demo: {driver.stats}")
    if config.frames_dir is not None and frames:
        from PIL import Image

        config.frames_dir.mkdir(parents=True, exist_ok=True)
        for name, f in frames.items():
            path = config.frames_dir / f"{name}.png"
            Image.fromarray(f.rgb).save(path)
            print(f"sim-demo: wrote {path}")
    return 0
