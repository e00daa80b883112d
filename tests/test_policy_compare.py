"""`policy compare`: success rates of groups from different report.json files, with the statistics of `policy eval`
(Wilson intervals, Fisher's exact test, the exact test stratified by evaluation seed over the shared seeds)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from policy.cli import main
from policy.compare import compare_groups, load_group, report
from teleserver.analysis.stats import fisher_exact

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results" / "policy-cpu-small-fragile"


def _report(path: Path, groups: dict[str, tuple[list[int], list[bool]]], variant: str = "fragile") -> Path:
    """A minimal report.json: per group its seeds and outcomes (events record broke; struck on the first only)."""
    rows = []
    for i, (name, (seeds, outcomes)) in enumerate(groups.items()):
        events = [{"broke": None if ok else 100, **({"struck": None} if i == 0 else {})} for ok in outcomes]
        rows.append({"name": name, "successes": sum(outcomes), "episodes": len(outcomes), "seeds": seeds,
                     "outcomes": outcomes, "events": events,
                     "tasks": [{"variant": variant, "seed": s, "break_force_n": 2.0} for s in seeds]})
    path.write_text(json.dumps({"data": {"task": {"variant": variant}, "groups": rows}}))
    return path


def test_the_committed_cross_study_figures_come_back_from_the_reports(tmp_path, capsys):
    """docs/results/policy-cpu-small-fragile/README.md quotes force dropout's Haptic-ACT against the first study's
    groups (11/100 vs 2/100, p 0.018; vs ACT's 18/100, p 0.23): one command from the two report.json files."""
    rc = main(["compare", f"{RESULTS}/report.json:act", f"{RESULTS}/report.json:haptic-act",
               f"{RESULTS}/force-dropout/report.json:haptic-act", "--names", "act,haptic-act,haptic-act-fd",
               "--out", str(tmp_path)])
    assert rc == 0
    data = json.loads((tmp_path / "compare.json").read_text())
    c = data["data"]["comparisons"]
    assert set(c) == {"act vs haptic-act", "act vs haptic-act-fd", "haptic-act vs haptic-act-fd"}
    fd = c["haptic-act vs haptic-act-fd"]
    assert (fd["rate_a"]["successes"], fd["rate_b"]["successes"]) == (2, 11)
    assert fd["p_fisher"] == pytest.approx(fisher_exact(2, 100, 11, 100), rel=1e-5)
    assert round(fd["p_fisher"], 3) == 0.018 and fd["n_strata"] == 50 and fd["intervals_overlap"]
    assert round(c["act vs haptic-act-fd"]["p_fisher"], 2) == 0.23
    # the first study's own comparison, as its report has it
    own = json.loads((RESULTS / "report.json").read_text())["data"]["success_comparisons"]["act vs haptic-act"]
    assert c["act vs haptic-act"]["p_fisher"] == own["p_fisher"]
    assert c["act vs haptic-act"]["p_stratified"] == pytest.approx(own["p_stratified"], rel=1e-5)
    groups = {g["label"]: g for g in data["data"]["groups"]}
    assert groups["haptic-act-fd"]["broke"] == 53 and groups["act"]["struck"] is None  # not recorded then
    assert data["command"][:2] == ["policy", "compare"] and "git_commit" in data["provenance"]
    out = capsys.readouterr().out
    assert "| haptic-act | haptic-act-fd | +9.0 | 0.0184 | * | 0.0189 (50 seeds) | yes |" in out
    assert (tmp_path / "compare.md").read_text().endswith(out)


def test_the_committed_dart_and_dagger_figures_come_back_from_the_reports(tmp_path):
    """The README's DART and DAgger rows: 0/100 (vs 2/100 p 0.50, vs force dropout's 11/100 p 0.0007, vs ACT's 18/100
    p 3e-6), then 1/100 after a DAgger round (vs DART p 1.0), breaking 31 times instead of 88."""
    rc = main(["compare", f"{RESULTS}/report.json:act", f"{RESULTS}/report.json:haptic-act",
               f"{RESULTS}/force-dropout/report.json:haptic-act", f"{RESULTS}/dart/report.json:haptic-act",
               f"{RESULTS}/dagger/report.json:haptic-act-dagger",
               "--names", "act,haptic-act,haptic-act-fd,haptic-act-dart,haptic-act-dagger", "--out", str(tmp_path)])
    assert rc == 0
    data = json.loads((tmp_path / "compare.json").read_text())["data"]
    c = data["comparisons"]
    assert round(c["haptic-act vs haptic-act-dart"]["p_fisher"], 2) == 0.50
    assert round(c["haptic-act-fd vs haptic-act-dart"]["p_fisher"], 4) == 0.0007
    assert f'{c["act vs haptic-act-dart"]["p_fisher"]:.0e}' == "3e-06"
    assert c["haptic-act-dart vs haptic-act-dagger"]["p_fisher"] == pytest.approx(1.0)
    groups = {g["label"]: g for g in data["groups"]}
    assert (groups["haptic-act-dart"]["successes"], groups["haptic-act-dagger"]["successes"]) == (0, 1)
    assert (groups["haptic-act-dart"]["broke"], groups["haptic-act-dagger"]["broke"]) == (88, 31)
    assert (groups["haptic-act-dart"]["struck"], groups["haptic-act-dagger"]["struck"]) == (69, 87)


def test_the_stratified_test_pairs_only_the_seeds_both_groups_ran(tmp_path):
    a = _report(tmp_path / "a.json", {"x": ([1, 2, 3, 4], [True, True, False, False])})
    b = _report(tmp_path / "b.json", {"y": ([3, 4, 5, 6], [True, True, False, False]),
                                       "z": ([7, 8, 9, 10], [False] * 4)})
    x, y, z = load_group(f"{a}:x"), load_group(f"{b}:y"), load_group(f"{b}:z")
    c = compare_groups([x, y, z])
    # x and y share seeds 3 and 4 (x fails both, y passes both); x and z share none
    # two strata (x 0/1 and 0/1, y 1/1 and 1/1): the exact conditional test's two-sided p is 0.5
    assert c[("x", "y")].n_strata == 2 and c[("x", "y")].p_stratified == pytest.approx(0.5, rel=1e-9)
    assert c[("x", "z")].p_stratified is None and c[("x", "z")].n_strata == 0
    assert c[("x", "y")].p_fisher == pytest.approx(fisher_exact(2, 4, 2, 4))
    assert list(compare_groups([x, y, z], against_first=True)) == [("x", "y"), ("x", "z")]
    assert main(["compare", f"{a}:x", f"{b}:y", f"{b}:z", "--against-first", "--out", str(tmp_path / "o")]) == 0
    assert set(json.loads((tmp_path / "o" / "compare.json").read_text())["data"]["comparisons"]) == {
        "x vs y", "x vs z"}
    md, data = report([x, z])
    assert "no shared seed" in md and data["groups"][1]["struck"] is None and data["groups"][0]["struck"] == 0


def test_what_cannot_be_compared_is_refused_by_name(tmp_path, capsys):
    a = _report(tmp_path / "a.json", {"x": ([1, 2], [True, False])})
    b = _report(tmp_path / "b.json", {"x": ([1, 2], [False, False])}, variant="pick_place")
    with pytest.raises(ValueError, match="has no group 'nope'; it has x"):
        load_group(f"{a}:nope")
    with pytest.raises(ValueError, match="expected REPORT.json:GROUP"):
        load_group(str(a))
    with pytest.raises(ValueError, match="different task variants"):
        compare_groups([load_group(f"{a}:x"), load_group(f"{b}:x", "x2")])
    with pytest.raises(ValueError, match="labels repeat"):
        compare_groups([load_group(f"{a}:x"), load_group(f"{a}:x")])
    old = json.loads(a.read_text())
    del old["data"]["groups"][0]["outcomes"]
    (tmp_path / "old.json").write_text(json.dumps(old))
    with pytest.raises(ValueError, match="no per-episode outcomes"):
        load_group(f"{tmp_path / 'old.json'}:x")
    with pytest.raises(ValueError, match="No such file"):
        load_group(f"{tmp_path / 'missing.json'}:x")
    with pytest.raises(ValueError, match="Is a directory"):
        load_group(f"{tmp_path}:x")
    (tmp_path / "bad.json").write_text("{}")
    assert main(["compare", f"{tmp_path / 'bad.json'}:x", f"{a}:x"]) == 2
    assert "not a `policy eval` report.json" in capsys.readouterr().err
    assert main(["compare", f"{a}:x", f"{a}:x", "--names", "one"]) == 2
    assert "--names gives 1 names for 2 groups" in capsys.readouterr().err


def _edit(tmp_path: Path, src: Path, name: str, change) -> Path:
    data = json.loads(src.read_text())
    change(data["data"])
    out = tmp_path / f"{name}.json"
    out.write_text(json.dumps(data))
    return out


@pytest.mark.parametrize("change, why", [
    (lambda d: d["groups"][0].pop("successes"), "disagree with its success count"),
    (lambda d: d["groups"][0].update(successes=2), "disagree with its success count"),
    (lambda d: d["groups"][0].update(seeds=[None, 2]), "`seeds` is not a list of int"),
    (lambda d: d["groups"][0].update(seeds=[1.7, 2.2]), "`seeds` is not a list of int"),  # no silent truncation
    (lambda d: d["groups"][0].update(outcomes=["true", "false"]), "`outcomes` is not a list of bool"),
    (lambda d: d["groups"][0].update(outcomes="TF"), "`outcomes` is not a list of bool"),
    (lambda d: d["groups"][0].update(events=[1, 2]), "`events` is not a list of dict"),
    (lambda d: d["groups"][0].update(tasks=["fragile", "fragile"]), "`tasks` is not a list of dict"),
    (lambda d: d.update(task="fragile"), "not a `policy eval` report.json group"),
    (lambda d: d["groups"][0]["tasks"][1].update(variant="heavy"), r"mixes task variants \['fragile', 'heavy'\]"),
    (lambda d: d["groups"].append(dict(d["groups"][0])), "2 groups are named 'x'; the name is ambiguous"),
])
def test_a_malformed_or_ambiguous_group_is_one_clear_line(tmp_path, capsys, change, why):
    """Whatever a report.json holds, `policy compare` names the group and what is wrong with it (rc 2), never a
    traceback, and never reads a wrong type as an outcome or a seed."""
    a = _report(tmp_path / "a.json", {"x": ([1, 2], [True, False])})
    bad = _edit(tmp_path, a, "bad", change)
    with pytest.raises(ValueError, match=why):
        load_group(f"{bad}:x")
    assert main(["compare", f"{bad}:x", f"{a}:x", "--names", "b,a"]) == 2
    assert f"{bad}" in capsys.readouterr().err


def test_groups_that_are_not_independent_samples_of_one_task_are_refused(tmp_path, capsys):
    """The stratified test pairs episodes by seed: the seeds must have drawn the same task in both reports, and
    the groups must not share episodes (a pool and its own training seed, or one group under two labels)."""
    a = _report(tmp_path / "a.json", {"x": ([1, 2], [True, False])})
    pool = _edit(tmp_path, a, "pool", lambda d: d["groups"].extend([
        dict(d["groups"][0], name="x#1", pooled_in="x"), dict(d["groups"][0], name="x#2", pooled_in="x")]))
    with pytest.raises(ValueError, match="one pools the other's episodes"):
        compare_groups([load_group(f"{pool}:x"), load_group(f"{pool}:x#1")])
    with pytest.raises(ValueError, match="are the same group"):
        compare_groups([load_group(f"{a}:x", "one"), load_group(f"{a}:x", "two")])
    # a pool's two training seeds are separate samples: compared (as `policy eval` compares them)
    assert compare_groups([load_group(f"{pool}:x#1"), load_group(f"{pool}:x#2")])
    base = _edit(tmp_path, a, "base", lambda d: d["task"].update(break_force_n=[1.5, 3.0], steps=400))
    other_range = _edit(tmp_path, base, "range", lambda d: d["task"].update(break_force_n=[5.0, 9.0], steps=100))
    with pytest.raises(ValueError, match="different task configurations .*break_force_n, steps"):
        compare_groups([load_group(f"{base}:x"), load_group(f"{other_range}:x", "y")])
    # a setting one report records and an older one does not is not a difference (it is named in the output)
    newer = _edit(tmp_path, a, "newer", lambda d: (d["task"].update(strike_force_n=10.0),
                                                   d["groups"][0]["tasks"][1].update(block_mass_kg=0.05)))
    md, data = report([load_group(f"{a}:x"), load_group(f"{newer}:x", "y")])
    assert data["task_keys_not_compared"] == ["strike_force_n"] and "not compared): strike_force_n." in md
    other_draw = _edit(tmp_path, a, "draw", lambda d: d["groups"][0]["tasks"][1].update(break_force_n=8.0))
    with pytest.raises(ValueError, match="drew different tasks on 1 shared seeds"):
        compare_groups([load_group(f"{a}:x"), load_group(f"{other_draw}:x", "y")])
    assert main(["compare", f"{a}:x", f"{other_draw}:x", "--names", "a,"]) == 2
    assert "has an empty name" in capsys.readouterr().err
    (tmp_path / "file").write_text("")
    assert main(["compare", f"{a}:x", f"{other_draw}:x", "--names", "a,b", "--out", str(tmp_path / "file")]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err
