"""`policy margin` and the fragile demonstrator's pre-shape: the closure error goes into the set-points sent and
nowhere else, a closure ahead in the reach breaks the block at the demonstrations' pre-shape (0.5) and not at 0.25,
the error past the force target breaks it at both; the sweep's tables; `--preshape` through collection, studies
and training."""

from __future__ import annotations

import json
import types
from pathlib import Path

import numpy as np
import pytest

from policy.margin import MarginConfig, PerturbedDemonstrator, run_cell
from policy.rollout import RolloutConfig, ScriptedController, run_episode
from policy.scripted import _CLOSED, _OPEN, ScriptedConfig, min_jerk, reach_lead_rad
from teleserver.sim.task import TaskConfig

FRAGILE = TaskConfig(variant="fragile")
SEED = 1000  # evaluation's first held-out seed; margins below from `policy margin -n 2` (this CPU)


def test_the_closure_error_is_in_the_set_points_sent_and_nowhere_else():
    cfg = ScriptedConfig(fragile_preshape=0.25)  # no contact in the reach: both runs see the same forces there
    rollout = RolloutConfig(task=FRAGILE, cameras=())
    ctl = PerturbedDemonstrator(0.1, 0.0, cfg, FRAGILE)
    plain = run_episode(SEED, ScriptedController(cfg, FRAGILE), rollout)
    lead = run_episode(SEED, ctl, rollout)
    phases = [ctl.demo.phase_of(k) for k in range(FRAGILE.steps)]
    reach = [k for k, p in enumerate(phases) if p == "reach"]
    before = [k for k, p in enumerate(phases) if p == "approach"]
    assert len(reach) == 50 and before == list(range(reach[0]))
    # the arm and the thumb's yaw as the demonstrator's; the closing DoFs ahead by exactly the ramped lead
    np.testing.assert_allclose(lead.actions[: reach[-1] + 1, :8], plain.actions[: reach[-1] + 1, :8], atol=1e-9)
    np.testing.assert_allclose(lead.actions[before], plain.actions[before], atol=1e-9)
    d = ctl.demo
    ramp = np.array([0.1 * min_jerk(d._phase_at(d._time(k))[1]) for k in reach])
    np.testing.assert_allclose(lead.actions[reach, 8:] - plain.actions[reach, 8:], ramp[:, None] * np.ones(5),
                               atol=1e-9)
    assert ramp[-1] > 0.099
    # the reports' measure of it: the lead against the demonstrations' pre-shape, 0 for the demonstrator itself
    assert reach_lead_rad(lead.actions, FRAGILE, 0.25) == pytest.approx(ramp.max(), abs=1e-9)
    assert abs(reach_lead_rad(plain.actions, FRAGILE, 0.25)) < 1e-9
    assert reach_lead_rad(plain.actions, FRAGILE, 0.5) == pytest.approx(0, abs=1e-9)  # behind it: never ahead
    u_end = d._phase_at(d._time(reach[-1]))[1]
    ahead = np.mean(0.15 * (_CLOSED - _OPEN)[1:]) * min_jerk(u_end)  # a quarter-closed hand ahead of a 0.1 one
    assert reach_lead_rad(plain.actions, FRAGILE, 0.1) == pytest.approx(ahead, abs=1e-9) and ahead > 0.1
    # the lead is held from the close to the release (the demonstrator regulating under it), then gone
    assert {round(ctl.error(k), 12) for k, p in enumerate(phases) if p in ("close", "lift", "carry", "lower")} == {0.1}
    assert max(ctl.error(k) for k, p in enumerate(phases) if p in ("release", "retreat")) == 0
    # over: the demonstrator's own closure replayed blind, plus the error: nothing in the reach, ramped in over the
    # close, held to the release, gone after; with no error the replay is the demonstrator's run to the last bit
    replay = plain.actions[:, 7:]
    again = run_episode(SEED, PerturbedDemonstrator(0.0, 0.0, cfg, FRAGILE, replay), rollout)
    np.testing.assert_array_equal(again.forces_n, plain.forces_n)
    over = PerturbedDemonstrator(0.0, 0.2, cfg, FRAGILE, replay)
    past = run_episode(SEED, over, rollout)
    errs = {p: [over.error(k) for k in range(FRAGILE.steps) if phases[k] == p] for p in dict.fromkeys(phases)}
    assert max(errs["approach"] + errs["reach"] + errs["release"] + errs["retreat"]) == 0
    assert errs["close"] == sorted(errs["close"]) and errs["close"][0] < 0.01 < errs["close"][-1]
    assert 0 < errs["close"][1] and errs["close"][-1] > 0.199
    assert set(errs["lift"] + errs["carry"] + errs["lower"]) == {0.2}
    # what reaches the hand: exactly the replayed closure plus the error (to the closed stop), whatever it felt
    sent = np.minimum(replay[:, 1:] + np.array([over.error(k) for k in range(FRAGILE.steps)])[:, None], _CLOSED[1:])
    np.testing.assert_allclose(past.actions[:, 8:], sent, atol=1e-9)
    np.testing.assert_allclose(past.actions[:, :7], plain.actions[:, :7], atol=1e-9)  # the arm: the demonstrator's
    with pytest.raises(ValueError, match="give the demonstrator's own"):
        PerturbedDemonstrator(0.0, 0.1, cfg, FRAGILE)


def test_a_closure_ahead_in_the_reach_breaks_the_block_at_pre_shape_half_not_at_a_quarter():
    """The knife edge the fragile studies' policies fell off: at the demonstrations' pre-shape 0.5 a hand 0.3 rad
    ahead in the reach breaks the block there (this seed: at 6.2 x its limit), at 0.25 it still succeeds (0.67 x);
    a blind copy of its closure 0.2 rad past the force target breaks it in the close."""
    ok = run_cell(0.5, 0.0, 0.0, 1, SEED)
    assert ok["successes"] == 1 and ok["median_peak_over_limit"] < 0.9
    ahead = run_cell(0.5, 0.3, 0.0, 1, SEED)
    assert ahead["broke_in"] == {"before": 1, "close": 0, "after": 0} and ahead["median_peak_over_limit"] > 2
    wide = run_cell(0.25, 0.3, 0.0, 1, SEED)
    assert wide["successes"] == 1 and wide["broke"] == 0 and wide["median_peak_over_limit"] < 0.9
    past = run_cell(0.25, 0.0, 0.2, 1, SEED)
    assert past["broke_in"] == {"before": 0, "close": 1, "after": 0} and past["successes"] == 0


def test_policy_margin_writes_a_table_per_sweep_and_refuses_bad_options(tmp_path, capsys):
    from policy.cli import main

    assert main(["margin", "--out", str(tmp_path / "m"), "--preshape", "0.25", "--lead", "0", "--over", "0.2",
                 "-n", "1", "--seed", str(SEED)]) == 0
    result = json.loads((tmp_path / "m" / "margin.json").read_text())
    assert [(c["preshape"], c["lead_rad"], c["over_rad"]) for c in result["cells"]] == [(0.25, 0, 0), (0.25, 0, 0.2)]
    assert [c["successes"] for c in result["cells"]] == [1, 0] and result["command"][:2] == ["policy", "margin"]
    md = (tmp_path / "m" / "margin.md").read_text()
    assert "| 0.2 | 0/1 (0-79 %) / 1 (0 / 1 / 0), " in md and md.count("| 0 | 1/1 (21-100 %) / 0 (0 / 0 / 0), ") == 2
    assert MarginConfig(leads=(0.0, 0.1), overs=(0.0, 0.2), preshapes=(0.5, 0.5)).cells() == [
        (0.5, 0.0, 0.0), (0.5, 0.1, 0.0), (0.5, 0.0, 0.2)]  # the shared 0 once, a pre-shape once
    capsys.readouterr()
    for argv, message in ((["--preshape", "0.95"], "pre-shapes must be in [0, 0.9], got 0.95"),
                          (["--lead", "-0.1"], "errors must be in [0, 1.0] rad, got -0.1")):
        assert main(["margin", "--out", str(tmp_path / "bad"), *argv]) == 2
        assert capsys.readouterr().err.strip() == f"policy margin: {message}"
    with pytest.raises(SystemExit):
        main(["margin", "--out", str(tmp_path / "bad"), "--lead", "x"])
    assert not (tmp_path / "bad").exists()


def test_training_refuses_demonstrations_of_two_pre_shapes():
    from policy.act.train import check_demonstrators

    def episode(name, **scripted):
        return types.SimpleNamespace(path=types.SimpleNamespace(name=name),
                                     metadata={"scripted": {"json": json.dumps(scripted)}})

    same = [episode("a.mcap", backoff_ratio=None, fragile_preshape=0.5), episode("b.mcap", backoff_ratio=None)]
    check_demonstrators(same)  # a recording without the field was the default's, 0.5
    with pytest.raises(ValueError, match=r"fragile_preshape 0.5: 2 \(a.mcap ...\); backoff_ratio None, "
                                         r"fragile_preshape 0.25: 1 \(c.mcap"):
        check_demonstrators(same + [episode("c.mcap", backoff_ratio=None, fragile_preshape=0.25)])


def test_a_study_collects_with_its_pre_shape_and_never_swaps_the_demonstrations(tmp_path):
    from policy.study import StudyConfig, _collection_plan

    wide = StudyConfig(task="fragile", demos=2, preshape=0.25)
    ((part, cmd),) = _collection_plan(tmp_path, wide)
    assert cmd[cmd.index("--preshape") + 1] == "0.25" and cmd[cmd.index("--task") + 1] == "fragile"
    assert "--preshape" not in _collection_plan(tmp_path, StudyConfig(task="fragile", demos=2))[0][1]
    part.mkdir(parents=True)
    (part / "summary.json").write_text(json.dumps({"task": "fragile", "rows": [{"seed": 0}, {"seed": 1}],
                                                   "config": {"scripted": {"fragile_preshape": 0.25}}}))
    assert _collection_plan(tmp_path, wide) == [(part, None)]  # done: the same demonstrator
    assert _collection_plan(tmp_path, StudyConfig(task="fragile", demos=2))[0][1] is not None  # another: again
    (tmp_path / "ckpt" / "act-s0").mkdir(parents=True)
    (tmp_path / "ckpt" / "act-s0" / "last.pt").write_bytes(b"")
    with pytest.raises(ValueError, match="pre-shape 0.25 .*asks for fragile with 0.0 and 0.5"):
        _collection_plan(tmp_path, StudyConfig(task="fragile", demos=2))
    with pytest.raises(ValueError, match="--preshape is the fragile demonstrator's .*, not pick_place's"):
        StudyConfig(task="pick_place", preshape=0.25)


def test_a_studys_evaluation_parts_evaluate_as_its_final_evaluation():
    """The parts' `policy eval` commands parse to the final evaluation's EvalConfig (its pre-shape too), so the rows
    they cache are read back under the same keys instead of rolled out again."""
    import dataclasses

    from policy.cli import build_parser, eval_config
    from policy.study import StudyConfig, _eval_args, _eval_config

    cfg = StudyConfig(task="fragile", preshape=0.25, eval_workers=2)
    final = _eval_config(cfg)
    assert final.preshape == 0.25 and final.ensemble_m == 0.01 and final.resume
    args = _eval_args([Path("a/last.pt")], ["act"], Path("p"), cfg, 25, 50)
    part = eval_config(build_parser().parse_args(args))
    assert (part.episodes, part.seed) == (25, 1025)
    assert dataclasses.replace(part, episodes=final.episodes, seed=final.seed) == final


def test_policy_eval_rolls_the_scripted_group_out_with_the_demonstrations_pre_shape(tmp_path):
    from policy.evaluate import EvalConfig, evaluate

    grasps = {}
    for preshape in (None, 0.25):
        out = tmp_path / str(preshape)
        evaluate([], None, out, EvalConfig(episodes=1, seed=SEED, task="fragile", preshape=preshape, resume=True))
        (row,) = [json.loads(line) for line in (out / "rollouts" / "scripted.jsonl").read_text().splitlines()]
        assert row["success"] and ("preshape" in row["key"]) == (preshape is not None)
        assert row["reach_lead_rad"] == 0.0  # the demonstrator against its own pre-shape (rounded to 1e-4)
        assert row["reach_offset_m"] == 0.0  # ... and its arm on its own way in
        grasps[preshape] = row["events"]["grasp"]
    # fingers that start the close further open touch the block later
    assert grasps[0.25] > grasps[None] + 5, grasps
    # a cached row from before the reach lead (the legacy pre-shape: the same key) loads, its lead n/a
    cache = tmp_path / "None" / "rollouts" / "scripted.jsonl"
    row = json.loads(cache.read_text())
    del row["reach_lead_rad"], row["reach_offset_m"]
    cache.write_text(json.dumps(row) + "\n")
    report = evaluate([], None, tmp_path / "None", EvalConfig(episodes=1, seed=SEED, task="fragile", preshape=0.5,
                                                                resume=True))
    (group,) = report["data"]["groups"]
    assert group["reach_lead_rad"] == [None] and group["successes"] == 1  # read back, not rolled out again
    assert group["reach_offset_m"] == [None]
    assert "| scripted | 1 | 0 | 0 / 0 / 0 | 0 | 0 | 0 | n/a | n/a |" in Path(report["markdown_path"]).read_text()
    with pytest.raises(ValueError, match="--preshape is the fragile demonstrator's .* not pick_place's"):
        evaluate([], None, tmp_path / "pp", EvalConfig(episodes=1, seed=SEED, task="pick_place", preshape=0.25))


def test_a_break_is_placed_on_the_scripted_schedule():
    from policy.scripted import broke_in, schedule_phase

    assert [schedule_phase(k, FRAGILE) for k in (98, 99, 148, 149, 198, 199)] == [
        "approach", "reach", "reach", "close", "close", "lift"]  # set-point k follows the schedule at (k + 1) dt
    events = [{"broke": 120}, {"broke": 99}, {"broke": 148}, {"broke": 149}, {"broke": 160}, {"broke": 250},
              {"broke": None}, {}]
    assert broke_in(events, FRAGILE) == {"before": 3, "close": 2, "after": 1}
    # the reach lead's window is the reach's steps, cut at the first contact when forces are given
    actions = np.zeros((FRAGILE.steps, 13))
    actions[:, 8:] = np.arange(FRAGILE.steps)[:, None] * 1e-3  # a closure that grows 1 mrad a step
    assert reach_lead_rad(actions, FRAGILE, 0.0) == pytest.approx(0.148)  # the reach's last step, 148
    forces = np.zeros((FRAGILE.steps, 5))
    forces[120:, 1] = 0.2  # the index touches at step 120
    assert reach_lead_rad(actions, FRAGILE, 0.0, forces) == pytest.approx(0.119)
    forces[50:, 1] = 0.2  # a touch before the reach: no reach step to measure
    assert np.isnan(reach_lead_rad(actions, FRAGILE, 0.0, forces))


def test_the_reach_offset_measures_the_arm_off_the_demonstrators_way_in_not_early_or_late_along_it():
    from policy.scripted import grasp_point_m, path_distance_m, reach_offset_m, reach_path_m, schedule_phase
    from teleserver.drivers.sim import SimDriver, SimDriverConfig

    rollout = RolloutConfig(task=FRAGILE, cameras=())
    plain = run_episode(SEED, ScriptedController(ScriptedConfig(), FRAGILE), rollout)
    with SimDriver(SimDriverConfig(mode="lockstep", seed=SEED, cameras=(), task=FRAGILE, scene=rollout.scene())) as d:
        assert d.sim.block == plain.block
    path = reach_path_m(plain.block, FRAGILE, scene=rollout.scene())
    reach = [k for k in range(FRAGILE.steps) if schedule_phase(k, FRAGILE) == "reach"]
    assert len(path) == reach[-1] + 1  # the approach and the reach
    # the demonstrator's rollout is its way in, set-point for set-point (its arm depends on nothing measured)
    np.testing.assert_allclose([grasp_point_m(a) for a in plain.actions[:len(path)]], path, atol=1e-9)
    assert reach_offset_m(plain.actions, path, FRAGILE) < 1e-9
    # late by 10 steps along the same way: nothing; the reach lead would count such a hand as behind, this not
    late = np.concatenate([np.repeat(plain.actions[:1], 10, axis=0), plain.actions[:-10]])
    assert reach_offset_m(late, path, FRAGILE) < 1e-9
    # the wrist's last joint turned through the reach, up to 0.1 rad: the grasp point (0.15 m out) swings off the way
    turned = plain.actions.copy()
    turned[reach, 6] += 0.1 * (np.arange(len(reach)) + 1) / len(reach)
    dist = path_distance_m(np.array([grasp_point_m(turned[k]) for k in reach]), path)
    moved = [np.linalg.norm(grasp_point_m(turned[k]) - grasp_point_m(plain.actions[k])) for k in reach]
    assert np.all(dist <= np.array(moved) + 1e-9)  # at most the displacement (the way may pass nearer)
    assert reach_offset_m(turned, path, FRAGILE) == pytest.approx(dist.max(), abs=1e-9) and dist.max() > 0.005
    forces = np.zeros((FRAGILE.steps, 5))
    forces[reach[10]:, 2] = 0.2  # touching from the reach's 11th step: its first 10 count
    assert reach_offset_m(turned, path, FRAGILE, forces_n=forces) == pytest.approx(dist[:10].max(), abs=1e-9)
    assert dist[:10].max() < 0.3 * dist.max()
    forces[:, 2] = 0.2  # touching before the reach
    assert np.isnan(reach_offset_m(turned, path, FRAGILE, forces_n=forces))


def test_the_committed_margin_table_comes_back_from_margin_json():
    """docs/results/policy-cpu-small-fragile/README.md's margin table, cell by cell, from the committed run."""
    import re

    root = Path(__file__).resolve().parents[1] / "docs" / "results" / "policy-cpu-small-fragile"
    cells = {(c["preshape"], c["lead_rad"], c["over_rad"]): c
             for c in json.loads((root / "margin" / "margin.json").read_text())["cells"]}
    text = (root / "README.md").read_text()
    section = text[text.index("## The task's margin"):text.index("## Cost")]
    rows = [ln for ln in section.splitlines() if re.match(r"\| (none|lead [\d.]+|over [\d.]+)", ln)]
    assert len(rows) == 10
    for ln in rows:
        label, *cols = [c.strip() for c in ln.strip("|").split("|")]
        kind, _, value = label.partition(" (")[0].partition(" ")
        lead, over = (float(value), 0.0) if kind == "lead" else (0.0, float(value)) if kind == "over" else (0.0, 0.0)
        for preshape, col in zip((0.5, 0.25), cols):
            figures = re.fullmatch(r"\**(\d+)/(\d+), (\d+) \((\d+) / (\d+) / (\d+)\)\**", col).groups()
            c = cells[(preshape, lead, over)]
            expected = (c["successes"], c["n"], c["broke"], *c["broke_in"].values())
            assert tuple(map(int, figures)) == expected, (label, col)
    # the committed reports' breaks, placed on the schedule (the same section)
    from policy.scripted import broke_in

    reports = {"ACT": ("report.json", "act"), "Haptic-ACT": ("report.json", "haptic-act"),
               "force dropout": ("force-dropout/report.json", "haptic-act"), "DART": ("dart/report.json", "haptic-act"),
               "DAgger": ("dagger/report.json", "haptic-act-dagger")}
    flat = " ".join(section.split())
    for label, (path, group) in reports.items():
        (g,) = [g for g in json.loads((root / path).read_text())["data"]["groups"] if g["name"] == group]
        where = broke_in(g["events"], FRAGILE)
        n = sum(e.get("broke") is not None for e in g["events"])
        assert f"{label} {where['before']} / {where['close']} / {where['after']} of {n}" in flat, label


def test_the_committed_wide_reach_table_comes_back_from_its_reports():
    """docs/results/policy-cpu-small-fragile/README.md's wide-reach table, row by row, from the committed reports:
    successes, breaks on the schedule, never lifted, grasps (before the lift), the medians of reach lead and offset,
    and the grasp's lag behind the demonstrator on the same seed."""
    import re

    from policy.scripted import broke_in, schedule_phase

    root = Path(__file__).resolve().parents[1] / "docs" / "results" / "policy-cpu-small-fragile"

    def groups(path):
        return {g["name"]: g for g in json.loads((root / "wide" / path).read_text())["data"]["groups"]}

    demo = groups("report.json")["scripted"]
    demo_grasp = dict(zip(demo["seeds"], (e["grasp"] for e in demo["events"])))

    def row(g):
        ev, where = g["events"], broke_in(g["events"], FRAGILE)
        grasps = [(s, e["grasp"]) for s, e in zip(g["seeds"], ev) if e["grasp"] is not None]
        before = sum(schedule_phase(k, FRAGILE) in ("approach", "reach", "close") for _, k in grasps)
        lag = [k - demo_grasp[s] for s, k in grasps if demo_grasp.get(s) is not None]
        leads = [x for x in g["reach_lead_rad"] if x is not None]
        offsets = [x for x in g["reach_offset_m"] if x is not None]
        return [f"{g['successes']}/{g['episodes']}", f"{g['broke']} ({where['before']} / {where['close']} / "
                f"{where['after']})", str(sum(e["lift"] is None for e in ev)), f"{len(grasps)} ({before})",
                f"{np.median(leads):.3f}", f"{1e3 * np.median(offsets):.1f}",
                f"{np.median(lag):+.0f}" if lag else "none grasped"]

    expected = {"scripted demonstrator": demo}
    for model, label in (("act", "ACT"), ("haptic-act", "Haptic-ACT")):
        expected[f"{label}, its own arm"] = groups("report.json")[model]
        expected[f"{label}, the demonstrator's arm"] = groups("scripted-arm/report.json")[f"{model}-arm"]
        expected[f"{label}, the demonstrator's arm, chunk execution"] = \
            groups(f"scripted-arm-chunk/{model}-report.json")[f"{model}-arm-chunk"]
    text = (root / "README.md").read_text()
    section = text[text.index("## The wider reach"):text.index("## Cost")]
    rows = {cols[0]: cols[1:] for cols in ([c.strip() for c in ln.strip("|").split("|")]
                                           for ln in section.splitlines() if re.match(r"\| (scripted|ACT|Haptic)", ln))}
    assert rows.keys() == expected.keys()
    for label, g in expected.items():
        assert rows[label] == row(g), label
