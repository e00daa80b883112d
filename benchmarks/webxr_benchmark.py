"""WebXR client figures: the page (headless Chromium, scripted XR stand-in at 72 Hz, a moving synthetic hand) ->
WSS on loopback -> the shim. Prints medians (and p99) over the run:

- frames/s reaching the shim; page frame time -> shim reception [ms] (same machine: one clock);
- the shim's work per frame (parse, hand math, gesture, smoothing) [ms];
- the smoothing's lag on a steady 0.5 m/s motion at 72 Hz for a few time constants (the stated cost: tau).

    .venv/bin/python benchmarks/webxr_benchmark.py [--seconds 10]
Needs Chromium (Debian: apt-get install chromium).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from clients.sources.webxr import WebXRSource, WebXRSourceConfig  # noqa: E402
from clients.webxr import synthetic  # noqa: E402
from clients.webxr.server import WebXRServerConfig  # noqa: E402
from clients.webxr.smoothing import PoseSmoother, SmoothingConfig  # noqa: E402
from webxr_page import PageBrowser, hand_input  # noqa: E402


class TimedSource(WebXRSource):
    def __init__(self, config: WebXRSourceConfig) -> None:
        self.latency_ms: list[float] = []
        self.work_ms: list[float] = []
        self.recv_s: list[float] = []
        super().__init__(config)

    def on_frame(self, frame, recv_ns, page_ns) -> None:
        t0 = time.perf_counter()
        super().on_frame(frame, recv_ns, page_ns)
        self.work_ms.append((time.perf_counter() - t0) * 1e3)
        self.latency_ms.append((recv_ns - frame.t_ms * 1e6) / 1e6)
        self.recv_s.append(recv_ns / 1e9)


def smoothing_lag_ms(tau_s: float, v: float = 0.5, rate: float = 72.0) -> float:
    sm = PoseSmoother(SmoothingConfig(position_tau_s=tau_s))
    for i in range(400):
        t = i / rate
        pos, *_ = sm.update(t, np.array([v * t, 0, 0]), np.array([0, 0, 0, 1.0]), np.zeros(5), 0.0)
    return (v * t - pos[0]) / v * 1e3


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        src = TimedSource(WebXRSourceConfig(server=WebXRServerConfig(port=0, cert_dir=d)))
        try:
            url = f"https://127.0.0.1:{src.server.port}/?token={src.server.token}&sim=1"
            with PageBrowser(url, Path(d) / "profile") as page:
                page.wait_js("window.webxrApp && window.webxrApp.state.connected", timeout_s=60)
                p0 = np.array([0.0, 1.1, -0.35])
                keys = []
                for i in range(21):  # a 10 cm circle every 2 s, fingers opening and closing
                    u = i / 20
                    pos = p0 + 0.1 * np.array([np.cos(2 * np.pi * u), 0.5 * np.sin(2 * np.pi * u), 0])
                    shape = synthetic.blend(synthetic.open_hand(), synthetic.fist(), 0.5 - 0.5 * np.cos(2 * np.pi * u))
                    keys.append({"t": 2.0 * u, "right": hand_input(shape, pos), "left": None})
                reps = int(np.ceil(args.seconds / 2.0))
                page.play([dict(k, t=k["t"] + 2.0 * r) for r in range(reps) for k in keys])
                time.sleep(1.0)
                n0 = len(src.latency_ms)
                time.sleep(args.seconds)
                lat, work, recv = (np.array(x[n0:]) for x in (src.latency_ms, src.work_ms, src.recv_s))
        finally:
            src.close()
    gaps = np.diff(recv) * 1e3
    print(f"frames reaching the shim: {len(lat) / args.seconds:.1f} /s (stand-in at 72 Hz); "
          f"inter-arrival median {np.median(gaps):.1f} ms, p99 {np.percentile(gaps, 99):.1f} ms")
    print(f"page frame time -> shim reception: median {np.median(lat):.2f} ms, p99 {np.percentile(lat, 99):.2f} ms")
    print(f"shim work per frame (parse, flexion, gesture, smoothing): median {np.median(work):.3f} ms, "
          f"p99 {np.percentile(work, 99):.3f} ms")
    for tau in (0.0, 0.015, 0.03, 0.06):
        print(f"smoothing tau {tau * 1e3:4.0f} ms: lag on a steady 0.5 m/s motion {smoothing_lag_ms(tau):5.1f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
