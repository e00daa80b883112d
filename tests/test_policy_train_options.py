"""The training speed options (channels-last ResNets, fused AdamW) change nothing but speed: the same losses and
weights as the default layout and optimiser, and a checkpoint that loads into the plain model (issue 20)."""

from __future__ import annotations

import dataclasses

import pytest

torch = pytest.importorskip("torch")

from policy.act.config import TrainConfig  # noqa: E402
from policy.act.data import ChunkDataset, normalization_stats  # noqa: E402
from policy.act.model import ACTPolicy  # noqa: E402
from policy.act.train import make_optimizer, prepare_for_training  # noqa: E402
from tests.test_act_model import TINY, synthetic_episode  # noqa: E402

torch.set_num_threads(1)


def _steps(tc: TrainConfig, n: int = 3) -> tuple[list[float], dict]:
    eps = [synthetic_episode(seed=s) for s in range(2)]
    torch.manual_seed(0)
    policy = prepare_for_training(ACTPolicy(TINY, normalization_stats(eps)), tc).train()
    opt = make_optimizer(policy, tc)
    ds = ChunkDataset(eps, TINY.cameras, TINY.chunk, fixed_steps=4)
    batch = torch.utils.data.default_collate([ds[i] for i in range(8)])
    losses = []
    for k in range(n):
        torch.manual_seed(100 + k)  # the CVAE's sampling noise: the same in every run
        loss = policy.loss(batch, "mse", 10.0)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    return losses, policy.state_dict()


def test_channels_last_and_fused_adamw_give_the_default_losses_and_weights():
    base, w0 = _steps(TrainConfig(lr=1e-3, channels_last=False, fused_optimizer=False))
    fast, w1 = _steps(TrainConfig(lr=1e-3))
    assert base[0] != base[-1]  # the steps moved the model
    assert fast == pytest.approx(base, rel=1e-4, abs=1e-6)
    # Adam's step is ~lr wherever a gradient is only rounding noise (the attention keys' bias: softmax ignores it),
    # so such weights may differ by up to one step per step; every other weight is the same.
    diff = torch.cat([(w1[k] - w0[k]).abs().flatten() for k in w0 if w0[k].is_floating_point()])
    assert float(diff.max()) <= 3 * 1e-3 + 1e-6
    assert float((diff > 1e-5).float().mean()) < 0.01
    conv1 = w1["model.backbones.0.0.weight"]
    assert conv1.is_contiguous(memory_format=torch.channels_last)
    plain = ACTPolicy(dataclasses.replace(TINY))
    plain.load_state_dict(w1)  # a channels-last checkpoint loads into the default layout
    assert plain.model.backbones[0][0].weight.is_contiguous()


def test_uint8_batches_give_the_float_batches_results():
    """The training batches carry uint8 images (4x less to move to a GPU); the model scales them where they are."""
    eps = [synthetic_episode(seed=s) for s in range(2)]
    ds = ChunkDataset(eps, TINY.cameras, TINY.chunk, fixed_steps=3)
    batch = torch.utils.data.default_collate([ds[i] for i in range(6)])
    assert batch["images"].dtype == torch.uint8
    as_float = dict(batch, images=batch["images"].float() / 255.0)
    torch.manual_seed(0)
    policy = ACTPolicy(TINY, normalization_stats(eps)).eval()
    torch.testing.assert_close(policy.predict(batch["state"], batch["images"], batch["forces"]),
                               policy.predict(as_float["state"], as_float["images"], as_float["forces"]),
                               rtol=0, atol=0)
    torch.manual_seed(1)
    a = policy.loss(batch, "mse", 10.0)["loss"]
    torch.manual_seed(1)
    b = policy.loss(as_float, "mse", 10.0)["loss"]
    assert float(a.detach()) == float(b.detach())
