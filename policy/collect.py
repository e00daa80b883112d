"""`policy collect`: scripted demonstrations of the pick-and-place task, written as MCAP recordings.

Episode i uses seed `seed + i` for the block's pose and size. Every episode is written (labelled success or
failure by the task's check), so the scripted policy's own success rate is on record; training keeps the
successful ones (the dataset reader filters by label). A `summary.json` lists each seed, its outcome and events.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from policy.rollout import EpisodeRecorder, RolloutConfig, ScriptedController, run_episode
from policy.scripted import ScriptedConfig
from teleserver.provenance import provenance


@dataclass(frozen=True)
class CollectConfig:
    episodes: int = 50
    seed: int = 0
    rollout: RolloutConfig = RolloutConfig(cameras=("front",))
    scripted: ScriptedConfig = ScriptedConfig()

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError("episodes must be >= 1")


def collect(out_dir: str | Path, config: CollectConfig = CollectConfig(), log=print,
            command: list[str] | None = None) -> dict:
    """Record `config.episodes` scripted episodes into `out_dir`; `command` (default sys.argv) goes in the summary."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    task = config.rollout.task
    current: dict[str, dict[str, str]] = {}  # the episode's drawn task, in its file's metadata
    rec = EpisodeRecorder(out, config.rollout, operator_id="scripted",
                          extra_metadata=lambda: {"scripted": {"json": json.dumps(asdict(config.scripted))}} | current)
    rows = []
    t0 = time.perf_counter()
    try:
        for i in range(config.episodes):
            seed = config.seed + i
            current["task"] = {k: str(v) for k, v in task.episode(seed).to_dict().items()}
            ctl = ScriptedController(config.scripted, config.rollout.task, config.rollout.scene())
            ep = run_episode(seed, ctl, config.rollout, rec)
            r = ep.result
            rows.append({"seed": seed, "success": r.success, "reason": r.reason, "events": asdict(r.events),
                         "file": ep.path.name if ep.path else None, "task": r.task, "peak_force_n": r.peak_force_n,
                         "mean_grasp_force_n": _mean_contact_force(ep.forces_n)})
            log(f"episode {i + 1}/{config.episodes} seed {seed}: {'success' if r.success else 'FAILURE'} "
                f"({r.reason}) {ep.wall_s:.1f} s")
    finally:
        rec.close()
    ok = sum(r["success"] for r in rows)
    summary = {"task": task.variant, "episodes": len(rows), "successes": ok, "success_rate": ok / len(rows),
               "seconds": time.perf_counter() - t0, "config": json.loads(json.dumps(asdict(config), default=str)),
               "command": list(sys.argv if command is None else command), "provenance": provenance(), "rows": rows}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    log(f"collected {len(rows)} episodes into {out}: scripted success rate {ok}/{len(rows)} "
        f"({100 * ok / len(rows):.1f} %)")
    return summary


def _mean_contact_force(forces: np.ndarray) -> list[float]:
    touching = forces.sum(1) > 0.05
    return forces[touching].mean(0).round(4).tolist() if touching.any() else [0.0] * forces.shape[1]


__all__ = ["CollectConfig", "collect"]
