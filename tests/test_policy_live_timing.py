"""Latency-aware lockstep rollouts (InferenceConfig.obs_delay_steps / query_period_steps): the policy runs with the
live path's timing, each chunk answering an older observation and aligned to it, chunks at most at the worker's
rate. Checked on a real (small, untrained) checkpoint against the runner's own queries."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from policy.act.config import PolicyConfig, TrainConfig  # noqa: E402
from policy.act.inference import InferenceConfig, PolicyRunner  # noqa: E402
from policy.act.train import save_checkpoint  # noqa: E402
from tests.test_act_model import synthetic_episode  # noqa: E402
from tests.test_policy_fast import SMALL, _trained_like  # noqa: E402

STEPS = 40


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    cfg = dataclasses.replace(SMALL, cameras=("front",))
    path = tmp_path_factory.mktemp("ckpt") / "c.pt"
    save_checkpoint(path, _trained_like(cfg, seed=3), PolicyConfig(cfg, TrainConfig()), epoch=0)
    return path


@pytest.fixture(scope="module")
def episode():
    return synthetic_episode(n=STEPS, seed=8, size=SMALL.image_size)


def roll(runner: PolicyRunner, ep) -> tuple[np.ndarray, list[int]]:
    """The runner's actions over the episode, and which step's observation each query answered (its q)."""
    asked: list[int] = []
    query = runner.query

    def spy(q, forces, images):
        asked.append(next(t for t in range(STEPS) if np.array_equal(ep.q[t], q)))
        return query(q, forces, images)

    runner.query = spy
    runner.reset()
    actions = [runner.act(ep.q[t], ep.forces[t], {"front": ep.images["front"][t]}) for t in range(STEPS)]
    return np.array(actions), asked


def test_no_delay_and_a_query_every_step_is_the_lockstep_ensembling(checkpoint, episode):
    base = PolicyRunner(checkpoint, InferenceConfig(ensemble_m=0.01, device="cpu"))
    live = PolicyRunner(checkpoint, InferenceConfig(ensemble_m=0.01, device="cpu"))
    a, _ = roll(base, episode)

    def live_act(q, forces, images):  # the live path with the lockstep timing (which `act` runs the old way)
        k = live._step
        live._step += 1
        return live._act_live(k, q, forces, images)

    live.act = live_act
    b, asked = roll(live, episode)
    assert asked == list(range(STEPS))
    np.testing.assert_allclose(b, a, rtol=0, atol=1e-12)


def test_a_delayed_observation_is_answered_late_and_its_chunk_aligned_to_it(checkpoint, episode):
    d = 3
    runner = PolicyRunner(checkpoint, InferenceConfig(ensemble_m=None, device="cpu", obs_delay_steps=d))
    actions, asked = roll(runner, episode)
    assert asked == list(range(STEPS - d))  # at step k the observation of step k - d
    for k in range(d):  # before the first chunk: hold where the robot is
        np.testing.assert_array_equal(actions[k], episode.q[k])
    # chunk queue: at step k >= d the newest chunk answered observation k - d; its action index d is for now
    ref = PolicyRunner(checkpoint, InferenceConfig(device="cpu"))
    for k in (d, d + 5, STEPS - 1):
        t = k - d
        chunk = ref.query(episode.q[t], episode.forces[t], {"front": episode.images["front"][t]})
        np.testing.assert_allclose(actions[k], chunk[d], rtol=0, atol=1e-6)


def test_chunks_come_at_most_at_the_query_rate(checkpoint, episode):
    runner = PolicyRunner(checkpoint, InferenceConfig(ensemble_m=0.01, device="cpu"))
    runner.use_live_timing(obs_delay_s=0.04, query_hz=30.0)  # 2 steps old, a chunk every 50/30 steps at 50 FPS
    assert runner.config.obs_delay_steps == 2 and runner.config.query_period_steps == pytest.approx(50 / 30)
    _, asked = roll(runner, episode)
    steps_queried = [t + 2 for t in asked]
    assert len(asked) == int(np.ceil((STEPS - 2) / (50 / 30)))  # 23 in 38 steps, as 30 Hz in 0.76 s
    assert all(1 <= b - a <= 2 for a, b in zip(steps_queried, steps_queried[1:]))
    with pytest.raises(ValueError, match="query_period_steps"):
        InferenceConfig(query_period_steps=0.5)


def test_camera_frames_older_than_the_state(checkpoint, episode):
    """camera_delay_steps: a query answers the state and forces of step k - d with the frames of step k - d - dc,
    and its chunk is aligned to the state's step; none before both exist."""
    d, dc = 2, 3
    runner = PolicyRunner(checkpoint, InferenceConfig(ensemble_m=None, device="cpu"))
    runner.use_live_timing(obs_delay_s=0.04, query_hz=None, camera_age_s=0.06)
    assert (runner.config.obs_delay_steps, runner.config.camera_delay_steps) == (d, dc)
    frames: list[int] = []
    query = runner.query

    def spy(q, forces, images):  # which step's frame (the images' brightness encodes time)
        frames.append(int(np.flatnonzero((episode.images["front"] == images["front"]).all(axis=(1, 2, 3)))[0]))
        return query(q, forces, images)

    runner.query = spy
    actions, asked = roll(runner, episode)
    assert asked == list(range(dc, STEPS - d)) and frames == [t - dc for t in asked]
    for k in range(d + dc):  # hold until a frame that old exists
        np.testing.assert_array_equal(actions[k], episode.q[k])
    ref = PolicyRunner(checkpoint, InferenceConfig(device="cpu"))
    for k in (d + dc, STEPS - 1):
        t = k - d
        chunk = ref.query(episode.q[t], episode.forces[t], {"front": episode.images["front"][t - dc]})
        np.testing.assert_allclose(actions[k], chunk[d], rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="camera_delay_steps"):
        InferenceConfig(camera_delay_steps=-1)


def test_force_input_zero_tells_the_policy_0_n_and_changes_only_the_forces(checkpoint, episode):
    """The ablation of Haptic-ACT's force input (`policy eval --force-input zero`): the runner answers exactly as
    if the sensors read 0 N, which differs from what it answers to the measured forces."""
    assert PolicyRunner(checkpoint).cfg.model.haptic
    zero, _ = roll(PolicyRunner(checkpoint, InferenceConfig(ensemble_m=0.01, force_input="zero")), episode)
    measured = PolicyRunner(checkpoint, InferenceConfig(ensemble_m=0.01))
    fed_zeros, _ = roll(measured, dataclasses.replace(episode, forces=np.zeros_like(episode.forces)))
    np.testing.assert_array_equal(zero, fed_zeros)
    as_measured, _ = roll(measured, episode)
    assert np.abs(as_measured - zero).max() > 1e-4
    with pytest.raises(ValueError, match="force_input"):
        InferenceConfig(force_input="noise")
