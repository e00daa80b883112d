"""`policy train`: ACT / Haptic-ACT on recorded episodes, with a validation split, checkpoints and resume.

Checkpoints (`last.pt` every `checkpoint_every` epochs and at the end, `best.pt`: the lowest validation loss so far)
hold the configuration, the weights with the normalisation statistics, the optimiser, the epoch, the loss history
and the episodes used, so `--resume` continues exactly and `policy eval` needs nothing else. Started by `torchrun`
it trains data-parallel, one process per GPU or CPU processes on gloo (policy/act/distributed.py).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import BatchSampler, DataLoader, RandomSampler

from policy.act import distributed
from policy.act.config import PolicyConfig, TrainConfig
from policy.act.data import ChunkDataset, normalization_stats
from policy.act.model import ACTPolicy, count_parameters, masked_error
from policy.act.precision import MixedPrecision, resolve_amp
from policy.dataset import DatasetConfig, EpisodeData, load_episodes
from teleserver.provenance import provenance

log = logging.getLogger(__name__)
CHECKPOINT_FORMAT = "haptic-act-checkpoint/1"


def pick_device(name: str = "auto") -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def load_training_episodes(sources, cfg: PolicyConfig) -> list[EpisodeData]:
    m = cfg.model
    return load_episodes(sources, DatasetConfig(rate_hz=cfg.rate_hz, cameras=m.cameras, image_size=m.image_size,
                                                labels=("success",), corrections=cfg.train.corrections))


def check_task(episodes: list[EpisodeData], task: str) -> None:
    """Refuse demonstrations of another task variant than the one trained for (`--task`): a fragile-block policy
    trained on pick_place grasps would be evaluated on a task it never saw. Episodes that name no variant pass."""
    other = [e for e in episodes if e.variant is not None and e.variant != task]
    if other:
        kinds = sorted({e.variant for e in other})
        names = ", ".join(e.path.name for e in other[:3]) + (" ..." if len(other) > 3 else "")
        raise ValueError(f"{len(other)} of {len(episodes)} episodes are of task {'/'.join(kinds)}, not --task {task} "
                         f"({names}); train with --task {kinds[0]} or on demonstrations of {task}")


def check_demonstrators(episodes: list[EpisodeData]) -> None:
    """Refuse scripted demonstrations of differently behaving demonstrators: one that opens a finger pressing too
    hard (ScriptedConfig.backoff_ratio, which noise injection sets) where the other holds, or one that pre-closes the
    hand further in the fragile reach (fragile_preshape): a model trained on both learns from labels that contradict
    each other. Episodes that record no scripted demonstrator pass."""
    from policy.scripted import LEGACY_PRESHAPE

    kinds: dict[tuple, list[EpisodeData]] = {}
    for e in episodes:
        if "scripted" in e.metadata:
            c = json.loads(e.metadata["scripted"].get("json", "{}"))
            # older recordings lack the pre-shape: theirs was 0.5
            kinds.setdefault((c.get("backoff_ratio"), c.get("fragile_preshape", LEGACY_PRESHAPE)), []).append(e)
    if len(kinds) > 1:
        seen = "; ".join(f"backoff_ratio {k[0]}, fragile_preshape {k[1]}: {len(v)} ({v[0].path.name} ...)"
                         for k, v in kinds.items())
        raise ValueError(f"the scripted demonstrations come from demonstrators that behave differently ({seen}); "
                         "train on one kind (noise-injected demonstrations apart from noise-free ones, one pre-shape)")


def split(episodes: list[EpisodeData], val_fraction: float, seed: int) -> tuple[list[EpisodeData], list[EpisodeData]]:
    n = len(episodes)
    n_val = 0 if n < 2 or val_fraction == 0 else max(1, int(round(n * val_fraction)))
    order = np.random.default_rng(seed).permutation(n)
    val = [episodes[i] for i in sorted(order[:n_val])]
    train = [episodes[i] for i in sorted(order[n_val:])]
    return train, val


def save_checkpoint(path: Path, policy: ACTPolicy, cfg: PolicyConfig, **extra) -> None:
    _save_state(path, policy.state_dict(), cfg, **extra)


def _save_state(path: Path, state_dict: dict, cfg: PolicyConfig, **extra) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save({"format": CHECKPOINT_FORMAT, "config": cfg.to_dict(), "state_dict": state_dict, **extra}, tmp)
    tmp.replace(path)  # a crash mid-write never leaves a truncated checkpoint


def read_checkpoint(path: str | Path) -> dict:
    """A checkpoint file's entries (on the CPU); ValueError if it is not one of ours."""
    ckpt = torch.load(Path(path), map_location="cpu", weights_only=False)
    if ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a {CHECKPOINT_FORMAT} file (format {ckpt.get('format')!r})")
    return ckpt


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> tuple[ACTPolicy, PolicyConfig, dict]:
    """The policy (eval mode, on `device`), its configuration and the checkpoint's other entries."""
    ckpt = read_checkpoint(path)
    cfg = PolicyConfig.from_dict(ckpt["config"])
    model_cfg = dataclasses.replace(cfg.model, pretrained=False)  # the weights come from the checkpoint
    policy = ACTPolicy(model_cfg)
    policy.load_state_dict(ckpt["state_dict"])
    policy.to(pick_device(device) if isinstance(device, str) else device).eval()
    return policy, cfg, ckpt


@dataclass
class TrainResult:
    out_dir: Path
    epochs: int
    history: list[dict]
    best_val: float
    seconds: float
    steps: int


def prepare_for_training(policy: ACTPolicy, tc: TrainConfig) -> ACTPolicy:
    """The training layout: channels-last ResNets when `tc.channels_last` (the weights' values, and so the
    checkpoints, are unchanged: either layout loads either checkpoint)."""
    if tc.channels_last:
        policy.model.backbones.to(memory_format=torch.channels_last)
    return policy


def make_optimizer(policy: ACTPolicy, tc: TrainConfig) -> torch.optim.AdamW:
    """AdamW with the backbone's own learning rate; the fused kernel when `tc.fused_optimizer` and torch has one
    for the parameters' device (CPU and CUDA float32 since torch 2.4)."""
    backbone = [p for n, p in policy.named_parameters() if n.startswith("model.backbones")]
    rest = [p for n, p in policy.named_parameters() if not n.startswith("model.backbones")]
    groups = [{"params": rest, "lr": tc.lr}, {"params": backbone, "lr": tc.lr_backbone}]
    if tc.fused_optimizer:
        try:
            return torch.optim.AdamW(groups, weight_decay=tc.weight_decay, fused=True)
        except (RuntimeError, TypeError) as e:  # no fused kernel for this device / dtype
            log.info("fused AdamW unavailable (%s); using the default implementation", e)
    return torch.optim.AdamW(groups, weight_decay=tc.weight_decay)


def check_same_training(ckpt: dict, tc: TrainConfig, where: Path, whose: str = "requested") -> None:
    """Refuse a checkpoint whose force dropout or batch size is not `tc`'s: continued (or reused) under other
    settings, it would not be the training its config names."""
    trained = ckpt["config"]["train"]
    for key, label in (("force_dropout", "force_dropout"), ("batch_size", "batch size")):
        got, want = trained.get(key, 0.0 if key == "force_dropout" else None), getattr(tc, key)
        if got != want:
            raise ValueError(f"{where}: trained with {label} {got}, not the {whose} {want}")


def init_from(policy: ACTPolicy, path: str | Path, cfg: PolicyConfig) -> dict[str, np.ndarray]:
    """Load `path`'s weights and normalisation statistics into `policy` (fine-tuning); returns the statistics.
    The checkpoint's model configuration must be `cfg`'s (ImageNet weights or not aside: the weights replace them)."""
    ckpt = read_checkpoint(path)
    theirs, ours = dict(ckpt["config"]["model"]), cfg.to_dict()["model"]
    theirs.pop("pretrained", None)
    differ = sorted(k for k in set(theirs) | set(ours) if k != "pretrained" and theirs.get(k) != ours.get(k))
    if differ:
        raise ValueError(f"{path}: its model configuration differs from the requested one in {differ}")
    policy.load_state_dict(ckpt["state_dict"])
    policy.model.weights_source = f"from {path} (epoch {ckpt.get('epoch')})"  # what the log and config.json say
    log.info("fine-tuning from %s (epoch %s)", path, ckpt.get("epoch"))
    return {n: b.detach().cpu().numpy() for n, b in policy.named_buffers() if "." not in n}


def _batches(loader: DataLoader, device: torch.device):
    for b in loader:
        yield {k: v.to(device, non_blocking=True) for k, v in b.items()}


def train(sources, out_dir: str | Path, cfg: PolicyConfig, resume: bool = False, progress: bool = True,
          episodes: list[EpisodeData] | None = None, command: list[str] | None = None) -> TrainResult:
    out = Path(out_dir)
    tc = cfg.train
    device = pick_device(tc.device)
    ctx = distributed.from_env()  # started by torchrun: data-parallel (policy/act/distributed.py)
    own_group = False
    if ctx is not None:
        device, own_group = distributed.init(ctx, device)
        progress = progress and ctx.is_main
    main = ctx is None or ctx.is_main
    if tc.amp == "auto":  # the mode this hardware runs fast; config.json and the checkpoints record that mode
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(tc, amp=resolve_amp(tc.amp, device)))
        tc = cfg.train
        log.info("amp auto: %s on %s", tc.amp, device)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(tc.seed)
    episodes = episodes if episodes is not None else load_training_episodes(sources, cfg)
    if not episodes:
        raise ValueError(f"no successful episodes{' or corrected rollouts' if tc.corrections else ''} in {sources}")
    check_task(episodes, cfg.task)
    check_demonstrators(episodes)
    train_eps, val_eps = split(episodes, tc.val_fraction, tc.seed)
    stats = normalization_stats(train_eps)
    policy = prepare_for_training(ACTPolicy(cfg.model, stats).to(device), tc)
    opt = make_optimizer(policy, tc)
    amp = MixedPrecision(tc.amp, device)
    history: list[dict] = []
    start_epoch, best_val, steps = 0, math.inf, 0
    last = out / "last.pt"
    if resume and last.exists():
        ckpt = torch.load(last, map_location="cpu", weights_only=False)
        if ckpt["config"]["model"] != cfg.to_dict()["model"]:
            raise ValueError(f"{last}: the checkpoint's model configuration differs from the requested one")
        check_same_training(ckpt, tc, last)
        policy.load_state_dict(ckpt["state_dict"])
        opt.load_state_dict(ckpt["optimizer"])
        amp.load_state_dict(ckpt.get("grad_scaler"))
        start_epoch, history = ckpt["epoch"] + 1, ckpt["history"]
        best_val, steps = ckpt.get("best_val", math.inf), ckpt.get("steps", 0)
        torch.set_rng_state(ckpt["torch_rng"])
        log.info("resumed from %s at epoch %d", last, start_epoch)
    elif resume:
        log.warning("--resume: no %s yet; starting from %s", last, tc.init_from or "scratch")
    if tc.init_from and start_epoch == 0:
        stats = init_from(policy, tc.init_from, cfg)
    ds = ChunkDataset(train_eps, cfg.model.cameras, cfg.model.chunk, tc.seed, force_dropout=tc.force_dropout)
    gen = torch.Generator().manual_seed(tc.seed)
    if ctx is None:
        loader = DataLoader(ds, batch_size=tc.batch_size, shuffle=True, num_workers=tc.workers, drop_last=False,
                            generator=gen)
    else:  # the same global batches in every process (the same seeded sampler), each takes its shard
        batches = BatchSampler(RandomSampler(ds, generator=gen), tc.batch_size, drop_last=False)
        loader = DataLoader(ds, batch_sampler=distributed.ShardedBatches(batches, ctx), num_workers=tc.workers,
                            generator=gen)
        ddp = torch.nn.parallel.DistributedDataParallel(
            distributed.LossSums(policy), device_ids=[device.index] if device.type == "cuda" else None)
    val_loader = None
    if val_eps:
        val_ds = ChunkDataset(val_eps, cfg.model.cameras, cfg.model.chunk, tc.seed, fixed_steps=8)
        val_loader = DataLoader(val_ds, batch_size=max(tc.batch_size, 16), shuffle=False)
    data = ", ".join(map(str, sources)) if isinstance(sources, (list, tuple)) else str(sources)
    meta = {"data": data, "train_episodes": [e.episode_id for e in train_eps], "val_episodes": [e.episode_id for e in val_eps],
            "stats": {k: v.tolist() for k, v in stats.items()}, "weights_source": policy.model.weights_source,
            "parameters": count_parameters(policy), "device": str(device), "command": list(sys.argv if command is None else command)}
    meta["world_size"] = 1 if ctx is None else ctx.world
    meta["provenance"] = provenance()  # the code that trained it (a resumed training: the last run's)
    meta["corrected_rollouts"] = [e.episode_id for e in episodes if e.expert is not None]
    if main:
        (out / "config.json").write_text(json.dumps(cfg.to_dict() | {"meta": meta}, indent=2, default=str))
    log.info("training %s: %d train / %d val episodes%s, %.1f M parameters, backbone %s, %s",
             "Haptic-ACT" if cfg.model.haptic else "ACT", len(train_eps), len(val_eps),
             f" ({len(meta['corrected_rollouts'])} corrected rollouts)" if tc.corrections else "",
             meta["parameters"] / 1e6, policy.model.weights_source, device)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=tc.epochs, initial=start_epoch, desc="epochs", unit="ep", dynamic_ncols=True)
    t0 = time.perf_counter()
    epoch = start_epoch - 1
    best: tuple[dict, dict] | None = None  # the best weights not yet written
    for epoch in range(start_epoch, tc.epochs):
        policy.train()
        ds.set_epoch(epoch)
        # the epoch's batch order a function of (seed, epoch), not of the epochs this process ran before it: a
        # resumed training draws the batches the uninterrupted one draws (test_resume_is_exact)
        gen.manual_seed(tc.seed * 1_000_003 + epoch)
        sums = {"loss": 0.0, "recon": 0.0, "kl": 0.0}
        n = 0
        for batch in _batches(loader, device):
            with amp.autocast():
                if ctx is None:
                    terms = policy.loss(batch, tc.loss, tc.kl_weight)
                    loss, size = terms["loss"], len(batch["state"])
                    values = {k: float(v.detach()) for k, v in terms.items()}
                else:
                    loss, values, size = distributed.sharded_step(ddp, batch, tc.loss, tc.kl_weight, tc.seed,
                                                                  steps, cfg.model.latent, ctx, device)
            opt.zero_grad(set_to_none=True)
            amp.step(loss, opt, policy.parameters(), tc.grad_clip)
            steps += 1
            for k in sums:
                sums[k] += values[k] * size
            n += size
        row = {"epoch": epoch, "steps": steps, **{k: v / n for k, v in sums.items()}}
        if val_loader is not None:
            row["val_recon"] = evaluate_loss(policy, val_loader, device, tc.loss)
        history.append(row)
        val = row.get("val_recon", row["recon"])
        last_epoch = epoch == tc.epochs - 1
        extra = {"epoch": epoch, "history": history, "steps": steps, "torch_rng": torch.get_rng_state(), **meta}
        if val < best_val:  # kept in memory; written with the next checkpoint (a write per epoch costs more)
            best_val = val
            best = ({k: v.detach().to("cpu", copy=True) for k, v in policy.state_dict().items()},
                    dict(extra, history=list(history)))
        if main and ((epoch + 1) % tc.checkpoint_every == 0 or last_epoch):
            save_checkpoint(last, policy, cfg, optimizer=opt.state_dict(), best_val=best_val,
                            grad_scaler=amp.state_dict(), **extra)
            if best is not None:
                _save_state(out / "best.pt", best[0], cfg, best_val=best_val, **best[1])
                best = None
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{row['loss']:.4f}", val=f"{val:.4f}")
        elif main and ((epoch + 1) % tc.checkpoint_every == 0 or last_epoch):
            log.info("epoch %d/%d (%d steps, %.0f s): loss %.4f recon %.4f kl %.3f val %.4f", epoch + 1, tc.epochs,
                     steps, time.perf_counter() - t0, row["loss"], row["recon"], row["kl"], val)
    if bar is not None:
        bar.close()
    if main:
        (out / "history.json").write_text(json.dumps(history, indent=1))
    if ctx is not None:
        torch.distributed.barrier()  # the checkpoints are written before any process returns
        if own_group:
            torch.distributed.destroy_process_group()
    return TrainResult(out, epoch + 1, history, best_val, time.perf_counter() - t0, steps)


@torch.no_grad()
def evaluate_loss(policy: ACTPolicy, loader: DataLoader, device: torch.device, kind: str) -> float:
    """Mean reconstruction loss with the style latent at 0 (how the policy acts at inference)."""
    policy.eval()
    total, n = 0.0, 0
    for b in _batches(loader, device):
        pred = policy.model(policy.norm("state", b["state"]), b["images"],
                            policy.norm("forces", b["forces"]) if policy.cfg.haptic else None)[0]
        total += float(masked_error(pred, policy.norm("actions", b["actions"]), b["is_pad"], kind)) * len(b["state"])
        n += len(b["state"])
    policy.train()
    return total / max(n, 1)


__all__ = ["CHECKPOINT_FORMAT", "TrainResult", "check_demonstrators", "check_task", "init_from", "load_checkpoint", "load_training_episodes", "make_optimizer", "check_same_training",
           "pick_device", "prepare_for_training", "read_checkpoint", "save_checkpoint", "split", "train"]
