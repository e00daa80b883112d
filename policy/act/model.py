"""ACT (Zhao et al., 2023) and Haptic-ACT: a CVAE whose decoder is a transformer over camera features, the robot's
joint positions, (Haptic-ACT) the fingertip forces and a style latent, predicting a chunk of future set-points.

Shapes (B batch, C cameras, K chunk): state (B, 13) rad, forces (B, 5) N, images (B, C, 3, H, W) float in [0, 1]
(or uint8 0-255),
actions (B, K, 13) rad, is_pad (B, K) bool. `ACTPolicy` owns the normalisation (mean / std saved with the
checkpoint: state, forces, actions) and works in physical units; `ACT` works on normalised values.

Differences from the original code, on purpose: every decoder layer is used (the original returns the first
layer's output, so 6 of its 7 decoder layers never reach the loss); positional encodings are added once to the
tokens (torch's transformer layers) rather than inside every attention; one ResNet18 per camera (the original
shares one); the loss is MSE (the paper) or L1 (ACT), with padded steps masked out.
"""

from __future__ import annotations

import logging
import math
import socket

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from policy.act.config import ModelConfig

log = logging.getLogger(__name__)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def resnet18_trunk(pretrained: bool) -> tuple[nn.Module, str]:
    """ResNet18 up to layer4 (stride 32, 512 channels) with frozen batch norm, as ACT / DETR use it.

    Returns (module, what was loaded). ImageNet weights come through torchvision's standard API (its cache, else a
    download); without them (offline) the trunk starts from random initialisation and says so."""
    from torchvision.models import ResNet18_Weights, resnet18
    from torchvision.ops.misc import FrozenBatchNorm2d

    net = resnet18(weights=None, norm_layer=FrozenBatchNorm2d)
    source = "random initialisation"
    if pretrained:
        old = socket.getdefaulttimeout()
        socket.setdefaulttimeout(15.0)  # an offline machine must not hang here
        try:
            net.load_state_dict(ResNet18_Weights.IMAGENET1K_V1.get_state_dict(progress=False))
            source = "ImageNet (torchvision IMAGENET1K_V1)"
        except Exception as e:  # no network, no cache
            log.warning("ImageNet weights for ResNet18 are unavailable (%s); the backbone starts from random "
                        "initialisation. Put resnet18-f37072fd.pth in torch's hub cache (%s) to use them.",
                        type(e).__name__, torch.hub.get_dir())
            source = "random initialisation (ImageNet weights unavailable)"
        finally:
            socket.setdefaulttimeout(old)
    trunk = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool, net.layer1, net.layer2, net.layer3, net.layer4)
    return trunk, source


def sine_table(n: int, dim: int) -> torch.Tensor:
    """(n, dim) 1-D sinusoidal position table."""
    pos = torch.arange(n, dtype=torch.float32)[:, None]
    div = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    table = torch.zeros(n, dim)
    table[:, 0::2] = torch.sin(pos * div)
    table[:, 1::2] = torch.cos(pos * div)[:, : dim // 2]
    return table


def sine_2d(h: int, w: int, dim: int) -> torch.Tensor:
    """(h * w, dim) 2-D sinusoidal positions of a feature map (DETR's, normalised to [0, 2 pi])."""
    half = dim // 2
    y = torch.arange(1, h + 1, dtype=torch.float32) / h * 2 * math.pi
    x = torch.arange(1, w + 1, dtype=torch.float32) / w * 2 * math.pi
    t = 10000.0 ** (2 * (torch.arange(half, dtype=torch.float32) // 2) / half)
    py, px = y[:, None] / t, x[:, None] / t  # (h, half), (w, half)
    py = torch.stack([py[:, 0::2].sin(), py[:, 1::2].cos()], dim=2).flatten(1)
    px = torch.stack([px[:, 0::2].sin(), px[:, 1::2].cos()], dim=2).flatten(1)
    pos = torch.cat([py[:, None, :].expand(h, w, half), px[None, :, :].expand(h, w, half)], dim=2)
    return pos.reshape(h * w, dim)


def to_unit(images: torch.Tensor) -> torch.Tensor:
    """Images as float in [0, 1]: uint8 ones (what the training batches carry, 4x less to move to the device) are
    converted where they are, the same values as converting them on the host."""
    return images.float().div_(255.0) if images.dtype == torch.uint8 else images


def masked_error(pred: torch.Tensor, target: torch.Tensor, is_pad: torch.Tensor, kind: str) -> torch.Tensor:
    """Mean squared (kind "mse") or absolute ("l1") error over the steps of each chunk that are not padding."""
    err = F.mse_loss(pred, target, reduction="none") if kind == "mse" else F.l1_loss(pred, target, reduction="none")
    valid = (~is_pad).unsqueeze(-1).to(pred.dtype)
    return (err * valid).sum() / (valid.sum() * pred.shape[-1]).clamp(min=1.0)


def _encoder(cfg: ModelConfig, layers: int) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(cfg.hidden, cfg.heads, cfg.ff, cfg.dropout, batch_first=True)
    return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)


class ACT(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.hidden
        self.weights_source = ""
        trunks = []
        for _ in cfg.cameras:
            trunk, self.weights_source = resnet18_trunk(cfg.pretrained)
            trunks.append(trunk)
        self.backbones = nn.ModuleList(trunks)
        self.input_proj = nn.Conv2d(512, d, kernel_size=1)
        h, w = (math.ceil(s / 32) for s in cfg.image_size)
        self.register_buffer("image_pos", sine_2d(h, w, d), persistent=False)
        self.register_buffer("img_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("img_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        # The decoder side's non-image tokens: latent, joint positions, (Haptic-ACT) fingertip forces.
        self.latent_proj = nn.Linear(cfg.latent, d)
        self.state_proj = nn.Linear(cfg.state_dim, d)
        self.force_proj = nn.Linear(cfg.force_dim, d) if cfg.haptic else None
        self.token_pos = nn.Embedding(3 if cfg.haptic else 2, d)
        self.encoder = _encoder(cfg, cfg.enc_layers)
        dec_layer = nn.TransformerDecoderLayer(d, cfg.heads, cfg.ff, cfg.dropout, batch_first=True)
        self.decoder = nn.TransformerDecoder(dec_layer, cfg.dec_layers, norm=nn.LayerNorm(d))
        self.queries = nn.Embedding(cfg.chunk, d)
        self.action_head = nn.Linear(d, cfg.action_dim)
        # CVAE encoder (training only): [CLS, joint positions, action chunk] -> the style latent's mean, log var.
        self.cls = nn.Embedding(1, d)
        self.enc_state = nn.Linear(cfg.state_dim, d)
        self.enc_action = nn.Linear(cfg.action_dim, d)
        self.cvae_encoder = _encoder(cfg, cfg.enc_layers)
        self.register_buffer("cvae_pos", sine_table(cfg.chunk + 2, d), persistent=False)
        self.to_latent = nn.Linear(d, 2 * cfg.latent)

    def encode_style(self, state: torch.Tensor, actions: torch.Tensor, is_pad: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        B = state.shape[0]
        tokens = torch.cat([self.cls.weight.expand(B, 1, -1), self.enc_state(state)[:, None],
                            self.enc_action(actions)], dim=1) + self.cvae_pos
        pad = torch.cat([torch.zeros(B, 2, dtype=torch.bool, device=state.device), is_pad], dim=1)
        out = self.cvae_encoder(tokens, src_key_padding_mask=pad)
        mu, logvar = self.to_latent(out[:, 0]).chunk(2, dim=-1)
        return mu, logvar

    def image_tokens(self, images: torch.Tensor) -> torch.Tensor:
        """(B, C, 3, H, W) float in [0, 1] or uint8 -> (B, C * h * w, hidden) with positions added."""
        toks = []
        for c, trunk in enumerate(self.backbones):
            x = (to_unit(images[:, c]) - self.img_mean) / self.img_std
            if trunk[0].weight.is_contiguous(memory_format=torch.channels_last):  # trained channels-last
                x = x.contiguous(memory_format=torch.channels_last)
            f = self.input_proj(trunk(x))  # (B, d, h, w)
            toks.append(f.flatten(2).transpose(1, 2) + self.image_pos)
        return torch.cat(toks, dim=1)

    def forward(self, state: torch.Tensor, images: torch.Tensor, forces: torch.Tensor | None = None,
                actions: torch.Tensor | None = None, is_pad: torch.Tensor | None = None,
                noise: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """Normalised inputs -> (normalised action chunk (B, K, A), mu, logvar). With `actions` (training) the
        style latent is sampled from the CVAE encoder (with `noise` (B, latent) ~ N(0, I) when given, else drawn
        here); without (inference) it is 0, the prior's mean."""
        B = state.shape[0]
        if actions is not None:
            if is_pad is None:
                is_pad = torch.zeros(actions.shape[:2], dtype=torch.bool, device=actions.device)
            mu, logvar = self.encode_style(state, actions, is_pad)
            eps = torch.randn_like(mu) if noise is None else noise.to(mu)
            z = mu + eps * (0.5 * logvar).exp()
        else:
            mu = logvar = None
            z = torch.zeros(B, self.cfg.latent, device=state.device)
        extra = [self.latent_proj(z), self.state_proj(state)]
        if self.force_proj is not None:
            if forces is None:
                raise ValueError("Haptic-ACT needs the fingertip forces")
            extra.append(self.force_proj(forces))
        extra_t = torch.stack(extra, dim=1) + self.token_pos.weight
        memory = self.encoder(torch.cat([extra_t, self.image_tokens(images)], dim=1))
        out = self.decoder(self.queries.weight.expand(B, -1, -1), memory)
        return self.action_head(out), mu, logvar


class ACTPolicy(nn.Module):
    """ACT plus the normalisation statistics (buffers, saved in the state dict), in physical units."""

    def __init__(self, cfg: ModelConfig, stats: dict[str, np.ndarray] | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        self.model = ACT(cfg)
        dims = {"state": cfg.state_dim, "forces": cfg.force_dim, "actions": cfg.action_dim}
        for k, n in dims.items():
            mean = torch.zeros(n) if stats is None else torch.as_tensor(stats[f"{k}_mean"], dtype=torch.float32)
            std = torch.ones(n) if stats is None else torch.as_tensor(stats[f"{k}_std"], dtype=torch.float32)
            self.register_buffer(f"{k}_mean", mean.clone())
            self.register_buffer(f"{k}_std", std.clone())

    def norm(self, key: str, x: torch.Tensor) -> torch.Tensor:
        return (x - getattr(self, f"{key}_mean")) / getattr(self, f"{key}_std")

    def denorm(self, key: str, x: torch.Tensor) -> torch.Tensor:
        return x * getattr(self, f"{key}_std") + getattr(self, f"{key}_mean")

    def loss(self, batch: dict[str, torch.Tensor], kind: str, kl_weight: float) -> dict[str, torch.Tensor]:
        """The training loss on a batch in physical units: reconstruction (MSE or L1, padded steps masked) +
        kl_weight * KL(q(z | a, s) || N(0, I))."""
        target = self.norm("actions", batch["actions"])
        pred, mu, logvar = self.model(self.norm("state", batch["state"]), batch["images"],
                                      self.norm("forces", batch["forces"]) if self.cfg.haptic else None,
                                      target, batch["is_pad"])
        recon = masked_error(pred, target, batch["is_pad"], kind)
        kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(dim=1).mean()
        return {"loss": recon + kl_weight * kl, "recon": recon, "kl": kl}

    def loss_sums(self, batch: dict[str, torch.Tensor], kind: str, noise: torch.Tensor | None = None
                  ) -> dict[str, torch.Tensor]:
        """The loss's sums over a shard of a batch, for data-parallel training: recon_sum / valid over all shards
        is the reconstruction term, kl_sum / samples the KL term (as `loss` on the whole batch)."""
        target = self.norm("actions", batch["actions"])
        pred, mu, logvar = self.model(self.norm("state", batch["state"]), batch["images"],
                                      self.norm("forces", batch["forces"]) if self.cfg.haptic else None,
                                      target, batch["is_pad"], noise)
        err = F.mse_loss(pred, target, reduction="none") if kind == "mse" else F.l1_loss(pred, target,
                                                                                         reduction="none")
        valid = (~batch["is_pad"]).unsqueeze(-1).to(pred.dtype)
        kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(dim=1)
        return {"recon_sum": (err * valid).sum(), "valid": valid.sum() * pred.shape[-1], "kl_sum": kl.sum(),
                "samples": torch.tensor(float(len(kl)), device=pred.device)}

    @torch.no_grad()
    def predict(self, state: torch.Tensor, images: torch.Tensor, forces: torch.Tensor | None = None) -> torch.Tensor:
        """Physical units in, the action chunk (B, K, 13) rad out (style latent 0)."""
        f = self.norm("forces", forces) if self.cfg.haptic else None
        pred, _, _ = self.model(self.norm("state", state), images, f)
        return self.denorm("actions", pred)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


__all__ = ["ACT", "ACTPolicy", "count_parameters", "masked_error", "resnet18_trunk", "sine_2d", "sine_table",
           "to_unit"]
