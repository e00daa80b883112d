"""`policy study` end to end on a tiny budget: demonstrations, ACT and Haptic-ACT from two training seeds, the
evaluation pooled per model, and a second run that resumes from everything on disk (nothing is redone)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace

import pytest

from policy.study import BUDGETS, StudyConfig, headline, study
from teleserver.provenance import provenance


def test_tiny_study_runs_end_to_end_pools_seeds_and_resumes(tmp_path):
    cfg = StudyConfig(**(BUDGETS["tiny"] | {"task": "fragile", "train_seeds": (0, 1), "eval_episodes": 1}))
    lines: list[str] = []
    report = study(tmp_path, cfg, log_fn=lines.append, command=["policy", "study", "--budget", "tiny"])
    data = json.loads((tmp_path / "report" / "report.json").read_text())["data"]
    c = data["success_comparisons"]["act vs haptic-act"]  # the last line: the answer, from the report's numbers
    assert lines[-1] == f"study: {headline(report)}" and lines[-1].startswith("study: haptic-act ")
    assert f"{100 * c['diff']:+.1f} points" in lines[-1] and "intervals overlap" in lines[-1]
    groups = {g["name"]: g for g in data["groups"]}
    assert set(groups) == {"act#1", "act#2", "act", "haptic-act#1", "haptic-act#2", "haptic-act", "scripted"}
    assert groups["act"]["members"] == ["act#1", "act#2"] and groups["act"]["episodes"] == 2
    assert groups["act#1"]["pooled_in"] == "act" and "training seed 1" in groups["act#2"]["source"]
    # comparisons between pooled models (and the scripted demonstrator), not between training seeds
    assert set(data["success_comparisons"]) == {"act vs haptic-act", "act vs scripted", "haptic-act vs scripted"}
    assert groups["scripted"]["tasks"][0]["variant"] == "fragile" and "break_force_n" in groups["scripted"]["tasks"][0]
    assert data["task"]["variant"] == "fragile"
    assert (tmp_path / "ckpt" / "haptic-act-s1" / "last.pt").exists()
    assert json.loads((tmp_path / "study.json").read_text())["provenance"] == provenance()  # the code it ran
    md = (tmp_path / "report" / "report.md").read_text()
    assert "Fisher" in md and "Wilson" in md and "fragile" in md
    assert "is not in its interval).\n\n| group |" in md  # the note is a paragraph of its own, the table renders
    # every model's training seeds against each other, and the stratified test on the shared evaluation seed
    assert set(data["training_seed_comparisons"]) == {"act#1 vs act#2", "haptic-act#1 vs haptic-act#2"}
    assert "Training seeds of each model against each other" in md and "stratified by seed" in md
    # one evaluation seed: one stratum, so the stratified test is Fisher's on the same table
    assert c["n_strata"] == 1 and c["p_stratified"] == pytest.approx(c["p_fisher"], rel=1e-5)
    assert "stratified by evaluation seed" in lines[-1]
    assert groups["act"]["outcomes"] == groups["act#1"]["outcomes"] + groups["act#2"]["outcomes"]
    assert len(groups["act"]["outcomes"]) == 2
    # Again: the demonstrations, the checkpoints and the rollouts on disk are reused, the report is the same.
    rollouts = {p.name: p.read_text() for p in (tmp_path / "report" / "rollouts").glob("*.jsonl")}
    mtimes = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*.pt")} | {
        p: p.stat().st_mtime_ns for p in tmp_path.rglob("*.mcap")}
    study(tmp_path, cfg, log_fn=lambda s: None, command=["policy", "study", "--budget", "tiny"])
    assert {p.name: p.read_text() for p in (tmp_path / "report" / "rollouts").glob("*.jsonl")} == rollouts
    assert {p: p.stat().st_mtime_ns for p in mtimes} == mtimes
    assert json.loads((tmp_path / "report" / "report.json").read_text())["data"]["groups"] == data["groups"]


def test_parallel_evaluation_splits_the_seeds_and_the_report_reads_their_rollouts_back(tmp_path):
    """eval_workers > 1: `policy eval` processes roll disjoint seed ranges out; the final evaluation reads every
    rollout back under the same keys (it rolls nothing out itself), so the report is that of one process."""
    cfg = StudyConfig(**(BUDGETS["tiny"] | {"task": "fragile", "eval_episodes": 2, "eval_workers": 2}))
    study(tmp_path, cfg, log_fn=lambda s: None, command=["policy", "study", "--budget", "tiny"])
    parts = sorted((tmp_path / "report" / "parts").iterdir())
    assert [p.name for p in parts] == ["part-0", "part-1"]
    seeds = {p.name: [json.loads(ln)["seed"] for ln in (p / "rollouts" / "act.jsonl").read_text().splitlines()]
             for p in parts}
    assert seeds == {"part-0": [1000], "part-1": [1001]}
    groups = {g["name"]: g for g in json.loads((tmp_path / "report" / "report.json").read_text())["data"]["groups"]}
    assert groups["act"]["episodes"] == groups["haptic-act"]["episodes"] == groups["scripted"]["episodes"] == 2
    for name in ("act", "haptic-act", "scripted"):
        merged = (tmp_path / "report" / "rollouts" / f"{name}.jsonl").read_text().splitlines()
        assert sorted(json.loads(ln)["seed"] for ln in merged) == [1000, 1001], name  # nothing appended again


def test_parallel_trainings_give_the_models_of_sequential_ones(tmp_path, capfd):
    """train_workers > 1: each model x seed trains in a spawned process; the weights are those of the same trainings
    run one after another in this process (same seeds, one thread), and the order of the checkpoints is kept."""
    import torch

    from policy.study import _collect, _train_all

    cfg = StudyConfig(**(BUDGETS["tiny"] | {"task": "fragile", "train_seeds": (0, 1)}))
    files = _collect(tmp_path / "shared", cfg, lambda s: None)
    got = {}
    for workers, amp, dropout in ((1, "off", 0.0), (3, "off", 0.0), (2, "bf16", 0.5)):
        cost: dict[str, float] = {}
        ckpts, names = _train_all(files, tmp_path / f"w{workers}",
                                  replace(cfg, train_workers=workers, amp=amp, force_dropout=dropout),
                                  lambda s: None, cost)
        assert names == ["act", "act", "haptic-act", "haptic-act"]
        assert [p.parent.name for p in ckpts] == ["act-s0", "act-s1", "haptic-act-s0", "haptic-act-s1"]
        assert set(cost) == {f"train_{m}_s{s}_s" for m in ("act", "haptic-act") for s in (0, 1)}
        got[workers] = [torch.load(p, map_location="cpu", weights_only=False) for p in ckpts]
    # each spawned training logs its progress, named by its job
    err = capfd.readouterr().err
    assert "INFO [haptic-act s1] policy.act.train: epoch 2/2" in err, err[-3000:]
    seq, par = ([c["state_dict"] for c in got[w]] for w in (1, 3))
    for a, b in zip(seq, par):
        assert a.keys() == b.keys()
        for k in a:
            assert torch.allclose(a[k].float(), b[k].float(), atol=1e-5), k
    # the training seed matters (so the comparison above is not between equal models by construction)
    assert any(not torch.allclose(seq[0][k].float(), seq[1][k].float()) for k in seq[0])
    # --amp bf16 reaches the spawned trainings: recorded in the checkpoint, and other arithmetic than float32's
    bf16 = got[2][0]
    assert bf16["config"]["train"]["amp"] == "bf16" and got[1][0]["config"]["train"]["amp"] == "off"
    assert any(not torch.allclose(bf16["state_dict"][k].float(), seq[0][k].float()) for k in seq[0])
    # --force-dropout reaches Haptic-ACT's trainings only (ACT ignores the forces), and their commands
    assert [c["config"]["train"]["force_dropout"] for c in got[2]] == [0.0, 0.0, 0.5, 0.5]
    assert "--force-dropout 0.5" in " ".join(got[2][2]["command"]) and "--force-dropout" not in got[2][0]["command"]
    # a finished study's Haptic-ACT is not reused under another P (it would be reported as trained with it)
    with pytest.raises(ValueError, match="force_dropout 0.5"):
        _train_all(files, tmp_path / "w2", replace(cfg, amp="bf16"), lambda s: None, {})
    # ... nor under another batch size; the recorded command names the batch and the image size it trained with
    with pytest.raises(ValueError, match="batch size 2, not the study's 3"):
        _train_all(files, tmp_path / "w2", replace(cfg, amp="bf16", force_dropout=0.5, batch_size=3), lambda s: None,
                   {})
    assert "--batch-size 2 --image-size 48x64" in " ".join(got[2][2]["command"])
    # the tiny budget trains the tiny architecture (not the preset's default)
    model = got[1][0]["config"]["model"]
    assert model["hidden"] == 64 and tuple(model["image_size"]) == (48, 64)


CHILDREN = """
import os, sys, time
from concurrent.futures import ProcessPoolExecutor
import multiprocessing
from policy.study import _start, _worker_init

# a part, as `policy collect` / `policy eval` start (policy.cli calls die_with_parent_from_env first)
part = _start([sys.executable, "-c", "from policy.lifetime import die_with_parent_from_env; "
               "die_with_parent_from_env(); import time; time.sleep(120)"], dict(os.environ))
pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"), initializer=_worker_init,
                           initargs=(1, os.getpid()))
training = pool.submit(os.getpid).result()
pool.submit(time.sleep, 120)
print(part.pid, training, flush=True)
time.sleep(120)
"""


def _running(pid: int) -> bool:
    """Alive and not a zombie (an orphan is reparented to a PID 1 that may not reap it at once)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_a_killed_study_takes_its_trainings_and_parts_with_it():
    """SIGKILL of the study (no signal reaches its children) ends its part processes and its pool's trainings:
    a restarted study never resumes a checkpoint that an orphan is still writing."""
    if not sys.platform.startswith("linux"):
        pytest.skip("PR_SET_PDEATHSIG is Linux's")
    import select

    study_proc = subprocess.Popen([sys.executable, "-c", CHILDREN], stdout=subprocess.PIPE, text=True)
    try:
        assert select.select([study_proc.stdout], [], [], 120)[0], "the study-like process printed no pids"
        pids = [int(p) for p in study_proc.stdout.readline().split()]
        assert len(pids) == 2 and all(_running(p) for p in pids)
    finally:
        study_proc.kill()
        study_proc.wait()
    deadline = time.monotonic() + 60  # a condition, not a timing: they go within milliseconds of the kill
    while any(_running(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    left = [p for p in pids if _running(p)]
    for p in left:
        os.kill(p, signal.SIGKILL)
    assert not left, f"processes {left} outlived the killed study"


def test_the_stratified_test_pairs_the_models_on_their_evaluation_seeds():
    """Pooled training seeds: per evaluation seed, each model's successes of its checkpoints; a group whose
    outcomes do not match its episodes (a pooled group with such a member) gives no strata."""
    import numpy as np

    from policy.evaluate import GroupResult, pooled
    from teleserver.analysis.stats import fisher_exact, stratified_exact

    def group(name, outcomes, seeds=range(1000, 1006)):
        g = GroupResult(name, sum(outcomes), len(outcomes), list(seeds), [], [], np.zeros((0, 5)), np.zeros((0, 5)),
                        [])
        g.outcomes = [bool(o) for o in outcomes]
        return g

    act = pooled("act", [group("act#1", [1, 0, 0, 0, 0, 0]), group("act#2", [1, 1, 0, 0, 0, 0])])
    hap = pooled("haptic-act", [group("haptic-act#1", [1, 1, 1, 1, 0, 1]), group("haptic-act#2", [1, 1, 1, 0, 1, 1])])
    strata = act.strata_with(hap)
    assert strata == [(2, 2, 2, 2), (1, 2, 2, 2), (0, 2, 2, 2), (0, 2, 1, 2), (0, 2, 1, 2), (0, 2, 2, 2)]
    # seed 1000, which every checkpoint passes, carries no evidence: the paired test is sharper than pooled Fisher
    p = stratified_exact(strata)
    assert p == pytest.approx(1 / 144, rel=1e-9) and p < fisher_exact(3, 12, 10, 12)
    assert group("live", [1, 0], seeds=[1000, 1001]).strata_with(act) == [(1, 1, 2, 2), (0, 1, 1, 2)]
    older = group("old", [1, 0], seeds=[1000, 1001])
    older.outcomes = []
    assert older.strata_with(act) == [] and act.strata_with(older) == []
    assert pooled("x", [older, group("y", [1], seeds=[1000])]).outcomes == []


def test_the_headline_says_whether_the_intervals_overlap():
    from teleserver.analysis.stats import compare_rates

    def report(a, b):
        c = compare_rates("act", a, 50, "haptic-act", b, 50).to_dict()
        return {"data": {"success_comparisons": {"act vs haptic-act": c}}}

    far, near = headline(report(10, 35)), headline(report(20, 24))
    assert far.startswith("haptic-act 35/50 (70 %") and "vs act 10/50 (20 %" in far
    assert "+50.0 points" in far and far.endswith("intervals do not overlap")
    assert "+8.0 points" in near and near.endswith("intervals overlap")
    assert headline({"data": {"success_comparisons": {}}}) == ""
    # one model (a screening run): each group's rate, pooled over the training seeds, members left out
    one = {"success_comparisons": {}, "groups": [
        {"name": "haptic-act#1", "successes": 20, "episodes": 50, "pooled_in": "haptic-act"},
        {"name": "haptic-act#2", "successes": 10, "episodes": 50, "pooled_in": "haptic-act"},
        {"name": "haptic-act", "successes": 30, "episodes": 100},
        {"name": "scripted", "successes": 48, "episodes": 50}]}
    assert headline({"data": one}) == ("haptic-act 30/100 (30 %, 95 % CI 22-40 %); "
                                       "scripted 48/50 (96 %, 95 % CI 87-99 %)")
    paired = compare_rates("act", 10, 50, "haptic-act", 35, 50, strata=[(0, 1, 1, 1)] * 25 + [(1, 1, 1, 1)] * 10
                           + [(0, 1, 0, 1)] * 15).to_dict()
    assert "Fisher p 8.4e-07 (stratified by evaluation seed 6e-08), intervals do not overlap" in headline(
        {"data": {"success_comparisons": {"act vs haptic-act": paired}}})


def test_a_groups_strikes_are_counted_only_where_every_episode_records_them():
    import numpy as np

    from policy.evaluate import GroupResult

    def group(events):
        return GroupResult("g", 0, len(events), list(range(len(events))), events, [""] * len(events),
                           np.zeros((0, 5)), np.zeros((0, 5)), [])

    new = {"grasp": 150, "lift": None, "release": None, "drop": None, "broke": None}
    assert group([new | {"struck": 106}, new | {"struck": None}, new | {"struck": 90}]).struck == 2
    assert group([new | {"struck": None}]).struck == 0
    assert group([new | {"struck": 106}, new]).struck is None  # one episode cached before the event: unknown
    assert group([]).struck is None
