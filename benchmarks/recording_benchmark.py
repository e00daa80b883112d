"""Recording cost: two 480x640 cameras at 30 Hz plus state at 120 Hz.

    .venv/bin/python benchmarks/recording_benchmark.py [--seconds 10]

1. The recorder alone, fed in real time with real camera JPEGs (rendered from the scene), set-points at 120 Hz,
   robot state and haptics at 30 Hz and operator hands at 72 Hz: write throughput, the recorder thread's CPU share
   of one core, drops (target 0) and file size per minute.
2. The server (real-time simulation, both cameras, a 72 Hz client process): 120 Hz tick lateness with recording
   off and then on, in the same run.
"""

from __future__ import annotations

import argparse
import io
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

import teleserver  # noqa: F401
from teleserver.drivers.sim import SimDriver, SimDriverConfig
from teleproto.messages import CameraFrameMsg, HapticCommand, OperatorHand, RobotStateMsg, TwinSetpoint
from teleserver.recording import topics as T
from teleserver.recording.client import request_record
from teleserver.recording.recorder import Recorder, RecorderConfig
from teleserver.robot.robot import HOME, ROBOT
from teleserver.robot.urdf import to_urdf
from teleserver.server.app import TeleServer
from teleserver.server.config import ServerConfig
from teleserver.server.runner import ServerThread
from teleserver.timing import Pacer
from teleserver.control.arbitration import ArbiterConfig
from teleproto.session import client_default, open_session, server_default

sys.path.insert(0, str(Path(__file__).parent))
from teleop_benchmark import free_port, pct  # noqa: E402


def camera_jpegs() -> dict[str, bytes]:
    with SimDriver(SimDriverConfig(mode="lockstep")) as d:
        d.step(seconds=0.5)
        out = {}
        for name, f in d.read_cameras().items():
            buf = io.BytesIO()
            Image.fromarray(f.rgb).save(buf, format="JPEG", quality=80)
            out[name] = buf.getvalue()
        return out


def recorder_alone(seconds: float, directory: Path) -> None:
    jpegs = camera_jpegs()
    r = Recorder(RecorderConfig(directory=directory), lambda: {}, to_urdf(ROBOT))
    r.start()
    t0 = time.perf_counter()
    pacer = Pacer(120.0, max_behind_periods=math.inf)  # the nominal message count, however late
    cpu0 = r.cpu_s
    k = 0
    while (now := time.perf_counter()) - t0 < seconds:
        ns = time.time_ns()
        r.record(T.SETPOINT, TwinSetpoint(q=HOME, source="operator", tick=k, flange_position=[0.4, 0, 0.4],
                                          flange_quaternion=[0, 1, 0, 0]))
        if k % 4 == 0:
            r.record(T.ROBOT_STATE, RobotStateMsg(q=HOME, dq=np.zeros(13), motor_values=np.zeros(6),
                                                  fingertip_forces=np.zeros(5), state_t_ns=ns))
            r.record(T.HAPTICS, HapticCommand(forces=np.zeros(5), duty=np.zeros(5), state_t_ns=ns))
            for name, data in jpegs.items():
                r.record(T.camera_topic(name), CameraFrameMsg(camera=name, width=640, height=480, jpeg=data,
                                                              capture_t_ns=ns))
        if k % 5 < 3:  # 72 Hz
            r.record(T.OPERATOR_HAND, OperatorHand(client_id="op", operator_id="", engaged=True, frame="openxr",
                                                   wrist_position=[0, 1.1, -0.3], wrist_quaternion=[0, 0, 0, 1],
                                                   flexion=np.zeros(5), thumb_abduction=0.5))
        k += 1
        pacer.wait()
    wall = time.perf_counter() - t0
    out = r.stop()
    cpu = r.cpu_s - cpu0
    r.close()
    size = Path(out.path).stat().st_size
    jpeg_kb = np.mean([len(v) for v in jpegs.values()]) / 1024
    print(f"recorder alone ({wall:.1f} s; JPEG ~{jpeg_kb:.0f} KiB per frame, 2 cameras at 30 Hz, set-points at "
          "120 Hz, state + haptics at 30 Hz, hands at 72 Hz):")
    print(f"  messages written {out.counters['written']}, dropped {out.counters['dropped_total']} (target 0)")
    print(f"  file {size / 1e6:.1f} MB: {size / wall / 1e6:.2f} MB/s written, {size / wall * 60 / 1e6:.0f} MB per minute")
    print(f"  recorder thread CPU: {cpu:.2f} s over {wall:.1f} s = {100 * cpu / wall:.1f} % of one core")


def server_lateness(seconds: float, directory: Path) -> None:
    port = free_port()
    cfg = ServerConfig(transport=server_default(port), arbiter=ArbiterConfig(silence_timeout_s=1.0),
                       sim=SimDriverConfig(), recorder=RecorderConfig(directory=directory))
    server = TeleServer(cfg, SimDriver(cfg.sim))
    with ServerThread(server):
        client = subprocess.Popen([sys.executable, "-m", "clients.teleclient", "--port", str(port), "--quiet",
                                   "--duration", str(2 * seconds + 6)], stdout=subprocess.DEVNULL)
        with open_session(client_default(port)) as session:
            deadline = time.monotonic() + 20
            while server.arbiter.state[1] != "operator-1" and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(1.0)
            results = {}
            for mode in ("off", "on"):
                if mode == "on":
                    request_record(session, server.keys, "bench", "start")
                    time.sleep(0.5)
                server.tick_lateness_ms._v.clear()
                t0, tick0 = time.monotonic(), server.tick
                time.sleep(seconds)
                results[mode] = (server.tick_lateness_ms.values(), (server.tick - tick0) / (time.monotonic() - t0))
            reply = request_record(session, server.keys, "bench", "stop")
        client.wait(60)
    print("server 120 Hz tick lateness [ms] (cameras on, 72 Hz client process):")
    for mode, (lat, rate) in results.items():
        print(f"  recording {mode:3s}: {pct(lat)}  tick rate {rate:.1f} Hz")
    p99 = {m: float(np.percentile(v, 99)) for m, (v, _) in results.items()}
    med = {m: float(np.median(v)) for m, (v, _) in results.items()}
    print(f"  on/off ratio: median {med['on'] / med['off']:.2f}x, p99 {p99['on'] / p99['off']:.2f}x")
    if reply is not None:
        print(f"  the episode: {reply.reason}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        recorder_alone(args.seconds, Path(d) / "alone")
        server_lateness(args.seconds, Path(d) / "server")


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).parent))
    main()
