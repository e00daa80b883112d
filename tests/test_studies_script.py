"""scripts/studies.sh, the one command behind issue 19's results: every command it would run parses as the policy
CLI takes it (so the script cannot drift from the CLI unseen), in the documented order, and an unknown step is
refused before anything runs."""

from __future__ import annotations

import shlex
import subprocess
from pathlib import Path

from policy.cli import build_parser, study_config

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "studies.sh"


def _print(*steps: str, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(SCRIPT), "--print", *steps], capture_output=True, text=True, timeout=30,
                          env={"PATH": "/usr/bin:/bin", **env})


def test_every_step_is_a_policy_command_the_cli_takes():
    p = _print(WORK="/w", AMP="off")
    assert p.returncode == 0, p.stderr
    lines = [ln.removeprefix("+ policy ") for ln in p.stdout.splitlines()]
    assert lines and all(not ln.startswith("+") for ln in lines)
    args = [build_parser().parse_args(shlex.split(ln)) for ln in lines]  # SystemExit on a flag the CLI lacks
    dagger_round = ["correct", "correct", "train", "train", "eval"]
    assert [a.command for a in args] == ["study", "eval", "eval", "study", "study", "study", *dagger_round,
                                         *dagger_round, "margin", "study", "eval", "eval", "eval", "study", "study",
                                         "study", "compare"]
    studies = [study_config(a) for a in args if a.command == "study"]
    assert [(s.task, s.force_dropout, s.closure_noise, s.preshape, s.models, s.train_seeds) for s in studies] == [
        ("fragile", 0.0, 0.0, None, ("act", "haptic-act"), (0, 1)),
        ("fragile", 0.5, 0.0, None, ("haptic-act",), (0, 1)),
        ("fragile", 0.0, 0.02, None, ("haptic-act",), (0, 1)),  # the screening, then ACT on the same demonstrations
        ("fragile", 0.0, 0.02, None, ("act", "haptic-act"), (0, 1)),
        ("fragile", 0.0, 0.0, 0.25, ("act", "haptic-act"), (0,)),  # the wider reach: its screening, then both seeds
        ("fragile", 0.0, 0.0, 0.25, ("act", "haptic-act"), (0, 1)),
        ("pick_place", 0.0, 0.0, None, ("act", "haptic-act"), (0, 1)),
        ("heavy", 0.0, 0.0, None, ("act", "haptic-act"), (0, 1))]
    # the cpu budget (the committed results' seeds and sizes), the environment's precision and folder
    assert all((s.preset, s.demos, s.eval_episodes, s.amp) == ("cpu-small", 50, 50, "off") for s in studies)
    assert [str(a.out) for a in args if a.command == "study"][:2] == ["/w/study-fragile", "/w/study-fragile-fd"]
    # the ablations evaluate the fragile study's own checkpoints on the study's held-out seeds
    chunk, zero, dagger, dagger2, arm, arm_chunk, arm_chunk_h = (a for a in args if a.command == "eval")
    assert str(chunk.checkpoints[0]) == "/w/study-fragile/ckpt/act-s0/last.pt" and chunk.query_every == 10
    assert zero.force_input == "zero" and zero.seed == 1000 and zero.episodes == 50
    # the DAgger rounds: the DART study's Haptic-ACT checkpoints corrected, fine-tuned, evaluated on the same seeds;
    # the second with the closure and the arm rules
    corrects = [a for a in args if a.command == "correct"]
    assert [str(a.checkpoint) for a in corrects] == [f"/w/study-fragile-dart/ckpt/haptic-act-s{s}/last.pt"
                                                     for s in (0, 1)] * 2
    assert all(a.seed == 2000 and a.episodes == 50 for a in corrects)
    assert [(a.lead_limit, a.stray_limit) for a in corrects] == [(None, None)] * 2 + [(0.1, 0.02)] * 2
    trains = [a for a in args if a.command == "train"]
    assert [a.flag_init for a in trains] == [str(a.checkpoint) for a in corrects]
    assert all(a.flag_corrections and a.data[-1] == str(c.out) for a, c in zip(trains, corrects))
    for round_eval, round_trains in ((dagger, trains[:2]), (dagger2, trains[2:])):
        assert [str(c) for c in round_eval.checkpoints] == [f"{a.out}/last.pt" for a in round_trains]
        assert round_eval.seed == 1000 and round_eval.episodes == 50
    # the wide screening's seed-0 checkpoints on the scripted arm: with the ensemble, then chunk execution
    wide = [f"/w/study-fragile-wide/ckpt/{m}-s0/last.pt" for m in ("act", "haptic-act")]
    assert [str(c) for c in arm.checkpoints] == wide and arm.temporal_ensemble == 0.01 and arm.episodes == 50
    assert [str(a.checkpoints[0]) for a in (arm_chunk, arm_chunk_h)] == wide
    assert all(a.arm == "scripted" and a.preshape == 0.25 and a.seed == 1000 for a in (arm, arm_chunk, arm_chunk_h))
    assert all(a.query_every == 10 and a.temporal_ensemble is None and a.episodes == 20
               for a in (arm_chunk, arm_chunk_h))
    # the margin sweep: the demonstrations' pre-shape and the wider one, on the held-out seeds
    (margin,) = (a for a in args if a.command == "margin")
    assert margin.preshape == (0.5, 0.25) and margin.seed == 1000 and margin.episodes == 50
    compare = args[-1]
    assert compare.groups[0] == "/w/study-fragile/report/report.json:act" and len(compare.groups) == 8
    assert compare.groups[-1] == "/w/study-fragile-wide/report/report.json:haptic-act"


def test_a_subset_runs_in_the_order_given_and_an_unknown_step_runs_nothing():
    p = _print("fragile-fd", "compare")
    assert p.returncode == 0 and [ln.split()[2] for ln in p.stdout.splitlines()] == ["study", "compare"]
    p = _print("fragile", "nope")
    assert p.returncode == 2 and p.stdout == "" and "unknown step 'nope'" in p.stderr


def test_in_a_session_of_its_own_nice_reaches_the_autogroup(tmp_path):
    """Autogroup scheduling shares the CPU between sessions before nice counts, so a study started with setsid at
    nice 19 took 60 % of a core each beside the suite: the script gives its autogroup the nice level too."""
    import os

    probe = subprocess.run(["setsid", "--wait", "sh", "-c", "echo 7 > /proc/self/autogroup"], capture_output=True,
                           timeout=30)
    if not os.access("/proc/self/autogroup", os.W_OK) or probe.returncode != 0:
        import pytest

        pytest.skip("no writable /proc/self/autogroup (autogroup scheduling off, or not allowed here)")
    fake = tmp_path / "python"  # stands in for the interpreter: reports what its process sees
    # the kernel prints nothing for the default autogroup (a process no ancestor of which called setsid, as under CI),
    # so each figure goes on a tagged line of its own
    fake.write_text("#!/bin/sh\necho \"group $(cat /proc/self/autogroup)\"\n"
                    "echo nice $(cut -d' ' -f19 /proc/self/stat)\n")
    fake.chmod(0o755)
    p = subprocess.run(["setsid", "--wait", "bash", str(SCRIPT), "compare"], capture_output=True, text=True,
                       timeout=30, env={"PATH": "/usr/bin:/bin", "PYTHON": str(fake), "NICE": "7"})
    assert p.returncode == 0, p.stderr
    own = os.nice(0)  # the process nice adds to the caller's; the autogroup's is set
    assert p.stdout.splitlines()[1].endswith(" nice 7") and p.stdout.splitlines()[2] == f"nice {min(19, own + 7)}"
    # in the caller's session the autogroup is left alone (it holds the caller's shell and everything else)
    p = subprocess.run(["bash", str(SCRIPT), "compare"], capture_output=True, text=True, timeout=30,
                       env={"PATH": "/usr/bin:/bin", "PYTHON": str(fake), "NICE": "7"})
    own_group = open("/proc/self/autogroup").read().strip()
    assert p.returncode == 0 and p.stdout.splitlines()[1].strip() == f"group {own_group}".strip(), p.stdout
