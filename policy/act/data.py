"""Training samples for ACT from recorded episodes: observation at step t, the next `chunk` set-points.

An epoch draws one random step from every episode (as ACT's EpisodicDataset); the draw is seeded by (seed, epoch,
index), so a run is repeatable and a resumed run continues the same sequence. Chunks that run past the episode's
end are padded with its last set-point and marked in `is_pad`, so the loss ignores them. An episode with an expert
mask (a corrected rollout, policy.dataset) gives chunks that start at its expert steps only, and the non-expert
steps inside a chunk (the policy driving again after the operator let go, a handover blend, ticks the operator
held still) are masked the same way.

`force_dropout` p (training only): each sample's fingertip forces read 0 N with probability p, drawn from (seed,
epoch, index) as the step is, so a resumed run drops the same samples.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset

from policy.dataset import EpisodeData

STD_FLOOR = 1e-2  # ACT clips the std: a constant signal (an unused finger) must not blow up


def normalization_stats(episodes: list[EpisodeData]) -> dict[str, np.ndarray]:
    """Mean / std of joint positions, fingertip forces and actions over every step of `episodes` that training
    can draw (the expert steps of a corrected rollout)."""
    if not episodes:
        raise ValueError("no episodes to compute normalisation statistics from")
    out = {}
    for key, attr in (("state", "q"), ("forces", "forces"), ("actions", "actions")):
        x = np.concatenate([getattr(e, attr)[_starts(e)] for e in episodes]).astype(np.float64)
        out[f"{key}_mean"] = x.mean(0).astype(np.float32)
        out[f"{key}_std"] = np.maximum(x.std(0), STD_FLOOR).astype(np.float32)
    return out


def _starts(e: EpisodeData) -> np.ndarray:
    """The steps a chunk may start at: the expert ones, or all."""
    return np.arange(len(e)) if e.expert is None else np.flatnonzero(e.expert)


class ChunkDataset(Dataset):
    def __init__(self, episodes: list[EpisodeData], cameras: tuple[str, ...], chunk: int, seed: int = 0,
                 fixed_steps: int | None = None, force_dropout: float = 0.0) -> None:
        """`fixed_steps`: instead of one random step per episode, `fixed_steps` evenly spaced steps of each
        (validation: the same samples every time). `force_dropout`: the probability that a sample's forces read
        0 N (not with `fixed_steps`: validation sees what the sensors said)."""
        if not 0 <= force_dropout <= 1:
            raise ValueError(f"force_dropout must be in [0, 1], got {force_dropout}")
        if force_dropout and fixed_steps:
            raise ValueError("force_dropout is for training samples, not fixed (validation) ones")
        if not episodes:
            raise ValueError("ChunkDataset needs at least one episode")
        for e in episodes:
            missing = [c for c in cameras if c not in e.images]
            if missing:
                raise ValueError(f"episode {e.episode_id} has no images of cameras {missing}")
            if not len(_starts(e)):
                raise ValueError(f"episode {e.episode_id} has no expert step to train on")
        self.episodes, self.cameras, self.chunk, self.seed = episodes, cameras, chunk, seed
        self.fixed_steps, self.force_dropout = fixed_steps, force_dropout
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.episodes) * (self.fixed_steps or 1)

    def index(self, i: int) -> tuple[EpisodeData, int]:
        if self.fixed_steps:
            e = self.episodes[i // self.fixed_steps]
            starts, j = _starts(e), i % self.fixed_steps
            return e, int(starts[int(round(j * (len(starts) - 1) / max(self.fixed_steps - 1, 1)))])
        e = self.episodes[i]
        starts = _starts(e)
        return e, int(starts[np.random.default_rng((self.seed, self.epoch, i)).integers(len(starts))])

    def dropped(self, i: int) -> bool:
        """Whether sample i of this epoch has its forces dropped (read 0 N)."""
        return bool(np.random.default_rng((self.seed, self.epoch, i, 1)).random() < self.force_dropout)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        e, t = self.index(i)
        n = len(e)
        steps = np.arange(t, t + self.chunk)
        idx = np.minimum(steps, n - 1)
        pad = steps >= n if e.expert is None else (steps >= n) | ~e.expert[idx]
        images = np.stack([e.images[c][t] for c in self.cameras])  # (C, H, W, 3) uint8
        forces = torch.as_tensor(e.forces[t], dtype=torch.float32)
        if self.force_dropout and self.dropped(i):
            forces = torch.zeros_like(forces)
        return {
            "state": torch.as_tensor(e.q[t], dtype=torch.float32),
            "forces": forces,
            "images": torch.from_numpy(images).permute(0, 3, 1, 2),  # uint8: the model scales it on the device
            "actions": torch.as_tensor(e.actions[idx], dtype=torch.float32),
            "is_pad": torch.as_tensor(pad),
        }


__all__ = ["ChunkDataset", "STD_FLOOR", "normalization_stats"]
