"""Teleoperation timing: IK step, 120 Hz tick lateness, operator-to-command latency vs raw Zenoh.

    .venv/bin/python benchmarks/teleop_benchmark.py [--seconds 10] [--no-cameras]

One run measures, in order:
1. the floor: a bare asyncio loop at 120 Hz in this process, nothing else running (how late this machine wakes);
2. the IK step alone (TwinIK.step toward a moving target);
3. the server (real-time simulation with both cameras rendered and JPEG-published at 30 Hz, state loop, status)
   with a scripted `teleclient` in a separate process at 72 Hz over Zenoh on loopback: tick lateness, the
   operator-to-command latency (client timestamp -> command handed to the driver) split into the Zenoh leg
   (client timestamp -> decoded in the server), the wait for the next tick, and the tick's compute up to the
   command; and beside it raw Zenoh one-way latency measured in the same run by a bare subscriber in this
   process (timestamp unpacked, no validation): the floor of the network leg.
4. robot-state-to-glove latency: from the driver's state sample to the haptic command received by a subscriber
   (the glove shim's position) in the same run.
Prints medians and p99 (this machine is noisy); "server overhead" = decode-to-command minus the tick wait.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import socket
import subprocess
import sys
import time

import msgpack
import numpy as np

from teleserver.control.arbitration import ArbiterConfig
from teleserver.drivers.sim import SimDriver, SimDriverConfig
from teleserver.robot.kinematics import xarm7_dh_flange
from teleserver.robot.robot import HOME
from teleserver.server.app import TeleServer
from teleserver.server.config import ServerConfig
from teleserver.server.runner import ServerThread
from teleserver.server.stats import Rolling
from teleserver.sim.scene import CAMERAS
from teleserver.timing import Pacer
from teleserver.transport.session import client_default, open_session, server_default
from teleserver.twin.ik import TwinIK


def pct(v: np.ndarray) -> str:
    if len(v) == 0:
        return "n/a"
    p50, p99 = np.percentile(v, [50, 99])
    return f"p50 {p50:7.3f}  p99 {p99:7.3f}  max {v.max():8.2f}  (n={len(v)})"


def floor_lateness(seconds: float) -> np.ndarray:
    async def run() -> list[float]:
        pacer = Pacer(120.0, max_behind_periods=math.inf)  # every deadline measured, however late
        end, out = pacer.anchor_ns + round(seconds * 1e9), []
        while pacer.next_deadline_ns < end:
            out.append((await pacer.await_next()).lateness_ns * 1e-6)
        return out

    return np.array(asyncio.run(run())[11:])  # the warm-up left out: the start and the first 11 deadlines


def ik_steps(n: int = 3000) -> np.ndarray:
    twin = TwinIK()
    base = xarm7_dh_flange(HOME[:7])
    out = []
    for k in range(n):
        T = base.copy()
        T[:3, 3] += 0.08 * np.array([np.sin(k / 90), np.cos(k / 70) - 1, np.sin(k / 50)])
        t = time.perf_counter()
        twin.step(T)
        out.append((time.perf_counter() - t) * 1e6)
    return np.array(out[100:])


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def server_run(seconds: float, cameras: bool) -> dict[str, np.ndarray]:
    port = free_port()
    cams = CAMERAS if cameras else ()
    cfg = ServerConfig(transport=server_default(port), publish_cameras=cameras,
                       arbiter=ArbiterConfig(silence_timeout_s=1.0), sim=SimDriverConfig(cameras=cams))
    server = TeleServer(cfg, SimDriver(cfg.sim))
    raw = Rolling(100_000)
    glove = Rolling(100_000)
    with ServerThread(server):
        session = open_session(client_default(port))

        def on_raw(sample) -> None:  # the floor of the network leg: unpack the timestamp only
            now = time.time_ns()
            raw.add((now - msgpack.unpackb(sample.payload.to_bytes())["t_ns"]) / 1e6)

        def on_haptics(sample) -> None:  # robot state sampled -> haptic command received by a client process
            glove.add((time.time_ns() - msgpack.unpackb(sample.payload.to_bytes())["state_t_ns"]) / 1e6)

        sub = session.declare_subscriber(server.keys.operator_hand, on_raw)
        sub_h = session.declare_subscriber(server.keys.haptics, on_haptics)
        client = subprocess.Popen([sys.executable, "-m", "clients.teleclient", "--port", str(port), "--quiet",
                                   "--duration", str(seconds + 2)], stdout=subprocess.DEVNULL)
        try:
            deadline = time.monotonic() + 20
            while server.arbiter.state[1] != "operator-1" and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(1.0)  # warm-up, then measure a clean window
            for r in (server.tick_lateness_ms, server.tick_compute_ms, server.operator_to_command_ms,
                      server.operator_one_way_ms, server.hand_wait_ms, server.tick_to_command_ms):
                r._v.clear()
            raw._v.clear()
            glove._v.clear()
            t0, tick0 = time.monotonic(), server.tick
            time.sleep(seconds)
            out = {
                "tick_rate": np.array([(server.tick - tick0) / (time.monotonic() - t0)]),
                "lateness": server.tick_lateness_ms.values(),
                "compute": server.tick_compute_ms.values(),
                "op_to_cmd": server.operator_to_command_ms.values(),
                "zenoh_leg": server.operator_one_way_ms.values(),
                "wait": server.hand_wait_ms.values(),
                "tick_to_cmd": server.tick_to_command_ms.values(),
                "raw": raw.values(),
                "glove": glove.values(),
            }
        finally:
            client.wait(30)
            sub.undeclare()
            sub_h.undeclare()
            session.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--no-cameras", action="store_true")
    args = ap.parse_args()
    floor = floor_lateness(min(args.seconds, 5.0))
    ik = ik_steps()
    r = server_run(args.seconds, not args.no_cameras)
    med = lambda v: float(np.median(v)) if len(v) else float("nan")  # noqa: E731
    print(f"floor: bare asyncio 120 Hz loop lateness [ms]   {pct(floor)}")
    print(f"IK step (TwinIK.step) [us]                      {pct(ik)}")
    print(f"server tick rate: {r['tick_rate'][0]:.1f} Hz (cameras {'off' if args.no_cameras else 'on'}, "
          "state loop, status, one 72 Hz client process)")
    print(f"server tick lateness [ms]                       {pct(r['lateness'])}")
    print(f"server tick compute [ms]                        {pct(r['compute'])}")
    print(f"raw Zenoh one-way (bare subscriber) [ms]        {pct(r['raw'])}")
    print(f"operator -> decoded in server [ms]              {pct(r['zenoh_leg'])}")
    print(f"decoded -> picked up by a tick (wait) [ms]      {pct(r['wait'])}")
    print(f"tick start -> command to driver [ms]            {pct(r['tick_to_cmd'])}")
    print(f"operator -> command to driver [ms]              {pct(r['op_to_cmd'])}")
    print(f"robot state -> glove command received [ms]      {pct(r['glove'])}")
    overhead = med(r["op_to_cmd"]) - med(r["raw"]) - med(r["wait"])
    print(f"server overhead above raw Zenoh at the median (op->cmd - raw - tick wait): {overhead:.3f} ms; "
          f"op->cmd / raw at the median: {med(r['op_to_cmd']) / med(r['raw']):.1f}x")
    p99 = lambda v: float(np.percentile(v, 99)) if len(v) else float("nan")  # noqa: E731
    targets = [
        ("IK step median < 0.1 ms", med(ik) / 1e3 < 0.1, f"{med(ik) / 1e3:.3f} ms"),
        ("tick lateness p99 < 2 ms", p99(r["lateness"]) < 2, f"{p99(r['lateness']):.2f} ms "
                                                              f"(floor p99 {p99(floor):.2f} ms)"),
        ("operator->command p99 < 10 ms", p99(r["op_to_cmd"]) < 10, f"{p99(r['op_to_cmd']):.2f} ms"),
        ("server overhead above raw Zenoh < 0.5 ms (median)", overhead < 0.5, f"{overhead:.3f} ms"),
    ]
    for name, ok, value in targets:
        print(f"target {name}: {'met' if ok else 'NOT met'} ({value})")


if __name__ == "__main__":
    main()
