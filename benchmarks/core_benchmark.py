"""The control core's cost alone, in lockstep (no Zenoh, no threads, no wall-clock pacing): what one tick and one
incoming hand cost the control process, beside the IK step alone measured in the same run (the floor).

    .venv/bin/python benchmarks/core_benchmark.py [--ticks 6000] [--json]

Prints p50 / p99 / max in microseconds for:
- `step (following)`: ControlCore.step while an operator streams hands at 90 Hz (clutch, IK, safety filter);
- `step (holding)`: ControlCore.step in hold (no IK target);
- `receive (hand)`: ControlCore.receive of one encoded OperatorHand (decode, validation, seq, clock offset);
- `TwinIK.step alone`: the placo IK step the tick contains (the floor of `step (following)`).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from teleserver.control.core import ControlCore, CoreConfig
from teleproto.keys import Keys
from teleproto.messages import ControlRequest, OperatorHand
from teleserver.robot.robot import HOME
from teleserver.twin.ik import TwinIK

KEYS = Keys("xarm7")


def _hand(seq: int, t_ns: int, y: float) -> bytes:
    return OperatorHand(client_id="op-1", operator_id="op", engaged=True, frame="robot",
                        wrist_position=np.array([0.3, y, 1.1]), wrist_quaternion=np.array([0.0, 0.0, 0.0, 1.0]),
                        flexion=np.full(5, 0.3), thumb_abduction=0.2, seq=seq, t_ns=t_ns).encode()


def _stats(us: list[float]) -> dict[str, float]:
    a = np.array(us)
    return {"p50_us": round(float(np.percentile(a, 50)), 1), "p99_us": round(float(np.percentile(a, 99)), 1),
            "max_us": round(float(a.max()), 1), "n": int(a.size)}


def run(ticks: int) -> dict[str, dict[str, float]]:
    cfg = CoreConfig()
    core = ControlCore(cfg, HOME)
    now = 1_800_000_000 * 10**9
    period = round(1e9 / cfg.rate_hz)
    core.control_request(KEYS.control("op-1"), ControlRequest(client_id="op-1", operator_id="op", action="engage").encode(),
                         now)
    follow, recv, hold = [], [], []
    seq, next_hand = 0, now
    for i in range(ticks):
        now += period
        while next_hand <= now:  # 90 Hz hands, moving slowly (a circle of 5 cm)
            payload = _hand(seq, next_hand - 1_000_000, 0.05 * np.sin(seq / 90))
            t0 = time.perf_counter_ns()
            core.receive("operator_hand", KEYS.operator_hand("op-1"), payload, now)
            recv.append((time.perf_counter_ns() - t0) / 1e3)
            seq += 1
            next_hand += round(1e9 / 90)
        t0 = time.perf_counter_ns()
        core.step(now)
        (follow if core.following else hold).append((time.perf_counter_ns() - t0) / 1e3)
        core.drain()
    core.hold("bench", now)
    for _ in range(ticks // 4):
        now += period
        t0 = time.perf_counter_ns()
        core.step(now)
        hold.append((time.perf_counter_ns() - t0) / 1e3)
    twin = TwinIK(cfg.twin, q0=HOME)
    target = twin.flange_pose()
    ik = []
    for i in range(ticks):
        target[1, 3] = 0.05 * np.sin(i / 120)
        t0 = time.perf_counter_ns()
        twin.step(target, None)
        ik.append((time.perf_counter_ns() - t0) / 1e3)
    return {"step (following)": _stats(follow), "step (holding)": _stats(hold), "receive (hand)": _stats(recv),
            "TwinIK.step alone": _stats(ik)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--ticks", type=int, default=6000, help="ticks at 120 Hz of simulated time (default 6000: 50 s)")
    p.add_argument("--json", action="store_true", help="one JSON object instead of the table")
    args = p.parse_args()
    res = run(args.ticks)
    if args.json:
        print(json.dumps(res))
        return
    print("| what | p50 us | p99 us | max us | n |\n|---|---|---|---|---|")
    for name, s in res.items():
        print(f"| {name} | {s['p50_us']:.1f} | {s['p99_us']:.1f} | {s['max_us']:.1f} | {s['n']} |")
    f, ik = res["step (following)"], res["TwinIK.step alone"]
    print(f"\nstep (following) / IK alone, p50: {f['p50_us'] / ik['p50_us']:.2f}x")


if __name__ == "__main__":
    main()
