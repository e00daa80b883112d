"""What the recording's own clock says, read back with the `mcap` package alone: the `/tf` rate whatever the
robot states' jitter (injected times), a lockstep episode's records all in simulated time, and the counts of
`episode_end` against the file's messages. No wall-clock timing: times are injected or simulated."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from teleproto.messages import RobotStateMsg
from teleserver.recording import topics as T
from teleserver.recording.recorder import Recorder, RecorderConfig
from teleserver.robot.robot import HOME, ROBOT
from teleserver.robot.urdf import to_urdf

T0_NS = 1_700_000_000 * 10**9


def read_mcap(path: str | Path):
    """(summary, [(topic, log_time_ns)], metadata, attachments) with the mcap package's seeking reader."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        msgs = [(ch.topic, m.log_time) for _, ch, m in reader.iter_messages(log_time_order=True)]
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        atts = list(reader.iter_attachments())
    return summary, msgs, meta, atts


def state(t_ns: int, k: int) -> RobotStateMsg:
    return RobotStateMsg(q=HOME, dq=np.zeros(13), motor_values=np.zeros(6), fingertip_forces=np.zeros(5),
                         state_t_ns=t_ns, t_ns=t_ns, seq=k)


def record_states(tmp_path: Path, times_ns: np.ndarray) -> str:
    r = Recorder(RecorderConfig(directory=tmp_path), dict, to_urdf(ROBOT))
    assert r.start(t_ns=int(times_ns[0])).ok
    for k, t in enumerate(times_ns):
        r.record(T.ROBOT_STATE, state(int(t), k), int(t))
    out = r.stop("success", t_ns=int(times_ns[-1]))
    r.close()
    assert out.ok and out.counters["dropped"] == 0
    return out.path


def jittered(rate_hz: float, seconds: float, jitter_ms: float, seed: int, gap_at_s: float | None = None):
    """A paced stream's times [ns]: k / rate plus uniform jitter of +- jitter_ms, optionally a 1 s silence."""
    rng = np.random.default_rng(seed)
    k = np.arange(int(rate_hz * seconds))
    t = T0_NS + np.round(1e9 * k / rate_hz + rng.uniform(-1e6 * jitter_ms, 1e6 * jitter_ms, len(k)))
    if gap_at_s is not None:
        t = t[(t < T0_NS + gap_at_s * 1e9) | (t >= T0_NS + (gap_at_s + 1.0) * 1e9)]
    return np.sort(t).astype(np.int64)


def rate_hz(times_ns) -> float:
    return (len(times_ns) - 1) / ((times_ns[-1] - times_ns[0]) / 1e9)


@pytest.mark.parametrize("in_hz, jitter_ms", [(30.0, 12.0), (30.0, 3.0), (120.0, 3.0), (20.0, 12.0)])
def test_tf_is_written_at_its_rate_whatever_the_jitter(tmp_path, in_hz, jitter_ms):
    """States at or below 30 Hz: every one gets its transforms (the old 'a full period since the last' rule kept
    ~19 Hz of a jittered 30 Hz stream); faster states: 30 Hz +- 1, also after a 1 s silence."""
    times = jittered(in_hz, 20.0, jitter_ms, seed=int(in_hz + jitter_ms), gap_at_s=10.0)
    _, msgs, _, _ = read_mcap(record_states(tmp_path, times))
    tf = np.array([t for topic, t in msgs if topic == T.TF.name])
    states = np.array([t for topic, t in msgs if topic == T.ROBOT_STATE.name])
    assert len(states) == len(times)
    if in_hz <= 30.0:
        np.testing.assert_array_equal(tf, states)
    before = tf[tf < T0_NS + 10e9]
    after = tf[tf >= T0_NS + 11e9]
    assert rate_hz(before) == pytest.approx(min(in_hz, 30.0), abs=1.0)
    assert rate_hz(after) == pytest.approx(min(in_hz, 30.0), abs=1.0)
    first_second = after[after < after[0] + 1e9]
    assert len(first_second) <= min(in_hz, 30.0) + 1  # no catching up after the silence


@pytest.mark.parametrize("stall_ms", [100, 300])
def test_tf_keeps_every_state_of_a_stalling_state_thread(tmp_path, stall_ms):
    """A 30 Hz paced loop that stalls, then publishes the states it owes 2 ms apart and goes on on its grid (as
    teleserver.timing.Pacer does): every state gets its transforms."""
    period = 1e9 / 30
    due = T0_NS + np.round(period * np.arange(300))
    times = due.copy()
    owed = int(stall_ms * 1e6 // period)
    for k in range(20, 280, 40):
        times[k:k + owed + 1] = due[k] + stall_ms * 1e6 + 2e6 * np.arange(owed + 1)
    times = np.sort(times).astype(np.int64)
    _, msgs, _, _ = read_mcap(record_states(tmp_path, times))
    tf = np.array([t for topic, t in msgs if topic == T.TF.name])
    np.testing.assert_array_equal(tf, times)


def test_episode_end_counts_every_message_in_the_file(tmp_path):
    times = jittered(120.0, 2.0, 3.0, seed=1)
    r = Recorder(RecorderConfig(directory=tmp_path), lambda: {"robot": {"name": "xarm7"}}, to_urdf(ROBOT))
    assert r.start(t_ns=int(times[0])).ok
    for k, t in enumerate(times.tolist()):
        r.record(T.ROBOT_STATE, state(t, k), t)
        if k % 60 == 0:
            r.record(T.CONTROL, {"source": "operator", "holder": "op", "reason": "test"}, t)
    assert r.label("success", t_ns=int(times[-1])).ok
    out = r.stop(t_ns=int(times[-1]))
    r.close()
    summary, msgs, meta, _ = read_mcap(out.path)
    end = meta["episode_end"]
    by_topic = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
    assert int(end["messages"]) == summary.statistics.message_count == len(msgs) == out.counters["written"]
    assert json.loads(end["by_topic"]) == by_topic
    assert {"/tf", "/episode/events", "/robot_description"} <= set(by_topic)
    assert by_topic["/episode/events"] == 3  # start, label, stop (the stop event counts itself)


def test_a_lockstep_episode_is_stamped_in_simulated_time(tmp_path):
    """`policy collect` (lockstep simulation): every message, attachment and time in the metadata is on the
    simulated clock, so the timeline ends one control step after the last data (it ended at the wall clock,
    15 s after the data of an 8 s episode), and starts with the data."""
    from policy.collect import CollectConfig, collect
    from policy.rollout import RolloutConfig
    from teleserver.sim.task import TaskConfig

    task = TaskConfig(steps=40, fps=50.0)
    cfg = CollectConfig(episodes=1, seed=3, rollout=RolloutConfig(task=task, cameras=("front",),
                                                                  camera_size=(24, 32)))
    summary_json = collect(tmp_path, cfg, log=lambda *_: None, command=["test"])
    path = tmp_path / summary_json["rows"][0]["file"]
    summary, msgs, meta, atts = read_mcap(path)
    step_ns = round(1e9 / task.fps)
    data = [t for topic, t in msgs if topic not in (T.EPISODE.name, T.ROBOT_DESCRIPTION.name)]
    first, last = min(data), max(data)
    assert last - first == (task.steps - 1) * step_ns
    end_ns = max(t for _, t in msgs)
    assert 0 <= end_ns - last <= step_ns  # the timeline ends within one control step of the last data
    assert summary.statistics.message_start_time == first and summary.statistics.message_end_time == end_ns
    assert all(a.log_time == a.create_time == first for a in atts) and [a.name for a in atts] == ["robot.urdf"]
    assert int(meta["episode"]["started_ns"]) == first and int(meta["episode_end"]["stopped_ns"]) == end_ns
    assert meta["episode_end"]["duration_s"] == f"{task.duration_s:.3f}"
    assert int(meta["episode_end"]["messages"]) == summary.statistics.message_count == len(msgs)
