"""ACT / Haptic-ACT compute cost: inference per control step (batch 1) and one training step (batch 8).

    .venv/bin/python benchmarks/policy_benchmark.py [--repeats 10] [--threads N] [--device cpu]

Configurations: the paper's model (hidden 512, FF 3200, encoder 4 / decoder 7) and the cpu-small preset, with two
cameras at 240x320 and 480x640 (inference) and the batch-8 training step at 240x320 and at the preset's own size.
Random weights (the cost does not depend on them). Prints medians over `--repeats` after one warm-up.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import torch

from policy.act.config import cpu_small, paper
from policy.act.model import ACTPolicy, count_parameters


def _inputs(cfg, batch: int, device):
    c = len(cfg.cameras)
    h, w = cfg.image_size
    return {
        "state": torch.randn(batch, cfg.state_dim, device=device),
        "forces": torch.rand(batch, cfg.force_dim, device=device),
        "images": torch.rand(batch, c, 3, h, w, device=device),
        "actions": torch.randn(batch, cfg.chunk, cfg.action_dim, device=device),
        "is_pad": torch.zeros(batch, cfg.chunk, dtype=torch.bool, device=device),
    }


def _sync(device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def time_inference(cfg, device, repeats: int) -> float:
    policy = ACTPolicy(cfg).to(device).eval()
    x = _inputs(cfg, 1, device)
    policy.predict(x["state"], x["images"], x["forces"])
    ts = []
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        policy.predict(x["state"], x["images"], x["forces"])
        _sync(device)
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def time_train_step(cfg, device, repeats: int, batch: int = 8) -> float:
    policy = ACTPolicy(cfg).to(device).train()
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-5)
    x = _inputs(cfg, batch, device)
    ts = []
    for i in range(repeats + 1):
        _sync(device)
        t0 = time.perf_counter()
        loss = policy.loss(x, "mse", 10.0)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        _sync(device)
        if i:
            ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--no-train", action="store_true", help="inference only")
    a = p.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    device = torch.device(a.device)
    print(f"device {device}, torch {torch.__version__}, {torch.get_num_threads()} threads, median of {a.repeats}")
    two = ("front", "wrist")
    print("| model | config | cameras | image | params [M] | inference batch 1 [ms] |")
    print("|---|---|---|---|---|---|")
    for haptic in (False, True):
        for name, preset in (("paper", paper), ("cpu-small", cpu_small)):
            for size in ((240, 320), (480, 640)):
                cfg = dataclasses.replace(preset(haptic).model, cameras=two, image_size=size, pretrained=False)
                ms = 1e3 * time_inference(cfg, device, a.repeats)
                print(f"| {'Haptic-ACT' if haptic else 'ACT'} | {name} | 2 | {size[0]}x{size[1]} | "
                      f"{count_parameters(ACTPolicy(cfg)) / 1e6:.1f} | {ms:.1f} |")
    if a.no_train:
        return
    print()
    print("| model | config | cameras | image | train step batch 8 [s] |")
    print("|---|---|---|---|---|")
    for name, preset, size, cams in (("paper", paper, (240, 320), two), ("cpu-small", cpu_small, (96, 128), ("front",)),
                                     ("paper", paper, (480, 640), ("front",))):
        cfg = dataclasses.replace(preset(True).model, cameras=cams, image_size=size, pretrained=False)
        s = time_train_step(cfg, device, max(3, a.repeats // 3))
        print(f"| Haptic-ACT | {name} | {len(cams)} | {size[0]}x{size[1]} | {s:.3f} |")


if __name__ == "__main__":
    main()
