"""`policy study` end to end on a tiny budget: demonstrations, ACT and Haptic-ACT from two training seeds, the
evaluation pooled per model, and a second run that resumes from everything on disk (nothing is redone)."""

from __future__ import annotations

import json

from policy.study import BUDGETS, StudyConfig, study


def test_tiny_study_runs_end_to_end_pools_seeds_and_resumes(tmp_path):
    cfg = StudyConfig(**(BUDGETS["tiny"] | {"task": "fragile", "train_seeds": (0, 1), "eval_episodes": 1}))
    study(tmp_path, cfg, log_fn=lambda s: None, command=["policy", "study", "--budget", "tiny"])
    data = json.loads((tmp_path / "report" / "report.json").read_text())["data"]
    groups = {g["name"]: g for g in data["groups"]}
    assert set(groups) == {"act#1", "act#2", "act", "haptic-act#1", "haptic-act#2", "haptic-act", "scripted"}
    assert groups["act"]["members"] == ["act#1", "act#2"] and groups["act"]["episodes"] == 2
    assert groups["act#1"]["pooled_in"] == "act" and "training seed 1" in groups["act#2"]["source"]
    # comparisons between pooled models (and the scripted demonstrator), not between training seeds
    assert set(data["success_comparisons"]) == {"act vs haptic-act", "act vs scripted", "haptic-act vs scripted"}
    assert groups["scripted"]["tasks"][0]["variant"] == "fragile" and "break_force_n" in groups["scripted"]["tasks"][0]
    assert data["task"]["variant"] == "fragile"
    assert (tmp_path / "ckpt" / "haptic-act-s1" / "last.pt").exists()
    md = (tmp_path / "report" / "report.md").read_text()
    assert "Fisher" in md and "Wilson" in md and "fragile" in md
    # Again: the demonstrations, the checkpoints and the rollouts on disk are reused, the report is the same.
    rollouts = {p.name: p.read_text() for p in (tmp_path / "report" / "rollouts").glob("*.jsonl")}
    mtimes = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*.pt")} | {
        p: p.stat().st_mtime_ns for p in tmp_path.rglob("*.mcap")}
    study(tmp_path, cfg, log_fn=lambda s: None, command=["policy", "study", "--budget", "tiny"])
    assert {p.name: p.read_text() for p in (tmp_path / "report" / "rollouts").glob("*.jsonl")} == rollouts
    assert {p: p.stat().st_mtime_ns for p in mtimes} == mtimes
    assert json.loads((tmp_path / "report" / "report.json").read_text())["data"]["groups"] == data["groups"]
