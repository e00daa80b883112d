"""`policy correct`: a round of DAgger in lockstep, the scripted demonstrator as the expert who takes over.

HG-DAgger (Kelly et al. 2019) with a simulated expert: a trained policy drives each episode; the scripted
demonstrator watches with privileged knowledge (the block's pose and the episode's drawn limit) and takes over, for
the rest of the episode, the first time the policy's grasp goes wrong:
- **pressing**: before the lift (the reach, where the expert pre-shapes the hand, and the close), a grasping finger
  (thumb, index, middle) presses over `force_ratio` x the expert's own target for it, which is where the expert
  itself would open that finger (ScriptedConfig.backoff_ratio); a policy that closes early breaks the block in
  the reach, before any close;
- **no grip**: at the lift's first step, the three grasping fingers together press less than half the expert's
  summed target (the hand would lift nothing).
- **leading** (with `lead_rad` set; off by default, as the committed round ran): in the reach, the hand's last
  set-point closes ahead of the expert's pre-shape by over `lead_rad` (the mean of the five closing DoFs, as
  policy.scripted.reach_lead_rad measures it): the error that breaks the block on the way in (`policy margin`),
  caught before any finger touches it, where a force rule comes after the impact. The expert's hand returns to
  its pre-shape (an opening, away from the block, as fast as the twin's joint speed limits allow), its arm goes on
  from the measured joints.
- **straying** (with `stray_m` set; off by default): in the reach, the grasp point of the hand's last set-point
  (where the expert's hand holds the block's centre) lies over `stray_m` off the expert's own way in for this
  block (policy.scripted.reach_path_m; early or late along it counts nothing, as the reports' reach offset): an arm
  that takes the hand into the block from the side, which no closure rule sees (a position only, and not cut at
  the first contact as the reports' measure is). The expert reaches again from the stand-off (its schedule delayed
  so that its reach starts again there: up to 1 s late, too late to release the block in time, after a take-over
  at the reach's end), its hand opening to its pre-shape.
From the take-over on the expert drives from where the policy left the robot (ScriptedPickPlace.take_over: its IK
restarts at the measured joints, its closure at the hand's last set-point) and regulates the grip on the measured
forces as in its demonstrations; after "no grip" it first closes again (the arm held at the grasp), or, with the
flange over `regrasp_m` from the grasp pose, reaches again from the stand-off and then closes, its schedule
delayed to match: the episode's end then leaves it less time to place the block.
Every episode is recorded as a live rollout is (policy.rollout.EpisodeRecorder): each set-point names what moved
it (`driver` policy, then operator), so `policy train DEMOS ROLLOUTS --corrections` trains on the expert's steps
only (policy.dataset). `summary.json` lists each seed's outcome and take-over.

The expert's configuration is recorded in each file as a demonstration's is, so `policy train` refuses to mix
corrections with demonstrations of a differently regulating demonstrator (policy.act.train.check_demonstrators):
the default (back-off 1.3) is that of noise-injected demonstrations (`policy collect --closure-noise`).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from policy.rollout import EpisodeRecorder, Observation, RolloutConfig, read_rows, run_episode
from policy.scripted import (HAND, ScriptedConfig, ScriptedPickPlace, check_preshape_task, closure_lead_rad,
                             grasp_point_m, path_distance_m, reach_path_m)
from teleserver.provenance import provenance
from teleserver.sim.scene import BlockSpec
from teleserver.sim.task import EpisodeTask, TaskConfig

_GRASPING = slice(0, 3)  # thumb, index, middle (FINGERS order): the fingers whose targets the expert sets
TAKEOVER_REASONS = ("pressing", "no grip", "leading", "straying")


@dataclass(frozen=True)
class TakeoverConfig:
    force_ratio: float = 1.3  # pressing: a grasping finger over this x the expert's target for it, before the lift
    grip_check: bool = True  # no grip: under half the expert's summed target at the lift's start
    # no grip: the expert closes again where the hand is (the flange within this of the grasp pose [m]), else it
    # reaches again from the stand-off first (an arm swept straight onto the block strikes it)
    regrasp_m: float = 0.02
    # the expert itself (ScriptedConfig.noise_injected(0) with this back-off: it opens a finger over it x target)
    backoff_ratio: float | None = 1.3
    # ... and this pre-shape (ScriptedConfig.fragile_preshape): the demonstrations' (policy collect --preshape)
    preshape: float = ScriptedConfig.fragile_preshape
    # leading: the hand ahead of the expert's pre-shape in the reach by over this [rad] (None: no such rule)
    lead_rad: float | None = None
    # straying: the hand's grasp point off the expert's way in, in the reach, by over this [m] (None: no such rule)
    stray_m: float | None = None

    def __post_init__(self) -> None:
        ScriptedConfig(fragile_preshape=self.preshape)  # its range check
        if not 1 <= self.force_ratio <= 5:
            raise ValueError(f"force_ratio must be in [1, 5], got {self.force_ratio}")
        if self.lead_rad is not None and not 0 < self.lead_rad <= 1:
            raise ValueError(f"lead_rad must be None or in (0, 1] rad, got {self.lead_rad}")
        if self.stray_m is not None and not 0 < self.stray_m <= 0.2:
            raise ValueError(f"stray_m must be None or in (0, 0.2] m, got {self.stray_m}")
        if self.backoff_ratio is not None and not 1 < self.backoff_ratio <= 3:
            raise ValueError(f"backoff_ratio must be None or in (1, 3], got {self.backoff_ratio}")

    def expert(self) -> ScriptedConfig:
        return ScriptedConfig(backoff_ratio=self.backoff_ratio, fragile_preshape=self.preshape)


class TakeoverController:
    """A policy that drives until the expert (the scripted demonstrator) takes over; a rollout controller
    (policy.rollout.Controller). `name` is the policy's until the take-over and "scripted" after it, so each
    recorded set-point names what moved it."""

    needs_images = True

    def __init__(self, policy, config: TakeoverConfig = TakeoverConfig(), task: TaskConfig = TaskConfig(),
                 scene=None) -> None:
        from teleserver.sim.scene import SceneConfig

        self.policy, self.config = policy, config
        self.expert = ScriptedPickPlace(config.expert(), task, scene or SceneConfig())
        self.takeover_step: int | None = None
        self.reason: str | None = None
        self.restart: str | None = None  # the phase a "no grip" or "straying" take-over restarts the schedule at
        self._last: np.ndarray | None = None  # the last set-point sent [rad]
        self._path: np.ndarray | None = None  # the expert's way in for this block (straying) [m]

    @property
    def name(self) -> str:
        return self.policy.name if self.takeover_step is None else "scripted"

    def reset(self, block: BlockSpec, task: EpisodeTask | None = None) -> None:
        self.policy.reset(block, task)
        self.expert.reset(block, task=task)
        self.takeover_step, self.reason, self.restart, self._last = None, None, None, None
        if self.config.stray_m is not None:
            self._path = reach_path_m(block, self.expert.task, self.expert.config, self.expert.scene)

    def check(self, step: int, forces_n: np.ndarray, last: np.ndarray | None = None) -> str | None:
        """The reason the expert takes over at `step` given the measured fingertip forces [N] and the last set-point
        sent (`last`, 13 rad; None at the first step), or None."""
        phase, target = self.expert.phase_of(step), self.expert.finger_target_n
        grasp = np.asarray(forces_n, dtype=float)[_GRASPING]
        if phase in ("reach", "close") and grasp.max() > self.config.force_ratio * target:
            return "pressing"
        in_reach = last is not None and self.expert.phase_of(step - 1) == "reach"  # the last set-point's phase
        if in_reach and self.config.lead_rad is not None:
            if closure_lead_rad(last, self.expert.reach_closure(step - 1)) > self.config.lead_rad:
                return "leading"
        if in_reach and self.config.stray_m is not None:
            if path_distance_m(grasp_point_m(last, self.expert.config)[None], self._path)[0] > self.config.stray_m:
                return "straying"
        if (self.config.grip_check and phase == "lift" and self.expert.phase_of(step - 1) == "close"
                and grasp.sum() < 0.5 * 3 * target):
            return "no grip"
        return None

    def act(self, obs: Observation) -> np.ndarray:
        if self.takeover_step is None:
            self.reason = self.check(obs.step, obs.forces_n, self._last)
            if self.reason is None:
                self._last = np.asarray(self.policy.act(obs), dtype=float)
                return self._last
            self.takeover_step = obs.step
            hand = obs.q[HAND] if self._last is None else self._last[HAND]
            restart = None
            if self.reason == "no grip":  # the close again, or the reach and the close, then the lift, late
                near = self.expert.grasp_offset_m(obs.q) <= self.config.regrasp_m
                restart = "close" if near else "reach"
            elif self.reason == "straying":  # the reach again, from the stand-off
                restart = "reach"
            self.restart = restart
            self.expert.take_over(obs.q, hand, obs.step, restart)
        self._last = self.expert.act(obs.step, obs.q, obs.forces_n)
        return self._last


@dataclass(frozen=True)
class CorrectConfig:
    episodes: int = 50
    seed: int = 2000  # rollout i uses seed + i: apart from the demonstrations (0..) and the evaluation (1000..)
    takeover: TakeoverConfig = field(default_factory=TakeoverConfig)
    ensemble_m: float | None = 0.01  # the policy's temporal ensembling (ACT's and the live server's default)
    camera_size: tuple[int, int] = (240, 320)
    task: str | None = None  # None: the checkpoint's
    device: str = "auto"
    threads: int | None = 1

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError("episodes must be >= 1")


def correct(checkpoint: str | Path, out_dir: str | Path, config: CorrectConfig = CorrectConfig(), log=print,
            command: list[str] | None = None) -> dict:
    """Roll the policy out on `config.episodes` seeds with the expert ready to take over, each episode recorded
    into `out_dir`. Resumable: the seeds already in `out_dir/rows.jsonl` are kept, and a recording of an episode
    that did not finish (no row) is removed before it is run again."""
    from policy.act.inference import InferenceConfig, PolicyController, PolicyRunner

    if not Path(checkpoint).is_file():
        raise FileNotFoundError(f"no checkpoint at {checkpoint}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runner = PolicyRunner(checkpoint, InferenceConfig(config.ensemble_m, None, config.device, config.threads))
    task = TaskConfig(fps=runner.cfg.rate_hz, variant=config.task or runner.cfg.task)
    if config.takeover.preshape != ScriptedConfig.fragile_preshape:
        check_preshape_task(config.takeover.preshape, task.variant)
    rollout = RolloutConfig(task=task, cameras=runner.cameras, camera_size=config.camera_size)
    ctl = TakeoverController(PolicyController(runner), config.takeover, task, rollout.scene())
    rows_path = out / "rows.jsonl"
    done = {r["seed"]: r for r in read_rows(rows_path)}
    finished = {r["file"] for r in done.values()}
    for f in out.glob("*.mcap"):  # an episode cut short by an interruption: run again
        if f.name not in finished:
            f.unlink()
    current: dict[str, dict[str, str]] = {}
    expert_meta = {"scripted": {"json": json.dumps(asdict(config.takeover.expert()))},
                   "takeover": {"json": json.dumps(asdict(config.takeover)), "checkpoint": str(checkpoint)}}
    rec = EpisodeRecorder(out, rollout, operator_id=f"policy:{runner.name}",
                          extra_metadata=lambda: expert_meta | current)
    t0 = time.perf_counter()
    try:
        for i in range(config.episodes):
            seed = config.seed + i
            if seed in done:
                continue
            current["task"] = {k: str(v) for k, v in task.episode(seed).to_dict().items()}
            ep = run_episode(seed, ctl, rollout, rec)
            r = ep.result
            row = {"seed": seed, "success": r.success, "reason": r.reason, "file": ep.path.name,
                   "takeover_step": ctl.takeover_step, "takeover": ctl.reason, "restart": ctl.restart,
                   "task": r.task, "peak_force_n": r.peak_force_n, "wall_s": round(ep.wall_s, 2)}
            with rows_path.open("a") as f:
                f.write(json.dumps(row, separators=(",", ":")) + "\n")
            done[seed] = row
            log(f"episode {i + 1}/{config.episodes} seed {seed}: {'success' if r.success else 'failure'} "
                f"({r.reason}); " + (f"expert took over at step {ctl.takeover_step} ({ctl.reason})"
                                     if ctl.reason else "the policy drove throughout") + f" {ep.wall_s:.1f} s")
    finally:
        rec.close()
    rows = [done[s] for s in sorted(done)]
    taken = [r for r in rows if r["takeover"]]
    summary = {"task": task.variant, "checkpoint": str(checkpoint), "episodes": len(rows),
               "successes": sum(r["success"] for r in rows), "takeovers": len(taken),
               "takeover_reasons": {k: sum(r["takeover"] == k for r in rows) for k in TAKEOVER_REASONS},
               "successes_without_takeover": sum(r["success"] and not r["takeover"] for r in rows),
               "seconds": round(sum(r.get("wall_s", 0.0) for r in rows), 1),  # every run's episodes
               "this_run_s": round(time.perf_counter() - t0, 1),
               "config": json.loads(json.dumps(asdict(config), default=str)),
               "command": list(sys.argv if command is None else command), "provenance": provenance(), "rows": rows}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    log(f"{len(rows)} rollouts into {out}: the expert took over {len(taken)} "
        f"({summary['takeover_reasons']}); {summary['successes']} succeeded, "
        f"{summary['successes_without_takeover']} without a take-over")
    return summary


__all__ = ["CorrectConfig", "TAKEOVER_REASONS", "TakeoverConfig", "TakeoverController", "correct"]
