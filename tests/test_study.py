"""A small simulated study end to end: simulated operators grasp the block through the real server (real-time
MuJoCo, Zenoh on loopback, MCAP recording) with glove feedback on (by feel) and off (by sight); the analysis of
the recordings shows lower mean force with feedback on, with the p-value computed."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from benchmarks.simulated_study import run_study
from teleserver.analysis.study import ALL, AnalysisConfig, analyze, load_all, write_study_report
from teleserver.recording.reader import read_recording


def test_simulated_study_shows_lower_force_with_feedback(tmp_path):
    """In lockstep (the server's control core, the simulation and the operator on simulated time; no thread), so
    that the result holds on any machine load: through the real server a loaded machine delays the glove's command,
    the grasp by feel closes further before it stops, and with 2 episodes per condition the sign flipped once
    (on 0.520 N vs off 0.437 N) in a suite beside two CPU burners."""
    results = run_study(tmp_path / "rec", skills=("expert",), episodes=2, place=False, log=lambda *_: None,
                        lockstep=True)
    assert len(results) == 4
    by = {f: [r for r in results if r.feedback == f] for f in ("off", "on")}
    # The switch reached the glove: off sends zeros (a feel grasp is impossible), on sends the duty law.
    assert all(r.max_duty == 0.0 for r in by["off"]) and all(r.max_duty > 0.5 for r in by["on"])
    # (the same on any load; another CPU's floating point may move a grasp's stop by a state sample or two, 0.015
    # of closure each: hence no per-episode margins)
    assert sum(r.label == "success" for r in results) >= 3, results
    # by feel it stops before its closure by sight (the block's forces felt): this run 0.74 vs 0.81 on average
    assert np.mean([r.stopped_closure for r in by["on"]]) < np.mean([r.stopped_closure for r in by["off"]]) - 0.03
    meta = read_recording(by["off"][0].path).metadata["episode"]
    assert (meta["haptic_feedback"], meta["operator_group"], meta["operator_id"]) == ("off", "expert", "sim-expert")

    episodes, skipped = load_all([tmp_path / "rec"])
    assert not skipped and all(e.phase is not None for e in episodes)
    result = analyze(episodes)
    c = result.comparison("condition", ALL)
    assert (c.n_a, c.n_b) == (2, 2)
    assert c.mean_b < 0.8 * c.mean_a, c  # lower mean force with feedback on (this run: 0.26 vs 0.47 N)
    assert math.isfinite(c.p_student) and 0 <= c.p_student <= 1 and math.isfinite(c.p_welch)
    md, js = write_study_report(result, tmp_path / "report", AnalysisConfig(), ["pytest"])
    data = json.loads(js.read_text())["data"]["comparisons"]["condition"][ALL]
    assert data["mean_b"] < data["mean_a"] and data["p_student"] == pytest.approx(c.p_student, rel=1e-5)  # (6 digits)
    assert "feedback on" in md.read_text()
    # Index and thumb carry the pinch: their forces drop with feedback too.
    for finger in ("thumb", "index"):
        f = result.comparison("condition", finger)
        assert f.mean_b < f.mean_a and np.isfinite(f.t_student), f


def test_a_lockstep_episode_is_the_same_twice(tmp_path):
    """Nothing of the wall clock or the scheduler reaches a lockstep episode: twice the same forces and commands."""
    from benchmarks.simulated_study import run_episode_lockstep

    runs = [run_episode_lockstep(tmp_path / f"r{i}", "expert", "on", 101, operator_seed=1, place=False)
            for i in range(2)]
    recs = [read_recording(r.path) for r in runs]
    forces = [np.array([m.data["fingertip_forces"] for m in rec.topic("/robot/state")]) for rec in recs]
    q = [np.array([m.data["q"] for m in rec.topic("/twin/setpoint")]) for rec in recs]
    assert forces[0].shape == forces[1].shape and forces[0].sum(1).max() > 0.5
    np.testing.assert_allclose(forces[0], forces[1], atol=1e-9)
    np.testing.assert_allclose(q[0], q[1], atol=1e-12)
    assert runs[0].stopped_closure == runs[1].stopped_closure and runs[0].label == runs[1].label == "success"

    # every record on the simulated clock: the same timeline from the episode's start in both files, and each
    # stream's log time is its message's own send time
    def timeline(rec) -> list[tuple[str, int]]:
        t0 = int(rec.metadata["episode"]["started_ns"])
        return sorted((m.topic, m.log_time_ns - t0) for m in rec.messages)

    assert timeline(recs[0]) == timeline(recs[1])
    for topic in ("/twin/setpoint", "/robot/state", "/glove/haptics"):
        msgs = recs[0].topic(topic)
        assert msgs and all(m.log_time_ns == m.data["t_ns"] for m in msgs), topic


@pytest.mark.realtime
def test_a_study_through_the_real_server_records_both_conditions(tmp_path):
    """The same study through the real server (real-time MuJoCo, Zenoh on loopback, the recorder request switching
    the glove): what holds on any load. Which condition presses harder is the lockstep test's: here the operator's
    feel is as late as the machine makes it."""
    results = run_study(tmp_path / "rec", skills=("expert",), episodes=1, place=False, log=lambda *_: None)
    by = {r.feedback: r for r in results}
    assert sorted(by) == ["off", "on"]
    # The switch reached the glove: off sends zeros (a feel grasp is impossible), on sends the duty law.
    assert by["off"].max_duty == 0.0 and by["on"].max_duty > 0.5
    assert by["on"].stopped_closure is not None  # its grasp ended (by feel; fully closed if the duty came late)
    off_rec = read_recording(by["off"].path)
    meta = off_rec.metadata["episode"]
    assert meta["haptic_feedback"] == "off" and meta["operator_group"] == "expert"
    assert meta["operator_id"] == "sim-expert"
    assert max(max(m.data["duty"]) for m in off_rec.topic("/glove/haptics")) == 0.0
    assert max(max(m.data["fingertip_forces"]) for m in off_rec.topic("/robot/state")) > 0.3  # still recorded
    assert read_recording(by["on"].path).metadata["episode"]["haptic_feedback"] == "on"
    episodes, skipped = load_all([tmp_path / "rec"])
    assert not skipped and all(e.phase is not None for e in episodes)
    c = analyze(episodes).comparison("condition", ALL)
    assert (c.n_a, c.n_b) == (1, 1) and math.isfinite(c.mean_a) and math.isfinite(c.mean_b)


@pytest.mark.realtime
def test_a_grasp_by_sight_breaks_the_fragile_block_and_the_server_says_so(tmp_path):
    """--task fragile: the block's limit (1.5-3 N, drawn from the scene seed) is below what a grasp by sight
    presses (~3.5-6 N); the episode's label comes from the server's task check (broken), and the recording names
    its variant, so that `policy train --task` can check it; with a camera, the episode is training data."""
    from benchmarks.simulated_study import run_episode

    r = run_episode(tmp_path, "expert", "off", 101, operator_seed=0, place=False, task="fragile", cameras=("front",))
    assert (r.label, r.reason) == ("failure", "the block broke"), r
    rec = read_recording(r.path)
    assert rec.metadata["episode"]["task"] == "fragile"
    assert rec.metadata["episode_end"]["label"] == "failure" and "broke" in rec.metadata["episode_end"]["notes"]
    # With a camera the episode is training data: its frames at 240x320 (as the scripted demonstrations'), the
    # drawn task, the steps at the policy's 50 Hz.
    from policy.dataset import DatasetConfig, load_episodes

    (ep,) = load_episodes(tmp_path, DatasetConfig(cameras=("front",), labels=None))
    assert ep.task == "fragile" and ep.label == "failure" and ep.images["front"].shape[1:] == (240, 320, 3)
    assert len(ep) == len(ep.images["front"]) > 50 and ep.forces.sum(1).max() > 0.5


def test_care_scales_the_feel_threshold_only():
    """OperatorConfig.care: the duty an operator means to stop at, x care (the same draw of its noise); its closure
    by sight does not change (it cannot see force); outside (0, 1] is refused."""
    import pytest

    from clients.sources.operators import SKILLS, OperatorConfig, OperatorSource

    plain = OperatorSource(OperatorConfig(skill="expert", grasp="feel", seed=3))
    gentle = OperatorSource(OperatorConfig(skill="expert", grasp="feel", seed=3, care=0.5))
    assert gentle.threshold == pytest.approx(plain.threshold - 0.5 * SKILLS["expert"].duty_threshold, abs=1e-12)
    assert gentle.sight_closure == plain.sight_closure
    for bad in (0.0, 1.5, float("nan")):
        with pytest.raises(ValueError, match="care"):
            OperatorConfig(care=bad)


def test_a_servo_grasp_regulates_on_the_weaker_side_of_the_pinch_as_felt_late():
    """grasp="servo" on injected glove duties (no simulation): fast to the preshape, slow after; the thumb alone is
    no grip, so it keeps closing; with both sides felt above its threshold it opens, below it closes, each only
    after its reaction time; and it lifts once a firm grip has been felt for hold_s."""


    from clients.sources.operators import PRESHAPE, SQUEEZE_RATIO, OperatorConfig, OperatorSource

    op = OperatorSource(OperatorConfig(skill="expert", grasp="servo", seed=3, hold_s=0.4))
    sk, dt = op.skill, 0.01
    glove = _Glove(op, dt)
    duty, run = glove.duty, glove.run

    approach_s = PRESHAPE * op.sight_closure / sk.close_rate
    run(approach_s / 2)  # the visually guided approach, at the full rate
    assert abs(op._closure - sk.close_rate * glove.t) < 1e-9
    run(approach_s / 2 + 0.05)
    c = op._closure
    run(0.2)  # past the preshape: the slow squeeze
    assert abs(op._closure - c - 0.2 * SQUEEZE_RATIO * sk.close_rate) < 1e-9
    duty(0.9, 0.0, 0.0)  # the thumb pushes the block alone: no grip felt, it goes on closing
    c = op._closure
    assert not run(0.5) and op._closure > c and not op._contact
    duty(0.9, 0.9, 0.2)  # both sides, above its threshold: felt only after its reaction time, then it opens
    c = op._closure
    run(sk.reaction_s - 2 * dt)
    assert op._closure > c and not op._contact
    c = op._closure
    run(0.2)
    assert op._contact and op._closure < c
    duty(op.threshold, op.threshold, 0.0)  # a firm grip at its threshold: it lifts after hold_s (+ the reaction)
    assert not run(sk.reaction_s + 0.2) and run(0.3)


def test_a_fingers_grasp_regulates_each_finger_on_its_own_felt_duty():
    """grasp="fingers" on injected glove duties (no simulation): each of the thumb, index and middle finger closes
    fast to the preshape, slowly after; a finger that touches squeezes on below its threshold (the thumb's
    sqrt(2) x the others': it presses against two fingers), holds within the band above it, opens beyond the
    band, each on what it felt a reaction time ago, independently of the others; the ring and pinky follow the
    middle; and the grasp is complete once every finger has been firm for hold_s. `grip_n` sets the threshold."""
    import dataclasses
    from types import SimpleNamespace

    import pytest

    from clients.sources.operators import (FINGER_SHARE, FINGERS_PRESHAPE, MAX_FINGER_DUTY, SETTLE_BAND,
                                           SQUEEZE_RATIO, THUMB_DUTY_SHARE, OperatorConfig, OperatorSource)
    from teleserver.haptics.glove import force_to_duty

    op = OperatorSource(OperatorConfig(skill="expert", grasp="fingers", seed=3, hold_s=0.4))
    sk, dt = op.skill, 0.01
    squeeze = SQUEEZE_RATIO * sk.close_rate
    thr = op.finger_thresholds  # (the expert's thumb target, 0.96, is capped at MAX_FINGER_DUTY)
    glove = _Glove(op, dt)
    duty, run = glove.duty, glove.run

    approach_s = FINGERS_PRESHAPE * op.sight_closure / sk.close_rate
    run(approach_s / 2)
    np.testing.assert_allclose(op.closure, np.full(3, sk.close_rate * glove.t), atol=1e-9)  # all three, fast
    run(approach_s / 2 + 0.05)
    c = op.closure
    run(0.2)  # past the preshape: the slow squeeze
    np.testing.assert_allclose(op.closure - c, np.full(3, 0.2 * squeeze), atol=1e-9)
    # The thumb touches, below its threshold: felt after the reaction time, it squeezes on (as do the others).
    duty(0.5 * thr[0], 0.0, 0.0)
    run(sk.reaction_s + 0.05)
    assert op._touching.tolist() == [True, False, False]
    # Thumb within its band, index beyond its band, middle below: hold, open, squeeze -- each on its own.
    duty(thr[0] * (1 + SETTLE_BAND / 2), thr[1] * 1.5, 0.5 * thr[2])
    run(sk.reaction_s + 0.02)
    c = op.closure
    assert not run(0.2)
    step = op.closure - c
    assert step[0] == 0.0 and step[1] == pytest.approx(-0.2 * squeeze * 0.5, abs=1e-9)
    assert step[2] == pytest.approx(0.2 * squeeze, abs=1e-9)
    # Every finger firm: complete after hold_s (+ the reaction time to feel it).
    duty(*thr)
    assert not run(sk.reaction_s + 0.2) and run(0.3)
    # The flexion sent: thumb, index, middle each from its own closure, ring and pinky follow the middle.
    op._plan, op._anchor = SimpleNamespace(R_goal=np.eye(3)), (np.zeros(3), np.eye(3))
    op.skill = dataclasses.replace(sk, tremor_flexion=0.0, tremor_m=0.0)
    flex = op._to_hand(np.zeros(3), np.array([0.2, 0.4, 0.6]), glove.t).flexion
    np.testing.assert_allclose(flex, [0.2, FINGER_SHARE * 0.4, FINGER_SHARE * 0.6, FINGER_SHARE * 0.6,
                                      FINGER_SHARE * 0.6])
    # grip_n: the threshold a finger needs for grip_n / 4 (the thumb twice that), the skill's noise kept relative.
    plain = OperatorSource(OperatorConfig(skill="expert", grasp="fingers", seed=3))
    gentle = OperatorSource(OperatorConfig(skill="expert", grasp="fingers", seed=3, grip_n=1.2))
    assert gentle.threshold == pytest.approx(force_to_duty(np.array([0.3]))[0] * plain.threshold
                                             / sk.duty_threshold, rel=1e-9)
    with pytest.raises(ValueError, match="grip_n"):
        OperatorConfig(grasp="fingers", grip_n=0.0)
    with pytest.raises(ValueError, match="grip_n"):
        OperatorConfig(grasp="feel", grip_n=1.2)  # the feel grasp stops at its duty threshold x care
    # A grip beyond what the glove can signal (duty saturates at 1): every target scaled below MAX_FINGER_DUTY,
    # the thumb's share kept, so no finger squeezes on for good.
    for o in (OperatorSource(OperatorConfig(skill="expert", grasp="fingers", seed=3, grip_n=8.0)), op):
        assert o.finger_thresholds.max() == pytest.approx(MAX_FINGER_DUTY)
        np.testing.assert_allclose(o.finger_thresholds / o.finger_thresholds[1], THUMB_DUTY_SHARE)
    low = OperatorSource(OperatorConfig(skill="expert", grasp="fingers", seed=3, grip_n=1.2))
    np.testing.assert_allclose(low.finger_thresholds, low.threshold * THUMB_DUTY_SHARE)  # below the cap: as is
    # The pinch: precision (nearer the fingertips) for the fingers grasp, palm for the others unless told; the
    # study's sight grasp is told precision, so only the feedback differs between its conditions.
    from clients.sources.operators import PINCH_POINT_HAND, PRECISION_PINCH_POINT_HAND

    def grasp_goal(**kw):
        o = OperatorSource(OperatorConfig(skill=dataclasses.replace(sk, grasp_noise_m=0.0), seed=3, **kw))
        o._flange, o._block = (np.array([0.3, 0.0, 0.3]), np.array([1.0, 0, 0, 0])), np.array([0.45, -0.1, 0.02,
                                                                                              1.0, 0, 0, 0])
        plan = o._make_plan(0.0)
        return plan.segments[-1][0], plan.R_goal

    for kw, point in (({"grasp": "fingers"}, PRECISION_PINCH_POINT_HAND), ({"grasp": "sight"}, PINCH_POINT_HAND),
                      ({"grasp": "sight", "pinch": "precision"}, PRECISION_PINCH_POINT_HAND),
                      ({"grasp": "fingers", "pinch": "palm"}, PINCH_POINT_HAND)):
        goal, R = grasp_goal(**kw)
        np.testing.assert_allclose(goal, np.array([0.45, -0.1, 0.02]) - R @ point, atol=1e-12, err_msg=str(kw))
        assert math.degrees(math.atan2(R[1, 2], R[0, 2])) == pytest.approx(0.0, abs=1e-9)  # fingers along the block
    with pytest.raises(ValueError, match="pinch"):
        OperatorConfig(pinch="fist")


@pytest.mark.realtime
def test_with_feedback_a_fingers_grasp_lifts_the_fragile_block_without_breaking_it(tmp_path):
    """The glove's point on the fragile task, through the real server: the expert regulating each finger on the
    duty it feels, meaning to press 0.6 x the limit it judges from the block's colour, lifts the block (limit
    2.46 N on scene seed 101) and holds it, its grip near the one it meant while up; by sight the same
    operator breaks it (test_a_grasp_by_sight_breaks_the_fragile_block_and_the_server_says_so). Measured with two
    CPU burners beside it: 6 of 6 lifted (seeds 100 and 101, three times each)."""
    from benchmarks.simulated_study import run_episode
    from teleserver.sim.task import TaskConfig

    limit = TaskConfig(variant="fragile").episode(101).break_force_n
    r = run_episode(tmp_path, "expert", "on", 101, operator_seed=101, place=False, task="fragile", feel="fingers",
                    grip_fraction=0.6)
    assert r.label == "success", r  # lifted, held, and the server's check says never broken
    rec = read_recording(r.path)
    states = list(rec.topic("/robot/state"))
    forces = np.array([m.data["fingertip_forces"] for m in states]).sum(1)
    z = np.array([m.data["objects"]["block"][2] for m in states])
    held = forces[z > z[0] + 0.02]  # while the block is up
    grip = 0.6 * limit
    assert len(held) > 10 and 0.5 * grip < np.median(held) < 1.5 * grip, (np.median(held), grip)
    assert rec.metadata["episode"]["haptic_feedback"] == "on" and "fingers" in rec.metadata["episode"]["notes"]


class _Glove:
    """Drives an operator's grasp on injected glove duties (thumb, index, middle; no simulation) in steps of dt."""

    def __init__(self, op, dt: float) -> None:
        self.op, self.dt, self.t = op, dt, 0.0

    def duty(self, *d: float) -> None:
        from types import SimpleNamespace

        self.op.on_haptics(SimpleNamespace(duty=np.array([*d, 0.0, 0.0])))

    def run(self, seconds: float) -> bool:
        """Close for `seconds`; whether the grasp is complete."""
        done = False
        for _ in range(int(round(seconds / self.dt))):
            self.t += self.dt
            done = self.op._close(self.t, self.dt)
        return done
