"""Mixed-precision training (`TrainConfig.amp`): the forward pass and the loss under torch.autocast, the weights,
the gradients and AdamW's state in float32.

- "bf16": bfloat16 autocast on the CPU or a GPU. bfloat16 has float32's exponent range, so no loss scaling. On a
  CPU with AVX512-BF16 or AMX oneDNN runs the convolutions and matrix products in bfloat16: on a 2-core AMD EPYC
  Zen 4 a cpu-small training step took 0.6x the float32 step, a paper-model step 0.47x
  (benchmarks/policy_benchmark.py); without those instructions it is emulated and much slower (see "auto").
- "fp16": float16 autocast on CUDA only, with a gradient scaler (float16 gradients underflow without one); the
  scaler's state is saved in the checkpoint, so a resumed training goes on with it.
- "off": float32 throughout (the default; inference is always float32, `policy.act.fast`).
- "auto": "bf16" where it runs in hardware (`native_bf16`: a CUDA GPU with bfloat16, a CPU with AVX512-BF16 or
  AMX), "off" elsewhere; resolved when a training starts, and its checkpoints record the mode it resolved to.
  Emulated bfloat16 is a trap: on an AVX2-only AMD EPYC (Zen 3) a cpu-small training step took 11.3 s in bf16
  against 0.77 s in float32 (14.7x; one thread, `benchmarks/policy_benchmark.py`'s step), so "bf16" asked for
  there logs a warning.

Gradient clipping sees the unscaled gradients (the scaler unscales before it)."""

from __future__ import annotations

import contextlib
import logging
from typing import Literal

import torch

log = logging.getLogger(__name__)

AMP_MODES = ("off", "bf16", "fp16", "auto")
AmpMode = Literal["off", "bf16", "fp16", "auto"]


def native_bf16(device: torch.device) -> bool | None:
    """Whether bfloat16 matrix products and convolutions run in hardware on `device` (None: torch cannot say)."""
    try:
        if device.type == "cuda":
            return bool(torch.cuda.is_bf16_supported(including_emulation=False))
        if device.type == "cpu":  # oneDNN's bfloat16 kernels need AVX512-BF16 or AMX; else they emulate
            return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    except (AttributeError, RuntimeError, TypeError):  # private helpers that another torch may lack
        return None
    return None


def resolve_amp(mode: str, device: torch.device) -> str:
    """"auto" -> "bf16" where `native_bf16(device)`, else "off"; any other mode as it is."""
    if mode != "auto":
        return mode
    return "bf16" if native_bf16(device) else "off"


class MixedPrecision:
    def __init__(self, mode: AmpMode, device: torch.device):
        if mode not in AMP_MODES:
            raise ValueError(f"amp must be one of {AMP_MODES}, got {mode!r}")
        if mode == "fp16" and device.type != "cuda":
            raise ValueError("amp 'fp16' needs a CUDA device (float16 with a gradient scaler); on the CPU use 'bf16'")
        if mode == "auto":
            raise ValueError("amp 'auto' is resolved before the training starts (resolve_amp)")
        if mode == "bf16" and native_bf16(device) is False:
            log.warning("amp bf16: this %s has no bfloat16 hardware (no AVX512-BF16 / AMX), so bfloat16 is "
                        "emulated: a training step may take ~15x the float32 one; --amp auto or off avoids it",
                        "CPU" if device.type == "cpu" else device)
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


__all__ = ["AMP_MODES", "AmpMode", "MixedPrecision", "native_bf16", "resolve_amp"]
