"""`policy eval --arm scripted` (policy.rollout.ScriptedArmController): a policy's hand on the scripted
demonstrator's arm. The arm is the demonstrator's to the last set-point, the hand the policy's, and the rollouts are
cached apart from those of the policy's own arm."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from policy.rollout import RolloutConfig, ScriptedArmController, ScriptedController, run_episode
from policy.scripted import HAND, ScriptedConfig
from teleserver.sim.task import TaskConfig

FRAGILE = TaskConfig(variant="fragile")
ROLLOUT = RolloutConfig(task=FRAGILE, cameras=())
SEED = 1000


class _Spy(ScriptedController):
    """A stand-in policy (the demonstrator with its grasp point 5 cm too high: its hand closes beside the block,
    which it never lifts) that keeps every set-point it returned."""

    name = "stand-in"
    needs_images = False

    def __init__(self) -> None:
        super().__init__(ScriptedConfig(grasp_point=(-0.075, 0.075, 0.13)), FRAGILE, ROLLOUT.scene())
        self.sent: list[np.ndarray] = []

    def act(self, obs) -> np.ndarray:
        self.sent.append(np.asarray(super().act(obs), dtype=float))
        return self.sent[-1]


def test_the_arm_is_the_demonstrators_and_the_hand_the_policys():
    alone = run_episode(SEED, _Spy(), ROLLOUT)
    assert not alone.result.success and alone.result.events.lift is None, alone.result.reason
    demo = run_episode(SEED, ScriptedController(ScriptedConfig(), FRAGILE, ROLLOUT.scene()), ROLLOUT)
    spy = _Spy()
    ctl = ScriptedArmController(spy, ScriptedConfig(), FRAGILE, ROLLOUT.scene())
    assert ctl.name == "stand-in"
    ep = run_episode(SEED, ctl, ROLLOUT)
    # the demonstrator's arm depends on nothing measured: the same joints as in its own run, step for step
    np.testing.assert_allclose(ep.actions[:, :7], demo.actions[:, :7], atol=1e-9)
    np.testing.assert_allclose(ep.actions[:, HAND], np.array(spy.sent)[:, HAND], atol=1e-9)
    assert ep.result.success, ep.result.reason  # the stand-in's hand grasps once the arm takes it to the block


def test_policy_eval_arm_scripted_is_keyed_apart_and_said_in_the_report(tmp_path):
    torch = pytest.importorskip("torch")
    from policy.evaluate import EvalConfig, evaluate
    from tests.test_dagger import _tiny_checkpoint

    torch.set_num_threads(1)
    ckpt, _, _ = _tiny_checkpoint(tmp_path)
    cfg = EvalConfig(episodes=1, seed=SEED, camera_size=(48, 64), device="cpu", task="fragile", scripted=False,
                     resume=True, arm="scripted")
    report = evaluate([ckpt], ["tiny"], tmp_path / "eval", cfg)
    cache = tmp_path / "eval" / "rollouts" / "tiny.jsonl"
    (row,) = [json.loads(line) for line in cache.read_text().splitlines()]
    assert row["key"]["arm"] == "scripted"
    assert "--arm scripted" in Path(report["markdown_path"]).read_text()
    # the policy's own arm: rolled out again, not read back from the scripted arm's row (and no "arm" in its key,
    # so the caches from before the option still match)
    report = evaluate([ckpt], ["tiny"], tmp_path / "eval", dataclasses.replace(cfg, arm="policy"))
    rows = [json.loads(line) for line in cache.read_text().splitlines()]
    assert len(rows) == 2 and "arm" not in rows[1]["key"]
    assert "--arm scripted" not in Path(report["markdown_path"]).read_text()
    with pytest.raises(ValueError, match="arm must be 'policy' or 'scripted', got 'both'"):
        EvalConfig(arm="both")
