"""Data-parallel training under `torchrun` (DistributedDataParallel): one process per GPU, or several CPU
processes with the gloo backend.

    torchrun --nproc_per_node 2 -m policy.cli train DATA --out runs/x ...

Every process draws the same global batch (the same seeded sampler) and takes its shard, samples rank::world. The
loss is made the whole batch's: each shard's sums are divided by the global counts (valid action elements, samples:
all-reduced) and multiplied by world, since DDP averages the gradients; the CVAE's sampling noise is drawn for the
whole batch from (seed, step) and sliced the same way. So N processes follow the trajectory of one process on the
same global batch (up to float rounding), apart from dropout, whose masks are each process's own. Rank 0 writes
the checkpoints (the same format: the module's weights, not DDP's), every rank can resume from them.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn


@dataclass(frozen=True)
class DistContext:
    rank: int
    world: int
    local_rank: int

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def from_env() -> DistContext | None:
    """The torchrun context (RANK, WORLD_SIZE, LOCAL_RANK), None when not started by torchrun."""
    if "WORLD_SIZE" not in os.environ or "RANK" not in os.environ:
        return None
    return DistContext(int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"]), int(os.environ.get("LOCAL_RANK", "0")))


def init(ctx: DistContext, device: torch.device) -> tuple[torch.device, bool]:
    """Join the process group (nccl on CUDA, gloo on the CPU) unless the caller has; returns this process's device
    and whether the group was created here (then `dist.destroy_process_group()` is the caller's to call)."""
    if device.type == "cuda":
        device = torch.device("cuda", ctx.local_rank)
        torch.cuda.set_device(device)
    if dist.is_initialized():
        return device, False
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return device, True


class ShardedBatches:
    """A batch sampler's batches, each cut to this process's samples rank::world (the last one may be short)."""

    def __init__(self, batches, ctx: DistContext) -> None:
        self.batches, self.ctx = batches, ctx

    def __iter__(self):
        for b in self.batches:
            yield b[self.ctx.rank :: self.ctx.world]

    def __len__(self) -> int:
        return len(self.batches)


class LossSums(nn.Module):
    """What DDP wraps: the policy's loss sums over a shard (DDP hooks its gradients through this forward)."""

    def __init__(self, policy: nn.Module) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, batch: dict[str, torch.Tensor], kind: str, noise: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.policy.loss_sums(batch, kind, noise)


def step_noise(seed: int, step: int, n: int, latent: int) -> torch.Tensor:
    """(n, latent) N(0, I) for the global batch of training step `step`: the same in every process."""
    g = torch.Generator().manual_seed(seed * 1_000_003 + step)
    return torch.randn(n, latent, generator=g)


def all_sum(values: list[torch.Tensor], device: torch.device) -> torch.Tensor:
    t = torch.stack([v.detach().to(device, torch.float64) for v in values])
    dist.all_reduce(t)
    return t


def sharded_step(ddp: nn.Module, batch: dict[str, torch.Tensor], kind: str, kl_weight: float, seed: int,
                 step: int, latent: int, ctx: DistContext, device: torch.device
                 ) -> tuple[torch.Tensor, dict[str, float], int]:
    """This shard's loss to back-propagate, the global batch's loss terms, and the global batch's size."""
    n_local = torch.tensor(float(len(batch["state"])))
    n_global = int(all_sum([n_local], device)[0])
    noise = step_noise(seed, step, n_global, latent)[ctx.rank :: ctx.world]
    sums = ddp(batch, kind, noise)
    valid_g, samples_g = all_sum([sums["valid"], sums["samples"]], device).tolist()
    recon = sums["recon_sum"] / max(valid_g, 1.0)
    kl = sums["kl_sum"] / samples_g
    global_recon, global_kl = all_sum([recon, kl], device).tolist()
    terms = {"loss": global_recon + kl_weight * global_kl, "recon": global_recon, "kl": global_kl}
    return ctx.world * (recon + kl_weight * kl), terms, n_global


__all__ = ["DistContext", "LossSums", "ShardedBatches", "from_env", "init", "sharded_step", "step_noise"]
