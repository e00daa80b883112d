"""collect -> train -> eval through the `policy` command, end to end, small enough for CI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

from policy.dataset import DatasetConfig, load_episodes  # noqa: E402
from teleserver.provenance import git_commit  # noqa: E402

POLICY = [sys.executable, "-m", "policy.cli"]


ENV = {**os.environ, "OMP_NUM_THREADS": "1"}  # small models: one thread each, whatever the machine's load


def run(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    p = subprocess.run([*POLICY, *args], capture_output=True, text=True, timeout=timeout, env=ENV)
    assert p.returncode == 0, f"policy {args[0]} failed:\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}"
    return p


def test_collect_train_eval_end_to_end(tmp_path: Path):
    demos, ckpt, report = tmp_path / "demos", tmp_path / "ckpt", tmp_path / "report"
    # Each product names the code that made it: this checkout's commit (none where the tests run from no checkout).
    commit, _ = git_commit()
    run("collect", "--out", str(demos), "-n", "2", "--seed", "3", "--camera-size", "64x80")
    summary = json.loads((demos / "summary.json").read_text())
    assert summary["episodes"] == 2 and summary["successes"] == 2
    files = sorted(demos.glob("*.mcap"))
    assert len(files) == 2
    # The same reader serves scripted and teleoperated recordings: 400 steps at 50 Hz, images, forces, actions.
    eps = load_episodes(demos, DatasetConfig(cameras=("front",)))
    assert [len(e) for e in eps] == [400, 400]
    assert eps[0].images["front"].shape == (400, 64, 80, 3) and eps[0].forces[:, :3].max() > 0.3
    assert eps[0].metadata["sim"]["seed"] == "3" and eps[0].operator_id == "scripted"
    assert eps[0].metadata["software"].get("git_commit") == commit == summary["provenance"].get("git_commit")
    assert eps[0].metadata["software"]["mujoco"] == summary["provenance"]["mujoco"]

    run("train", str(demos), "--out", str(ckpt), "--model", "haptic-act", "--preset", "cpu-small", "--epochs", "2",
        "--image-size", "64x64", "--checkpoint-every", "1", "--no-progress", "--threads", "1")
    assert (ckpt / "last.pt").exists() and (ckpt / "best.pt").exists()
    history = json.loads((ckpt / "history.json").read_text())
    assert [h["epoch"] for h in history] == [0, 1] and all("val_recon" in h for h in history)
    trained = json.loads((ckpt / "config.json").read_text())["meta"]["provenance"]
    assert trained.get("git_commit") == commit and trained["torch"].startswith("2.")
    # The live path's frozen model (policy.act.fast) answers recorded observations as the eager model does.
    from policy.act.inference import InferenceConfig, PolicyRunner

    eager = PolicyRunner(ckpt / "last.pt", InferenceConfig(device="cpu", optimised=False))
    frozen = PolicyRunner(ckpt / "last.pt", InferenceConfig(device="cpu"))
    for t in (0, 150, 399):
        obs = (eps[1].q[t], eps[1].forces[t], {"front": eps[1].images["front"][t]})
        np.testing.assert_allclose(frozen.query(*obs), eager.query(*obs), rtol=0, atol=1e-4)  # rad

    run("eval", str(ckpt / "last.pt"), "--out", str(report), "-n", "1", "--camera-size", "64x80",
        "--demos", str(demos), "--query-every", "25")
    md = (report / "report.md").read_text()
    data = json.loads((report / "report.json").read_text())
    for png in ("mean_force_per_episode.png", "force_boxplot.png", "mean_force_curves.png"):
        assert (report / png).stat().st_size > 1000
    names = [g["name"] for g in data["data"]["groups"]]
    assert names == ["haptic-act", "scripted", "demos"]
    scripted = data["data"]["groups"][1]
    assert scripted["successes"] == 1 and scripted["seeds"] == [1000]
    assert scripted["events"][0]["struck"] is None and scripted["struck"] == 0 and "| struck table or basket |" in md
    # successes, broke, broke before / in / after the close, dropped, never lifted, struck
    assert "| scripted | 1 | 0 | 0 / 0 / 0 | 0 | 0 | 0 |" in md and scripted["broke_in"] == {"before": 0, "close": 0,
                                                                                          "after": 0}
    assert "haptic-act vs scripted" in data["data"]["comparisons"]
    assert "policy eval" in md and "policy train" in md and "policy collect" in md  # the producing commands
    assert "p Welch" in md and "scripted" in md
    assert data["provenance"].get("git_commit") == commit and data["provenance"]["placo"]
    if commit is not None:  # the report names the evaluating code and each checkpoint's training code
        assert f"Code: commit {commit[:12]}" in md
        assert f"trained at commit {commit[:12]}" in data["data"]["groups"][0]["source"]


def test_bad_arguments_are_one_clear_line(tmp_path: Path):
    p = subprocess.run([*POLICY, "train", str(tmp_path), "--out", str(tmp_path / "c"), "--preset", "cpu-small"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "no successful episodes" in p.stderr
    p = subprocess.run([*POLICY, "train", str(tmp_path), "--out", str(tmp_path / "c"), "--threads", "0"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "--threads must be >= 1, got 0" in p.stderr and "Traceback" not in p.stderr
    p = subprocess.run([*POLICY, "collect", "--camera-size", "big"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "HEIGHTxWIDTH" in p.stderr
