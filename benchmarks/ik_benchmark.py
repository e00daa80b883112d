"""Per-tick cost of the twin's IK step and of the safety filter.

Run from the repository root:

    .venv/bin/python benchmarks/ik_benchmark.py [--steps 5000]

The twin tracks a target moving on a 10 cm circle around the home flange pose (with a slow wrist yaw) at 120 Hz
tick spacing, like a streaming operator; each `TwinIK.step` and each `SafetyFilter.filter` call is timed on its
own. Prints median and p99 in microseconds; the 120 Hz tick budget is 8333 us.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from teleserver.control.safety import SafetyFilter
from teleserver.robot.kinematics import xarm7_dh_flange
from teleserver.robot.robot import HOME
from teleserver.robot.transforms import axis_angle_matrix
from teleserver.twin.ik import TwinConfig, TwinIK


def _stats(samples_s: list[float]) -> str:
    us = np.asarray(samples_s) * 1e6
    return f"median {np.median(us):7.1f} us   p99 {np.percentile(us, 99):7.1f} us   max {us.max():7.1f} us"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=5000)
    args = ap.parse_args()

    config = TwinConfig()
    twin = TwinIK(config)
    safety = SafetyFilter()
    home = xarm7_dh_flange(HOME[:7])
    dt = config.dt
    z = np.array([0.0, 0.0, 1.0])

    ik_t, safety_t, errors = [], [], []
    q_prev = twin.q
    for k in range(-200, args.steps):  # the first 200 ticks warm up and are not timed
        t = k * dt
        target = home.copy()
        target[:3, 3] += 0.1 * np.array([np.cos(2 * np.pi * 0.25 * t) - 1.0, np.sin(2 * np.pi * 0.25 * t), 0.0])
        target[:3, :3] = axis_angle_matrix(z, 0.5 * np.sin(2 * np.pi * 0.1 * t)) @ home[:3, :3]

        t0 = time.perf_counter()
        q_cmd = twin.step(target)
        t1 = time.perf_counter()
        res = safety.filter(q_prev, q_cmd)
        t2 = time.perf_counter()
        q_prev = res.q
        if k >= 0:
            ik_t.append(t1 - t0)
            safety_t.append(t2 - t1)
            errors.append(np.linalg.norm(twin.flange_pose()[:3, 3] - target[:3, 3]))

    print(f"{args.steps} ticks toward a moving target (0.25 Hz, 10 cm circle, +-0.5 rad yaw)")
    print(f"TwinIK.step          {_stats(ik_t)}")
    print(f"SafetyFilter.filter  {_stats(safety_t)}")
    print(f"tracking error       median {np.median(errors) * 1e3:.2f} mm   max {np.max(errors) * 1e3:.2f} mm")
    c = safety.counters
    print(f"safety counters      filtered {c.filtered}  clamped {c.clamped}  rejected "
          f"{c.rejected_nonfinite + c.rejected_workspace}")


if __name__ == "__main__":
    main()
