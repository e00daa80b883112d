"""The frozen inference path (policy.act.fast) against the eager model: the same actions within 1e-4 rad, for
ACT and Haptic-ACT, one and two cameras, batch 1 and 3, through oneDNN and through the plain fallback, and from a
checkpoint written by the training path (issue 20)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from policy.act import fast  # noqa: E402
from policy.act.config import ModelConfig, PolicyConfig, TrainConfig, paper  # noqa: E402
from policy.act.data import ChunkDataset, normalization_stats  # noqa: E402
from policy.act.fast import FastACT, fold_frozen_bn  # noqa: E402
from policy.act.inference import InferenceConfig, PolicyRunner  # noqa: E402
from policy.act.model import ACTPolicy  # noqa: E402
from policy.act.train import save_checkpoint  # noqa: E402
from tests.test_act_model import synthetic_episode  # noqa: E402

torch.set_num_threads(1)
ATOL_RAD = 1e-4  # the bound on the actions

SMALL = ModelConfig(image_size=(64, 96), hidden=64, ff=160, heads=4, enc_layers=2, dec_layers=3, latent=8, chunk=10,
                    pretrained=False)


def _trained_like(cfg: ModelConfig, seed: int = 0) -> ACTPolicy:
    """Random weights, and frozen batch-norm statistics and normalisation far from identity (a fresh ResNet's
    gamma 1 / beta 0 / mean 0 / var 1 would make the folding trivially right)."""
    torch.manual_seed(seed)
    eps = [synthetic_episode(seed=s, size=cfg.image_size) for s in range(2)]
    policy = ACTPolicy(cfg, normalization_stats(eps))
    g = torch.Generator().manual_seed(seed)
    for name, buf in policy.named_buffers():
        if name.endswith(("running_mean", "weight", "bias")) and "backbones" in name:
            buf.copy_(torch.randn(buf.shape, generator=g) * 0.2 + (1.0 if name.endswith("weight") else 0.0))
        elif name.endswith("running_var"):
            buf.copy_(torch.rand(buf.shape, generator=g) * 2 + 0.2)
    return policy.eval()


def _recorded_batch(cfg: ModelConfig, n: int) -> dict:
    """Observations as training and evaluation see them: steps of a synthetic recorded episode."""
    ep = synthetic_episode(n=60, seed=3, size=cfg.image_size)
    ep.images.update({c: ep.images["front"][:, ::-1].copy() for c in cfg.cameras if c != "front"})
    ds = ChunkDataset([ep], cfg.cameras, cfg.chunk, fixed_steps=n)
    return torch.utils.data.default_collate([ds[i] for i in range(n)])


def test_folding_a_frozen_batch_norm_into_its_convolution_is_exact():
    from torchvision.ops.misc import FrozenBatchNorm2d

    torch.manual_seed(0)
    conv = torch.nn.Conv2d(3, 8, 3, padding=1, bias=False)
    bn = FrozenBatchNorm2d(8)
    bn.weight.copy_(torch.rand(8) + 0.5)
    bn.bias.copy_(torch.randn(8))
    bn.running_mean.copy_(torch.randn(8))
    bn.running_var.copy_(torch.rand(8) + 0.1)
    x = torch.randn(2, 3, 16, 16)
    w, b = fold_frozen_bn(conv, bn)
    torch.testing.assert_close(torch.nn.functional.conv2d(x, w, b, padding=1), bn(conv(x)), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("onednn", [True, False])
@pytest.mark.parametrize("haptic,cameras,batch", [(True, ("front",), 1), (False, ("front",), 3),
                                                   (True, ("front", "wrist"), 3)])
def test_fast_path_gives_the_eager_actions(monkeypatch, onednn, haptic, cameras, batch):
    if onednn and not fast._onednn_ok(torch.device("cpu")):
        pytest.skip("this torch has no oneDNN")
    monkeypatch.setattr(fast, "_onednn_ok", lambda device: onednn and device.type == "cpu")
    cfg = dataclasses.replace(SMALL, haptic=haptic, cameras=cameras)
    policy = _trained_like(cfg)
    b = _recorded_batch(cfg, batch)
    ref = policy.predict(b["state"], b["images"], b["forces"])
    frozen = FastACT(policy)
    assert frozen.onednn is onednn
    out = frozen.predict(b["state"], b["images"], b["forces"])
    assert out.shape == ref.shape == (batch, cfg.chunk, 13)
    assert float((out - ref).abs().max()) < ATOL_RAD
    assert float(ref.std()) > 1e-2  # the comparison is not between two constants
    if haptic:  # the forces reach the output through the frozen path too
        moved = frozen.predict(b["state"], b["images"], b["forces"] + 3.0)
        assert float((moved - out).abs().max()) > 1e-4


def test_fast_path_on_the_paper_model():
    cfg = dataclasses.replace(paper(True).model, image_size=(64, 96), pretrained=False)
    policy = _trained_like(cfg)
    b = _recorded_batch(cfg, 1)
    ref = policy.predict(b["state"], b["images"], b["forces"])
    out = FastACT(policy).predict(b["state"], b["images"], b["forces"])
    assert float((out - ref).abs().max()) < ATOL_RAD


def test_a_training_checkpoint_runs_in_either_runner_with_the_same_actions(tmp_path):
    cfg = dataclasses.replace(SMALL, cameras=("front",))
    policy = _trained_like(cfg, seed=1)
    save_checkpoint(tmp_path / "c.pt", policy, PolicyConfig(cfg, TrainConfig()), epoch=0)
    eager = PolicyRunner(tmp_path / "c.pt", InferenceConfig(device="cpu", optimised=False))
    frozen = PolicyRunner(tmp_path / "c.pt", InferenceConfig(device="cpu"))
    ep = synthetic_episode(n=30, seed=5, size=cfg.image_size)
    for t in (0, 7, 29):
        obs = (ep.q[t], ep.forces[t], {"front": ep.images["front"][t]})
        np.testing.assert_allclose(frozen.query(*obs), eager.query(*obs), rtol=0, atol=ATOL_RAD)
    assert frozen.query_s and eager.query_s
