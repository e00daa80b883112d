"""How much recovery a folder of scripted fragile demonstrations shows (docs/policy.md, "Noise-injected
demonstrations"): per successful episode, in the close phase, the steps where the index finger's trained action
opens, the steps where that finger presses over 1.3 x its force target, and the peak summed fingertip force
over the block's limit. Noise-free demonstrations only ever close, so they show none.

    .venv/bin/python scripts/demo_recoveries.py study-fragile/demos study-fragile-dart/demos
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from policy.dataset import DatasetConfig, load_episodes
from policy.scripted import PHASES, ScriptedConfig
from teleserver.robot.robot import FINGERS, JOINT_NAMES
from teleserver.sim.task import TaskConfig

INDEX_JOINT = JOINT_NAMES.index("index_proximal_joint")
INDEX_FORCE = FINGERS.index("index")


def close_steps(rate_hz: float) -> slice:
    """The close phase's control steps (policy.scripted.PHASES fill the task's episode)."""
    bounds = np.cumsum([0.0] + [d for _, d in PHASES])
    bounds *= TaskConfig().duration_s / bounds[-1]
    i = [p for p, _ in PHASES].index("close")
    return slice(int(round(bounds[i] * rate_hz)), int(round(bounds[i + 1] * rate_hz)))


def recoveries(folder: Path) -> dict:
    eps = load_episodes(sorted(folder.rglob("*.mcap")), DatasetConfig(cameras=()))  # the successes, as trained on
    close = close_steps(DatasetConfig().rate_hz)
    opening, over, peak = [], [], []
    for ep in eps:
        limit = float(ep.metadata["task"]["break_force_n"])
        target = ScriptedConfig().fragile_fraction * limit / 3
        a = ep.actions[close, INDEX_JOINT]
        opening.append(int((np.diff(a) < -1e-6).sum()))
        over.append(int((ep.forces[close, INDEX_FORCE] > 1.3 * target).sum()))
        peak.append(float(ep.forces[close].sum(axis=1).max()) / limit)
    return {"episodes": len(eps), "with_opening": int(np.count_nonzero(opening)),
            "opening_median": float(np.median(opening)), "over_median": float(np.median(over)),
            "peak_over_limit_median": round(float(np.median(peak)), 2), "close_steps": close.stop - close.start}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("folders", nargs="+", type=Path, help="demonstration folders (policy collect / study demos)")
    for f in p.parse_args().folders:
        r = recoveries(f)
        print(f"{f}: {r['episodes']} successful episodes; in the close ({r['close_steps']} steps) the index finger's "
              f"action opens in {r['with_opening']} (median {r['opening_median']:g} steps), presses over 1.3 x its "
              f"target for a median {r['over_median']:g} steps; peak summed force in the close / limit, median "
              f"{r['peak_over_limit_median']:g}")


if __name__ == "__main__":
    main()
