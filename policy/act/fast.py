"""A frozen inference path for a trained ACT / Haptic-ACT: the same function as `ACTPolicy.predict`, computed faster.

What it does, each exact up to float32 rounding (tests/test_policy_fast.py holds it within 1e-4 rad of the eager
model on recorded inputs):
- the frozen batch norms are folded into the convolutions before them (w * gamma / sigma, beta - mu * gamma /
  sigma); the ResNet18 runs channels-last, its weights packed once into oneDNN's blocked layout for the model's
  image size, ReLU and the residual add fused into the convolutions;
- every linear layer of the transformer (attention projections, feed-forward, heads) runs through oneDNN with its
  weight packed once at load (`torch.ops.mkldnn._linear_pointwise`, ReLU fused into the first feed-forward layer):
  on this project's AMD EPYC that is ~2x MKL's sgemm, which torch's nn.Linear uses (MKL picks a slow path on AMD);
- attention is torch's fused `scaled_dot_product_attention`;
- what does not depend on the observation is computed once: the style latent's token (z = 0 at inference: its
  projection's bias), and the first decoder layer's self-attention over the learnt queries;
- everything under `torch.inference_mode`.
On a GPU (or a torch without oneDNN) the same graph runs with plain F.linear / F.conv2d. The checkpoint is
unchanged (one file, the eager model's weights): the frozen form is rebuilt at load (0.2-0.7 s, paper model).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from policy.act.model import ACTPolicy, to_unit


def _onednn_ok(device: torch.device) -> bool:
    return device.type == "cpu" and torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn,
                                                                                    "_linear_pointwise")


class _Linear:
    """y = x W^T + b, optionally ReLU'd; W packed for oneDNN once when it can be."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor | None, relu: bool, onednn: bool) -> None:
        self.relu = relu
        self.onednn = onednn
        w = weight.detach().float().contiguous()
        self.bias = None if bias is None else bias.detach().float().contiguous()
        self.weight = torch.ops.mkldnn._reorder_linear_weight(w, None) if onednn else w

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if self.onednn:
            return torch.ops.mkldnn._linear_pointwise(x, self.weight, self.bias, "relu" if self.relu else "none",
                                                      [], "")
        y = F.linear(x, self.weight, self.bias)
        return F.relu(y) if self.relu else y


class _Attention:
    """nn.MultiheadAttention (batch_first, no masks, eval) as packed projections + fused attention."""

    def __init__(self, mha: nn.MultiheadAttention, onednn: bool) -> None:
        d = mha.embed_dim
        self.heads, self.d = mha.num_heads, d
        w, b = mha.in_proj_weight, mha.in_proj_bias
        self.qkv = _Linear(w, b, False, onednn)  # self-attention: one projection for q, k, v
        self.q = _Linear(w[:d], b[:d], False, onednn)  # cross-attention: q from the queries, k, v from memory
        self.kv = _Linear(w[d:], b[d:], False, onednn)
        self.out = _Linear(mha.out_proj.weight, mha.out_proj.bias, False, onednn)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:  # (B, T, d) -> (B, H, T, d / H)
        B, T, _ = x.shape
        return x.view(B, T, self.heads, self.d // self.heads).transpose(1, 2)

    def _merge(self, o: torch.Tensor) -> torch.Tensor:
        B, _, T, _ = o.shape
        return self.out(o.transpose(1, 2).reshape(B, T, self.d))

    def self_attn(self, x: torch.Tensor) -> torch.Tensor:
        q, k, v = self.qkv(x).chunk(3, dim=-1)
        return self._merge(F.scaled_dot_product_attention(self._heads(q), self._heads(k), self._heads(v)))

    def cross_attn(self, x: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        k, v = self.kv(memory).chunk(2, dim=-1)
        return self._merge(F.scaled_dot_product_attention(self._heads(self.q(x)), self._heads(k), self._heads(v)))


class _Norm:
    def __init__(self, ln: nn.LayerNorm) -> None:
        self.shape, self.eps = ln.normalized_shape, ln.eps
        self.weight, self.bias = ln.weight.detach().clone(), ln.bias.detach().clone()

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return F.layer_norm(x, self.shape, self.weight, self.bias, self.eps)


def _check_layer(layer: nn.Module) -> None:
    if layer.norm_first or not (layer.activation is F.relu or isinstance(layer.activation, nn.ReLU)):
        raise ValueError("the frozen path implements post-norm ReLU layers (torch's defaults, as ACT)")


class _EncoderLayer:
    def __init__(self, layer: nn.TransformerEncoderLayer, onednn: bool) -> None:
        _check_layer(layer)
        self.attn = _Attention(layer.self_attn, onednn)
        self.ff1 = _Linear(layer.linear1.weight, layer.linear1.bias, True, onednn)
        self.ff2 = _Linear(layer.linear2.weight, layer.linear2.bias, False, onednn)
        self.norm1, self.norm2 = _Norm(layer.norm1), _Norm(layer.norm2)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        x = self.norm1(x + self.attn.self_attn(x))
        return self.norm2(x + self.ff2(self.ff1(x)))


class _DecoderLayer:
    def __init__(self, layer: nn.TransformerDecoderLayer, onednn: bool) -> None:
        _check_layer(layer)
        self.self_attn = _Attention(layer.self_attn, onednn)
        self.cross = _Attention(layer.multihead_attn, onednn)
        self.ff1 = _Linear(layer.linear1.weight, layer.linear1.bias, True, onednn)
        self.ff2 = _Linear(layer.linear2.weight, layer.linear2.bias, False, onednn)
        self.norm1, self.norm2, self.norm3 = _Norm(layer.norm1), _Norm(layer.norm2), _Norm(layer.norm3)

    def first_block(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm1(x + self.self_attn.self_attn(x))

    def rest(self, x: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        x = self.norm2(x + self.cross.cross_attn(x, memory))
        return self.norm3(x + self.ff2(self.ff1(x)))

    def __call__(self, x: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        return self.rest(self.first_block(x), memory)


def fold_frozen_bn(conv: nn.Conv2d, bn: nn.Module) -> tuple[torch.Tensor, torch.Tensor]:
    """(weight, bias) of conv followed by a frozen batch norm (torchvision's FrozenBatchNorm2d or an eval
    BatchNorm2d): y = (conv(x) - mean) / sqrt(var + eps) * gamma + beta."""
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    w = conv.weight * scale.view(-1, 1, 1, 1)
    b = bn.bias - bn.running_mean * scale
    if conv.bias is not None:
        b = b + conv.bias * scale
    return w.detach().contiguous(), b.detach().contiguous()


class _Conv:
    """A convolution with its batch norm folded in, channels-last, optionally ReLU'd (and with a residual added
    before the ReLU). Once `pack`ed for its input's shape (oneDNN on the CPU) it runs oneDNN's convolution with the
    weights already in its blocked layout and ReLU / the residual fused: unpacked, oneDNN reorders the weights on
    every call (the trunk at 240x320: 122-135 ms unpacked, 69-75 ms packed, 1 thread). Unpacked: plain F.conv2d."""

    def __init__(self, conv: nn.Conv2d, bn: nn.Module, relu: bool) -> None:
        w, b = fold_frozen_bn(conv, bn)
        self.weight = w.to(memory_format=torch.channels_last)
        self.bias = b
        self.stride, self.padding, self.dilation, self.groups = conv.stride, conv.padding, conv.dilation, conv.groups
        self.relu = relu
        self.packed: torch.Tensor | None = None
        self.seen_shape: tuple[int, ...] | None = None  # the input shape of the last call (for `pack`)

    def pack(self) -> None:
        self.packed = torch._C._nn.mkldnn_reorder_conv2d_weight(
            self.weight.contiguous().to_mkldnn(), list(self.padding), list(self.stride), list(self.dilation),
            self.groups, list(self.seen_shape))

    def __call__(self, x: torch.Tensor, residual: torch.Tensor | None = None) -> torch.Tensor:
        if self.packed is not None:
            act = "relu" if self.relu else None
            if residual is None:
                return torch.ops.mkldnn._convolution_pointwise(x, self.packed, self.bias, self.padding, self.stride,
                                                               self.dilation, self.groups, act or "none", [], "")
            return torch.ops.mkldnn._convolution_pointwise(x, residual, self.packed, self.bias, self.padding,
                                                           self.stride, self.dilation, self.groups, "add", None,
                                                           act, [], "")
        self.seen_shape = tuple(x.shape)
        y = F.conv2d(x, self.weight, self.bias, self.stride, self.padding, self.dilation, self.groups)
        if residual is not None:
            y.add_(residual)
        return y.relu_() if self.relu else y


class _Block:
    """torchvision's BasicBlock: relu(bn2(conv2(relu(bn1(conv1(x))))) + shortcut(x))."""

    def __init__(self, block: nn.Module) -> None:
        self.c1 = _Conv(block.conv1, block.bn1, True)
        self.c2 = _Conv(block.conv2, block.bn2, True)
        self.down = None if block.downsample is None else _Conv(block.downsample[0], block.downsample[1], False)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        shortcut = x if self.down is None else self.down(x)
        return self.c2(self.c1(x), residual=shortcut)


class _Trunk:
    """The ResNet18 trunk of `resnet18_trunk` (conv1, bn1, relu, maxpool, layer1..4), folded."""

    def __init__(self, trunk: nn.Sequential) -> None:
        conv1, bn1, _relu, self.maxpool, *layers = trunk
        self.stem = _Conv(conv1, bn1, True)
        self.blocks = [_Block(b) for layer in layers for b in layer]

    def convs(self) -> list[_Conv]:
        return [self.stem] + [c for b in self.blocks for c in (b.c1, b.c2, b.down) if c is not None]

    def pack(self, image_size: tuple[int, int]) -> None:
        """Pack every convolution's weights for the shapes a (1, 3, H, W) image gives (one unpacked pass)."""
        with torch.inference_mode():
            self(torch.zeros(1, 3, *image_size))
        for c in self.convs():
            c.pack()

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.stem(x.contiguous(memory_format=torch.channels_last)))
        for b in self.blocks:
            x = b(x)
        return x


class FastACT:
    """`ACTPolicy.predict` of a trained policy, frozen (see the module doc). The policy is read, not changed:
    later changes to its weights are not seen (build a new FastACT)."""

    def __init__(self, policy: ACTPolicy) -> None:
        m = policy.model
        self.cfg = policy.cfg
        self.device = next(policy.parameters()).device
        onednn = _onednn_ok(self.device)
        self.onednn = onednn
        with torch.no_grad():
            self.trunks = [_Trunk(t) for t in m.backbones]
            if onednn and hasattr(torch.ops.mkldnn, "_convolution_pointwise"):
                for t in self.trunks:
                    t.pack(self.cfg.image_size)
            self.input_proj = _Linear(m.input_proj.weight.flatten(1), m.input_proj.bias, False, onednn)
            self.image_pos = m.image_pos.clone()
            self.img_mean, self.img_std = m.img_mean.clone(), m.img_std.clone()
            pos = m.token_pos.weight.detach()
            self.latent_token = (m.latent_proj.bias.detach() + pos[0])[None, None]  # z = 0: the bias alone
            self.state_proj = _Linear(m.state_proj.weight, m.state_proj.bias, False, onednn)
            self.force_proj = None if m.force_proj is None else _Linear(m.force_proj.weight, m.force_proj.bias,
                                                                        False, onednn)
            self.token_pos = pos.clone()
            self.encoder = [_EncoderLayer(layer, onednn) for layer in m.encoder.layers]
            self.decoder = [_DecoderLayer(layer, onednn) for layer in m.decoder.layers]
            self.dec_norm = _Norm(m.decoder.norm)
            self.first_self_attn = self.decoder[0].first_block(m.queries.weight.detach()[None]) if self.decoder \
                else None  # the queries are learnt constants: their first self-attention block is too
            self.head = _Linear(m.action_head.weight, m.action_head.bias, False, onednn)
            self.stats = {k: (getattr(policy, f"{k}_mean").clone(), getattr(policy, f"{k}_std").clone())
                          for k in ("state", "forces", "actions")}

    def _image_tokens(self, images: torch.Tensor) -> torch.Tensor:
        toks = []
        for c, trunk in enumerate(self.trunks):
            x = (to_unit(images[:, c]) - self.img_mean) / self.img_std
            f = trunk(x)  # (B, 512, h, w) channels-last: (B, h, w, 512) in memory
            B, C, h, w = f.shape
            f = f.permute(0, 2, 3, 1).reshape(B, h * w, C)
            toks.append(self.input_proj(f) + self.image_pos)
        return torch.cat(toks, dim=1)

    def predict(self, state: torch.Tensor, images: torch.Tensor, forces: torch.Tensor | None = None
                ) -> torch.Tensor:
        """Physical units in, the action chunk (B, K, 13) rad out, as ACTPolicy.predict."""
        with torch.inference_mode():
            B = state.shape[0]
            mean, std = self.stats["state"]
            extra = [self.latent_token.expand(B, 1, -1),
                     (self.state_proj((state - mean) / std) + self.token_pos[1])[:, None]]
            if self.force_proj is not None:
                if forces is None:
                    raise ValueError("Haptic-ACT needs the fingertip forces")
                fm, fs = self.stats["forces"]
                extra.append((self.force_proj((forces - fm) / fs) + self.token_pos[2])[:, None])
            x = torch.cat(extra + [self._image_tokens(images)], dim=1)
            for layer in self.encoder:
                x = layer(x)
            memory = x
            out = self.first_self_attn.expand(B, -1, -1)
            out = self.decoder[0].rest(out, memory)
            for layer in self.decoder[1:]:
                out = layer(out, memory)
            pred = self.head(self.dec_norm(out))
            am, asd = self.stats["actions"]
            return pred * asd + am


__all__ = ["FastACT", "fold_frozen_bn"]
