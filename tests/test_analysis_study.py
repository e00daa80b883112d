"""The study analysis on real MCAP recordings written by the real recorder: grasp segmentation at known contact
times, grouping by condition / operator group from the episode metadata, statistics against scipy, the report and
`teleserver analyze`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy import stats as st

from teleserver.analysis.study import ALL, AnalysisConfig, analyze, load_all, load_episode
from teleproto.messages import RecordRequest, RobotStateMsg
from teleserver.recording import topics as T
from teleserver.recording.recorder import Recorder, RecorderConfig
from teleserver.robot.robot import HOME, ROBOT
from teleserver.robot.urdf import to_urdf

URDF = to_urdf(ROBOT)
RATE_HZ = 30.0
T0_NS = 1_700_000_000_000_000_000


def _forces(level: np.ndarray, contact_s: float, release_s: float, duration_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(t_ns, forces): zero, then `level` (5,) N from contact_s to release_s, then zero."""
    t = np.arange(0, duration_s, 1 / RATE_HZ)
    f = np.zeros((t.size, 5))
    f[(t >= contact_s) & (t < release_s)] = level
    return (T0_NS + np.round(t * 1e9)).astype(np.int64), f


def record_episode(directory: Path, level, *, group: str, feedback: str, operator: str = "op",
                   contact_s: float = 1.0, release_s: float = 3.0, duration_s: float = 4.0,
                   label: str = "success", switch_mid: bool = False) -> Path:
    rec = Recorder(RecorderConfig(directory=directory), lambda: {"software": {"teleserver": "test"}}, URDF)
    try:
        out = rec.start("pick_place", operator, "", group, {"haptic_feedback": feedback})
        assert out.ok, out
        t_ns, f = _forces(np.asarray(level, float), contact_s, release_s, duration_s)
        for k, (tn, fk) in enumerate(zip(t_ns, f)):
            rec.record(T.ROBOT_STATE, RobotStateMsg(q=HOME, dq=np.zeros(13), motor_values=np.zeros(6),
                                                    fingertip_forces=fk, contact_forces=fk, state_t_ns=int(tn),
                                                    seq=k), int(tn))
            if switch_mid and k == 10:
                rec.record(T.EPISODE, {"event": "haptics", "haptic_feedback": "off", "by": "test"})
        done = rec.stop(label)
        assert done.ok, done
        return Path(done.path)
    finally:
        rec.close()


def test_grasp_segmentation_on_a_recording_with_known_contact_times(tmp_path):
    p = record_episode(tmp_path, [1.0, 0.5, 0.5, 0.0, 0.0], group="expert", feedback="on", contact_s=1.2,
                       release_s=2.7)
    ep = load_episode(p)
    assert ep.operator_group == "expert" and ep.haptic_feedback == "on" and ep.label == "success"
    s, e = ep.phase
    assert ep.t_s[s] == pytest.approx(1.2, abs=1 / RATE_HZ)
    assert ep.t_s[e - 1] == pytest.approx(2.7, abs=1 / RATE_HZ) and ep.t_s[e - 1] < 2.7
    assert ep.grasp_s == pytest.approx(1.5, abs=2 / RATE_HZ)
    np.testing.assert_allclose(ep.mean_n, [1.0, 0.5, 0.5, 0.0, 0.0])
    assert not ep.condition_changed


def test_study_groups_and_statistics_match_scipy(tmp_path):
    rng = np.random.default_rng(7)
    levels = {}
    for group, base in (("beginner", 2.0), ("expert", 1.4)):
        for feedback, factor in (("off", 1.0), ("on", 0.7)):
            for k in range(3):
                level = base * factor * (1 + 0.1 * rng.standard_normal(5))
                p = record_episode(tmp_path, level, group=group, feedback=feedback, operator=f"{group}{k}")
                levels[p.name] = (group, feedback, level)
    # Left out: an episode whose condition changed mid-way (from condition comparisons), one with no contact, and a
    # file that is not a recording (counted, never fatal).
    record_episode(tmp_path, [3.0] * 5, group="expert", feedback="on", switch_mid=True)
    record_episode(tmp_path, [0.0] * 5, group="expert", feedback="on")
    (tmp_path / "broken.mcap").write_bytes(b"not an mcap file")
    episodes, skipped = load_all([tmp_path])
    assert len(episodes) == 14 and [Path(p).name for p, _ in skipped] == ["broken.mcap"]
    result = analyze(episodes, AnalysisConfig(), skipped)
    assert len(result.skipped) == 2  # broken + no grasp
    off = np.array([lv for g, f, lv in levels.values() if f == "off"])
    on = np.array([lv for g, f, lv in levels.values() if f == "on"])
    c = result.comparison("condition", "index")
    ref = st.ttest_ind(off[:, 1], on[:, 1])
    assert (c.n_a, c.n_b) == (6, 6) and c.p_student == pytest.approx(ref.pvalue) and c.t_student == pytest.approx(
        ref.statistic)
    assert c.p_welch == pytest.approx(st.ttest_ind(off[:, 1], on[:, 1], equal_var=False).pvalue)
    call = result.comparison("condition", ALL)
    assert call.mean_b == pytest.approx(on.mean()) and call.rel_diff < -0.2
    w = result.comparison("condition within expert", "thumb")
    ex_off = np.array([lv for g, f, lv in levels.values() if g == "expert" and f == "off"])
    assert w.n_a == 3 and w.mean_a == pytest.approx(ex_off[:, 0].mean())
    g = result.comparison("group expert vs beginner", ALL)
    assert g.mean_b < g.mean_a and g.n_a == 6 and g.n_b == 7  # the changed-condition one counts for its group
    # Per-sample tests use every sample of the grasp instead (many more, same means here).
    ps = analyze(episodes, AnalysisConfig(per="sample")).comparison("condition", "index")
    assert ps.n_a > 100 and ps.mean_a == pytest.approx(off[:, 1].mean(), rel=0.02)


def test_teleserver_analyze_writes_the_report(tmp_path, capsys):
    from teleserver.cli import main

    for feedback, level in (("off", 2.0), ("off", 2.2), ("on", 1.4), ("on", 1.5)):
        record_episode(tmp_path / "rec", [level, level, level / 2, 0, 0], group="beginner", feedback=feedback)
    record_episode(tmp_path / "rec", [1.0, 1.1, 0.5, 0, 0], group="expert", feedback="on")
    record_episode(tmp_path / "rec", [1.3, 1.2, 0.6, 0, 0], group="expert", feedback="off")
    out = tmp_path / "report"
    assert main(["analyze", str(tmp_path / "rec"), "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "feedback off" in text and "Student p=" in text
    md = (out / "report.md").read_text()
    assert "teleserver analyze" in md and "## Comparison: condition" in md and "p (Welch)" in md
    for png in ("box_by_condition.png", "bar_by_condition.png", "box_by_group.png", "bar_by_group.png",
                "box_by_group_and_condition.png", "curves_by_condition.png"):
        assert f"]({png})" in md and (out / png).read_bytes()[:4] == b"\x89PNG"
    data = json.loads((out / "report.json").read_text())
    comp = data["data"]["comparisons"]["condition"][ALL]
    assert comp["mean_b"] < comp["mean_a"] and 0 <= comp["p_student"] <= 1
    assert len(data["data"]["episodes"]) == 6 and data["commands"][0].startswith("teleserver analyze")
    # Nothing readable: a clear error, exit 2.
    (tmp_path / "empty").mkdir()
    assert main(["analyze", str(tmp_path / "empty"), "-o", str(tmp_path / "r2")]) == 2
    assert "no readable episode" in capsys.readouterr().err


def test_record_request_study_fields_are_optional_on_the_wire():
    import msgpack

    r = RecordRequest(client_id="c", action="start", operator_group="expert", haptics="off")
    back = RecordRequest.decode(r.encode())
    assert back.operator_group == "expert" and back.haptics == "off"
    old = msgpack.unpackb(RecordRequest(client_id="c", action="status").encode())
    for k in ("operator_group", "haptics"):
        old.pop(k)
    legacy = RecordRequest.decode(msgpack.packb(old))  # a client that predates the fields
    assert legacy.operator_group is None and legacy.haptics is None
    from teleproto.messages import OutOfRange

    with pytest.raises(OutOfRange):
        RecordRequest(client_id="c", action="start", haptics="maybe")


def test_analysis_config_is_validated():
    with pytest.raises(ValueError):
        AnalysisConfig(contact_threshold_n=-1)
    with pytest.raises(ValueError):
        AnalysisConfig(per="trial")
