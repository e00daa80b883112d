"""ACT / Haptic-ACT compute cost: inference per control step (batch 1, one chunk) and one training step (batch 8:
forward, backward, AdamW), for our eager model, our optimised paths, and (`--compare-lerobot`) LeRobot's ACT.

    .venv/bin/python benchmarks/policy_benchmark.py [--repeats 10] [--threads N] [--device cpu] [--no-train]
    .venv/bin/python benchmarks/policy_benchmark.py --compare-lerobot [--json]

Paths ("impl"): ours-eager (ACTPolicy.predict; the training step as before issue 20: contiguous ResNets, unfused
AdamW), ours-optimised (inference: policy.act.fast.FastACT, what `policy serve` / `policy eval` run; training:
channels-last ResNets and fused AdamW, what `policy train` runs), ours-bf16 (training only: `policy train --amp
bf16`), ours-fp16 (CUDA only, training: `--amp fp16`), ours-compiled (`--compile`: torch.compile of the eager model's
predict, and of the bf16 training step's forward pass; timing only), lerobot (LeRobot's ACTPolicy with the same configuration, a 5-D environment state standing in for the
forces; only when `lerobot` is importable), lerobot-amp (training only: LeRobot's `--policy.use_amp=true`, autocast
around its forward pass).
The paths are alternated repeat by repeat, so a busy machine slows them alike; the ratios are to ours-eager /
LeRobot in the same run. Random weights (the cost does not depend on them).

Default run: the paper model and cpu-small, two cameras at 240x320 and 480x640 (inference), batch-8 training
steps. `--compare-lerobot`: the issue's configuration (paper model, one camera at 240x320, Haptic-ACT and ACT).
`--json`: one JSON line per configuration and path: impl, model, cameras, image_size, infer_ms, train_step_s, with
device, threads, torch (and params under `--compare-lerobot`).

LeRobot pins its own torch (0.4.4: torch 2.10, ~8 GB with its CUDA wheels): install it beside the project in a
virtual environment of its own and run this script there with the project on PYTHONPATH; our imports need one
package more there, mcap (numpy, torchvision and Pillow come with LeRobot):

    python3.11 -m venv /tmp/lrvenv && /tmp/lrvenv/bin/pip install 'lerobot>=0.4,<0.5' 'mcap>=1.2,<2'
    PYTHONPATH=. /tmp/lrvenv/bin/python benchmarks/policy_benchmark.py --compare-lerobot [--threads 1] [--json]

Our numbers from that venv are on LeRobot's torch; run the same command with .venv/bin/python for ours on the
project's torch (docs/policy.md, "Cost", has both).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch

from policy.act.config import ModelConfig, TrainConfig, cpu_small, paper
from policy.act.fast import FastACT
from policy.act.model import ACTPolicy, count_parameters
from policy.act.precision import MixedPrecision
from policy.act.train import make_optimizer, prepare_for_training


def _inputs(cfg, batch: int, device):
    c = len(cfg.cameras)
    h, w = cfg.image_size
    g = torch.Generator().manual_seed(0)
    return {
        "state": torch.randn(batch, cfg.state_dim, generator=g).to(device),
        "forces": torch.rand(batch, cfg.force_dim, generator=g).to(device),
        "images": torch.rand(batch, c, 3, h, w, generator=g).to(device),
        "actions": torch.randn(batch, cfg.chunk, cfg.action_dim, generator=g).to(device),
        "is_pad": torch.zeros(batch, cfg.chunk, dtype=torch.bool, device=device),
    }


def _sync(device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _alternate(fns: dict[str, Callable[[], object]], repeats: int, device) -> dict[str, float]:
    """Median seconds of each function, called in turn `repeats` times after one warm-up each."""
    for fn in fns.values():
        fn()
    ts: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            _sync(device)
            t0 = time.perf_counter()
            fn()
            _sync(device)
            ts[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in ts.items()}


# --- ours ---

def inference_fns(cfg, device, compile: bool = False) -> dict[str, Callable[[], object]]:
    """compile: also ours-compiled, the eager model's predict under torch.compile (timing only: not a path that
    `policy serve` runs, and not checked against the 1e-4 rad bound)."""
    policy = ACTPolicy(cfg).to(device).eval()
    frozen = FastACT(policy)
    x = _inputs(cfg, 1, device)
    out = {"ours-eager": lambda: policy.predict(x["state"], x["images"], x["forces"]),
           "ours-optimised": lambda: frozen.predict(x["state"], x["images"], x["forces"])}
    if compile:
        compiled = torch.compile(policy.predict)
        out["ours-compiled"] = lambda: compiled(x["state"], x["images"], x["forces"])
    return out


def _train_step_fn(policy, opt, x, amp: MixedPrecision) -> Callable[[], object]:
    def step():  # as policy.act.train takes it, without the gradient clipping (LeRobot's step has none)
        with amp.autocast():
            loss = policy.loss(x, "mse", 10.0)["loss"]
        opt.zero_grad(set_to_none=True)
        amp.step(loss, opt, policy.parameters(), None)
    return step


def train_fns(cfg, device, batch: int = 8, compile: bool = False) -> dict[str, Callable[[], object]]:
    """ours-eager: the step before issue 20; ours-optimised: `policy train`'s default (float32); ours-bf16:
    `policy train --amp bf16` (bfloat16 autocast; fast where the CPU has AVX512-BF16 / AMX, or on a GPU);
    ours-fp16 (CUDA only): `--amp fp16`, float16 with the gradient scaler; ours-compiled (`compile`): ours-bf16
    with the loss's forward pass under torch.compile (not a `policy train` option: timing only)."""
    x = _inputs(cfg, batch, device)
    configs = [("ours-eager", TrainConfig(lr=1e-5, channels_last=False, fused_optimizer=False)),
               ("ours-optimised", TrainConfig(lr=1e-5)), ("ours-bf16", TrainConfig(lr=1e-5, amp="bf16"))]
    if device.type == "cuda":
        configs.append(("ours-fp16", TrainConfig(lr=1e-5, amp="fp16")))
    if compile:
        configs.append(("ours-compiled", TrainConfig(lr=1e-5, amp="bf16")))
    out = {}
    for impl, tc in configs:
        policy = prepare_for_training(ACTPolicy(cfg).to(device), tc).train()
        if impl == "ours-compiled":
            policy.loss = torch.compile(policy.loss)
        out[impl] = _train_step_fn(policy, make_optimizer(policy, tc), x, MixedPrecision(tc.amp, device))
    return out


# --- LeRobot (optional) ---

def lerobot_available() -> bool:
    try:
        import lerobot  # noqa: F401
    except ImportError:
        return False
    return True


def lerobot_policy(cfg, device):
    """LeRobot's ACTPolicy configured as `cfg` (ResNet18 random init, the forces as a 5-D environment state), as
    LeRobot 0.4.4 (lerobot.policies.act) builds it: the same 83.9 M parameters as ours for the paper model. Its
    normalisation lives in LeRobot's processor pipeline, outside the model, and is not timed (ours is inside the
    model and timed: a few elementwise passes over the image)."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy as LeRobotACT

    h, w = cfg.image_size
    inputs = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(cfg.state_dim,))}
    if cfg.haptic:
        inputs["observation.environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(cfg.force_dim,))
    for c in cfg.cameras:
        inputs[f"observation.images.{c}"] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, h, w))
    lcfg = ACTConfig(input_features=inputs,
                     output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(cfg.action_dim,))},
                     chunk_size=cfg.chunk, n_action_steps=cfg.chunk, dim_model=cfg.hidden, n_heads=cfg.heads,
                     dim_feedforward=cfg.ff, n_encoder_layers=cfg.enc_layers, n_decoder_layers=cfg.dec_layers,
                     n_vae_encoder_layers=cfg.enc_layers, latent_dim=cfg.latent, dropout=cfg.dropout,
                     kl_weight=10.0, pretrained_backbone_weights=None, device=str(device), push_to_hub=False)
    return LeRobotACT(lcfg).to(device)


def _lerobot_batch(cfg, x: dict) -> dict:
    b = {"observation.state": x["state"], "action": x["actions"], "action_is_pad": x["is_pad"]}
    if cfg.haptic:
        b["observation.environment_state"] = x["forces"]
    for i, c in enumerate(cfg.cameras):
        b[f"observation.images.{c}"] = x["images"][:, i]
    return b


def lerobot_inference_fn(cfg, device) -> Callable[[], object]:
    policy = lerobot_policy(cfg, device).eval()
    b = _lerobot_batch(cfg, _inputs(cfg, 1, device))
    b = {k: v for k, v in b.items() if not k.startswith("action")}

    def infer():
        with torch.no_grad():
            return policy.predict_action_chunk(b)
    return infer


def lerobot_train_fn(cfg, device, batch: int = 8, amp: bool = False) -> Callable[[], object]:
    """amp: LeRobot's `--policy.use_amp=true`, which its training script runs as `torch.autocast(device.type)`
    around the forward pass (bfloat16 on a CPU, float16 with a GradScaler on CUDA)."""
    policy = lerobot_policy(cfg, device).train()
    # LeRobot's own optimiser: its ACT preset (AdamW, lr 1e-5, weight decay 1e-4) over its parameter groups
    # (the backbone's learning rate apart), as ours; neither step clips the gradients.
    opt = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    b = _lerobot_batch(cfg, _inputs(cfg, batch, device))

    scaler = torch.amp.GradScaler(device.type) if amp and device.type == "cuda" else None

    def step():
        with torch.autocast(device.type) if amp else contextlib.nullcontext():
            loss, _ = policy.forward(b)
        opt.zero_grad(set_to_none=True)
        if scaler is None:
            loss.backward()
            opt.step()
        else:
            scaler.scale(loss).backward()
            scaler.step(opt)
            scaler.update()
    return step


# --- reports ---

def _name(cfg) -> str:
    return "Haptic-ACT" if cfg.haptic else "ACT"


def _row(impl: str, cfg, infer_s: float | None, train_s: float | None, params: int | None = None) -> dict:
    r = {"impl": impl, "model": _name(cfg), "cameras": len(cfg.cameras), "image_size": list(cfg.image_size),
         "infer_ms": None if infer_s is None else round(1e3 * infer_s, 1),
         "train_step_s": None if train_s is None else round(train_s, 3)}
    return r if params is None else r | {"params": params}


def paper_model(haptic: bool) -> ModelConfig:
    """The issue-20 configuration: the paper's model (ModelConfig's defaults, as `paper()`), one camera at 240x320,
    random weights. Built without PolicyConfig, whose task check imports mujoco, which LeRobot's venv lacks."""
    return ModelConfig(haptic=haptic, image_size=(240, 320), pretrained=False)


def compare(a, device, emit: Callable[[list[dict]], None] = lambda rows: None) -> list[dict]:
    """The issue-20 table; `emit` gets each model's rows as soon as they are measured (a run stopped by a time
    limit keeps what it measured)."""
    have_lerobot = lerobot_available()
    if not have_lerobot and not a.json:
        print("lerobot is not importable here: ours alone (see this script's docstring to install it beside)")
    if not a.json:
        print_compare_header()
    rows = []
    for haptic in (True, False):
        cfg = paper_model(haptic)
        fns = inference_fns(cfg, device, a.compile)
        if have_lerobot:
            fns["lerobot"] = lerobot_inference_fn(cfg, device)
        infer = _alternate(fns, a.repeats, device)
        train: dict[str, float] = {}
        if not a.no_train:
            tf = train_fns(cfg, device, compile=a.compile)
            if have_lerobot:
                tf["lerobot"] = lerobot_train_fn(cfg, device)
                tf["lerobot-amp"] = lerobot_train_fn(cfg, device, amp=True)
            train = _alternate(tf, max(2, a.repeats // 3), device)
            del tf
        params = {"ours": count_parameters(ACTPolicy(cfg))}
        if have_lerobot:
            params["lerobot"] = count_parameters(lerobot_policy(cfg, device))
        impls = list(infer) + [k for k in train if k not in infer]
        model_rows = [_row(k, cfg, infer.get(k), train.get(k), params[k.split("-")[0]]) for k in impls]
        emit(model_rows)
        rows += model_rows
    return rows


def print_compare_header() -> None:
    print("| model | impl | params | inference batch 1 [ms] | x ours-eager | x lerobot | train step batch 8 [s] | "
          "x ours-eager | x lerobot |")
    print("|---|---|---|---|---|---|---|---|---|", flush=True)


def print_compare(rows: list[dict]) -> None:
    """Table rows; the ratios are to the same model's ours-eager and lerobot rows among `rows`."""
    for r in rows:
        base = {x["impl"]: x for x in rows if x["model"] == r["model"]}

        def ratio(key, ref, r=r, base=base):
            if ref not in base or r[key] is None or base[ref][key] in (None, 0):
                return "-"
            return f"{r[key] / base[ref][key]:.2f}"
        t = "-" if r["train_step_s"] is None else f"{r['train_step_s']:.2f}"
        i = "-" if r["infer_ms"] is None else f"{r['infer_ms']:.1f}"
        print(f"| {r['model']} | {r['impl']} | {r['params'] / 1e6:.2f} M | {i} | {ratio('infer_ms', 'ours-eager')} | "
              f"{ratio('infer_ms', 'lerobot')} | {t} | {ratio('train_step_s', 'ours-eager')} | "
              f"{ratio('train_step_s', 'lerobot')} |", flush=True)


def default_tables(a, device) -> list[dict]:
    two = ("front", "wrist")
    rows = []
    if not a.json:
        print("| model | config | cameras | image | params [M] | eager [ms] | optimised [ms] | ratio |")
        print("|---|---|---|---|---|---|---|---|")
    for haptic in (False, True):
        for name, preset in (("paper", paper), ("cpu-small", cpu_small)):
            for size in ((240, 320), (480, 640)):
                cfg = dataclasses.replace(preset(haptic).model, cameras=two, image_size=size, pretrained=False)
                t = _alternate(inference_fns(cfg, device), a.repeats, device)
                rows += [_row(k, cfg, v, None) for k, v in t.items()]
                if not a.json:
                    print(f"| {_name(cfg)} | {name} | 2 | {size[0]}x{size[1]} | "
                          f"{count_parameters(ACTPolicy(cfg)) / 1e6:.1f} | {1e3 * t['ours-eager']:.1f} | "
                          f"{1e3 * t['ours-optimised']:.1f} | {t['ours-optimised'] / t['ours-eager']:.2f} |")
    if a.no_train:
        return rows
    if not a.json:
        print()
        print("| model | config | cameras | image | eager step [s] | optimised step [s] | ratio | bf16 step [s] | ratio |")
        print("|---|---|---|---|---|---|---|---|---|")
    for name, preset, size, cams in (("paper", paper, (240, 320), two), ("cpu-small", cpu_small, (96, 128), ("front",)),
                                     ("paper", paper, (480, 640), ("front",))):
        cfg = dataclasses.replace(preset(True).model, cameras=cams, image_size=size, pretrained=False)
        t = _alternate(train_fns(cfg, device), max(2, a.repeats // 3), device)
        rows += [_row(k, cfg, None, v) for k, v in t.items()]
        if not a.json:
            print(f"| Haptic-ACT | {name} | {len(cams)} | {size[0]}x{size[1]} | {t['ours-eager']:.3f} | "
                  f"{t['ours-optimised']:.3f} | {t['ours-optimised'] / t['ours-eager']:.2f} | {t['ours-bf16']:.3f} | "
                  f"{t['ours-bf16'] / t['ours-eager']:.2f} |")
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--no-train", action="store_true", help="inference only")
    p.add_argument("--compare-lerobot", action="store_true",
                   help="the issue-20 configuration, ours vs LeRobot's ACT (ours alone without lerobot)")
    p.add_argument("--json", action="store_true", help="one JSON line per configuration and path")
    p.add_argument("--json-out", type=Path, default=None, metavar="FILE",
                   help="also write the JSON lines to FILE (with the table printed)")
    p.add_argument("--compile", action="store_true",
                   help="with --compare-lerobot: also ours-compiled rows (torch.compile; minutes of compilation)")
    a = p.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    device = torch.device(a.device)
    if not a.json:
        print(f"device {device}, torch {torch.__version__}, {torch.get_num_threads()} threads, median of "
              f"{a.repeats} (training: {max(2, a.repeats // 3)}), paths alternated")
    if a.json_out is not None:
        a.json_out.write_text("")

    def emit(rows: list[dict]) -> None:  # as they are measured: a run cut short keeps its finished rows
        lines = [json.dumps(r | {"device": str(device), "threads": torch.get_num_threads(),
                                 "torch": torch.__version__}) for r in rows]
        if a.json_out is not None:
            with a.json_out.open("a") as f:
                f.write("".join(f"{line}\n" for line in lines))
        if a.json:
            print("\n".join(lines), flush=True)
        elif a.compare_lerobot:
            print_compare(rows)

    if a.compare_lerobot:
        compare(a, device, emit)
    else:
        emit(default_tables(a, device))


if __name__ == "__main__":
    main()
