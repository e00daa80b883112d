"""DAgger in lockstep (policy.dagger): the scripted demonstrator takes over a policy's grasp that goes wrong, the
rollouts are recorded with what drove each step, and a fine-tuning round trains on the expert's steps only."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from policy.act.config import PolicyConfig, TrainConfig  # noqa: E402
from policy.act.train import train  # noqa: E402
from policy.dagger import CorrectConfig, TakeoverConfig, TakeoverController, correct  # noqa: E402
from policy.dataset import DatasetConfig, load_episodes  # noqa: E402
from policy.rollout import RolloutConfig, ScriptedController, run_episode  # noqa: E402
from policy.scripted import ScriptedConfig  # noqa: E402
from teleserver.sim.task import TaskConfig  # noqa: E402
from tests.test_act_model import TINY, synthetic_episode  # noqa: E402

torch.set_num_threads(1)
TASK = TaskConfig(variant="fragile")
ROLLOUT = RolloutConfig(task=TASK, cameras=("front",), camera_size=(48, 64))


class _Stand(ScriptedController):
    """A stand-in for a trained policy: the scripted demonstrator configured to go wrong."""

    name = "stand-in"


class _NeverGrips(_Stand):
    """The demonstrator, its hand held as the reach leaves it (pre-shaped, short of the block)."""

    def act(self, obs) -> np.ndarray:
        a = super().act(obs)
        if self.demo.phase in ("approach", "reach"):
            self._open = a[7:].copy()
        a[7:] = self._open
        return a


@pytest.mark.parametrize("stand_in, seed, phase", [
    # its summed target 0.95 x the limit (the demonstrations': 0.6), so each finger ~0.32 x the limit;
    # alone: a peak of 4.5 N on a 2.68 N block, with the expert 2.0 N
    (ScriptedConfig(fragile_fraction=0.95), 1004, "close"),
    # it pre-shapes the hand 90 % closed in the reach (the demonstrations: 50 %), as the DART checkpoints break
    # the block before any close; alone: 9.7 N on a 2.38 N block, with the expert 1.8 N
    (ScriptedConfig(fragile_preshape=0.9), 1000, "reach"),
], ids=["squeezes-in-the-close", "closes-in-the-reach"])
def test_the_expert_takes_over_a_grasp_that_presses_too_hard_and_the_block_survives(stand_in, seed, phase):
    """Alone, the stand-in breaks the block; with the expert watching, it drives until a grasping finger presses
    over 1.3 x the expert's target before the lift, then the expert eases off and the block survives."""
    alone = run_episode(seed, _Stand(stand_in, TASK, ROLLOUT.scene()), ROLLOUT)
    assert alone.result.events.broke is not None, alone.result.reason
    ctl = TakeoverController(_Stand(stand_in, TASK, ROLLOUT.scene()), TakeoverConfig(), TASK, ROLLOUT.scene())
    ep = run_episode(seed, ctl, ROLLOUT)
    k = ctl.takeover_step
    assert ctl.reason == "pressing" and k is not None and k < alone.result.events.broke
    assert ctl.expert.phase_of(k) == phase
    target = ctl.expert.finger_target_n
    assert ep.forces_n[k, :3].max() > 1.3 * target  # the rule, on what the controller was shown
    watched = [j for j in range(k) if ctl.expert.phase_of(j) in ("reach", "close")]
    assert watched and all(ep.forces_n[j, :3].max() <= 1.3 * target for j in watched)  # the first such step
    np.testing.assert_allclose(ep.actions[:k], alone.actions[:k], atol=1e-9)  # the policy drove until then
    assert ep.result.events.broke is None, ep.result.reason


def test_the_expert_takes_over_a_hand_that_never_grips_as_the_lift_starts():
    seed = 1000
    ctl = TakeoverController(_NeverGrips(ScriptedConfig(), TASK, ROLLOUT.scene()), TakeoverConfig(), TASK,
                             ROLLOUT.scene())
    ep = run_episode(seed, ctl, ROLLOUT)
    k = ctl.takeover_step
    assert ctl.reason == "no grip"
    schedule = ctl.policy.demo  # the schedule as it was (the expert's own is delayed by its take-over)
    assert (schedule.phase_of(k - 1), schedule.phase_of(k)) == ("close", "lift")
    assert ctl.expert.phase_of(k) == "close" and ctl.restart == "close"  # the hand is at the grasp: close again
    assert ep.forces_n[:k, :3].max() < 0.05  # it never touched the block
    assert ep.forces_n[k:, :3].sum(1).max() > ctl.expert.finger_target_n  # the expert closed on it
    assert ep.result.events.lift is not None and ep.result.events.lift > k + 25  # and lifted it, late
    # the expert's first set-point continues the hand from where the policy left it (no jump to its own closure)
    assert np.abs(ep.actions[k, 7:] - ep.actions[k - 1, 7:]).max() < 0.05
    off = TakeoverController(_NeverGrips(ScriptedConfig(), TASK, ROLLOUT.scene()),
                             TakeoverConfig(grip_check=False), TASK, ROLLOUT.scene())
    run_episode(seed, off, ROLLOUT)
    assert off.takeover_step is None


def test_a_hand_that_grips_above_the_block_is_taken_over_and_reaches_again_before_closing():
    """The stand-in grasps 5 cm above the block (its grasp point off): no grip at the lift, the flange far from the
    grasp pose, so the expert reaches again from the stand-off, then closes and lifts (late: the episode ends
    before it places the block)."""
    seed = 1000
    high = ScriptedConfig(grasp_point=(-0.075, 0.075, 0.13))  # the block 5 cm lower in the hand than it should be
    ctl = TakeoverController(_Stand(high, TASK, ROLLOUT.scene()), TakeoverConfig(), TASK, ROLLOUT.scene())
    ep = run_episode(seed, ctl, ROLLOUT)
    k = ctl.takeover_step
    assert (ctl.reason, ctl.restart) == ("no grip", "reach")
    assert ctl.expert.grasp_offset_m(ep.q[k]) > 0.04
    assert ctl.expert.phase_of(k) == "reach" and ep.forces_n[:k, :3].max() < 0.05
    assert ep.forces_n[k:, :3].sum(1).max() > ctl.expert.finger_target_n
    assert ep.result.events.broke is None and ep.result.events.lift is not None and ep.result.events.lift > k + 75


def test_a_hand_closing_ahead_in_the_reach_is_taken_over_before_it_touches_the_block():
    """The leading rule (`--lead-limit`): a hand 0.3 rad ahead of the expert's pre-shape (policy margin: at pre-shape
    0.5 that breaks 50 of 50 blocks in the reach) is taken over the first step its lead passes 0.1 rad, before any
    finger touches; the force rule alone comes only after the impact (alone: broken in the reach)."""
    from policy.margin import PerturbedDemonstrator

    seed = 1000

    def ahead():
        stand = PerturbedDemonstrator(0.3, 0.0, ScriptedConfig(), TASK)
        stand.name = "stand-in"
        return stand

    alone = run_episode(seed, ahead(), ROLLOUT)
    assert alone.result.events.broke is not None and ahead().demo.phase_of(alone.result.events.broke) == "reach"
    forced = TakeoverController(ahead(), TakeoverConfig(), TASK, ROLLOUT.scene())
    late = run_episode(seed, forced, ROLLOUT)  # here: the force rule fires the step after the block broke
    assert forced.reason == "pressing" and late.result.events.broke is not None
    ctl = TakeoverController(ahead(), TakeoverConfig(lead_rad=0.1), TASK, ROLLOUT.scene())
    ep = run_episode(seed, ctl, ROLLOUT)
    k = ctl.takeover_step
    assert ctl.reason == "leading" and ctl.expert.phase_of(k - 1) == "reach" and k < forced.takeover_step
    lead = [np.mean(ep.actions[j, 8:13] - ctl.expert.reach_closure(j)[1:]) for j in range(k)]
    assert lead[-1] > 0.1 and all(x <= 0.1 for x in lead[:-1] if x is not None)  # the first step over the limit
    assert ep.forces_n[:k + 1, :3].max() < 0.05  # no finger had touched the block
    np.testing.assert_allclose(ep.actions[:k], alone.actions[:k], atol=1e-9)  # the stand-in drove until then
    # the expert's hand back on its pre-shape (as fast as the twin's joint speed limits let the thumb), then its
    # grasp: the block survives and is lifted
    after = [np.mean(ep.actions[j, 8:13] - ctl.expert.reach_closure(j)[1:]) for j in range(k, k + 6)]
    assert after[0] < lead[-1] - 0.05 and after[-1] < 0.01, after
    assert ep.result.events.broke is None and ep.result.events.lift is not None, ep.result.reason
    with pytest.raises(ValueError, match=r"lead_rad must be None or in \(0, 1\] rad, got 0"):
        TakeoverConfig(lead_rad=0)


def test_an_arm_off_the_experts_way_in_is_taken_over_and_the_expert_reaches_again():
    """The straying rule (`--stray-limit`): the stand-in of test_a_hand_that_grips_above_the_block_... (its grasp
    point 5 cm too high: it grips nothing) is taken over in the reach, the first step its grasp point lies over
    2 cm off the expert's way in (before any contact); the expert reaches again from the stand-off, grasps, lifts
    and places the block."""
    from policy.scripted import grasp_point_m, path_distance_m, reach_path_m

    seed = 1000
    high = ScriptedConfig(grasp_point=(-0.075, 0.075, 0.13))
    ctl = TakeoverController(_Stand(high, TASK, ROLLOUT.scene()), TakeoverConfig(stray_m=0.02), TASK,
                             ROLLOUT.scene())
    ep = run_episode(seed, ctl, ROLLOUT)
    k = ctl.takeover_step
    assert (ctl.reason, ctl.restart) == ("straying", "reach")
    schedule = ctl.policy.demo  # the stand-in's schedule (the expert's own is delayed by its take-over)
    assert schedule.phase_of(k - 1) == "reach" and ep.forces_n[:k + 1, :3].max() < 0.05  # before any contact
    path = reach_path_m(ep.block, TASK, ScriptedConfig(), ROLLOUT.scene())
    off = path_distance_m(np.array([grasp_point_m(a) for a in ep.actions[:k]]), path)
    reach = [j for j in range(k) if schedule.phase_of(j) == "reach"]
    assert off[reach[-1]] > 0.02 and all(off[j] <= 0.02 for j in reach[:-1])  # the first reach step over it
    assert ctl.expert.phase_of(k) == "reach" and ctl.expert.position(k)[1] < 0.05  # the reach from its start
    assert ep.result.success, ep.result.reason
    with pytest.raises(ValueError, match=r"stray_m must be None or in \(0, 0.2\] m, got 0.5"):
        TakeoverConfig(stray_m=0.5)


def _tiny_checkpoint(tmp_path):
    eps = [dataclasses.replace(synthetic_episode(n=40, seed=s), episode_id=f"demo-{s}", task="fragile")
           for s in range(2)]
    cfg = PolicyConfig(TINY, TrainConfig(epochs=1, batch_size=2, val_fraction=0.0, device="cpu"), task="fragile")
    train(None, tmp_path / "ckpt", cfg, progress=False, episodes=eps)
    return tmp_path / "ckpt" / "last.pt", cfg, eps


def test_corrected_rollouts_are_recorded_resumed_and_trained_on_the_experts_steps(tmp_path):
    ckpt, cfg, demos = _tiny_checkpoint(tmp_path)
    out = tmp_path / "corrections"
    logged: list[str] = []
    cc = CorrectConfig(episodes=1, seed=1000, camera_size=(48, 64), device="cpu")
    correct(ckpt, out, cc, log=logged.append)
    first = json.loads((out / "summary.json").read_text())["rows"]
    (out / "cut-short.mcap").write_bytes(b"not a finished episode")  # an interrupted episode's file
    summary = correct(ckpt, out, dataclasses.replace(cc, episodes=2), log=logged.append)
    assert not (out / "cut-short.mcap").exists()
    rows = summary["rows"]
    assert [r["seed"] for r in rows] == [1000, 1001] and rows[0] == first[0]  # the first kept, not run again
    assert sum("episode" in line for line in logged) == 2
    assert sorted(p.name for p in out.glob("*.mcap")) == sorted(r["file"] for r in rows)
    # a 1-epoch tiny model cannot grasp: the expert takes over every episode
    assert all(r["takeover"] in ("pressing", "no grip") for r in rows), rows
    assert summary["takeovers"] == 2
    assert summary["seconds"] == pytest.approx(sum(r["wall_s"] for r in rows), abs=0.1) and summary["seconds"] > 0
    eps = load_episodes(out, DatasetConfig(cameras=("front",), corrections=True))
    assert len(eps) == 2
    for ep, row in zip(sorted(eps, key=lambda e: e.metadata["sim"]["seed"]), rows):
        k = row["takeover_step"]
        assert ep.metadata["sim"]["seed"] == str(row["seed"])
        assert json.loads(ep.metadata["scripted"]["json"])["backoff_ratio"] == 1.3
        # the grid starts with the first camera frame: step i of the episode is grid index i - offset
        offset = 400 - len(ep)
        expected = np.arange(offset, 400) >= k
        np.testing.assert_array_equal(ep.expert, expected)
        assert set(ep.drivers[~ep.expert]) == {"policy"} and set(ep.drivers[ep.expert]) == {"operator"}
    # a DAgger round: fine-tuned from the checkpoint on the demonstrations and the corrections' expert steps
    tuned = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, corrections=True, init_from=str(ckpt)))
    train(None, tmp_path / "round1", tuned, progress=False, episodes=demos + eps)
    meta = json.loads((tmp_path / "round1" / "config.json").read_text())
    assert len(meta["meta"]["corrected_rollouts"]) == 2 and meta["train"]["init_from"] == str(ckpt)


def test_fine_tuning_starts_from_the_checkpoints_weights_and_normalisation(tmp_path):
    ckpt, cfg, demos = _tiny_checkpoint(tmp_path)
    base = torch.load(ckpt, map_location="cpu", weights_only=False)["state_dict"]
    other = [dataclasses.replace(synthetic_episode(n=40, seed=7), episode_id="other", task="fragile")]
    other[0].q[:] += 1.0  # other statistics: a training from scratch would normalise by them
    tc = dataclasses.replace(cfg.train, lr=1e-12, lr_backbone=1e-12, init_from=str(ckpt))
    train(None, tmp_path / "tuned", dataclasses.replace(cfg, train=tc), progress=False, episodes=other)
    tuned = torch.load(tmp_path / "tuned" / "last.pt", map_location="cpu", weights_only=False)["state_dict"]
    for name, w in base.items():
        torch.testing.assert_close(tuned[name], w, atol=1e-6, rtol=0, msg=name)
    meta = json.loads((tmp_path / "tuned" / "config.json").read_text())["meta"]
    np.testing.assert_allclose(meta["stats"]["state_mean"], base["state_mean"].numpy(), atol=1e-6)
    assert meta["weights_source"] == f"from {ckpt} (epoch 0)"
    wider = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, hidden=32), train=tc)
    with pytest.raises(ValueError, match="differs from the requested one in .*hidden"):
        train(None, tmp_path / "wider", wider, progress=False, episodes=other)


@pytest.mark.parametrize("args, text", [
    (["missing.pt"], "no checkpoint at missing.pt"),
    (["missing.pt", "--force-ratio", "9"], "force_ratio must be in [1, 5], got 9.0"),
    (["missing.pt", "--backoff-ratio", "4"], "backoff_ratio must be None or in (1, 3], got 4.0"),
    (["missing.pt", "--lead-limit", "2"], "lead_rad must be None or in (0, 1] rad, got 2.0"),
    (["missing.pt", "--preshape", "0.95"], "fragile_preshape must be in [0, 0.9] (of the way to closed), got 0.95"),
])
def test_bad_correct_options_are_one_clear_line(tmp_path, args, text):
    p = subprocess.run([sys.executable, "-m", "policy.cli", "correct", *args, "--out", str(tmp_path / "c")],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert p.returncode == 2, p.stderr
    assert text in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "c").exists()  # nothing written
