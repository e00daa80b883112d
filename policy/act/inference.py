"""Running a trained policy step by step: observation in, one 13-joint set-point out.

Two ways to turn chunks into set-points, as ACT:
- chunk execution: query every `query_every` steps and play the chunk's next actions open loop;
- temporal ensembling (`ensemble_m` set): query every step, and average every chunk's prediction for the current
  step with weights exp(-m * i), i = 0 for the oldest prediction (ACT's m = 0.01).
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from policy.act.train import load_checkpoint
from teleserver.sim.scene import BlockSpec


FORCE_INPUTS = ("measured", "zero")


@dataclass(frozen=True)
class InferenceConfig:
    ensemble_m: float | None = None  # temporal ensembling weight; None: chunk execution
    query_every: int | None = None  # chunk execution: steps between queries (None: the whole chunk)
    device: str = "auto"
    threads: int | None = None  # torch CPU threads (None: torch's default)
    optimised: bool = True  # the frozen inference path (policy.act.fast); False: the eager model
    # The live path's timing, in control steps (latency-aware lockstep evaluation): the observation a chunk answers
    # is `obs_delay_steps` old when the chunk is used (camera frame age + transport + the forward pass), and a new
    # chunk comes at most every `query_period_steps` (the worker answers the 30 Hz robot state: 50/30 steps at
    # 50 FPS). Each chunk is aligned to its observation's step, as the server aligns it to obs_t_ns, so its first
    # actions are never used. 0 and 1: query every step with the newest observation (the lockstep default).
    # `camera_delay_steps`: the camera frames a chunk sees are this much older again than its state and forces
    # (live: the worker pairs a state with that cycle's frames, rendered and JPEG-coded before it; docs/policy.md).
    obs_delay_steps: int = 0
    query_period_steps: float = 1.0
    camera_delay_steps: int = 0
    # What the policy is told the fingertip forces are: "measured" (the sensors), or "zero" (0 N throughout, as
    # before any contact: an ablation that shows what Haptic-ACT's force input does in closed loop; ACT ignores it)
    force_input: str = "measured"

    def __post_init__(self) -> None:
        if self.force_input not in FORCE_INPUTS:
            raise ValueError(f"force_input must be one of {FORCE_INPUTS}, got {self.force_input!r}")
        if self.ensemble_m is not None and self.ensemble_m < 0:
            raise ValueError("ensemble_m must be >= 0")
        if self.query_every is not None and self.query_every < 1:
            raise ValueError("query_every must be >= 1")
        if self.obs_delay_steps < 0 or self.camera_delay_steps < 0 or not self.query_period_steps >= 1:
            raise ValueError("obs_delay_steps and camera_delay_steps must be >= 0 and query_period_steps >= 1")

    @property
    def live_timing(self) -> bool:
        return self.obs_delay_steps > 0 or self.camera_delay_steps > 0 or self.query_period_steps != 1.0


class PolicyRunner:
    def __init__(self, checkpoint: str | Path, config: InferenceConfig = InferenceConfig()) -> None:
        if config.threads:
            torch.set_num_threads(config.threads)
        self.policy, self.cfg, ckpt = load_checkpoint(checkpoint, config.device)
        self.device = next(self.policy.parameters()).device
        self._predict = self.policy.predict
        if config.optimised:
            from policy.act.fast import FastACT

            self._predict = FastACT(self.policy).predict
        self.config = config
        self.checkpoint = Path(checkpoint)
        self.epoch = ckpt.get("epoch")
        self.training_command: list[str] = list(ckpt.get("command") or [])
        self.training_provenance: dict[str, str] = dict(ckpt.get("provenance") or {})  # absent: trained before it
        m = self.cfg.model
        self.chunk = m.chunk
        self.query_every = min(config.query_every or m.chunk, m.chunk)
        self.name = "haptic-act" if m.haptic else "act"
        self.query_s: deque[float] = deque(maxlen=10_000)  # seconds per forward pass, the newest
        self.reset()

    def use_live_timing(self, obs_delay_s: float, query_hz: float | None, camera_age_s: float = 0.0) -> None:
        """Run as the live path does (InferenceConfig.obs_delay_steps / query_period_steps / camera_delay_steps),
        from seconds and a rate, converted with the policy's own control rate; then a fresh episode."""
        rate = self.cfg.rate_hz
        self.config = replace(self.config, obs_delay_steps=round(obs_delay_s * rate),
                              query_period_steps=max(1.0, rate / query_hz) if query_hz else 1.0,
                              camera_delay_steps=round(camera_age_s * rate))
        self.reset()

    @property
    def cameras(self) -> tuple[str, ...]:
        return self.cfg.model.cameras

    def reset(self) -> None:
        self._step = 0
        self._plan: np.ndarray | None = None  # chunk execution: the current chunk and where we are in it
        self._plan_i = 0
        self._chunks: deque[tuple[int, np.ndarray]] = deque()  # ensembling: (step queried, chunk)
        # live timing: the last observations, back to the oldest a query can use (its camera frames)
        self._obs: deque[tuple] = deque(maxlen=self.config.obs_delay_steps + self.config.camera_delay_steps + 1)
        self._next_query = 0.0  # live timing: the step from which the next query may be made

    def _images(self, images: dict[str, np.ndarray]) -> torch.Tensor:
        h, w = self.cfg.model.image_size
        out = []
        for c in self.cameras:
            if c not in images:
                raise ValueError(f"the policy needs camera {c!r}; got {sorted(images)}")
            img = images[c]
            if img.shape[:2] != (h, w):
                from PIL import Image

                img = np.asarray(Image.fromarray(img).resize((w, h), Image.BILINEAR))
            out.append(torch.from_numpy(np.array(img, dtype=np.uint8)).permute(2, 0, 1))  # a writable copy
        return torch.stack(out)[None].to(self.device).float().div_(255.0)

    def query(self, q: np.ndarray, forces_n: np.ndarray, images: dict[str, np.ndarray]) -> np.ndarray:
        """One forward pass: the (chunk, 13) set-points [rad] for this step and the next chunk - 1."""
        t0 = time.perf_counter()
        state = torch.as_tensor(np.asarray(q, dtype=np.float32))[None].to(self.device)
        forces_n = np.zeros(np.shape(forces_n)) if self.config.force_input == "zero" else forces_n
        forces = torch.as_tensor(np.asarray(forces_n, dtype=np.float32))[None].to(self.device)
        chunk = self._predict(state, self._images(images), forces)[0].cpu().numpy().astype(np.float64)
        self.query_s.append(time.perf_counter() - t0)
        return chunk

    def act(self, q: np.ndarray, forces_n: np.ndarray, images: dict[str, np.ndarray]) -> np.ndarray:
        k = self._step
        self._step += 1
        if self.config.live_timing:
            return self._act_live(k, q, forces_n, images)
        if self.config.ensemble_m is not None:
            self._chunks.append((k, self.query(q, forces_n, images)))
            while self._chunks and self._chunks[0][0] <= k - self.chunk:
                self._chunks.popleft()
            preds = np.stack([c[k - s] for s, c in self._chunks])  # oldest first
            w = np.exp(-self.config.ensemble_m * np.arange(len(preds)))
            return (w[:, None] * preds).sum(0) / w.sum()
        if self._plan is None or self._plan_i >= self.query_every:
            self._plan, self._plan_i = self.query(q, forces_n, images), 0
        a = self._plan[self._plan_i]
        self._plan_i += 1
        return a

    def _act_live(self, k: int, q: np.ndarray, forces_n: np.ndarray, images: dict[str, np.ndarray]) -> np.ndarray:
        """Step k as the live path runs it: at most one query per `query_period_steps`, answering the state and
        forces of step k - obs_delay_steps and the camera frames of camera_delay_steps before that, its chunk
        aligned to the state's step; then the chunks that cover step k, ensembled (oldest weight 1, as the
        server's policy source) or the newest alone (chunk queue). Before the first chunk covers a step the robot
        holds where it is (the live server holds until one arrives)."""
        d, dc = self.config.obs_delay_steps, self.config.camera_delay_steps
        self._obs.append((q, forces_n, images))
        if k >= d + dc and k >= self._next_query:
            q_d, forces_d, _ = self._obs[-1 - d]
            self._chunks.append((k - d, self.query(q_d, forces_d, self._obs[0][2])))
            while self._next_query <= k:
                self._next_query += self.config.query_period_steps
        while self._chunks and self._chunks[0][0] <= k - self.chunk:
            self._chunks.popleft()
        if not self._chunks:
            return np.asarray(q, dtype=np.float64)
        if self.config.ensemble_m is None:
            s, c = self._chunks[-1]
            return c[k - s]
        preds = np.stack([c[k - s] for s, c in self._chunks])  # oldest first
        w = np.exp(-self.config.ensemble_m * np.arange(len(preds)))
        return (w[:, None] * preds).sum(0) / w.sum()


class PolicyController:
    """A trained policy as a rollout controller (policy.rollout)."""

    needs_images = True

    def __init__(self, runner: PolicyRunner) -> None:
        self.runner = runner
        self.name = runner.name

    def reset(self, block: BlockSpec, task=None) -> None:  # the policy sees neither the block's pose nor its limit
        self.runner.reset()

    def act(self, obs) -> np.ndarray:
        return self.runner.act(obs.q, obs.forces_n, obs.images)


__all__ = ["InferenceConfig", "PolicyController", "PolicyRunner"]
