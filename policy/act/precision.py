"""Mixed-precision training (`TrainConfig.amp`): the forward pass and the loss under torch.autocast, the weights,
the gradients and AdamW's state in float32.

- "bf16": bfloat16 autocast on the CPU or a GPU. bfloat16 has float32's exponent range, so no loss scaling. On a
  CPU with AVX512-BF16 or AMX (this project's 2-core AMD EPYC has AVX512-BF16) oneDNN runs the convolutions and
  matrix products in bfloat16: a cpu-small training step takes 0.6x the float32 step here, a paper-model step
  0.47x (benchmarks/policy_benchmark.py); without those instructions it may be slower than float32.
- "fp16": float16 autocast on CUDA only, with a gradient scaler (float16 gradients underflow without one); the
  scaler's state is saved in the checkpoint, so a resumed training goes on with it.
- "off": float32 throughout (the default; inference is always float32, `policy.act.fast`).

Gradient clipping sees the unscaled gradients (the scaler unscales before it)."""

from __future__ import annotations

import contextlib
from typing import Literal

import torch

AMP_MODES = ("off", "bf16", "fp16")
AmpMode = Literal["off", "bf16", "fp16"]


class MixedPrecision:
    def __init__(self, mode: AmpMode, device: torch.device):
        if mode not in AMP_MODES:
            raise ValueError(f"amp must be one of {AMP_MODES}, got {mode!r}")
        if mode == "fp16" and device.type != "cuda":
            raise ValueError("amp 'fp16' needs a CUDA device (float16 with a gradient scaler); on the CPU use 'bf16'")
        self.mode, self.device = mode, device
        self.dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(mode)
        self.scaler = torch.amp.GradScaler(device.type) if mode == "fp16" else None

    def autocast(self):
        """The context of a forward pass and its loss."""
        if self.dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=self.dtype)

    def step(self, loss: torch.Tensor, opt: torch.optim.Optimizer, params, grad_clip: float | None) -> None:
        """Backward, clip the (unscaled) gradients' norm to grad_clip (None: no clipping) and step; with a scaler a
        step with inf / nan gradients is skipped."""
        if self.scaler is None:
            loss.backward()
            if grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(params, grad_clip)
            opt.step()
            return
        self.scaler.scale(loss).backward()
        self.scaler.unscale_(opt)
        if grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(params, grad_clip)
        self.scaler.step(opt)
        self.scaler.update()

    def state_dict(self) -> dict | None:
        return None if self.scaler is None else self.scaler.state_dict()

    def load_state_dict(self, state: dict | None) -> None:
        if self.scaler is not None and state:
            self.scaler.load_state_dict(state)


__all__ = ["AMP_MODES", "AmpMode", "MixedPrecision"]
