"""ACT / Haptic-ACT: shapes, the haptic switch, padding masks, normalisation, checkpoints, overfitting, ensembling."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from policy.act.config import ModelConfig, PolicyConfig, TrainConfig, cpu_small, paper  # noqa: E402
from policy.act.data import ChunkDataset, normalization_stats  # noqa: E402
from policy.act.inference import InferenceConfig, PolicyRunner  # noqa: E402
from policy.act.model import ACTPolicy, count_parameters  # noqa: E402
from policy.act.train import load_checkpoint, save_checkpoint, train  # noqa: E402
from policy.dataset import EpisodeData  # noqa: E402

# Tiny models: one thread is as fast as two, and immune to oversubscription when the machine is busy.
torch.set_num_threads(1)

TINY = ModelConfig(image_size=(32, 32), hidden=64, ff=128, heads=4, enc_layers=1, dec_layers=3, latent=8,
                   chunk=10, pretrained=False)


def synthetic_episode(n: int = 40, seed: int = 0, size=(32, 32)) -> EpisodeData:
    """A smooth joint trajectory, forces that rise mid-episode, images whose brightness encodes time."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 50.0
    q = np.stack([np.sin(2 * np.pi * (0.3 + 0.05 * j) * t + j) for j in range(13)], axis=1)
    actions = np.roll(q, -1, axis=0)
    actions[-1] = q[-1]
    forces = np.clip(np.sin(np.pi * t / t[-1])[:, None] * np.array([1.0, 0.8, 0.6, 0.0, 0.0]), 0, None)
    img = np.zeros((n, *size, 3), dtype=np.uint8)
    img[:] = (np.linspace(0, 255, n).astype(np.uint8))[:, None, None, None]
    img[:, : size[0] // 2, :, 0] = rng.integers(0, 255)
    return EpisodeData(f"synthetic-{seed}", Path("synthetic"), "success", "pick_place", "test", t, q, forces,
                       actions, {"front": img})


def batch_of(ds: ChunkDataset, idx) -> dict:
    return torch.utils.data.default_collate([ds[i] for i in idx])


def test_presets_are_the_paper_and_a_small_cpu_configuration():
    p = paper().model
    assert (p.hidden, p.ff, p.heads, p.enc_layers, p.dec_layers, p.latent, p.chunk) == (512, 3200, 8, 4, 7, 32, 50)
    t = paper().train
    assert (t.lr, t.batch_size, t.epochs, t.loss) == (1e-5, 8, 2000, "mse")
    assert paper(haptic=False).model.haptic is False and cpu_small().model.image_size == (96, 128)
    d = cpu_small().to_dict()
    assert PolicyConfig.from_dict(d) == cpu_small()
    with pytest.raises(ValueError, match="multiple of heads"):
        ModelConfig(hidden=100, heads=8)
    with pytest.raises(ValueError, match="loss"):
        TrainConfig(loss="huber")


def test_shapes_and_the_haptic_switch():
    torch.manual_seed(0)
    ep = synthetic_episode()
    ds = ChunkDataset([ep], ("front",), TINY.chunk, fixed_steps=4)
    b = batch_of(ds, range(4))
    assert b["images"].shape == (4, 1, 3, 32, 32) and b["actions"].shape == (4, 10, 13)
    for haptic in (True, False):
        policy = ACTPolicy(dataclasses.replace(TINY, haptic=haptic), normalization_stats([ep])).eval()
        pred, mu, logvar = policy.model(b["state"], b["images"], b["forces"], b["actions"], b["is_pad"])
        assert pred.shape == (4, 10, 13) and mu.shape == logvar.shape == (4, 8)
        out = policy.predict(b["state"], b["images"], b["forces"])
        assert out.shape == (4, 10, 13) and torch.isfinite(out).all()
        changed = policy.predict(b["state"], b["images"], b["forces"] + 3.0)
        # Only Haptic-ACT sees the forces.
        assert (not torch.allclose(out, changed)) if haptic else torch.equal(out, changed)
    haptic_params = count_parameters(ACTPolicy(TINY))
    assert haptic_params - count_parameters(ACTPolicy(dataclasses.replace(TINY, haptic=False))) == 5 * 64 + 64 + 64
    with pytest.raises(ValueError, match="forces"):
        ACTPolicy(TINY).model(b["state"], b["images"], None)


def test_padded_steps_do_not_enter_the_loss_and_every_decoder_layer_learns():
    torch.manual_seed(0)
    ep = synthetic_episode(n=30)
    policy = ACTPolicy(dataclasses.replace(TINY, dropout=0.0), normalization_stats([ep]))
    ds = ChunkDataset([ep], ("front",), TINY.chunk, fixed_steps=6)
    b = batch_of(ds, range(6))
    assert b["is_pad"][-1].sum() == TINY.chunk - 1  # the last step's chunk is all padding but its first action
    garbage = dict(b, actions=torch.where(b["is_pad"][..., None], torch.full_like(b["actions"], 1e3), b["actions"]))
    for kind in ("mse", "l1"):
        torch.manual_seed(1)
        a = policy.loss(b, kind, 10.0)["recon"]
        torch.manual_seed(1)
        g = policy.loss(garbage, kind, 10.0)["recon"]
        # The CVAE encoder masks padded actions too, so the sampled latent is identical.
        assert torch.allclose(a, g, atol=1e-6), (kind, a, g)
    policy.zero_grad()
    policy.loss(b, "mse", 10.0)["loss"].backward()
    for i, layer in enumerate(policy.model.decoder.layers):
        grad = sum(p.grad.abs().sum() for p in layer.parameters() if p.grad is not None)
        assert grad > 0, f"decoder layer {i} gets no gradient"


def test_normalisation_round_trip_and_statistics():
    eps = [synthetic_episode(seed=s) for s in range(3)]
    stats = normalization_stats(eps)
    q = np.concatenate([e.q for e in eps])
    np.testing.assert_allclose(stats["state_mean"], q.mean(0), atol=1e-6)
    assert np.all(stats["forces_std"][3:] == 1e-2)  # unused fingers: floored std, not a division by zero
    policy = ACTPolicy(TINY, stats)
    x = torch.as_tensor(eps[0].actions, dtype=torch.float32)
    torch.testing.assert_close(policy.denorm("actions", policy.norm("actions", x)), x)
    assert abs(float(policy.norm("state", torch.as_tensor(q, dtype=torch.float32)).mean())) < 1e-4


def test_corrected_rollouts_train_on_the_operators_steps_only(tmp_path):
    """DAgger: chunks of a corrected rollout start at its expert steps only, the steps where the policy drove again
    inside a chunk are masked, validation samples and normalisation use expert steps, and `policy train` records
    which episodes were corrected rollouts."""
    demo = synthetic_episode(n=40)
    expert = np.zeros(40, dtype=bool)
    expert[20:] = True
    expert[30:35] = False  # the operator handed back to the policy, then took over again
    fixed = dataclasses.replace(synthetic_episode(n=40, seed=1), episode_id="rollout-1", label="failure",
                                expert=expert)
    ds = ChunkDataset([fixed], ("front",), chunk=10, seed=0)
    starts = {}
    for epoch in range(300):
        ds.set_epoch(epoch)
        starts.setdefault(ds.index(0)[1], epoch)
    assert set(starts) == set(np.flatnonzero(expert).tolist())  # every expert step, nothing else
    ds.set_epoch(starts[25])
    np.testing.assert_array_equal(ds[0]["is_pad"].numpy(), ~expert[25:35])  # 30-34: the policy's, masked
    ds.set_epoch(starts[37])
    np.testing.assert_array_equal(ds[0]["is_pad"].numpy(), np.arange(37, 47) >= 40)  # past the end, as ever
    val = ChunkDataset([fixed], ("front",), chunk=10, fixed_steps=4)
    assert [val.index(i)[1] for i in range(4)] == [20, 25, 29, 39]  # evenly over the 15 expert steps
    np.testing.assert_allclose(normalization_stats([fixed])["actions_mean"], fixed.actions[expert].mean(0),
                               atol=1e-6)
    with pytest.raises(ValueError, match="no expert step"):
        ChunkDataset([dataclasses.replace(fixed, expert=np.zeros(40, dtype=bool))], ("front",), chunk=10)
    cfg = PolicyConfig(TINY, TrainConfig(epochs=2, batch_size=2, val_fraction=0.0, device="cpu", corrections=True))
    train(None, tmp_path, cfg, progress=False, episodes=[demo, fixed])
    import json

    meta = json.loads((tmp_path / "config.json").read_text())
    assert meta["meta"]["corrected_rollouts"] == ["rollout-1"] and meta["train"]["corrections"] is True


def test_force_dropout_zeroes_the_forces_of_a_seeded_share_of_training_samples_only(tmp_path):
    """Modality dropout against the copycat failure: a drawn share of the training samples reads 0 N, the same
    draws in a new dataset (a resumed run), nothing else of a sample changes, validation never drops, and a
    training does not resume with another share."""
    ep = synthetic_episode(n=40)
    eps = [dataclasses.replace(ep, episode_id=f"e{i}") for i in range(4)]
    ds = ChunkDataset(eps, ("front",), TINY.chunk, seed=3, force_dropout=0.25)
    plain = ChunkDataset(eps, ("front",), TINY.chunk, seed=3)
    again = ChunkDataset(eps, ("front",), TINY.chunk, seed=3, force_dropout=0.25)
    dropped = kept = changed = 0
    for epoch in range(100):
        for d in (ds, plain, again):
            d.set_epoch(epoch)
        for i in range(len(eps)):
            a, b, c = ds[i], plain[i], again[i]
            for k in ("state", "images", "actions", "is_pad"):
                assert torch.equal(a[k], b[k]), k
            assert torch.equal(a["forces"], c["forces"])  # the same draw
            if ds.dropped(i):
                assert torch.equal(a["forces"], torch.zeros(5))
                dropped += 1
                changed += int(b["forces"].abs().sum() > 0)  # (the synthetic forces are 0 N at the ends)
            else:
                assert torch.equal(a["forces"], b["forces"])
                kept += 1
    # 400 draws of p = 0.25: the binomial's 99.99 % range is 72..130 (a fixed draw: the seed decides it)
    assert 72 <= dropped <= 130 and dropped + kept == 400 and changed > 0.8 * dropped, (dropped, changed)
    with pytest.raises(ValueError, match="validation"):
        ChunkDataset(eps, ("front",), TINY.chunk, fixed_steps=4, force_dropout=0.25)
    with pytest.raises(ValueError, match="force_dropout"):
        TrainConfig(force_dropout=1.5)
    with pytest.raises(ValueError, match="Haptic-ACT"):  # ACT ignores the forces: a P there is a mistake
        PolicyConfig(dataclasses.replace(TINY, haptic=False), TrainConfig(force_dropout=0.5))
    base = TrainConfig(epochs=1, batch_size=2, val_fraction=0.0, device="cpu", force_dropout=0.5)
    with_dropout = train(None, tmp_path, PolicyConfig(TINY, base), progress=False, episodes=eps)
    without = train(None, tmp_path / "plain", PolicyConfig(TINY, dataclasses.replace(base, force_dropout=0.0)),
                    progress=False, episodes=eps)
    assert with_dropout.history[0]["recon"] != pytest.approx(without.history[0]["recon"], rel=1e-4)  # it reached
    import json

    assert json.loads((tmp_path / "config.json").read_text())["train"]["force_dropout"] == 0.5
    with pytest.raises(ValueError, match="force_dropout 0.5"):
        train(None, tmp_path, PolicyConfig(TINY, dataclasses.replace(base, epochs=2, force_dropout=0.0)),
              resume=True, progress=False, episodes=eps)
    with pytest.raises(ValueError, match="batch size 2, not the requested 3"):  # another batch: another training
        train(None, tmp_path, PolicyConfig(TINY, dataclasses.replace(base, epochs=2, batch_size=3)),
              resume=True, progress=False, episodes=eps)


def test_checkpoint_round_trip_gives_identical_actions(tmp_path):
    torch.manual_seed(0)
    ep = synthetic_episode()
    cfg = PolicyConfig(TINY, TrainConfig())
    policy = ACTPolicy(TINY, normalization_stats([ep])).eval()
    b = batch_of(ChunkDataset([ep], ("front",), TINY.chunk, fixed_steps=3), range(3))
    before = policy.predict(b["state"], b["images"], b["forces"])
    save_checkpoint(tmp_path / "c.pt", policy, cfg, epoch=0)
    loaded, cfg2, meta = load_checkpoint(tmp_path / "c.pt")
    assert cfg2 == cfg and meta["epoch"] == 0
    torch.testing.assert_close(loaded.predict(b["state"], b["images"], b["forces"]), before, rtol=0, atol=0)
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(Exception):
        load_checkpoint(tmp_path / "bad.pt")


def test_overfits_one_short_episode(tmp_path):
    ep = synthetic_episode(n=40)
    cfg = PolicyConfig(dataclasses.replace(TINY, dropout=0.0),
                       TrainConfig(lr=1e-3, lr_backbone=1e-3, batch_size=8, epochs=60, kl_weight=1e-2,
                                   val_fraction=0.0, checkpoint_every=1000, seed=0, device="cpu"))
    r = train(None, tmp_path, cfg, progress=False, episodes=[ep] * 8)
    first, last = r.history[0]["recon"], min(h["recon"] for h in r.history[-5:])
    assert last < first / 10, (first, last)
    assert (tmp_path / "last.pt").exists() and (tmp_path / "history.json").exists()


@pytest.mark.parametrize("force_dropout", [0.0, 0.5])
def test_resume_is_exact(tmp_path, force_dropout):
    ep = synthetic_episode(n=30)
    base = TrainConfig(lr=1e-3, batch_size=4, epochs=2, val_fraction=0.0, checkpoint_every=1, device="cpu",
                       force_dropout=force_dropout)
    train(None, tmp_path, PolicyConfig(TINY, base), progress=False, episodes=[ep] * 4)
    r = train(None, tmp_path, PolicyConfig(TINY, dataclasses.replace(base, epochs=4)), resume=True, progress=False,
              episodes=[ep] * 4)
    assert [h["epoch"] for h in r.history] == [0, 1, 2, 3]
    # exact: the same losses and weights as 4 epochs in one go (batch order, CVAE noise, dropout and AdamW's state
    # all continue where they stopped)
    whole = train(None, tmp_path / "whole", PolicyConfig(TINY, dataclasses.replace(base, epochs=4)), progress=False,
                  episodes=[ep] * 4)
    for a, b in zip(whole.history, r.history):
        assert a == pytest.approx(b, rel=1e-6, abs=1e-9), (a, b)
    w_whole = torch.load(tmp_path / "whole" / "last.pt", weights_only=False)["state_dict"]
    w_resumed = torch.load(tmp_path / "last.pt", weights_only=False)["state_dict"]
    for k, v in w_whole.items():
        torch.testing.assert_close(w_resumed[k], v, rtol=1e-6, atol=1e-7, msg=k)
    with pytest.raises(ValueError, match="model configuration"):
        train(None, tmp_path, PolicyConfig(dataclasses.replace(TINY, hidden=32), dataclasses.replace(base, epochs=5)),
              resume=True, progress=False, episodes=[ep] * 4)


def test_temporal_ensembling_and_chunk_execution(tmp_path, monkeypatch):
    ep = synthetic_episode()
    save_checkpoint(tmp_path / "c.pt", ACTPolicy(TINY, normalization_stats([ep])), PolicyConfig(TINY), epoch=0)
    chunks = [np.full((10, 13), float(k)) + np.arange(10)[:, None] * 100 for k in range(5)]
    # chunk k predicts, for step k + i, the value k + 100 i.

    def scripted_query(self, q, f, images):
        return chunks[self._step - 1]

    monkeypatch.setattr(PolicyRunner, "query", scripted_query)
    r = PolicyRunner(tmp_path / "c.pt", InferenceConfig(ensemble_m=0.5, device="cpu"))
    obs = (ep.q[0], ep.forces[0], {"front": ep.images["front"][0]})
    out = [r.act(*obs)[0] for _ in range(3)]
    w = np.exp(-0.5 * np.arange(3))
    # Step 2 averages chunk 0's third action (200), chunk 1's second (101) and chunk 2's first (2).
    assert out[2] == pytest.approx((w * [200, 101, 2]).sum() / w.sum())
    assert out[0] == 0.0
    r = PolicyRunner(tmp_path / "c.pt", InferenceConfig(query_every=2, device="cpu"))
    out = [r.act(*obs)[0] for _ in range(4)]
    assert out == [0.0, 100.0, 2.0, 102.0]  # query at steps 0 and 2, play each chunk's first two actions


def test_training_refuses_demonstrations_of_another_task_variant(tmp_path):
    """--task fragile on pick_place demonstrations is an error that names the files and the way out; episodes that
    name no variant (the real robot, free-text tasks) pass, and the drawn task's record wins over the name."""
    from policy.act.train import check_task

    ep = synthetic_episode(n=20)
    drawn = dataclasses.replace(ep, path=Path("demo-007.mcap"), task="pick the block",
                                metadata={"task": {"variant": "fragile", "break_force_n": "2.1"}})
    real = dataclasses.replace(ep, task="pick the block")
    assert (ep.variant, drawn.variant, real.variant) == ("pick_place", "fragile", None)
    check_task([drawn, real], "fragile")
    cfg = PolicyConfig(TINY, TrainConfig(epochs=1, val_fraction=0.0, device="cpu"), task="heavy")
    with pytest.raises(ValueError, match=r"2 of 3 episodes are of task fragile/pick_place, not --task heavy "
                                         r"\(synthetic, demo-007.mcap\); train with --task fragile"):
        train(None, tmp_path, cfg, progress=False, episodes=[ep, drawn, real])
    assert not (tmp_path / "last.pt").exists()
