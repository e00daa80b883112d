"""Observation-to-action latency of the policy worker: camera frame timestamp -> first set-point from the chunk that
answers it, p50 / p99, on CPU with the cpu-small configuration.

Runs the server in this process (realtime simulator, cameras as `teleserver serve` renders them: front and wrist,
480x640, 30 Hz) and `policy serve` as a separate process (one torch thread), hands control to the policy, and joins
the worker's answers (which frame and state each chunk answered, when it was published) with the server's record
of the first set-point each chunk produced. Without --checkpoint it uses a cpu-small model with random weights:
the latency does not depend on the weights.

    .venv/bin/python benchmarks/policy_latency.py [--duration 20] [--checkpoint PATH] [--cameras front]
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def random_cpu_small_checkpoint(path: Path, haptic: bool = True) -> Path:
    from policy.act.config import cpu_small
    from policy.act.data import normalization_stats
    from policy.act.model import ACTPolicy
    from policy.act.train import save_checkpoint
    from policy.dataset import EpisodeData
    from teleserver.robot.robot import HOME

    cfg = cpu_small(haptic)
    n = 10
    ep = EpisodeData("stats", path, "success", "pick_place", "", np.arange(n) / cfg.rate_hz, np.tile(HOME, (n, 1)),
                     np.zeros((n, 5)), np.tile(HOME, (n, 1)))
    save_checkpoint(path, ACTPolicy(cfg.model, normalization_stats([ep])), cfg, epoch=0)
    return path


def pct(x: list[float]) -> str:
    if not x:
        return "n/a"
    a = np.asarray(x)
    return f"p50 {np.percentile(a, 50):6.1f}  p99 {np.percentile(a, 99):6.1f}  (n={len(a)})"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration", type=float, default=20.0, help="seconds under policy control")
    p.add_argument("--checkpoint", type=Path, help="a policy train checkpoint (default: random cpu-small weights)")
    p.add_argument("--cameras", default="front,wrist", help="cameras the simulator renders (default front,wrist)")
    p.add_argument("--threads", type=int, default=1, help="the worker's torch threads")
    a = p.parse_args()

    import teleserver  # noqa: F401  (MUJOCO_GL)
    from clients.client import ClientConfig, TeleClient
    from clients.sources import HandSample
    from teleserver.drivers.sim import SimDriver, SimDriverConfig
    from teleserver.server.app import TeleServer
    from teleserver.server.config import ServerConfig
    from teleserver.server.runner import ServerThread
    from teleproto.session import client_default, server_default

    class NoHand:
        def sample(self, t: float) -> HandSample | None:
            return None

        def close(self) -> None:
            pass

    tmp = Path(tempfile.mkdtemp(prefix="policy-latency-"))
    ckpt = a.checkpoint or random_cpu_small_checkpoint(tmp / "cpu-small-random.pt")
    answers_path = tmp / "answers.jsonl"
    port = free_port()
    cfg = ServerConfig(transport=server_default(port),
                       sim=SimDriverConfig(mode="realtime", cameras=tuple(c for c in a.cameras.split(",") if c)))
    server = TeleServer(cfg, SimDriver(cfg.sim))
    with ServerThread(server):
        worker = subprocess.Popen([sys.executable, "-m", "policy.cli", "serve", "--checkpoint", str(ckpt), "--port",
                                   str(port), "--quiet", "--threads", str(a.threads), "--answers-out",
                                   str(answers_path)])
        try:
            t0 = time.monotonic()
            while not server.policy_sources and time.monotonic() - t0 < 120:
                if worker.poll() is not None:
                    raise SystemExit(f"the worker exited with {worker.returncode}")
                time.sleep(0.2)
            tool = TeleClient(ClientConfig(client_id="bench", print_hz=0, transport=client_default(port)), NoHand(),
                              session=server._session)
            r = tool.request("set_source", "policy")
            if r is None or not r.ok:
                raise SystemExit(f"set_source policy refused: {r}")
            time.sleep(a.duration)
            status = server.status()
            first = dict(server.policy_first_setpoints)  # obs_t_ns -> first set-point t_ns
        finally:
            worker.send_signal(signal.SIGTERM)
            worker.wait(30)
    answers = [json.loads(line) for line in answers_path.read_text().splitlines()]
    frame_to_sp, frame_to_state, state_to_pub, pub_to_sp, query = [], [], [], [], []
    for ans in answers:
        sp = first.get(ans["obs_t_ns"])
        query.append(ans["query_ms"])
        if sp is None:  # answered before the policy had control, or superseded before any tick used it
            continue
        frame = min(ans["frame_t_ns"].values())  # the oldest frame the chunk saw
        frame_to_sp.append((sp - frame) / 1e6)
        frame_to_state.append((ans["obs_t_ns"] - frame) / 1e6)
        state_to_pub.append((ans["published_ns"] - ans["obs_t_ns"]) / 1e6)
        pub_to_sp.append((sp - ans["published_ns"]) / 1e6)
    print(f"policy latency, CPU, {ckpt.name}, {a.threads} torch thread(s), cameras {a.cameras}, "
          f"{a.duration:.0f} s under policy control (source at the end: {status.source}; {status.message})")
    print(f"  camera frame -> first set-point [ms]:  {pct(frame_to_sp)}")
    print(f"    frame capture -> state sample [ms]:  {pct(frame_to_state)}")
    print(f"    state sample -> chunk published [ms]: {pct(state_to_pub)}")
    print(f"    chunk published -> set-point [ms]:   {pct(pub_to_sp)}")
    print(f"  forward pass [ms]:                     {pct(query)}")
    print(f"  chunks: {len(answers)} answered, {len(frame_to_sp)} drove a set-point; server counters: "
          + ", ".join(f"{k}={v}" for k, v in status.counters.items() if k.startswith("policy.")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
