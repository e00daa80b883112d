"""Noise-injected demonstrations (DART, policy.scripted `closure_noise`): the closure sent carries a seeded,
slowly varying offset while the hand closes; the demonstrator regulates on the force it makes; its intended
set-point is recorded as the label (/demo/expert_action) and is what training reads."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from policy.collect import CollectConfig, collect
from policy.dataset import DatasetConfig, load_episode
from policy.rollout import RolloutConfig, ScriptedController, run_episode
from policy.scripted import PHASES, ScriptedConfig, ScriptedPickPlace
from policy.study import BUDGETS, StudyConfig, _collect
from teleserver.recording import topics as T
from teleserver.recording.reader import read_recording
from teleserver.robot import inspire_hand
from teleserver.sim.scene import BlockSpec, SceneConfig
from teleserver.sim.task import TaskConfig

FRAGILE = TaskConfig(variant="fragile")
N_ARM = 7
STROKE = np.array([inspire_hand.THUMB_PITCH_RANGE[1], *([inspire_hand.FINGER_PROXIMAL_RANGE[1]] * 4)])


class _Trace(ScriptedController):
    """Keeps, per step, the phase, the set-point sent and the label."""

    def reset(self, block, task=None):
        super().reset(block, task)
        self.rows: list[tuple[str, np.ndarray, np.ndarray]] = []

    def act(self, obs):
        a = super().act(obs)
        self.rows.append((self.demo.phase, np.array(a), np.array(self.demo.intended)))
        return a


def _trace(seed: int, noise: float) -> tuple[_Trace, object]:
    ctl = _Trace(ScriptedConfig(closure_noise=noise), FRAGILE)
    ep = run_episode(seed, ctl, RolloutConfig(task=FRAGILE, cameras=()))
    return ctl, ep


def test_the_noise_moves_the_closure_sent_not_the_label_seeded_by_the_episode():
    ctl, _ = _trace(3, 0.02)
    offsets = {}
    for phase, sent, label in ctl.rows:
        assert np.array_equal(sent[:N_ARM + 1], label[:N_ARM + 1]), phase  # the arm and the thumb's yaw: never
        off = (sent[N_ARM + 1:] - label[N_ARM + 1:]) / STROKE  # per hand DoF, a fraction of its stroke
        offsets.setdefault(phase, []).append(off)
    for phase in ("approach", "reach", "release", "retreat"):
        assert np.abs(offsets[phase]).max() < 1e-12, phase  # no noise before the grasp nor after it
    close = np.array(offsets["close"])  # (steps, 5)
    unclipped = np.all(np.abs(close - close[:, :1]) < 1e-9, axis=1)
    assert unclipped.mean() > 0.5  # one offset for every finger (unless a finger meets its limit)
    sd = close[unclipped, 0].std()
    assert 0.004 < sd < 0.04, sd  # the process's sd is 0.02 (one 1 s phase at a 0.3 s correlation time)
    # after the close it decays: the lift starts from the close's last offset and shrinks
    lift = np.abs(np.array(offsets["lift"])[:, 0])
    assert lift[-1] < 0.2 * max(lift[0], 1e-6) + 1e-6
    # the same episode seed, the same noise; another seed, other noise
    again, _ = _trace(3, 0.02)
    assert all(np.array_equal(a[1], b[1]) for a, b in zip(ctl.rows, again.rows))
    other, _ = _trace(4, 0.02)
    theirs = [(s[N_ARM + 1:] - lab[N_ARM + 1:]) / STROKE for p, s, lab in other.rows if p == "close"]
    assert not np.allclose(np.array(offsets["close"])[:20], theirs[:20])


def test_without_noise_the_label_is_what_is_sent_and_nothing_extra_is_recorded(tmp_path):
    ctl, ep = _trace(3, 0.0)
    assert ep.result.success
    assert all(np.array_equal(s, lab) for _, s, lab in ctl.rows) and ctl.label is None
    cfg = CollectConfig(1, 3, RolloutConfig(task=FRAGILE, camera_size=(48, 64)))
    summary = collect(tmp_path, cfg, log=lambda s: None)
    rec = read_recording(tmp_path / summary["rows"][0]["file"])
    assert not rec.topic(T.EXPERT_ACTION.name) and rec.topic(T.SETPOINT.name)


def _closing(demo: ScriptedPickPlace) -> int:
    """The first control step of the close phase."""
    t_close = demo._bounds[[p for p, _ in PHASES].index("close")]
    return int(np.ceil(t_close / demo.task.dt))


@pytest.mark.parametrize("noise", [0.0, 0.02])
def test_with_noise_the_demonstrator_eases_off_a_finger_pressing_too_hard(noise):
    demo = ScriptedPickPlace(ScriptedConfig(closure_noise=noise), FRAGILE)
    task = FRAGILE.episode(3)
    demo.reset(BlockSpec.sample(3, SceneConfig().block), task=task)
    target = ScriptedConfig().fragile_fraction * task.break_force_n / 3
    k0 = _closing(demo)
    q = np.zeros(13)
    for k in range(k0 + 10):  # close for 10 steps with no force felt: every finger closes
        demo.act(k, q, np.zeros(5))
    closed = demo.intended[N_ARM + 2].copy()  # the index finger
    demo.act(k0 + 10, q, np.array([0.0, 1.2 * target, 0, 0, 0]))  # over the target, under the backoff ratio: hold
    assert demo.intended[N_ARM + 2] == pytest.approx(closed, abs=1e-12)
    demo.act(k0 + 11, q, np.array([0.0, 1.5 * target, 0, 0, 0]))  # over backoff_ratio x the target
    if noise:
        assert demo.intended[N_ARM + 2] < closed - 1e-4  # it opens (the label a policy learns to recover by)
    else:
        assert demo.intended[N_ARM + 2] == pytest.approx(closed, abs=1e-12)  # noise-free: it never opens


def test_a_noisy_demonstration_trains_on_its_labels(tmp_path):
    cfg = CollectConfig(1, 3, RolloutConfig(task=FRAGILE, camera_size=(48, 64)), ScriptedConfig(closure_noise=0.02))
    summary = collect(tmp_path, cfg, log=lambda s: None)
    assert summary["config"]["scripted"]["closure_noise"] == 0.02
    path = tmp_path / summary["rows"][0]["file"]
    rec = read_recording(path)
    sent = np.array([m.data["q"] for m in rec.topic(T.SETPOINT.name)])
    labels = np.array([m.data["q"] for m in rec.topic(T.EXPERT_ACTION.name)])
    assert sent.shape == labels.shape and np.abs(sent - labels).max() > 1e-3
    ep = load_episode(path, DatasetConfig(cameras=("front",), image_size=(48, 64)))
    # one set-point and one label per control step, on the same stamps: the dataset's actions are the labels
    assert np.allclose(ep.actions, labels[:len(ep.actions)]) and not np.allclose(ep.actions, sent[:len(ep.actions)])


def test_the_study_collects_with_the_noise_and_never_swaps_the_demonstrations_of_a_trained_study(tmp_path):
    cfg = StudyConfig(**(BUDGETS["tiny"] | {"task": "fragile", "demos": 1, "closure_noise": 0.02}))
    files = _collect(tmp_path, cfg, lambda s: None)
    assert len(files) == 1 and read_recording(files[0]).topic(T.EXPERT_ACTION.name)
    done = json.loads((tmp_path / "demos" / "part-0" / "summary.json").read_text())
    assert done["config"]["scripted"]["closure_noise"] == 0.02 and "--closure-noise" in done["command"]
    assert _collect(tmp_path, cfg, lambda s: None) == files  # done: not collected again
    (tmp_path / "ckpt" / "act-s0").mkdir(parents=True)
    (tmp_path / "ckpt" / "act-s0" / "last.pt").write_bytes(b"")
    with pytest.raises(ValueError, match="closure noise 0.02.*another folder"):
        _collect(tmp_path, StudyConfig(**(BUDGETS["tiny"] | {"task": "fragile", "demos": 1})), lambda s: None)
    with pytest.raises(ValueError, match="closure_noise"):
        ScriptedConfig(closure_noise=0.5)


def test_a_study_of_one_model_then_of_both_trains_only_the_missing_one(tmp_path):
    """--models: a screening run trains one model; the same study run again with both adds the other."""
    from policy.study import _train_all

    cfg = StudyConfig(**(BUDGETS["tiny"] | {"task": "fragile", "models": ("haptic-act",)}))
    files = _collect(tmp_path, cfg, lambda s: None)
    ckpts, names = _train_all(files, tmp_path, cfg, lambda s: None, {})
    assert names == ["haptic-act"] and [p.parent.name for p in ckpts] == ["haptic-act-s0"]
    assert not (tmp_path / "ckpt" / "act-s0").exists()
    stamp = ckpts[0].stat().st_mtime_ns
    ckpts, names = _train_all(files, tmp_path, replace(cfg, models=("act", "haptic-act")), lambda s: None, {})
    assert names == ["act", "haptic-act"] and (tmp_path / "ckpt" / "act-s0" / "last.pt").exists()
    assert ckpts[1].stat().st_mtime_ns == stamp  # finished: skipped, not trained again
    with pytest.raises(ValueError, match="models must be"):
        replace(cfg, models=("act", "act"))
    with pytest.raises(ValueError, match="models must be"):
        replace(cfg, models=("diffusion",))
