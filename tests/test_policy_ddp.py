"""`policy train` under torchrun: two CPU processes (gloo) follow one process on the same global batches: the same
losses epoch by epoch and the same weights at the end; rank 0 writes the one checkpoint format (issue 20)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent("""
    import dataclasses, json, sys
    import torch
    torch.set_num_threads(1)
    from policy.act.config import PolicyConfig, TrainConfig
    from policy.act.train import train
    from tests.test_act_model import TINY, synthetic_episode

    out, epochs, resume = sys.argv[1], int(sys.argv[2]), sys.argv[3] == "resume"
    eps = [synthetic_episode(seed=s) for s in range(7)]
    # dropout 0: each process draws its own dropout masks, the one thing a data-parallel run cannot share
    cfg = PolicyConfig(dataclasses.replace(TINY, dropout=0.0),
                       TrainConfig(lr=1e-3, lr_backbone=1e-3, batch_size=4, epochs=epochs, val_fraction=0.0,
                                   checkpoint_every=1))
    r = train(None, out, cfg, resume=resume, progress=False, episodes=eps)  # 7 samples an epoch: global batches of 4 and 3
    if torch.distributed.is_initialized() is False and r is not None:
        print(json.dumps({"history": r.history}))
""")


def _torchrun(tmp_path: Path, nproc: int, name: str, epochs: int = 3, resume: bool = False
              ) -> tuple[list[dict], dict]:
    script = tmp_path / "run.py"
    script.write_text(SCRIPT)
    out = tmp_path / name
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
                        str(script), str(out), str(epochs), "resume" if resume else "new"], check=False, cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, f"exit {r.returncode}\n{r.stdout[-2000:]}\n{r.stderr[-4000:]}"
    ckpt = torch.load(out / "last.pt", map_location="cpu", weights_only=False)
    return json.loads((out / "history.json").read_text()), ckpt


def test_two_gloo_processes_train_as_one_process_on_the_same_global_batch(tmp_path):
    one, ckpt1 = _torchrun(tmp_path, 1, "one")
    two, ckpt2 = _torchrun(tmp_path, 2, "two")
    assert [r["steps"] for r in two] == [r["steps"] for r in one] == [2, 4, 6]
    for a, b in zip(one, two):
        for k in ("loss", "recon", "kl"):
            assert b[k] == pytest.approx(a[k], rel=1e-4, abs=1e-6), (k, a, b)
    assert one[0]["loss"] != pytest.approx(one[-1]["loss"], rel=1e-3)  # it trained
    assert ckpt2["world_size"] == 2 and ckpt1["world_size"] == 1
    assert ckpt2["format"] == ckpt1["format"] and set(ckpt2["state_dict"]) == set(ckpt1["state_dict"])
    # Adam moves weights whose gradient is only rounding noise by ~lr a step (the attention keys' bias)
    diff = torch.cat([(ckpt2["state_dict"][k] - v).abs().flatten() for k, v in ckpt1["state_dict"].items()
                      if v.is_floating_point()])
    assert float(diff.max()) <= 6 * 1e-3 and float((diff > 1e-4).float().mean()) < 0.01
    from policy.act.train import load_checkpoint

    policy, _, _ = load_checkpoint(ROOT / tmp_path / "two" / "last.pt")  # a plain process loads a DDP checkpoint
    assert not policy.training
    # Interrupted after 2 epochs and resumed by the same torchrun command to 3: the uninterrupted run's losses and
    # weights (the batch order, the CVAE noise from (seed, step) and AdamW's state all continue).
    _torchrun(tmp_path, 2, "resumed", epochs=2)
    resumed, ckpt3 = _torchrun(tmp_path, 2, "resumed", epochs=3, resume=True)
    assert [r["epoch"] for r in resumed] == [0, 1, 2]
    for a, b in zip(two, resumed):
        for k in ("loss", "recon", "kl"):
            assert b[k] == pytest.approx(a[k], rel=1e-6, abs=1e-9), (k, a, b)
    for k, v in ckpt2["state_dict"].items():
        torch.testing.assert_close(ckpt3["state_dict"][k], v, rtol=1e-6, atol=1e-7, msg=k)
