"""The dataset reader's alignment against a recording with known timestamps, and its filters."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from policy.dataset import DatasetConfig, EpisodeError, load_episode, load_episodes
from teleproto.messages import CameraFrameMsg, RobotStateMsg, TwinSetpoint
from teleserver.recording import topics as T
from teleserver.recording.recorder import Recorder, RecorderConfig
from teleserver.robot.robot import HOME, ROBOT
from teleserver.robot.urdf import to_urdf

T0 = 1_000_000_000_000  # ns


def jpeg_of(value: int) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", (32, 24), (value, 255 - value, 0)).save(buf, format="JPEG", quality=95)
    return buf.getvalue()


def record_known(tmp_path, label="success", task="pick_place", seconds=2.0, source=lambda t_s: "operator",
                 driver=None):
    """State at 30 Hz with q[0] = its own time [s]; set-points at 120 Hz with q[1] = time, held by `source(time)`
    and moved by `driver(time)` (None: not recorded, as before TwinSetpoint.driver); camera at 30 Hz whose red
    channel encodes the frame index (offset 5 ms)."""
    r = Recorder(RecorderConfig(directory=tmp_path), lambda: {}, to_urdf(ROBOT))
    assert r.start(task=task).ok
    n_state, n_sp = int(30 * seconds), int(120 * seconds)
    events = []
    for k in range(n_sp):
        t = T0 + int(k * 1e9 / 120)
        q = HOME.copy()
        q[1] = k / 120
        sp = TwinSetpoint(q=q, source=source(k / 120), tick=k, flange_position=[0.4, 0, 0.4],
                          flange_quaternion=[1, 0, 0, 0], t_ns=t, driver=driver(k / 120) if driver else None)
        events.append((t, T.SETPOINT, sp))
    for k in range(n_state):
        t = T0 + int(k * 1e9 / 30)
        q = HOME.copy()
        q[0] = k / 30
        forces = np.full(5, k / 30)
        events.append((t, T.ROBOT_STATE, RobotStateMsg(q=q, dq=np.zeros(13), motor_values=np.zeros(6),
                                                       fingertip_forces=forces, state_t_ns=t, t_ns=t)))
        tc = t + 5_000_000
        events.append((tc, T.camera_topic("front"), CameraFrameMsg(camera="front", width=32, height=24,
                                                                   jpeg=jpeg_of(4 * k), capture_t_ns=tc, t_ns=tc)))
    for t, topic, msg in sorted(events, key=lambda e: e[0]):
        r.record(topic, msg, log_time_ns=t)
    out = r.stop(label)
    r.close()
    return out.path


def test_alignment_is_zero_order_hold_on_source_timestamps(tmp_path):
    path = record_known(tmp_path)
    ep = load_episode(path, DatasetConfig(rate_hz=50.0, cameras=("front",)))
    # The grid starts when every stream has a sample: the first camera frame at +5 ms.
    grid_ns = T0 + 5_000_000 + np.arange(len(ep)) * 20_000_000
    np.testing.assert_allclose(ep.t, (grid_ns - grid_ns[0]) / 1e9)
    k_state = np.floor((grid_ns - T0) / (1e9 / 30) + 1e-9)
    np.testing.assert_allclose(ep.q[:, 0], k_state / 30)
    np.testing.assert_allclose(ep.forces[:, 2], k_state / 30)
    k_sp = np.floor((grid_ns - T0) / (1e9 / 120) + 1e-9)
    np.testing.assert_allclose(ep.actions[:, 1], k_sp / 120)
    k_cam = np.floor((grid_ns - T0 - 5_000_000) / (1e9 / 30) + 1e-9)
    red = ep.images["front"][:, 12, 16, 0].astype(int)
    np.testing.assert_allclose(red, 4 * k_cam, atol=3)  # JPEG rounding
    assert ep.images["front"].shape == (len(ep), 24, 32, 3)
    assert ep.label == "success" and ep.task == "pick_place"
    # It ends at the last robot state: nothing extrapolated.
    assert grid_ns[-1] <= T0 + (60 - 1) * 1e9 / 30


def test_resize_and_missing_camera(tmp_path):
    path = record_known(tmp_path, seconds=0.5)
    ep = load_episode(path, DatasetConfig(rate_hz=15, image_size=(12, 16)))
    assert ep.images["front"].shape[1:] == (12, 16, 3)
    with pytest.raises(EpisodeError, match="camera 'wrist'"):
        load_episode(path, DatasetConfig(cameras=("wrist",)))


def test_label_and_task_filters(tmp_path):
    record_known(tmp_path, "success", seconds=0.3)
    record_known(tmp_path, "failure", seconds=0.3)
    record_known(tmp_path, "success", task="stack", seconds=0.3)
    assert len(load_episodes(tmp_path, DatasetConfig())) == 2
    assert len(load_episodes(tmp_path, DatasetConfig(labels=None))) == 3
    assert [e.task for e in load_episodes(tmp_path, DatasetConfig(tasks=("stack",)))] == ["stack"]
    assert [e.label for e in load_episodes(tmp_path, DatasetConfig(labels=("failure",)))] == ["failure"]


def test_corrected_rollouts_keep_the_operator_steps_whatever_their_label(tmp_path):
    """DAgger: with `corrections`, a policy rollout an operator took over at 0.5 s is kept although it failed, and
    (no drivers recorded: an older recording) its steps after the take-over are expert; a rollout nobody corrected
    is dropped, successful or not; demonstrations pass the label filter as before. Without it, nothing changes."""
    took_over = lambda t: "policy" if t < 0.5 else "operator"  # noqa: E731
    record_known(tmp_path, "success", seconds=1.0)  # a demonstration
    record_known(tmp_path, "failure", seconds=1.0)  # a failed demonstration: dropped as ever
    record_known(tmp_path, "failure", task="rollout_corrected", seconds=1.0, source=took_over)
    record_known(tmp_path, "success", task="rollout_alone", seconds=1.0, source=lambda t: "policy")
    record_known(tmp_path, "failure", task="rollout_held", seconds=1.0,
                 source=lambda t: "policy" if t < 0.5 else "hold")
    plain = load_episodes(tmp_path, DatasetConfig())
    assert [e.task for e in plain] == ["pick_place", "rollout_alone"] and all(e.expert is None for e in plain)
    eps = {e.task: e for e in load_episodes(tmp_path, DatasetConfig(corrections=True))}
    assert sorted(eps) == ["pick_place", "rollout_corrected"]
    assert eps["pick_place"].expert is None and (eps["pick_place"].sources == "operator").all()
    fixed = eps["rollout_corrected"]
    assert fixed.label == "failure" and fixed.expert.dtype == bool
    # The grid's set-point at each step is the newest at or before it: expert from the first one at >= 0.5 s.
    np.testing.assert_array_equal(fixed.expert, fixed.actions[:, 1] >= 0.5 - 1e-9)
    assert 0 < fixed.expert.sum() < len(fixed) and fixed.drivers is None


def test_corrections_are_the_steps_the_operators_hand_moved(tmp_path):
    """With recorded drivers, the expert steps of a corrected rollout are those the operator's hand moved: not the
    handover blend after the take-over (0.5-0.6 s), nor the ticks the operator held control with the clutch
    released (0.8-0.9 s), although the operator held the drive in both."""
    def moved(t):
        return "policy" if t < 0.5 else "handover" if t < 0.6 else "still" if 0.8 <= t < 0.9 else "operator"

    record_known(tmp_path, "failure", task="rollout_corrected", seconds=1.2,
                 source=lambda t: "policy" if t < 0.5 else "operator", driver=moved)
    [ep] = load_episodes(tmp_path, DatasetConfig(corrections=True))
    t_sp = ep.actions[:, 1]  # the held set-point's own time [s]
    assert set(ep.drivers) == {"policy", "handover", "still", "operator"}
    np.testing.assert_array_equal(ep.expert, np.array([moved(t + 1e-9) == "operator" for t in t_sp]))
    assert ep.expert.sum() < (ep.sources == "operator").sum()  # fewer than the source alone would give
    assert not ep.expert[(t_sp < 0.6) | ((t_sp >= 0.8) & (t_sp < 0.9))].any() and ep.expert[t_sp >= 0.9].all()


def test_set_points_without_a_driver_fall_back_to_their_source_step_by_step(tmp_path):
    """A recording spanning a server upgrade: the first 0.6 s without drivers (expert where the operator held the
    drive), then with them (the still ticks at 0.8-0.9 s are not expert although the operator held the drive)."""
    record_known(tmp_path, "failure", task="rollout_corrected", seconds=1.2,
                 source=lambda t: "policy" if t < 0.3 else "operator",
                 driver=lambda t: None if t < 0.6 else "still" if 0.8 <= t < 0.9 else "operator")
    [ep] = load_episodes(tmp_path, DatasetConfig(corrections=True))
    t_sp = ep.actions[:, 1]
    np.testing.assert_array_equal(ep.drivers == "", t_sp < 0.6 - 1e-9)
    np.testing.assert_array_equal(ep.expert, (t_sp >= 0.3 - 1e-9) & ~((t_sp >= 0.8 - 1e-9) & (t_sp < 0.9 - 1e-9)))


def test_episode_paths_take_folders_and_files_together(tmp_path):
    """`policy train DEMOS ROLLOUTS`: every folder's episodes (recovered copies preferred), then loose files."""
    from policy.dataset import episode_paths

    demos, rollouts = tmp_path / "demos", tmp_path / "rollouts"
    for folder, names in ((demos, ("b.mcap", "a.mcap")), (rollouts, ("r.mcap", "r.recovered.mcap", "notes.txt"))):
        folder.mkdir()
        for n in names:
            (folder / n).write_bytes(b"")
    extra = tmp_path / "one.mcap"
    assert episode_paths([demos, str(rollouts), extra]) == [demos / "a.mcap", demos / "b.mcap",
                                                            rollouts / "r.recovered.mcap", extra]
    assert episode_paths(demos) == [demos / "a.mcap", demos / "b.mcap"] and episode_paths(extra) == [extra]
