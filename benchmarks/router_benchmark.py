"""What the router and its security cost: one-way latency publisher -> router -> subscriber and the router
process's CPU, for a direct peer link (no router), a plain-TCP router, a TLS + mTLS + user/password + ACL router
without the denial report, and the same with it (Zenoh's ACL log at TRACE, parsed by `teleserver router`).

    .venv/bin/python benchmarks/router_benchmark.py [--seconds 5] [--rate 200] [--repeats 3]

The publisher (operator identity) sends `--rate` small messages per second on its own hand key
tele/xarm7/operator/hand/operator-bench (protocol version 2: a key naming one of its ids; the secured router's
hand limit is 250 messages/s per session, so keep `--rate` below it to time every message), a subscriber
(server identity) in the same process timestamps them (same clock); both are Zenoh clients of a
`teleserver router` subprocess on loopback. Prints medians over the repeats of each run's p50 / p99 latency and of
the router's CPU share (user + system time / wall time, from /proc). This machine is a noisy 2-core VM.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from teleserver.security.deployment import DeploymentSpec, create
from teleserver.timing import Pacer

KEY = "tele/xarm7/operator/hand/operator-bench"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


def _plain(mode: str, listen: list[str], connect: list[str]) -> zenoh.Config:
    c = zenoh.Config()
    for k, v in (("mode", mode), ("listen/endpoints", listen), ("connect/endpoints", connect),
                 ("scouting/multicast/enabled", False)):
        c.insert_json5(k, json.dumps(v))
    return c


def _measure(pub_conf: zenoh.Config, sub_conf: zenoh.Config, seconds: float, rate: float) -> np.ndarray:
    lat: list[float] = []
    with zenoh.open(sub_conf) as sub_s, zenoh.open(pub_conf) as pub_s:
        sub = sub_s.declare_subscriber(
            KEY, lambda s: lat.append((time.perf_counter_ns() - struct.unpack("<q", s.payload.to_bytes()[:8])[0])
                                      / 1e6))
        pub = pub_s.declare_publisher(KEY, express=True)
        time.sleep(0.5)
        lat.clear()
        pacer, t_end = Pacer(rate, max_behind_periods=math.inf), time.perf_counter() + seconds  # the nominal count
        pad = b"x" * 120  # about an OperatorHand message
        while time.perf_counter() < t_end:
            pub.put(struct.pack("<q", time.perf_counter_ns()) + pad)
            pacer.wait()
        time.sleep(0.2)
        pub.undeclare()
        sub.undeclare()
    return np.array(lat)


def _router(args: list[str]) -> tuple[subprocess.Popen, list[str]]:
    proc = subprocess.Popen([sys.executable, "-m", "teleserver", "router", "--status-every", "0", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True).start()
    t_end = time.monotonic() + 30
    while not any("listening on" in ln for ln in lines):
        if proc.poll() is not None or time.monotonic() > t_end:
            raise RuntimeError("router did not start: " + "".join(lines))
        time.sleep(0.05)
    return proc, lines


def run_case(case: str, folder: Path, seconds: float, rate: float) -> tuple[float, float, float]:
    """(p50 ms, p99 ms, router CPU share) of one run."""
    if case == "direct peer link (no router)":
        port = _free_port()
        lat = _measure(_plain("peer", ["tcp/127.0.0.1:0"], [f"tcp/127.0.0.1:{port}"]),
                       _plain("peer", [f"tcp/127.0.0.1:{port}"], []), seconds, rate)
        return float(np.percentile(lat, 50)), float(np.percentile(lat, 99)), float("nan")
    port = _free_port()
    if case == "plain TCP router":
        proc, _ = _router(["--listen", f"tcp/127.0.0.1:{port}", "--no-denial-report"])
        pub = sub = lambda: _plain("client", [], [f"tcp/127.0.0.1:{port}"])  # noqa: E731
    else:
        dep = create(DeploymentSpec(port=port, listen_host="127.0.0.1"), folder / f"d{port}")
        extra = ["--no-denial-report"] if "without" in case else []
        proc, _ = _router(["--config", str(dep.router_config), *extra])
        pub = lambda: zenoh.Config.from_file(str(dep.config("operator")))  # noqa: E731
        sub = lambda: zenoh.Config.from_file(str(dep.config("server")))  # noqa: E731
    try:
        cpu0, t0 = _cpu_s(proc.pid), time.monotonic()
        lat = _measure(pub(), sub(), seconds, rate)
        share = (_cpu_s(proc.pid) - cpu0) / (time.monotonic() - t0)
    finally:
        proc.terminate()
        proc.wait(10)
    return float(np.percentile(lat, 50)), float(np.percentile(lat, 99)), share


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--rate", type=float, default=200.0, help="messages per second (under the router's 250/s hand limit)")
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    cases = ("direct peer link (no router)", "plain TCP router", "TLS+mTLS+usrpwd+ACL router without denial report",
             "TLS+mTLS+usrpwd+ACL router with denial report")
    print(f"{a.rate:.0f} msg/s for {a.seconds:.0f} s, medians of {a.repeats} runs")
    print(f"{'case':52s} {'p50 ms':>8s} {'p99 ms':>8s} {'router CPU':>11s}")
    with tempfile.TemporaryDirectory() as tmp:
        for case in cases:
            runs = np.array([run_case(case, Path(tmp), a.seconds, a.rate) for _ in range(a.repeats)])
            p50, p99, cpu = np.median(runs, axis=0)
            print(f"{case:52s} {p50:8.2f} {p99:8.2f} {cpu * 100:10.1f}%", flush=True)


if __name__ == "__main__":
    main()
