"""Does the browser viewer slow the control loop? The server's 120 Hz tick lateness without a viewer, then with a
viewer process and 0, 1 and 3 headless Chromium pages connected to it.

    .venv/bin/python benchmarks/viewer_benchmark.py [--seconds 8] [--nice 10] [--no-cameras]

Setup, all on loopback: the server in this process (ServerThread, real-time simulation, both cameras rendered and
JPEG-published at 30 Hz), a scripted `teleclient` process at 72 Hz moving the robot, and a viewer PROCESS
(`python -m teleserver.viewer`, started with `nice` like `teleserver serve` does). Each browser is a headless
Chromium (software WebGL) loading the page for the whole case, killed after it. Per case: the server's tick
lateness p50 / p99 / max, the tick rate, and the viewer's own update rate and update cost (from its stats lines).
Needs Debian's `chromium` for the browser cases (skipped without it).
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from teleserver.control.arbitration import ArbiterConfig
from teleserver.drivers.sim import SimDriver, SimDriverConfig
from teleserver.server.app import TeleServer
from teleserver.server.config import ServerConfig
from teleserver.server.runner import ServerThread
from teleserver.server.stats import Rolling
from teleserver.sim.scene import CAMERAS
from teleproto.session import server_default
from teleserver.viewer.headless import HeadlessChromium, find_chromium
from teleserver.viewer.main import ViewerProcess


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ViewerOutput:
    """Reads the viewer process's stdout: its URL and its `viewer-stats k=v ...` lines."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.url: str | None = None
        self.stats: dict[str, float] = {}
        self._lock = threading.Lock()
        threading.Thread(target=self._read, args=(proc,), daemon=True).start()

    def _read(self, proc: subprocess.Popen) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            if self.url is None and (m := re.search(r"on (http://\S+)", line)):
                self.url = m.group(1)
            if line.startswith("viewer-stats "):
                stats = {k: float(v) for k, v in (kv.split("=", 1) for kv in line.split()[1:])}
                with self._lock:
                    self.stats = stats

    def latest(self) -> dict[str, float]:
        with self._lock:
            return dict(self.stats)


@dataclass
class Case:
    name: str
    lateness: np.ndarray  # ms
    tick_hz: float
    viewer: dict[str, float]
    browsers: int
    viewer_cpu: float = float("nan")  # % of one core
    browser_cpu: float = float("nan")  # % of one core, all browsers (renderer and GPU processes included)


def cpu_seconds(pids: list[int]) -> float:
    """utime + stime of these processes and of every process in their process groups [s] (Linux /proc)."""
    import os

    groups, total = set(pids), 0.0
    tick = os.sysconf("SC_CLK_TCK")
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        pid, pgid = int(entry.name), int(fields[2])
        if pid in groups or pgid in groups:
            total += (int(fields[11]) + int(fields[12])) / tick
    return total


def wait_until(cond, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.1)
    return False


def measure(server: TeleServer, seconds: float) -> tuple[np.ndarray, float]:
    server.tick_lateness_ms = Rolling(100_000)  # a clean window (the tick loop reads the attribute each tick)
    t0, tick0 = time.monotonic(), server.tick
    time.sleep(seconds)
    return server.tick_lateness_ms.values(), (server.tick - tick0) / (time.monotonic() - t0)


def run(seconds: float, nice: int, cameras: bool, browser_counts: tuple[int, ...],
        browser_nice: int = 0, update_hz: float = 30.0) -> list[Case]:
    port = free_port()
    cams = CAMERAS if cameras else ()
    cfg = ServerConfig(transport=server_default(port), publish_cameras=cameras,
                       arbiter=ArbiterConfig(silence_timeout_s=1.0), sim=SimDriverConfig(mode="realtime", cameras=cams))
    server = TeleServer(cfg, SimDriver(cfg.sim))
    cases: list[Case] = []
    chromium = find_chromium()
    total = seconds * (2 + len(browser_counts)) + 60
    with ServerThread(server), tempfile.TemporaryDirectory(prefix="viewer-bench-") as tmp:
        operator = subprocess.Popen([sys.executable, "-m", "clients.teleclient", "--port", str(port), "--quiet",
                                     "--duration", str(total)], stdout=subprocess.DEVNULL)
        viewer: ViewerProcess | None = None
        try:
            if not wait_until(lambda: server.arbiter.state[1] == "operator-1", 30):
                raise SystemExit("the scripted operator did not engage")
            time.sleep(1.0)
            lat, hz = measure(server, seconds)
            cases.append(Case("no viewer", lat, hz, {}, 0, 0.0, 0.0))
            viewer = ViewerProcess.for_server(robot=cfg.robot, transport=cfg.transport, port=0, nice=nice,
                                              cameras=cameras,
                                              extra=["--stats-every", "1", "--update-hz", f"{update_hz:g}"])
            viewer.proc = subprocess.Popen(viewer.command, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                           text=True)
            out = ViewerOutput(viewer.proc)
            if not wait_until(lambda: out.url is not None and out.latest().get("state_hz", 0) > 0, 60):
                raise SystemExit("the viewer process did not start")
            for n in browser_counts:
                if n > 0 and chromium is None:
                    print(f"(skipping {n} browser(s): no Chromium; apt-get install chromium)", flush=True)
                    continue
                browsers = [HeadlessChromium(out.url, Path(tmp) / f"profile-{n}-{i}",  # type: ignore[arg-type]
                                             nice=browser_nice).start() for i in range(n)]
                try:
                    connected = wait_until(lambda n=n: out.latest().get("clients", -1) >= n, 60)
                    if not connected:
                        print(f"(only {out.latest().get('clients')} of {n} browsers connected)", flush=True)
                    time.sleep(1.0)  # past the page load
                    bpids = [b.proc.pid for b in browsers if b.proc is not None]
                    v0, b0, t0 = cpu_seconds([viewer.proc.pid]), cpu_seconds(bpids), time.monotonic()
                    lat, hz = measure(server, seconds)
                    dt = time.monotonic() - t0
                    vcpu = 100 * (cpu_seconds([viewer.proc.pid]) - v0) / dt
                    bcpu = 100 * (cpu_seconds(bpids) - b0) / dt if bpids else 0.0
                    stats = out.latest()
                finally:
                    for b in browsers:
                        b.close()
                cases.append(Case(f"viewer + {n} browser{'s' if n != 1 else ''}", lat, hz, stats,
                                  int(stats.get("clients", 0)), vcpu, bcpu))
                wait_until(lambda: out.latest().get("clients", 0) == 0, 15)
        finally:
            if viewer is not None:
                viewer.stop()
            operator.terminate()
            operator.wait(10)
    return cases


def print_table(cases: list[Case]) -> None:
    print(f"{'case':<22} {'tick lateness p50 / p99 / max [ms]':>36} {'tick Hz':>8} {'viewer upd Hz':>14} "
          f"{'upd p50 [ms]':>12} {'browsers':>9} {'viewer CPU':>11} {'browsers CPU':>13}")
    for c in cases:
        p50, p99 = np.percentile(c.lateness, [50, 99]) if len(c.lateness) else (np.nan, np.nan)
        mx = c.lateness.max() if len(c.lateness) else np.nan
        upd = c.viewer.get("update_hz", np.nan)
        cost = c.viewer.get("update_ms_p50", np.nan)
        print(f"{c.name:<22} {p50:10.3f} / {p99:7.3f} / {mx:8.2f}     {c.tick_hz:8.1f} {upd:14.1f} {cost:12.2f} "
              f"{c.browsers:9d} {c.viewer_cpu:10.0f}% {c.browser_cpu:12.0f}%", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=8.0, help="measurement per case [s] (default 8)")
    ap.add_argument("--nice", type=int, default=10, help="the viewer process's nice value (serve uses 10)")
    ap.add_argument("--no-cameras", action="store_true")
    ap.add_argument("--browsers", type=int, nargs="+", default=[0, 1, 3])
    ap.add_argument("--browser-nice", type=int, default=0,
                    help="nice value of the Chromium processes (0: they compete like a local browser would)")
    ap.add_argument("--rounds", type=int, default=1, help="repeat the whole sequence (a fresh server each time)")
    ap.add_argument("--update-hz", type=float, default=30.0, help="the viewer's update rate limit (default 30)")
    args = ap.parse_args()
    print(f"server: real-time sim, cameras {'off' if args.no_cameras else 'on'}, a 72 Hz scripted operator; "
          f"viewer process at nice {args.nice} ({args.update_hz:g} Hz updates), browsers at nice {args.browser_nice}; "
          f"{args.seconds:g} s per case",
          flush=True)
    for r in range(args.rounds):
        cases = run(args.seconds, args.nice, not args.no_cameras, tuple(args.browsers), args.browser_nice,
                    args.update_hz)
        print(f"-- round {r + 1} of {args.rounds}")
        print_table(cases)


if __name__ == "__main__":
    main()
