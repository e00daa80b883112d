"""Noise-injected demonstrations (DART, policy.scripted `closure_noise`): the closure sent carries a seeded,
slowly varying offset while the hand closes; the demonstrator regulates on the force it makes; its intended
set-point is recorded as the label (/demo/expert_action) and is what training reads."""

from __future__ import annotations

import importlib.util
import json
from dataclasses import replace
from pathlib import Path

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
ROOT = Path(__file__).resolve().parents[1]
SUCCEEDS = 5  # a fragile seed whose noise-injected demonstration (0.02) succeeds
N_ARM = 7
STROKE = np.array([inspire_hand.THUMB_PITCH_RANGE[1], *([inspire_hand.FINGER_PROXIMAL_RANGE[1]] * 4)])


def _noisy(noise: float = 0.02) -> ScriptedConfig:
    return ScriptedConfig.noise_injected(noise)


class _Trace(ScriptedController):
    """Keeps, per step, the phase, the close's progress, the set-point sent, the expert action and the offset."""

    def reset(self, block, task=None):
        super().reset(block, task)
        self.rows: list[tuple[str, float, np.ndarray, np.ndarray, float]] = []

    def act(self, obs):
        a = super().act(obs)
        d = self.demo
        i, u = d._phase_at((obs.step + 1) * d.task.dt)
        self.rows.append((d.phase, u, np.array(a), np.array(d.expert_action), d.offset))
        return a


def _trace(seed: int, noise: float) -> tuple[_Trace, object]:
    ctl = _Trace(_noisy(noise), FRAGILE)
    ep = run_episode(seed, ctl, RolloutConfig(task=FRAGILE, cameras=()))
    return ctl, ep


def test_the_noise_moves_the_closure_sent_not_the_expert_action_seeded_by_the_episode():
    ctl, _ = _trace(3, 0.02)
    until = ScriptedConfig().closure_noise_until
    lim = ctl.demo._ik.max_hand_step
    prev = None
    for phase, u, sent, expert, offset in ctl.rows:
        assert np.array_equal(sent[:N_ARM + 1], expert[:N_ARM + 1]), phase  # the arm and the thumb's yaw: never
        off = (sent[N_ARM + 1:] - expert[N_ARM + 1:]) / STROKE  # per hand DoF, a fraction of its stroke
        if phase != "close" or u >= 1.0:
            assert offset == 0.0, (phase, u)  # no noise before the close nor after it: the lift starts without
        if phase in ("lift", "carry", "lower") and prev is not None:
            assert np.allclose(off, 0.0, atol=1e-12), phase  # the expert's hand is the hand sent again
        if phase == "close" and u < until and abs(offset) > 1e-3:
            # one offset for every finger (unless a finger meets its limit), the process's but for the rate limit
            common = np.median(off)
            assert (np.abs(off - common) < 1e-9).sum() >= 3, off
            assert abs(common - offset) <= 2 * (lim[1:] / STROKE).max(), (common, offset)
        if prev is not None:  # the expert action's hand moves as a set-point can: within the IK's rate limit
            assert np.all(np.abs(expert[N_ARM:] - prev[N_ARM:]) <= lim + 1e-9), phase
        prev = expert
    drawn = np.array([o for p, u, *_, o in ctl.rows if p == "close" and u < until])
    assert 0.004 < drawn.std() < 0.04, drawn.std()  # the process's sd is 0.02 (0.6 s at a 0.3 s correlation)
    fading = [abs(o) for p, u, *_, o in ctl.rows if p == "close" and u >= until]
    assert fading[-1] < 0.05 * max(fading[0], 1e-6) + 1e-9  # faded out by the close's end
    # the same episode seed, the same noise; another seed, other noise
    again, _ = _trace(3, 0.02)
    assert all(np.array_equal(a[2], b[2]) for a, b in zip(ctl.rows, again.rows))
    other, _ = _trace(4, 0.02)
    theirs = np.array([o for p, u, *_, o in other.rows if p == "close" and u < until])
    assert not np.allclose(drawn[:20], theirs[:20])


def test_without_noise_the_label_is_what_is_sent_and_nothing_extra_is_recorded(tmp_path):
    ctl, ep = _trace(3, 0.0)
    assert ep.result.success
    assert all(np.array_equal(s, e) for _, _, s, e, _ in ctl.rows) and ctl.expert_action is None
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
    demo = ScriptedPickPlace(_noisy(noise), FRAGILE)
    task = FRAGILE.episode(3)
    demo.reset(BlockSpec.sample(3, SceneConfig().block), task=task)
    target = ScriptedConfig().fragile_fraction * task.break_force_n / 3
    k0 = _closing(demo)
    q = np.zeros(13)
    for k in range(k0 + 10):  # close for 10 steps with no force felt: every finger closes
        demo.act(k, q, np.zeros(5))
    closed = demo.expert_action[N_ARM + 2].copy()  # the index finger
    demo.act(k0 + 10, q, np.array([0.0, 1.2 * target, 0, 0, 0]))  # over the target, under the backoff ratio: hold
    assert demo.expert_action[N_ARM + 2] == pytest.approx(closed, abs=1e-12)
    demo.act(k0 + 11, q, np.array([0.0, 1.5 * target, 0, 0, 0]))  # over backoff_ratio x the target
    if noise:
        assert demo.expert_action[N_ARM + 2] < closed - 1e-4  # it opens (what a policy learns to recover by)
    else:
        assert demo.expert_action[N_ARM + 2] == pytest.approx(closed, abs=1e-12)  # noise-free: it never opens


def test_a_noisy_demonstration_trains_on_its_expert_actions_and_never_beside_noise_free_ones(tmp_path):
    from policy.act.train import check_demonstrators
    from policy.dataset import load_episodes

    rollout = RolloutConfig(task=FRAGILE, camera_size=(48, 64))
    summary = collect(tmp_path / "noisy", CollectConfig(1, SUCCEEDS, rollout, _noisy()), log=lambda s: None)
    assert summary["successes"] == 1 and summary["config"]["scripted"]["closure_noise"] == 0.02
    path = tmp_path / "noisy" / summary["rows"][0]["file"]
    rec = read_recording(path)
    sent = np.array([m.data["q"] for m in rec.topic(T.SETPOINT.name)])
    experts = np.array([m.data["q"] for m in rec.topic(T.EXPERT_ACTION.name)])
    assert sent.shape == experts.shape and np.abs(sent - experts).max() > 1e-3
    dcfg = DatasetConfig(cameras=("front",), image_size=(48, 64))
    (ep,) = load_episodes(tmp_path / "noisy", dcfg)  # a success: training keeps it
    # one set-point and one expert action per control step, on the same stamps: training learns the latter
    n = len(ep.actions)
    assert np.allclose(ep.actions, experts[:n]) and not np.allclose(ep.actions, sent[:n])
    assert np.array_equal(ep.actions, load_episode(path, dcfg).actions)
    collect(tmp_path / "plain", CollectConfig(1, SUCCEEDS, rollout), log=lambda s: None)
    # scripts/demo_recoveries.py (the figures in docs/policy.md): recoveries in the noisy one only
    spec = importlib.util.spec_from_file_location("demo_recoveries", ROOT / "scripts" / "demo_recoveries.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    noisy, plain = script.recoveries(tmp_path / "noisy"), script.recoveries(tmp_path / "plain")
    assert noisy["episodes"] == plain["episodes"] == 1 and noisy["close_steps"] == 50
    assert noisy["with_opening"] == 1 and noisy["opening_median"] >= 1 and plain["with_opening"] == 0
    both = load_episodes([tmp_path / "noisy", tmp_path / "plain"], dcfg)
    check_demonstrators(both[:1])
    with pytest.raises(ValueError, match="behave differently.*backoff_ratio 1.3, fragile_preshape 0.5: 1"
                                         ".*backoff_ratio None, fragile_preshape 0.5: 1"):
        check_demonstrators(both)


def test_the_study_collects_with_the_noise_and_never_swaps_the_demonstrations_of_a_trained_study(tmp_path):
    from policy.study import study

    tiny = BUDGETS["tiny"] | {"task": "fragile", "demos": 1}
    cfg = StudyConfig(**(tiny | {"closure_noise": 0.02}))
    files = _collect(tmp_path, cfg, lambda s: None)
    assert len(files) == 1 and read_recording(files[0]).topic(T.EXPERT_ACTION.name)
    done = json.loads((tmp_path / "demos" / "part-0" / "summary.json").read_text())
    assert done["config"]["scripted"]["closure_noise"] == 0.02 and "--closure-noise" in done["command"]
    assert done["config"]["scripted"]["backoff_ratio"] == 1.3
    assert _collect(tmp_path, cfg, lambda s: None) == files  # done: not collected again
    # no checkpoint yet: another noise collects the part again, with that noise
    other = StudyConfig(**(tiny | {"closure_noise": 0.01}))
    files = _collect(tmp_path, other, lambda s: None)
    assert json.loads((tmp_path / "demos" / "part-0" / "summary.json").read_text())["config"]["scripted"][
        "closure_noise"] == 0.01 and len(files) == 1
    # another number of demonstrations: the part holds other seeds, collected again
    more = StudyConfig(**(tiny | {"closure_noise": 0.01, "demos": 2}))
    files = _collect(tmp_path, more, lambda s: None)
    assert [r["seed"] for r in json.loads((tmp_path / "demos" / "part-0" / "summary.json").read_text())["rows"]] == [
        0, 1] and len(files) == 2
    (tmp_path / "ckpt" / "act-s0").mkdir(parents=True)
    (tmp_path / "ckpt" / "act-s0" / "last.pt").write_bytes(b"")
    (tmp_path / "study.json").write_text("the record")
    for refused in (StudyConfig(**(tiny | {"demos": 2})), StudyConfig(**(tiny | {"task": "heavy", "closure_noise": 0.01,
                                                                              "demos": 2})),
                    StudyConfig(**(tiny | {"closure_noise": 0.01}))):  # the same but 1 demonstration
        with pytest.raises(ValueError, match=r"closure noise 0.01 and pre-shape 0.5 \(seeds 0..1\).*another folder"):
            study(tmp_path, refused, log_fn=lambda s: None)
    assert (tmp_path / "study.json").read_text() == "the record"  # refused before anything was written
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


class _Skips(ScriptedController):
    """A noise-injected demonstrator whose expert action is missing at the given steps (a file cut short after
    its last set-point, or a broken one)."""

    def __init__(self, missing: set[int]) -> None:
        super().__init__(_noisy(), FRAGILE)
        self.missing, self._k = missing, -1

    def act(self, obs):
        self._k = obs.step
        return super().act(obs)

    @property
    def expert_action(self):
        return None if self._k in self.missing else super().expert_action


@pytest.mark.parametrize("where", ["last", "middle"])
def test_a_file_missing_an_expert_action_ends_before_it_or_is_refused(tmp_path, where):
    from policy.dataset import EpisodeError
    from policy.rollout import EpisodeRecorder

    rollout = RolloutConfig(task=FRAGILE, camera_size=(48, 64))
    steps = FRAGILE.steps
    rec = EpisodeRecorder(tmp_path, rollout, operator_id="scripted")
    try:
        ep = run_episode(SUCCEEDS, _Skips({steps - 1} if where == "last" else {100}), rollout, rec)
    finally:
        rec.close()
    dcfg = DatasetConfig(cameras=("front",), image_size=(48, 64))
    if where == "middle":
        with pytest.raises(EpisodeError, match="not stamped as the set-points"):
            load_episode(ep.path, dcfg)
        return
    data = load_episode(ep.path, dcfg)
    experts = np.array([m.data["q"] for m in read_recording(ep.path).topic(T.EXPERT_ACTION.name)])
    assert len(experts) == steps - 1 and len(data.actions) == steps - 1  # the step without one is left out
    assert np.allclose(data.actions, experts)
