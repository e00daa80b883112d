"""`policy margin`: how far a hand's closure may stray from the scripted demonstrator's before the fragile block
breaks: the demonstrator itself, with a closure error added to what it sends, over held-out seeds.

Two errors, each a policy's failure in one phase (hand DoFs 1-5: thumb pitch and the four fingers, in rad):
- **lead**: the hand closes ahead of the demonstrator in the reach, before any contact (ramped in with the
  reach's min-jerk profile, gone at the close's start, where the demonstrator closes from its own pre-shape).
  No force is felt until the fingers touch, so sensing cannot save this: only an accurate closure can.
- **over**: the hand closes past where the demonstrator stops at its force target (ramped in over the close, held
  through the lift, carry and lower): a policy that does not stop at the contact. Feeling the force can.

The demonstrator regulates on the forces the perturbed hand makes, as it would under a policy's error: only the
set-point sent carries the error. The task is the training's (`TaskConfig(variant="fragile")`, seeds as
evaluation's), so a cell's success rate is what a policy with exactly that error would score.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from policy.rollout import Observation, RolloutConfig, ScriptedController, run_episode
from policy.scripted import _CLOSED, MAX_PRESHAPE, PHASES, ScriptedConfig, min_jerk
from teleserver.analysis.stats import wilson
from teleserver.provenance import provenance
from teleserver.robot.robot import ARM_JOINT_NAMES
from teleserver.sim.task import TaskConfig

_N_ARM = len(ARM_JOINT_NAMES)
_FINGERS = slice(_N_ARM + 1, _N_ARM + 6)  # thumb pitch, index, middle, ring, pinky (the closing DoFs)
_HELD = ("lift", "carry", "lower")  # the over-closure is held through these (the demonstrator's grip)
MAX_ERROR_RAD = 1.0


class PerturbedDemonstrator(ScriptedController):
    """The scripted demonstrator with a closure error in what it sends (`lead_rad` in the reach, `over_rad` from the
    close until the release; module docstring)."""

    name = "scripted-perturbed"

    def __init__(self, lead_rad: float = 0.0, over_rad: float = 0.0, config: ScriptedConfig = ScriptedConfig(),
                 task: TaskConfig = TaskConfig(variant="fragile")) -> None:
        if not (0 <= lead_rad <= MAX_ERROR_RAD and 0 <= over_rad <= MAX_ERROR_RAD):
            raise ValueError(f"lead and over must be in [0, {MAX_ERROR_RAD}] rad, got {lead_rad}, {over_rad}")
        super().__init__(config, task)
        self.lead_rad, self.over_rad = lead_rad, over_rad

    def error(self, step: int) -> float:
        """The closure error [rad] added to each closing DoF's set-point of control step `step`."""
        d = self.demo
        i, u = d._phase_at(d._time(step))
        phase = PHASES[i][0]
        if phase == "reach":
            return self.lead_rad * min_jerk(u)
        if phase == "close":
            return self.over_rad * min_jerk(u)
        return self.over_rad if phase in _HELD else 0.0

    def act(self, obs: Observation) -> np.ndarray:
        a = np.array(super().act(obs), dtype=float)
        e = self.error(obs.step)
        if e:
            a[_FINGERS] = np.minimum(a[_FINGERS] + e, _CLOSED[1:])
        return a


@dataclass(frozen=True)
class MarginConfig:
    preshapes: tuple[float, ...] = (0.5, 0.25)  # ScriptedConfig.fragile_preshape, one sweep each
    leads: tuple[float, ...] = (0.0, 0.05, 0.1, 0.15, 0.2, 0.3)  # rad, each with over 0
    overs: tuple[float, ...] = (0.05, 0.1, 0.15, 0.2)  # rad, each with lead 0 (over 0 is the lead sweep's 0)
    episodes: int = 50
    seed: int = 1000  # episode i uses seed + i: evaluation's held-out seeds

    def __post_init__(self) -> None:
        if self.episodes < 1 or not self.preshapes or not (self.leads or self.overs):
            raise ValueError("need episodes >= 1, a pre-shape and an error to sweep")
        for p in self.preshapes:
            if not 0 <= p <= MAX_PRESHAPE:
                raise ValueError(f"pre-shapes must be in [0, {MAX_PRESHAPE}], got {p}")
        for e in (*self.leads, *self.overs):
            if not 0 <= e <= MAX_ERROR_RAD:
                raise ValueError(f"errors must be in [0, {MAX_ERROR_RAD}] rad, got {e}")

    def cells(self) -> list[tuple[float, float, float]]:
        """(pre-shape, lead, over) of every cell, in the tables' order (duplicates once)."""
        per = [(lead, 0.0) for lead in self.leads] + [(0.0, over) for over in self.overs]
        return [(p, lead, over) for p in self.preshapes for lead, over in dict.fromkeys(per)]


def run_cell(preshape: float, lead: float, over: float, episodes: int, seed: int) -> dict:
    """One cell: `episodes` episodes from `seed`, their outcomes, and the cell's figures."""
    task = TaskConfig(variant="fragile")
    rollout = RolloutConfig(task=task, cameras=())
    rows = []
    for s in range(seed, seed + episodes):
        ctl = PerturbedDemonstrator(lead, over, ScriptedConfig(fragile_preshape=preshape), task)
        r = run_episode(s, ctl, rollout).result
        rows.append({"seed": s, "success": r.success, "broke": r.events.broke,
                     "broke_in": None if r.events.broke is None else ctl.demo.phase_of(r.events.broke),
                     "peak_over_limit": round(r.peak_force_n / r.task["break_force_n"], 3)})
    broke = sorted(x["broke"] for x in rows if x["broke"] is not None)
    rate = wilson(sum(x["success"] for x in rows), len(rows))
    before = sum(x["broke_in"] in ("approach", "reach", "close") for x in rows)
    return {"preshape": preshape, "lead_rad": lead, "over_rad": over, "n": len(rows), "successes": rate.successes,
            "success": rate.to_dict(), "broke": len(broke), "broke_before_lift": before,
            "broke_in_reach": sum(x["broke_in"] == "reach" for x in rows),
            "median_broke_step": float(np.median(broke)) if broke else None,
            "median_peak_over_limit": float(np.median([x["peak_over_limit"] for x in rows])), "rows": rows}


def _table(cells: list[dict], key: str, label: str) -> list[str]:
    """One sweep's table: a row per error (`key`: lead_rad or over_rad, the other 0), a column per pre-shape."""
    other = "over_rad" if key == "lead_rad" else "lead_rad"
    cells = [c for c in cells if c[other] == 0]
    shapes = list(dict.fromkeys(c["preshape"] for c in cells))
    errors = sorted(set(c[key] for c in cells))
    lines = [f"| {label} [rad] | " + " | ".join(f"pre-shape {p}: success / broke (before lift), peak/limit"
                                                for p in shapes) + " |",
             "|---|" + "---|" * len(shapes)]
    for e in errors:
        row = []
        for p in shapes:
            c = next((c for c in cells if c["preshape"] == p and c[key] == e), None)
            row.append("-" if c is None else
                       f"{c['successes']}/{c['n']} ({100 * c['success']['low']:.0f}-{100 * c['success']['high']:.0f} "
                       f"%) / {c['broke']} ({c['broke_before_lift']}), {c['median_peak_over_limit']:.2f}")
        lines.append(f"| {e:g} | " + " | ".join(row) + " |")
    return lines


def margin(out: str | Path, config: MarginConfig = MarginConfig(), log=print, command: list[str] | None = None
           ) -> dict:
    """Every cell of `config`, written to `out`/margin.json and margin.md; returns the former's content."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    cells = []
    for preshape, lead, over in config.cells():
        c = run_cell(preshape, lead, over, config.episodes, config.seed)
        cells.append(c)
        log(f"pre-shape {preshape} lead {lead} over {over}: {c['successes']}/{c['n']} succeeded, {c['broke']} broke "
            f"({c['broke_before_lift']} before the lift), median peak {c['median_peak_over_limit']:.2f} x the limit")
    result = {"config": asdict(config), "seconds": round(time.perf_counter() - t0, 1), "cells": cells,
              "command": list(sys.argv if command is None else command), "provenance": provenance()}
    (out / "margin.json").write_text(json.dumps(result, indent=1))
    md = ["# How far a closure may stray before the fragile block breaks", "",
          f"The scripted demonstrator with a closure error added to its set-points (policy/margin.py), "
          f"{config.episodes} episodes per cell, seeds {config.seed}..{config.seed + config.episodes - 1}; "
          "success with its 95 % Wilson interval, broken blocks (before the lift), the median of each episode's "
          "peak summed force over its drawn limit. `lead`: the hand ahead of the demonstrator in the reach; `over`: "
          "past where it stops at its force target, in the close and held after.", "",
          *_table(cells, "lead_rad", "lead"), "", *_table(cells, "over_rad", "over"), "",
          f"Command: `{' '.join(result['command'])}` ({result['seconds']:.0f} s)."]
    (out / "margin.md").write_text("\n".join(md) + "\n")
    return result


__all__ = ["MarginConfig", "PerturbedDemonstrator", "margin", "run_cell"]
