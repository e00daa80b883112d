"""Teleoperation timing, layout against layout, with the machine's floor measured in the same run.

    .venv/bin/python benchmarks/teleop_benchmark.py [--seconds 10] [--burn N] [--layout inprocess|split|both]
        [--realtime auto|off] [--runs inprocess:off,split:auto] [--no-cameras] [--no-faults]

`--burn N` starts N CPU-burning processes (`while True: pass`) for the whole run (floors included). Each run
(a layout and a real-time mode: `--layout both` is inprocess:off, the old layout at normal priority, then
split:<--realtime>) measures, with both cameras rendered and published at 30 Hz and a scripted `teleclient`
process at 72 Hz driving over Zenoh on loopback:
- in the server: tick lateness and compute, operator -> command to the driver (client timestamp -> command)
  split into the Zenoh leg (client timestamp -> decoded), the wait for the next tick and the tick's work;
- outside, in a separate process at nice -10 (a Zenoh subscriber, as a robot-side consumer would be): set-points'
  rate and inter-arrival time, raw Zenoh one-way latency of the client's hands (timestamp unpacked, nothing
  validated: the floor of the network leg), and robot state -> glove command received;
- split layout, unless --no-faults: the simulator process SIGKILLed, then SIGSTOPped: signal -> the tick that
  held [ms], and the restart's duration.
Floors, measured first in this process under the same load: a bare asyncio 120 Hz loop's lateness (the old
tick's), a bare 120 Hz thread loop's lateness (the new tick's; at SCHED_FIFO where --realtime auto is granted),
and the IK step alone. Medians, p99 and max: these machines are noisy; compare runs of the same invocation.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np

from teleserver.control.arbitration import ArbiterConfig
from teleserver.drivers.registry import make_driver
from teleserver.drivers.sim import SimDriverConfig
from teleserver.drivers.sim_process import SimProcessConfig, WorkerConfig
from teleserver.realtime import RealtimeConfig, make_thread_realtime
from teleserver.robot.kinematics import xarm7_dh_flange
from teleserver.robot.robot import HOME
from teleserver.server.app import TeleServer
from teleserver.server.config import ServerConfig
from teleserver.server.runner import ServerThread
from teleserver.sim.scene import CAMERAS
from teleserver.timing import Pacer
from teleproto.session import client_default, open_session, server_default
from teleserver.twin.ik import TwinIK


def pct(v) -> str:
    v = np.asarray(v, dtype=float)
    if len(v) == 0:
        return "n/a"
    p50, p99 = np.percentile(v, [50, 99])
    return f"p50 {p50:7.3f}  p99 {p99:7.3f}  max {v.max():8.2f}  (n={len(v)})"


def p99(v) -> float:
    return float(np.percentile(v, 99)) if len(v) else float("nan")


def med(v) -> float:
    return float(np.median(v)) if len(v) else float("nan")


# -- floors ---------------------------------------------------------------------------------------------------------
def floor_asyncio(seconds: float) -> np.ndarray:
    async def run() -> list[float]:
        pacer = Pacer(120.0, max_behind_periods=math.inf)  # every deadline measured, however late
        end, out = pacer.anchor_ns + round(seconds * 1e9), []
        while pacer.next_deadline_ns < end:
            out.append((await pacer.await_next()).lateness_ns * 1e-6)
        return out

    return np.array(asyncio.run(run())[11:])  # the warm-up left out: the start and the first 11 deadlines


def floor_thread(seconds: float, fifo_priority: int | None) -> tuple[np.ndarray, str]:
    out: list[float] = []
    policy = ["SCHED_OTHER"]

    def run() -> None:
        if fifo_priority is not None:
            why = make_thread_realtime(fifo_priority)
            policy[0] = f"SCHED_OTHER ({why})" if why else f"SCHED_FIFO {fifo_priority}"
        pacer = Pacer(120.0, max_behind_periods=math.inf)
        end = pacer.anchor_ns + round(seconds * 1e9)
        while pacer.next_deadline_ns < end:
            out.append(pacer.wait().lateness_ns * 1e-6)

    t = threading.Thread(target=run)
    t.start()
    t.join()
    return np.array(out[11:]), policy[0]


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


# -- the outside observer (a process of its own) ------------------------------------------------------------------
def outside_main(port: int, robot: str) -> None:
    """Subscribe to set-points, hands and haptics until stdin closes; then print one JSON object of samples, each
    with its arrival time (time.time_ns())."""
    from teleproto.keys import Keys

    try:
        os.nice(-10)
    except OSError:
        pass
    keys = Keys(robot)
    setpoints: list[tuple[int, int]] = []  # (arrival ns, tick)
    raw: list[tuple[int, float]] = []  # (arrival ns, one-way ms)
    glove: list[tuple[int, float]] = []
    session = open_session(client_default(port))

    def on_setpoint(s) -> None:
        setpoints.append((time.time_ns(), msgpack.unpackb(s.payload.to_bytes())["tick"]))

    def on_hand(s) -> None:
        now = time.time_ns()
        raw.append((now, (now - msgpack.unpackb(s.payload.to_bytes())["t_ns"]) / 1e6))

    def on_haptics(s) -> None:
        now = time.time_ns()
        glove.append((now, (now - msgpack.unpackb(s.payload.to_bytes())["state_t_ns"]) / 1e6))

    subs = [session.declare_subscriber(keys.setpoint, on_setpoint),
            session.declare_subscriber(keys.operator_hand_any, on_hand),
            session.declare_subscriber(keys.haptics, on_haptics)]
    print("ready", flush=True)
    sys.stdin.read()
    for s in subs:
        s.undeclare()
    session.close()
    print(json.dumps({"setpoints": setpoints, "raw": raw, "glove": glove}), flush=True)


def _window(samples, t0: int, t1: int) -> list:
    return [s for s in samples if t0 <= s[0] < t1]


# -- one server run ---------------------------------------------------------------------------------------------------
def server_run(seconds: float, cameras: bool, layout: str, realtime: str, faults: bool) -> dict:
    port = free_port()
    cams = CAMERAS if cameras else ()
    cfg = ServerConfig(transport=server_default(port), publish_cameras=cameras,
                       arbiter=ArbiterConfig(silence_timeout_s=1.0), sim=SimDriverConfig(cameras=cams),
                       realtime=RealtimeConfig(mode=realtime.split("+")[0],
                                               io_priority=70 if realtime.endswith("+io") else None))
    # As `teleserver serve` does: the simulator's physics one below the tick where real time is asked for.
    physics = cfg.realtime.priority - 1 if cfg.realtime.mode != "off" else None
    server = TeleServer(cfg, make_driver("sim", sim=cfg.sim, layout=layout,
                                         sim_process=SimProcessConfig(worker=WorkerConfig(physics_priority=physics))))
    with ServerThread(server):
        outside = subprocess.Popen([sys.executable, __file__, "--outside", str(port)], stdin=subprocess.PIPE,
                                   stdout=subprocess.PIPE, text=True)
        client = subprocess.Popen([sys.executable, "-m", "clients.teleclient", "--port", str(port), "--quiet",
                                   "--duration", str(seconds + 40)], stdout=subprocess.DEVNULL)
        try:
            assert outside.stdout.readline().strip() == "ready"
            deadline = time.monotonic() + 60
            while server.arbiter.state[1] != "operator-1" and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(1.0)  # warm-up, then measure a clean window
            for r in (server.tick_lateness_ms, server.tick_compute_ms, server.operator_to_command_ms,
                      server.operator_one_way_ms, server.hand_wait_ms, server.tick_to_command_ms, server.gc_ms):
                r._v.clear()
            w0, tick0 = time.time_ns(), server.tick
            time.sleep(seconds)
            w1, tick1 = time.time_ns(), server.tick
            out = {
                "tick_rate": (tick1 - tick0) / ((w1 - w0) / 1e9),
                "lateness": server.tick_lateness_ms.values(),
                "compute": server.tick_compute_ms.values(),
                "op_to_cmd": server.operator_to_command_ms.values(),
                "zenoh_leg": server.operator_one_way_ms.values(),
                "wait": server.hand_wait_ms.values(),
                "tick_to_cmd": server.tick_to_command_ms.values(),
                "gc": server.gc_ms.values(),
                "tick_policy": server.realtime.tick_policy,
                "realtime": server.realtime.line(),
            }
            if faults and layout == "split":
                out["faults"] = fault_run(server)
        finally:
            client.kill()
            client.wait(30)
            got, _ = outside.communicate("", timeout=60)
    seen = json.loads(got)
    sp = _window(seen["setpoints"], w0, w1)
    arrivals = np.array([a for a, _ in sp], dtype=float)
    out["outside_rate"] = (len(sp) - 1) / ((arrivals[-1] - arrivals[0]) / 1e9) if len(sp) > 1 else float("nan")
    out["outside_gap"] = np.diff(arrivals) / 1e6
    out["raw"] = np.array([v for _, v in _window(seen["raw"], w0, w1)])
    out["glove"] = np.array([v for _, v in _window(seen["glove"], w0, w1)])
    return out


def fault_run(server: TeleServer) -> dict:
    """SIGKILL, then SIGSTOP of the simulator process: signal -> the tick that saw it and held [ms]."""
    d = server.driver
    res = {}
    for name, sig in (("killed", signal.SIGKILL), ("stopped", signal.SIGSTOP)):
        restarts = server.counters.get("backend.restarts")
        pid = d.pid
        t0 = time.monotonic_ns()
        os.kill(pid, sig)
        while server.backend_fault is None:
            time.sleep(0.001)
        res[f"{name}_to_hold_ms"] = (server._fault_since_ns - t0) / 1e6
        res[f"{name}_reason"] = server.backend_fault.reason
        if sig == signal.SIGSTOP:
            time.sleep(0.3)
            os.kill(pid, signal.SIGCONT)
        else:
            while server.counters.get("backend.restarts") == restarts:
                time.sleep(0.01)
            res["restart_s"] = (time.monotonic_ns() - t0) / 1e9
        while server.backend_fault is not None:
            time.sleep(0.01)
    return res


# -- the report -------------------------------------------------------------------------------------------------------
def report(name: str, r: dict, floors: dict) -> None:
    f_async, f_thread = floors["asyncio"], floors["thread"]
    print(f"\n== {name}: tick thread {r['tick_policy']}; {r['realtime']}")
    print(f"server tick rate {r['tick_rate']:.1f} Hz; seen outside (nice -10 subscriber) {r['outside_rate']:.1f} Hz")
    print(f"tick lateness [ms]                         {pct(r['lateness'])}")
    print(f"tick compute [ms]                          {pct(r['compute'])}")
    if len(r["gc"]):
        print(f"scheduled gc between ticks [ms]            {pct(r['gc'])}")
    print(f"raw Zenoh one-way, client hands [ms]       {pct(r['raw'])}")
    print(f"operator -> decoded in server [ms]         {pct(r['zenoh_leg'])}")
    print(f"decoded -> picked up by a tick (wait) [ms] {pct(r['wait'])}")
    print(f"tick start -> command to driver [ms]       {pct(r['tick_to_cmd'])}")
    print(f"operator -> command to driver [ms]         {pct(r['op_to_cmd'])}")
    print(f"robot state -> glove command received [ms] {pct(r['glove'])}")
    print(f"set-point inter-arrival outside [ms]       {pct(r['outside_gap'])}")
    overhead = med(r["op_to_cmd"]) - med(r["raw"]) - med(r["wait"])
    print(f"server overhead above raw Zenoh at the median (op->cmd - raw - tick wait): {overhead:.3f} ms")
    for k, v in r.get("faults", {}).items():
        print(f"fault {k}: {v if isinstance(v, str) else f'{v:.2f}'}")
    targets = [
        ("tick compute p99 < 0.5 ms", p99(r["compute"]) < 0.5, f"{p99(r['compute']):.2f} ms"),
        ("tick lateness p99 < 2 ms, max < 5 ms", p99(r["lateness"]) < 2 and max(r["lateness"], default=0) < 5,
         f"p99 {p99(r['lateness']):.2f}, max {max(r['lateness'], default=float('nan')):.2f} ms (floors: asyncio "
         f"p99 {p99(f_async):.2f} max {f_async.max():.2f}, thread p99 {p99(f_thread):.2f} max "
         f"{f_thread.max():.2f} ms)"),
        ("operator->command p99 < 10 ms", p99(r["op_to_cmd"]) < 10,
         f"{p99(r['op_to_cmd']):.2f} ms (raw Zenoh p99 {p99(r['raw']):.2f} ms)"),
        ("server overhead < 0.5 ms (median)", overhead < 0.5, f"{overhead:.3f} ms"),
        ("robot state->glove p99 < 5 ms", p99(r["glove"]) < 5, f"{p99(r['glove']):.2f} ms"),
        ("outside set-points >= 118 Hz, inter-arrival p99 < 12 ms", r["outside_rate"] >= 118
         and p99(r["outside_gap"]) < 12, f"{r['outside_rate']:.1f} Hz, p99 {p99(r['outside_gap']):.2f} ms, max "
                                         f"{max(r['outside_gap'], default=float('nan')):.1f} ms"),
        ("IK step median < 0.1 ms", med(floors["ik"]) / 1e3 < 0.1, f"{med(floors['ik']) / 1e3:.3f} ms"),
    ]
    if "faults" in r:
        f = r["faults"]
        worst = max(f["killed_to_hold_ms"], f["stopped_to_hold_ms"])
        targets.append(("simulator died / hung -> held < 250 ms", worst < 250,
                        f"killed {f['killed_to_hold_ms']:.1f} ms, stopped {f['stopped_to_hold_ms']:.1f} ms"))
    for tname, ok, value in targets:
        print(f"target {tname}: {'met' if ok else 'NOT met'} ({value})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--no-cameras", action="store_true")
    ap.add_argument("--burn", type=int, default=0, help="CPU-burning processes beside the run")
    ap.add_argument("--layout", choices=("inprocess", "split", "both"), default="both")
    ap.add_argument("--realtime", choices=("auto", "off"), default="auto",
                    help="the split layout's real-time mode (auto: SCHED_FIFO where permitted)")
    ap.add_argument("--runs", default=None, help="explicit runs, e.g. inprocess:off,split:off,split:auto (auto+io: "
                    "also the Zenoh runtime's threads at SCHED_FIFO 70)")
    ap.add_argument("--no-faults", action="store_true")
    ap.add_argument("--outside", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.outside is not None:
        return outside_main(args.outside, "xarm7")
    if args.runs:
        runs = [tuple(r.split(":")) for r in args.runs.split(",")]
    else:
        runs = {"inprocess": [("inprocess", "off")], "split": [("split", args.realtime)],
                "both": [("inprocess", "off"), ("split", args.realtime)]}[args.layout]
    runs.sort(key=lambda r: r[1] != "off")  # process-wide real-time settings last (they stay once applied)
    burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.burn)]
    try:
        print(f"{os.cpu_count()} CPUs, {args.burn} burner(s), cameras {'off' if args.no_cameras else 'on'}, "
              f"{args.seconds:g} s per run", flush=True)
        rt = any(m.startswith("auto") for _, m in runs)
        floors = {"asyncio": floor_asyncio(5.0), "ik": ik_steps()}
        floors["thread"], policy = floor_thread(5.0, 80 if rt else None)
        print(f"floor: bare asyncio 120 Hz loop lateness [ms]  {pct(floors['asyncio'])}")
        print(f"floor: bare 120 Hz thread ({policy}) [ms]  {pct(floors['thread'])}")
        print(f"IK step (TwinIK.step) [us]                     {pct(floors['ik'])}")
        for layout, mode in runs:
            r = server_run(args.seconds, not args.no_cameras, layout, mode, not args.no_faults)
            report(f"{layout} layout, realtime {mode}", r, floors)
    finally:
        for b in burners:
            b.kill()
            b.wait()


if __name__ == "__main__":
    main()
