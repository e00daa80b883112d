"""The training speed options (channels-last ResNets, fused AdamW) change nothing but speed: the same losses and
weights as the default layout and optimiser, and a checkpoint that loads into the plain model (issue 20). Mixed
precision (bf16 autocast) changes the arithmetic, not what is learnt: its losses follow float32's within bfloat16's
rounding, the weights stay float32, and it learns what float32 learns."""

from __future__ import annotations

import dataclasses

import pytest

torch = pytest.importorskip("torch")

from policy.act.config import TrainConfig  # noqa: E402
from policy.act.data import ChunkDataset, normalization_stats  # noqa: E402
from policy.act.config import PolicyConfig  # noqa: E402
from policy.act.model import ACTPolicy  # noqa: E402
from policy.act.precision import MixedPrecision  # noqa: E402
from policy.act.train import load_checkpoint, make_optimizer, prepare_for_training, train  # noqa: E402
from tests.test_act_model import TINY, synthetic_episode  # noqa: E402

torch.set_num_threads(1)


def _steps(tc: TrainConfig, n: int = 3, seen: set | None = None) -> tuple[list[float], dict]:
    """n training steps on one fixed batch as train() takes them (autocast, backward, clip, AdamW); `seen` collects
    the dtypes that the convolutions and linear layers computed in."""
    eps = [synthetic_episode(seed=s) for s in range(2)]
    torch.manual_seed(0)
    policy = prepare_for_training(ACTPolicy(TINY, normalization_stats(eps)), tc).train()
    if seen is not None:
        for mod in policy.modules():
            if isinstance(mod, (torch.nn.Conv2d, torch.nn.Linear)):
                mod.register_forward_hook(lambda m, i, o: seen.add(o.dtype))
    opt = make_optimizer(policy, tc)
    amp = MixedPrecision(tc.amp, torch.device("cpu"))
    ds = ChunkDataset(eps, TINY.cameras, TINY.chunk, fixed_steps=4)
    batch = torch.utils.data.default_collate([ds[i] for i in range(8)])
    losses = []
    for k in range(n):
        torch.manual_seed(100 + k)  # the CVAE's sampling noise: the same in every run
        with amp.autocast():
            loss = policy.loss(batch, "mse", 10.0)["loss"]
        opt.zero_grad(set_to_none=True)
        amp.step(loss, opt, policy.parameters(), tc.grad_clip)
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


def test_bf16_autocast_computes_in_bfloat16_and_follows_the_float32_losses():
    seen32: set = set()
    base, w0 = _steps(TrainConfig(lr=1e-3), n=4, seen=seen32)
    seen16: set = set()
    mixed, w1 = _steps(TrainConfig(lr=1e-3, amp="bf16"), n=4, seen=seen16)
    assert seen32 == {torch.float32} and torch.bfloat16 in seen16  # the layers really ran in bfloat16
    assert base[0] != base[-1]
    assert mixed == pytest.approx(base, rel=0.03)  # bfloat16 keeps 8 bits of mantissa: ~0.4 % per rounding
    assert mixed != base  # ... and it is not float32 under another name
    assert all(v.dtype == w0[k].dtype for k, v in w1.items())  # the weights stay float32


def test_fp16_needs_cuda_and_a_bad_mode_is_refused():
    with pytest.raises(ValueError, match="CUDA"):
        MixedPrecision("fp16", torch.device("cpu"))
    with pytest.raises(ValueError, match="amp"):
        TrainConfig(amp="int8")


@pytest.mark.parametrize("hardware", [True, False])
def test_amp_auto_trains_in_bf16_only_where_the_cpu_has_it_and_records_the_mode(tmp_path, monkeypatch, caplog,
                                                                                  hardware):
    """--amp auto: bf16 on a CPU with AVX512-BF16 or AMX, float32 elsewhere (emulated bfloat16 took 14.7x the
    float32 step on an AVX2-only EPYC); the checkpoint records the mode it trained in, and bf16 asked for on a CPU
    without it says so."""
    from policy.act import precision

    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: hardware)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    cpu = torch.device("cpu")
    assert precision.native_bf16(cpu) is hardware
    assert precision.resolve_amp("auto", cpu) == ("bf16" if hardware else "off")
    assert precision.resolve_amp("off", cpu) == "off" and precision.resolve_amp("bf16", cpu) == "bf16"
    with pytest.raises(ValueError, match="resolved before"):
        MixedPrecision("auto", cpu)
    with caplog.at_level("WARNING", logger="policy.act.precision"):
        MixedPrecision("bf16", cpu)
    assert ("no bfloat16 hardware" in caplog.text) is not hardware
    tc = TrainConfig(epochs=1, batch_size=2, val_fraction=0.0, device="cpu", amp="auto")
    train(None, tmp_path, PolicyConfig(TINY, tc), progress=False, episodes=[synthetic_episode()] * 2)
    policy, cfg, meta = load_checkpoint(tmp_path / "last.pt")
    assert cfg.train.amp == ("bf16" if hardware else "off")


def test_bf16_training_learns_what_float32_learns_and_resumes(tmp_path):
    """train() with amp='bf16' overfits one short episode as float32 does (within 2x of its final loss), writes
    float32 checkpoints that load into the plain model, and resumes."""
    ep = synthetic_episode(n=40)
    finals = {}
    for amp in ("off", "bf16"):
        tc = TrainConfig(lr=1e-3, lr_backbone=1e-3, batch_size=8, epochs=60, kl_weight=1e-2, val_fraction=0.0,
                         checkpoint_every=30, seed=0, device="cpu", amp=amp)
        cfg = PolicyConfig(dataclasses.replace(TINY, dropout=0.0), tc)
        r = train(None, tmp_path / amp, cfg, progress=False, episodes=[ep] * 8)
        first = r.history[0]["recon"]
        finals[amp] = min(h["recon"] for h in r.history[-5:])
        assert finals[amp] < first / 10, (amp, first, finals[amp])
    assert finals["bf16"] < 2 * finals["off"] + 1e-4, finals
    policy, cfg, meta = load_checkpoint(tmp_path / "bf16" / "last.pt")
    assert cfg.train.amp == "bf16" and all(p.dtype == torch.float32 for p in policy.parameters())
    r = train(None, tmp_path / "bf16", dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, epochs=62)),
              resume=True, progress=False, episodes=[ep] * 8)
    assert [h["epoch"] for h in r.history][-3:] == [59, 60, 61]
