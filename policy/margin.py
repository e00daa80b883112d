"""`policy margin`: how far a hand's closure may stray from the scripted demonstrator's before the fragile block
breaks: the demonstrator itself, with a closure error added to what it sends, over held-out seeds.

Two errors, each a policy's failure in one phase (hand DoFs 1-5: thumb pitch and the four fingers, in rad):
- **lead**: the hand closes ahead of the demonstrator in the reach, before any contact (ramped in with the
  reach's min-jerk profile, then held until the release, while the demonstrator regulates its own closure on the
  forces the lead makes, so the close ends at its force target all the same unless the lead alone presses past
  it). No force is felt until the fingers touch, so sensing cannot save the reach: only an accurate closure can.
- **over**: the demonstrator's own closure, replayed blind (its set-points of the same seed without error: no force
  loop, as a policy that copies the closure from the pixels), plus an error ramped in over the close and held
  through the lift, carry and lower: so the hand ends exactly `over` past where the demonstrator stopped at its
  force target. Feeling the force is what would stop it.

The arm is the demonstrator's in both (its path does not depend on the forces). The task is the training's
(`TaskConfig(variant="fragile")`, seeds as evaluation's), so a cell's success rate is what a policy with exactly
that error would score.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from policy.rollout import Observation, RolloutConfig, ScriptedController, run_episode
from policy.scripted import (_CLOSED, CLOSING, GRIP_PHASES, HAND, MAX_PRESHAPE, ScriptedConfig, broke_in,
                             min_jerk)
from teleserver.analysis.stats import wilson
from teleserver.provenance import provenance
from teleserver.sim.task import TaskConfig

MAX_ERROR_RAD = 1.0


class PerturbedDemonstrator(ScriptedController):
    """The scripted demonstrator with a closure error in what it sends (module docstring): `lead_rad` in the reach;
    `over_rad` on top of `replay` ((steps, 6) rad: the hand set-points of the demonstrator's own run of the seed,
    sent instead of its regulated closure), from the close until the release."""

    name = "scripted-perturbed"

    def __init__(self, lead_rad: float = 0.0, over_rad: float = 0.0, config: ScriptedConfig = ScriptedConfig(),
                 task: TaskConfig = TaskConfig(variant="fragile"), replay: np.ndarray | None = None) -> None:
        if not (0 <= lead_rad <= MAX_ERROR_RAD and 0 <= over_rad <= MAX_ERROR_RAD):
            raise ValueError(f"lead and over must be in [0, {MAX_ERROR_RAD}] rad, got {lead_rad}, {over_rad}")
        if over_rad and replay is None:
            raise ValueError("an over-closure is added to a replayed closure: give the demonstrator's own (replay)")
        super().__init__(config, task)
        self.lead_rad, self.over_rad, self.replay = lead_rad, over_rad, replay

    def error(self, step: int) -> float:
        """The closure error [rad] added to each closing DoF's set-point of control step `step`."""
        phase, u = self.demo.position(step)
        if phase == "reach":
            return self.lead_rad * min_jerk(u)
        if phase == "close":
            return self.lead_rad + self.over_rad * min_jerk(u)
        return self.lead_rad + self.over_rad if phase in GRIP_PHASES else 0.0

    def act(self, obs: Observation) -> np.ndarray:
        a = np.array(super().act(obs), dtype=float)
        if self.replay is not None:
            a[HAND] = self.replay[obs.step]
        e = self.error(obs.step)
        if e:
            a[CLOSING] = np.minimum(a[CLOSING] + e, _CLOSED[1:])
        return a


@dataclass(frozen=True)
class MarginConfig:
    preshapes: tuple[float, ...] = (0.5, 0.25)  # ScriptedConfig.fragile_preshape, one sweep each
    leads: tuple[float, ...] = (0.05, 0.1, 0.125, 0.15, 0.2, 0.3)  # rad, each with over 0 (and the cell 0, 0)
    overs: tuple[float, ...] = (0.05, 0.1, 0.15, 0.2)  # rad, each with lead 0
    episodes: int = 50
    seed: int = 1000  # episode i uses seed + i: evaluation's held-out seeds

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        if not self.preshapes:
            raise ValueError("no pre-shape to sweep")
        for p in self.preshapes:
            if not 0 <= p <= MAX_PRESHAPE:
                raise ValueError(f"pre-shapes must be in [0, {MAX_PRESHAPE}], got {p}")
        for e in (*self.leads, *self.overs):
            if not 0 <= e <= MAX_ERROR_RAD:
                raise ValueError(f"errors must be in [0, {MAX_ERROR_RAD}] rad, got {e}")

    def cells(self) -> list[tuple[float, float, float]]:
        """(pre-shape, lead, over) of every cell, in the tables' order (duplicates once)."""
        per = [(0.0, 0.0)] + [(lead, 0.0) for lead in self.leads] + [(0.0, over) for over in self.overs]
        return [(p, lead, over) for p in dict.fromkeys(self.preshapes) for lead, over in dict.fromkeys(per)]


def run_cell(preshape: float, lead: float, over: float, episodes: int, seed: int,
             replays: dict[tuple[float, int], np.ndarray] | None = None) -> dict:
    """One cell: `episodes` episodes from `seed`, their outcomes, and the cell's figures. `replays` caches the
    demonstrator's own hand set-points per (pre-shape, seed), which an over-closure is added to."""
    task = TaskConfig(variant="fragile")
    rollout = RolloutConfig(task=task, cameras=())
    config = ScriptedConfig(fragile_preshape=preshape)
    replays = {} if replays is None else replays
    rows = []
    for s in range(seed, seed + episodes):
        replay = None
        if over:
            if (preshape, s) not in replays:
                replays[(preshape, s)] = run_episode(s, ScriptedController(config, task), rollout).actions[:, HAND]
            replay = replays[(preshape, s)]
        ctl = PerturbedDemonstrator(lead, over, config, task, replay)
        ep = run_episode(s, ctl, rollout)
        if not lead and not over:
            replays[(preshape, s)] = ep.actions[:, HAND]
        r = ep.result
        rows.append({"seed": s, "success": r.success, "broke": r.events.broke,
                     "peak_over_limit": round(r.peak_force_n / r.task["break_force_n"], 3)})
    broke = sorted(x["broke"] for x in rows if x["broke"] is not None)
    rate = wilson(sum(x["success"] for x in rows), len(rows))
    return {"preshape": preshape, "lead_rad": lead, "over_rad": over, "n": len(rows), "successes": rate.successes,
            "success": {k: round(v, 4) if isinstance(v, float) else v for k, v in rate.to_dict().items()},
            "broke": len(broke), "broke_in": broke_in(rows, task),
            "median_broke_step": float(np.median(broke)) if broke else None,
            "median_peak_over_limit": float(np.median([x["peak_over_limit"] for x in rows])), "rows": rows}


def _table(cells: list[dict], key: str, label: str) -> list[str]:
    """One sweep's table: a row per error (`key`: lead_rad or over_rad, the other 0), a column per pre-shape."""
    other = "over_rad" if key == "lead_rad" else "lead_rad"
    cells = [c for c in cells if c[other] == 0]
    shapes = list(dict.fromkeys(c["preshape"] for c in cells))
    errors = sorted(set(c[key] for c in cells))
    lines = [f"| {label} [rad] | " + " | ".join(f"pre-shape {p}: success / broke (before / in / after the close), "
                                                "peak/limit" for p in shapes) + " |",
             "|---|" + "---|" * len(shapes)]
    for e in errors:
        row = []
        for p in shapes:
            c = next((c for c in cells if c["preshape"] == p and c[key] == e), None)
            row.append("-" if c is None else
                       f"{c['successes']}/{c['n']} ({100 * c['success']['low']:.0f}-{100 * c['success']['high']:.0f} "
                       f"%) / {c['broke']} ({' / '.join(str(c['broke_in'][k]) for k in ('before', 'close', 'after'))})"
                       f", {c['median_peak_over_limit']:.2f}")
        lines.append(f"| {e:g} | " + " | ".join(row) + " |")
    return lines


def margin(out: str | Path, config: MarginConfig = MarginConfig(), log=print, command: list[str] | None = None
           ) -> dict:
    """Every cell of `config`, written to `out`/margin.json and margin.md; returns the former's content."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    cells, replays = [], {}
    for preshape, lead, over in config.cells():
        c = run_cell(preshape, lead, over, config.episodes, config.seed, replays)
        cells.append(c)
        log(f"pre-shape {preshape} lead {lead} over {over}: {c['successes']}/{c['n']} succeeded, {c['broke']} broke "
            f"({c['broke_in']['before']} before the close, {c['broke_in']['close']} in it), median peak "
            f"{c['median_peak_over_limit']:.2f} x the limit")
    result = {"config": asdict(config), "seconds": round(time.perf_counter() - t0, 1), "cells": cells,
              "command": list(sys.argv if command is None else command), "provenance": provenance()}
    (out / "margin.json").write_text(json.dumps(result, indent=1))
    md = ["# How far a closure may stray before the fragile block breaks", "",
          f"The scripted demonstrator with a closure error added to its set-points (policy/margin.py), "
          f"{config.episodes} episodes per cell, seeds {config.seed}..{config.seed + config.episodes - 1}; "
          "success with its 95 % Wilson interval, broken blocks (before / in / after the close, on the scripted "
          "schedule), the median of each episode's peak summed force over its drawn limit. `lead`: the hand ahead of "
          "the demonstrator in the reach (held after it, the demonstrator regulating on the force); `over`: its own "
          "closure replayed blind, plus this much from the close on.", "",
          *_table(cells, "lead_rad", "lead"), "", *_table(cells, "over_rad", "over"), "",
          f"Command: `{' '.join(result['command'])}` ({result['seconds']:.0f} s)."]
    (out / "margin.md").write_text("\n".join(md) + "\n")
    return result


__all__ = ["MarginConfig", "PerturbedDemonstrator", "margin", "run_cell"]
