"""`policy eval`: roll policies out in simulation on held-out seeds and compare them as the paper does.

Groups: each checkpoint (ACT, Haptic-ACT, ...), the scripted demonstrator on the same seeds, optionally a folder
of recorded demonstrations, and optionally live runs through the server (`policy live-eval`'s results.json). Per group: the success rate (with its events), and the fingertip forces during the
grasp phase (teleserver.analysis.grasp: first sustained contact to release). Force statistics per finger:
- per episode: the mean force over the episode's grasp phase (one value per episode: independent samples, the
  primary comparison);
- per sample: every grasp-phase sample pooled (what box plots of force time series, like the paper's, show; the
  samples of one episode are not independent, so these p-values overstate significance).
Student's and Welch's t-tests between every pair of groups, box plots per finger, mean-force curves over the grasp
and a Markdown + JSON report naming the commands and seeds.
"""

from __future__ import annotations

import json
import shlex
import sys
import time
from dataclasses import asdict, dataclass, field
from itertools import combinations
from pathlib import Path

import numpy as np

from policy.rollout import (EpisodeRollout, RolloutConfig, ScriptedArmController, ScriptedController, read_rows,
                            run_episode)
from policy.scripted import (LEGACY_PRESHAPE, ScriptedConfig, broke_in, check_preshape_task, reach_lead_rad,
                             reach_path_m, reach_offset_m, resolve_preshape)
from teleserver.provenance import describe
from teleserver.sim.task import TaskConfig, check_variant
from teleserver.analysis import plots
from teleserver.analysis.grasp import grasp_phase
from teleserver.analysis.report import image_link, markdown_table, write_report
from teleserver.analysis.stats import (Comparison, Rate, compare, compare_rates, significance_marks, summarize,
                                       wilson)
from teleserver.robot.robot import FINGERS


@dataclass(frozen=True)
class EvalConfig:
    episodes: int = 20
    seed: int = 1000  # rollout i uses seed + i; collection starts at 0, so these block poses are unseen
    ensemble_m: float | None = None
    query_every: int | None = None
    camera_size: tuple[int, int] = (240, 320)
    device: str = "auto"
    # torch CPU threads (None: torch's default). 1: measured 2026-12-21 on the 2-core VM (cpu-small Haptic-ACT,
    # one query): idle 29 ms vs 22 ms on 2 threads, but beside two CPU-bound processes 96 ms vs 405 ms
    threads: int | None = 1
    eager: bool = False  # run the checkpoints' eager model instead of the frozen inference path (policy.act.fast)
    demos: Path | None = None
    live: tuple[Path, ...] = ()  # `policy live-eval` results.json files, one group each
    scripted: bool = True
    # fragile: the demonstrations' pre-shape (ScriptedConfig.fragile_preshape; None: its default): the scripted
    # group's demonstrator, and what every group's reach lead is measured against
    preshape: float | None = None
    contact_threshold_n: float = 0.05
    task: str | None = None  # the task variant (None: the checkpoints' own, pick_place without checkpoints)
    resume: bool = False  # keep every rollout in OUT/rollouts/*.jsonl and reuse those already there
    # Latency-aware rollouts (the live path's timing in lockstep): the observation each chunk answers is this old
    # when it is used [s] (live: the camera frame's age + Zenoh + the forward pass), and chunks come at most at
    # query_hz (live: the 30 Hz robot state). 0 / None: a fresh query every step.
    obs_delay_s: float = 0.0
    query_hz: float | None = None
    camera_age_s: float = 0.0  # the frames are this much older again than the state [s] (live: 26-53 ms p50 measured)
    force_input: str = "measured"  # InferenceConfig.force_input: "zero" tells the policies 0 N throughout (ablation)
    # what drives the policies' arm: their own set-points ("policy"), or the scripted demonstrator's ("scripted": the
    # hand's skill alone, policy.rollout.ScriptedArmController; the demonstrator pre-shaped as `preshape`)
    arm: str = "policy"

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError("episodes must be >= 1")
        if self.task is not None:
            check_variant(self.task)
        if not 0 <= self.obs_delay_s <= 1 or (self.query_hz is not None and not 0.1 <= self.query_hz <= 1000):
            raise ValueError("obs_delay_s must be in [0, 1] s and query_hz in [0.1, 1000] Hz")
        if not 0 <= self.camera_age_s <= 1:
            raise ValueError(f"camera_age_s must be in [0, 1] s, got {self.camera_age_s}")
        if self.preshape is not None:
            ScriptedConfig(fragile_preshape=self.preshape)  # its range check
        if self.arm not in ("policy", "scripted"):
            raise ValueError(f"arm must be 'policy' or 'scripted', got {self.arm!r}")


def _live_timing_text(cfg: EvalConfig) -> str:
    """The report's words for the latency-aware options ("" without them)."""
    if not (cfg.obs_delay_s or cfg.query_hz or cfg.camera_age_s):
        return ""
    out = f"; the live path's timing: each chunk answers an observation {cfg.obs_delay_s * 1e3:g} ms old"
    if cfg.camera_age_s:
        out += f", its camera frames {cfg.camera_age_s * 1e3:g} ms older"
    if cfg.query_hz:
        out += f", a chunk at most every {1 / cfg.query_hz * 1e3:.1f} ms"
    return out


@dataclass
class GroupResult:
    name: str
    successes: int
    episodes: int
    seeds: list[int]
    events: list[dict]
    reasons: list[str]
    episode_means: np.ndarray  # (n_grasped, 5) mean force per finger over each grasp phase [N]
    samples: np.ndarray  # (k, 5) every grasp-phase sample [N]
    curves: list[np.ndarray]  # grasp-phase force series (T_i, 5)
    act_ms_median: float | None = None
    source: str = ""
    tasks: list[dict] = field(default_factory=list)  # per episode: the variant, its drawn threshold (EpisodeTask)
    peak_forces_n: list[float] = field(default_factory=list)  # per episode: the robot's peak force on the block
    members: list[str] = field(default_factory=list)  # a pooled group: its per-seed groups
    pooled_in: str = ""  # a training seed's group: the pooled group it is part of (compared only there)
    outcomes: list[bool] = field(default_factory=list)  # per episode, with `seeds`: did it succeed
    # per episode: the hand's closure ahead of the demonstrator's in the reach [rad] (policy.scripted.reach_lead_rad;
    # None: no reach step before the first contact, or a row cached before the field); how many rows had the field
    reach_leads: list[float | None] = field(default_factory=list)
    reach_lead_rows: int = 0
    # per episode: how far the arm strayed from the demonstrator's way in, in the reach [m]
    # (policy.scripted.reach_offset_m; None as for the lead); how many rows had the field
    reach_offsets: list[float | None] = field(default_factory=list)
    reach_offset_rows: int = 0

    def strata_with(self, other: GroupResult) -> list[tuple[int, int, int, int]]:
        """Per evaluation seed both groups ran (the same block pose and limit): (successes, episodes) of this
        group, then of `other`; [] when a group has no per-episode outcomes."""
        def by_seed(g: GroupResult) -> dict:
            out: dict = {}
            if len(g.outcomes) != len(g.seeds):
                return out
            for seed, ok in zip(g.seeds, g.outcomes):
                s, n = out.get(seed, (0, 0))
                out[seed] = (s + bool(ok), n + 1)
            return out

        a, b = by_seed(self), by_seed(other)
        return [(*a[s], *b[s]) for s in sorted(a.keys() & b.keys(), key=str)]

    @property
    def rate(self) -> Rate:
        return wilson(self.successes, self.episodes)

    @property
    def broke(self) -> int:
        return sum(e.get("broke") is not None for e in self.events)

    @property
    def struck(self) -> int | None:
        """Episodes where the robot struck the table or the basket (event `struck`); None where an episode does not
        say (rollouts cached before the event existed, live runs: it is not on the wire), or no episode has events."""
        if not self.events or any("struck" not in e for e in self.events):
            return None
        return sum(e["struck"] is not None for e in self.events)

    @property
    def success_rate(self) -> float:
        return self.successes / self.episodes if self.episodes else float("nan")


def grasp_segments(forces: np.ndarray, dt: float, threshold: float) -> np.ndarray | None:
    t = np.arange(len(forces)) * dt
    ph = grasp_phase(forces, t, contact_threshold_n=threshold)
    return None if ph is None else forces[ph[0]:ph[1]]


def _group(name: str, forces_list: list[np.ndarray], dt: float, threshold: float, successes: int, seeds,
           events, reasons, act_ms=None, source="") -> GroupResult:
    curves = [c for c in (grasp_segments(f, dt, threshold) for f in forces_list) if c is not None and len(c)]
    means = np.array([c.mean(0) for c in curves]).reshape(-1, len(FINGERS))
    samples = np.concatenate(curves) if curves else np.zeros((0, len(FINGERS)))
    return GroupResult(name, successes, len(forces_list), list(seeds), events, reasons, means, samples, curves,
                       act_ms, source)


def _episode_row(ep: EpisodeRollout, key: dict, rollout: RolloutConfig, preshape: float, contact_n: float) -> dict:
    """One rollout's row; `preshape`: the demonstrator's in the reach, that the hand's lead (until it first touches
    the block, over `contact_n`) is measured against; the arm's offset is measured against the demonstrator's way
    in for the episode's block, up to the same contact."""
    r, task = ep.result, rollout.task
    lead = reach_lead_rad(ep.actions, task, preshape, ep.forces_n, contact_n)
    offset = reach_offset_m(ep.actions, reach_path_m(ep.block, task, scene=rollout.scene()), task,
                                 forces_n=ep.forces_n, contact_n=contact_n)
    return {"key": key, "seed": ep.seed, "success": r.success, "reason": r.reason, "events": asdict(r.events),
            "reach_lead_rad": round(lead, 4) if np.isfinite(lead) else None,  # None: touched before the reach
            "reach_offset_m": round(offset, 4) if np.isfinite(offset) else None,
            "task": r.task, "peak_force_n": r.peak_force_n, "act_ms_median": round(float(np.median(ep.act_s)) * 1e3, 3),
            "forces_n": np.round(ep.forces_n, 4).tolist()}


def rollouts_group(name: str, controller, cfg: EvalConfig, rollout: RolloutConfig, log=print,
                   cache: Path | None = None, key: dict | None = None) -> GroupResult:
    """`cfg.episodes` rollouts of `controller`. With `cache` (a JSON-lines file) every episode is appended as it
    ends and the episodes already there under the same `key` (what the controller and the rollouts are) are
    read back instead of run again: an interrupted evaluation resumes where it stopped."""
    key = json.loads(json.dumps(key or {}, default=str))
    done = {row["seed"]: row for row in (read_rows(cache) if cache is not None else []) if row.get("key") == key}
    # the reach's reference: the demonstrations' pre-shape where the demonstrator pre-shapes (fragile), else open
    preshape = resolve_preshape(cfg.preshape) if rollout.task.variant == "fragile" else 0.0
    rows = []
    for i in range(cfg.episodes):
        seed = cfg.seed + i
        if seed in done:
            rows.append(done[seed])
            continue
        ep = run_episode(seed, controller, rollout)
        rows.append(_episode_row(ep, key, rollout, preshape, cfg.contact_threshold_n))
        if cache is not None:
            cache.parent.mkdir(parents=True, exist_ok=True)
            with cache.open("a") as f:
                f.write(json.dumps(rows[-1], separators=(",", ":")) + "\n")
        log(f"{name}: episode {i + 1}/{cfg.episodes} seed {seed}: "
            f"{'success' if ep.result.success else 'failure'} ({ep.result.reason}) {ep.wall_s:.1f} s")
    act_ms = float(np.median([r["act_ms_median"] for r in rows]))
    g = _group(name, [np.array(r["forces_n"], dtype=float).reshape(-1, len(FINGERS)) for r in rows], rollout.task.dt,
               cfg.contact_threshold_n, sum(bool(r["success"]) for r in rows), [r["seed"] for r in rows],
               [r["events"] for r in rows], [r["reason"] for r in rows], act_ms)
    g.tasks, g.peak_forces_n = [r["task"] for r in rows], [r["peak_force_n"] for r in rows]
    g.outcomes = [bool(r["success"]) for r in rows]
    g.reach_leads = [r.get("reach_lead_rad") for r in rows]
    g.reach_lead_rows = sum("reach_lead_rad" in r for r in rows)
    g.reach_offsets = [r.get("reach_offset_m") for r in rows]
    g.reach_offset_rows = sum("reach_offset_m" in r for r in rows)
    return g


def pooled(name: str, members: list[GroupResult]) -> GroupResult:
    """One model's checkpoints (training seeds) as one group: every episode of every member."""
    cat = (lambda xs: np.concatenate(xs) if xs else np.zeros((0, len(FINGERS))))
    g = GroupResult(name, sum(m.successes for m in members), sum(m.episodes for m in members),
                    [s for m in members for s in m.seeds], [e for m in members for e in m.events],
                    [r for m in members for r in m.reasons], cat([m.episode_means for m in members]),
                    cat([m.samples for m in members]), [c for m in members for c in m.curves],
                    float(np.median([m.act_ms_median for m in members if m.act_ms_median is not None] or [np.nan])),
                    f"pooled over {len(members)} training seeds: " + ", ".join(m.name for m in members),
                    [t for m in members for t in m.tasks], [p for m in members for p in m.peak_forces_n])
    g.members = [m.name for m in members]
    g.reach_leads = [x for m in members for x in m.reach_leads] \
        if all(len(m.reach_leads) == m.episodes for m in members) else []
    g.reach_lead_rows = sum(m.reach_lead_rows for m in members)
    g.reach_offsets = [x for m in members for x in m.reach_offsets] \
        if all(len(m.reach_offsets) == m.episodes for m in members) else []
    g.reach_offset_rows = sum(m.reach_offset_rows for m in members)
    g.outcomes = [o for m in members for o in m.outcomes] if all(len(m.outcomes) == m.episodes for m in members) \
        else []
    return g


def _seed(value: str) -> int | str:
    """A recording's seed (MCAP metadata are strings) as the int rollouts use, so the groups' seeds compare."""
    return int(value) if str(value).isdigit() else value


def demos_group(folder: Path, cfg: EvalConfig, rate_hz: float) -> GroupResult:
    from policy.dataset import DatasetConfig, load_episodes

    eps = load_episodes(folder, DatasetConfig(rate_hz=rate_hz, cameras=(), labels=None))
    ok = sum(e.label == "success" for e in eps)
    g = _group("demos", [e.forces for e in eps], 1.0 / rate_hz, cfg.contact_threshold_n, ok,
               [_seed(e.metadata.get("sim", {}).get("seed", e.episode_id)) for e in eps], [], [e.label for e in eps],
               source=str(folder))
    g.outcomes = [e.label == "success" for e in eps]
    return g


def live_group(path: Path, cfg: EvalConfig) -> tuple[GroupResult, str]:
    """A `policy live-eval` run (its results.json) as a group, and the command that produced it."""
    data = json.loads(Path(path).read_text())
    try:
        rate, results = float(data["force_rate_hz"]), data["results"]
        forces = [np.array(r["forces_n"], dtype=float).reshape(-1, len(FINGERS)) for r in results]
        g = _group(data["name"], forces, 1.0 / rate, cfg.contact_threshold_n, sum(bool(r["success"]) for r in results),
                   [r["seed"] for r in results],
                   [{k: r["events"].get(k) for k in ("grasp", "lift", "release", "drop", "broke")} for r in results],
                   [r["result"] for r in results], source=f"live through the server: {path}")
        # the variant, its drawn threshold and the peak force, as the lockstep rows have them (older files: none)
        forces_n = [dict(r.get("task_forces_n") or {}) for r in results]
        g.tasks = [{"variant": r.get("task", "pick_place"), "seed": r["seed"],
                    **{k: v for k, v in f.items() if k != "peak_force_n"}} for r, f in zip(results, forces_n)]
        g.peak_forces_n = [f.get("peak_force_n") for f in forces_n]
        g.outcomes = [bool(r["success"]) for r in results]
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: not a `policy live-eval` results.json ({e})") from e
    return g, str(data.get("command", ""))


STRATIFIED_NOTE = (
    "p (Fisher): the pooled episodes as independent. p (stratified by seed): the exact conditional test stratified "
    "by evaluation seed (exact Cochran-Mantel-Haenszel, R's `mantelhaen.test(exact = TRUE)`) over the seeds both "
    "groups ran: each seed is one block pose, size and limit, so a seed every checkpoint of both models passes, or "
    "fails, carries no evidence; with one checkpoint per model it is the exact McNemar test. In brackets the seeds "
    "it covers; \"no shared seed\": the groups ran different seeds (the demonstrations are seeds 0-49).\n\n")
SEED_SPREAD_NOTE = (
    "The same tests between the checkpoints of one model trained from different seeds (the same demonstrations): "
    "a spread of the size of the models' difference means the comparison cannot tell a model from a training "
    "seed.\n\n")


def _fmt_p(p: float) -> str:
    return "nan" if not np.isfinite(p) else f"{p:.2e}" if p < 1e-3 else f"{p:.3f}"


def compare_groups(groups: list[GroupResult]) -> dict[tuple[str, str], dict[str, list[Comparison]]]:
    """Per pair (a, b) and finger: t-tests on per-episode means ("per_episode") and on pooled samples."""
    return {(a.name, b.name): {
        "per_episode": [compare(a.name, a.episode_means[:, i], b.name, b.episode_means[:, i])
                        for i in range(len(FINGERS))],
        "per_sample": [compare(a.name, a.samples[:, i], b.name, b.samples[:, i]) for i in range(len(FINGERS))],
    } for a, b in combinations(groups, 2)}


def _preshape_key(cfg: EvalConfig, task: TaskConfig) -> dict:
    """The pre-shape's part of a group's cache key: none for the legacy 0.5, which every row cached before the
    option was rolled out with (or measured against); refuses `--preshape` for a task whose demonstrator does not
    pre-shape."""
    check_preshape_task(cfg.preshape, task.variant)
    preshape = resolve_preshape(cfg.preshape)
    return {} if task.variant != "fragile" or preshape == LEGACY_PRESHAPE else {"preshape": preshape}


def evaluate(checkpoints: list[Path], names: list[str] | None, out_dir: Path, cfg: EvalConfig = EvalConfig(),
             log=print, command: list[str] | None = None) -> dict:
    from policy.act.inference import InferenceConfig, PolicyController, PolicyRunner

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if names is not None and len(names) != len(checkpoints):
        raise ValueError(f"{len(names)} names for {len(checkpoints)} checkpoints")
    t0 = time.perf_counter()
    groups: list[GroupResult] = []

    commands = [shlex.join(sys.argv if command is None else command)]
    # (the training and collection commands follow, read from the checkpoints and the demonstrations' summary)
    variant = cfg.task
    trained_for: dict[str, str] = {}
    # the scripted demonstrator of the scripted group and of `--arm scripted` (the demonstrations' pre-shape)
    demonstrator = ScriptedConfig(fragile_preshape=resolve_preshape(cfg.preshape))
    task = TaskConfig(variant=variant or "pick_place")
    for i, ck in enumerate(checkpoints):
        runner = PolicyRunner(ck, InferenceConfig(cfg.ensemble_m, cfg.query_every, cfg.device, cfg.threads,
                                                  optimised=not cfg.eager, force_input=cfg.force_input))
        if cfg.obs_delay_s or cfg.query_hz or cfg.camera_age_s:
            runner.use_live_timing(cfg.obs_delay_s, cfg.query_hz, cfg.camera_age_s)
        name = names[i] if names else runner.name
        if runner.training_command:
            commands.append(shlex.join(runner.training_command))
        trained_for[str(ck)] = runner.cfg.task
        if cfg.task is None and len(set(trained_for.values())) > 1:
            raise ValueError(f"the checkpoints were trained for different tasks ({trained_for}): give --task")
        task = TaskConfig(fps=runner.cfg.rate_hz, variant=variant or runner.cfg.task)
        rollout = RolloutConfig(task=task, cameras=runner.cameras, camera_size=cfg.camera_size)
        n_same = sum(n == name for n in names) if names else 1
        label = f"{name}#{sum(n == name for n in names[:i]) + 1}" if n_same > 1 else name
        key = {"checkpoint": str(Path(ck).resolve()), "epoch": runner.epoch, "task": task.variant,
               "ensemble_m": cfg.ensemble_m, "query_every": cfg.query_every, "camera_size": cfg.camera_size,
               "eager": cfg.eager}
        if runner.config.live_timing:  # (absent otherwise: the rollouts cached before these options still match)
            key |= {"obs_delay_steps": runner.config.obs_delay_steps,
                    "query_period_steps": runner.config.query_period_steps}
            if runner.config.camera_delay_steps:  # (likewise: the caches of delays without it still match)
                key["camera_delay_steps"] = runner.config.camera_delay_steps
        if cfg.force_input != "measured":  # (likewise)
            key["force_input"] = cfg.force_input
        key |= _preshape_key(cfg, task)  # the reach lead's reference
        controller = PolicyController(runner)
        if cfg.arm == "scripted":  # (absent otherwise, as above)
            key["arm"] = "scripted"
            controller = ScriptedArmController(controller, demonstrator, task, rollout.scene())
        g = rollouts_group(label, controller, cfg, rollout, log, _cache(out, cfg, label), key)
        trained = runner.training_provenance
        g.source = (f"{ck} (epoch {runner.epoch}, training seed {runner.cfg.train.seed}"
                    + (f", trained at {describe(trained).split(';')[0]})" if trained.get("git_commit") else ")"))
        g.pooled_in = name if n_same > 1 else ""
        groups.append(g)
    for name in dict.fromkeys(g.pooled_in for g in groups if g.pooled_in):  # names in order, once
        members = [g for g in groups if g.pooled_in == name]
        at = next(i for i, g in enumerate(groups) if g is members[-1])
        groups.insert(at + 1, pooled(name, members))
    if cfg.scripted:
        rollout = RolloutConfig(task=task, cameras=(), camera_size=cfg.camera_size)
        key = {"scripted": True, "task": task.variant} | _preshape_key(cfg, task)
        groups.append(rollouts_group("scripted", ScriptedController(demonstrator, task=task), cfg, rollout, log,
                                     _cache(out, cfg, "scripted"), key))
    for path in cfg.live:
        g, command = live_group(path, cfg)
        if any(g.name == other.name for other in groups):
            g.name = f"{g.name}-{len(groups)}"  # two runs under one name: keep both apart
        groups.append(g)
        if command:
            commands.append(command)
    if cfg.demos is not None:
        groups.append(demos_group(cfg.demos, cfg, task.fps))
        summary = cfg.demos / "summary.json"
        if summary.exists():
            commands.append(shlex.join(json.loads(summary.read_text())["command"]))
    if not groups:
        raise ValueError("nothing to evaluate: give checkpoints, --scripted, --live or --demos")
    comparisons = compare_groups([g for g in groups if not g.pooled_in])
    report = _write(groups, comparisons, cfg, out, commands, time.perf_counter() - t0,
                    rollouts=bool(checkpoints) or cfg.scripted, task=task)
    return report


def _cache(out: Path, cfg: EvalConfig, label: str) -> Path | None:
    return out / "rollouts" / f"{label}.jsonl" if cfg.resume else None


def _write(groups: list[GroupResult], comparisons: dict, cfg: EvalConfig, out: Path, commands: list[str],
           seconds: float, rollouts: bool = True, task: TaskConfig = TaskConfig()) -> dict:
    figs = {}
    main = [g for g in groups if not g.pooled_in]  # training seeds' groups appear in the tables, not the figures
    per_ep = {g.name: g.episode_means for g in main if len(g.episode_means)}
    samples = {g.name: g.samples for g in main if len(g.samples)}
    if per_ep:
        marks = {k: c["per_episode"] for k, c in comparisons.items() if k[0] in per_ep and k[1] in per_ep}
        figs["bar"] = plots.bar_chart(per_ep, out / "mean_force_per_episode.png",
                                      "Mean fingertip force during the grasp (per episode)", comparisons=marks)
        smarks = {k: c["per_sample"] for k, c in comparisons.items() if k[0] in samples and k[1] in samples}
        figs["box"] = plots.box_plot_per_finger(samples, out / "force_boxplot.png",
                                                "Fingertip force during the grasp (all samples)", comparisons=smarks)
        figs["curves"] = plots.mean_force_curves({g.name: g.curves for g in main if g.curves},
                                                 out / "mean_force_curves.png", dt_s=1.0 / TaskConfig().fps,
                                                 title="Mean fingertip force over the grasp")
    rows = []
    for g in groups:
        means = [summarize(g.episode_means[:, i]).mean if len(g.episode_means) else float("nan")
                 for i in range(len(FINGERS))]
        total = float(np.nanmean(g.episode_means.sum(1))) if len(g.episode_means) else float("nan")
        r = g.rate
        ci = "" if g.episodes == 0 else f"{100 * r.low:.1f}-{100 * r.high:.1f} %"
        rows.append([g.name, f"{g.successes}/{g.episodes} ({100 * g.success_rate:.1f} %)", ci, len(g.episode_means),
                     *[f"{m:.3f}" for m in means], f"{total:.3f}"])
    table = markdown_table(["group", "success", "95 % CI (Wilson)", "grasps", *[f"{f} [N]" for f in FINGERS],
                            "sum [N]"], rows)
    setup = []
    if rollouts:
        setup.append(f"Rollouts: {cfg.episodes} per group, seeds {cfg.seed}..{cfg.seed + cfg.episodes - 1} (block pose "
                     f"and size per seed), {TaskConfig().steps} steps at {TaskConfig().fps:g} FPS; chunk execution"
                     + ((f" (a query every {cfg.query_every} steps)" if cfg.query_every else " (a query per chunk)")
                        if cfg.ensemble_m is None
                        else f" with temporal ensembling m={cfg.ensemble_m}")
                     + _live_timing_text(cfg) + f"; cameras rendered at {cfg.camera_size[0]}x{cfg.camera_size[1]}"
                     + ("; the policies are told the fingertip forces are 0 N throughout (--force-input zero)"
                        if cfg.force_input == "zero" else "")
                     + ("; the policies' hands on the scripted demonstrator's arm (--arm scripted: the arm's error "
                        "taken away, the hand's skill alone)" if cfg.arm == "scripted" else "") + ".")
    if cfg.live:
        setup.append("Live groups (`policy live-eval`): through `teleserver serve` on the realtime simulation, per "
                     "episode a scene reset, a settling pause, the handover to the running policy worker, driving for "
                     "the configured duration, the server's score; their seeds, durations and commands are in each "
                     "results.json (forces: the robot states' 30 Hz, resampled to 50 Hz).")
    setup.append(f"Forces: the grasp phase (first sustained contact, total force > {cfg.contact_threshold_n} N, to "
                 "release). " + "; ".join(f"{g.name}: {g.source}" for g in groups if g.source))
    if task.variant != "pick_place":
        lo, hi = task.break_force_n if task.variant == "fragile" else task.slip_force_n
        what = ("breaks when the robot's summed normal force on it exceeds a limit" if task.variant == "fragile"
                else f"is heavy and slippery (friction {task.heavy_friction:g}): a summed grip under its slip force "
                     "cannot hold it; slip force")
        setup.insert(0, f"Task: {task.variant}: the block {what} drawn per seed from {lo:g}-{hi:g} N (each episode's "
                        "value is in report.json, groups[].tasks).")
    pooled_note = ("Groups named NAME#k are one training seed each; NAME pools their episodes (the comparisons use "
                   "the pooled groups; pooling treats every episode as independent, so a spread between training "
                   "seeds, visible in their rows, is not in its interval).\n\n" if any(g.members for g in groups)
                   else "")
    sections = [("Setup", " ".join(setup)),
                ("Success rate and mean fingertip force per finger (mean of per-episode grasp means)",
                 pooled_note + table)]
    outcomes = []
    for g in groups:
        if not g.events:
            continue
        drops = sum(e.get("drop") is not None for e in g.events)
        never = sum(e.get("lift") is None for e in g.events)
        peaks = [p for p in g.peak_forces_n if p is not None]
        where = broke_in(g.events, task)
        leads = [x for x in g.reach_leads if x is not None] if g.reach_lead_rows == g.episodes else []
        offsets = [x for x in g.reach_offsets if x is not None] if g.reach_offset_rows == g.episodes else []
        outcomes.append([g.name, g.successes, g.broke, " / ".join(str(where[k]) for k in ("before", "close", "after")),
                         drops, never, "n/a" if g.struck is None else g.struck,
                         f"{np.median(leads):.3f}" if leads else "n/a",
                         f"{1e3 * np.median(offsets):.1f}" if offsets else "n/a",
                         f"{np.median(peaks):.2f}" if peaks else "", f"{max(peaks):.2f}" if peaks else ""])
    if outcomes:
        sections.append(("Outcomes per group", markdown_table(
            ["group", "successes", "broke", "broke before / in / after the close", "dropped", "never lifted",
             "struck table or basket", "median reach lead [rad]", "median reach offset [mm]", "median peak force [N]",
             "max peak force [N]"],
            outcomes)
            + "\nBroke before / in / after the close: the step the block broke at, placed on the scripted schedule "
              "(before: the approach and the reach, where the demonstrator has not started closing; after: from the "
              "lift on). Reach lead: per episode, the most the hand's closure (the mean of its five closing DoFs) ran "
              "ahead of the scripted demonstrator's pre-shape in the reach before it first touched the block "
              "(`policy margin` shows what a lead costs; the median over the episodes that reached the reach "
              "untouched); n/a: not rolled out here, or rollouts cached before the field. Reach offset: per "
              "episode, the most the grasp point (where the demonstrator's hand holds the block's centre) of a "
              "set-point in the reach lay off the demonstrator's own way in for that block, before the first touch "
              "(early or late along that way counts nothing, nor a hand turned about that point; the demonstrator's "
              "own rollouts stray 0); n/a as for the lead. The schedule is the "
              "lockstep rollouts' (live runs and demonstrations are placed on it as well).\n"
            + f"\nStruck: a robot part pressed on the table or the basket over {task.strike_force_n:g} N (the arm "
              "driven into the table, the fingers onto the basket's wall; it does not decide success); n/a: not "
              "recorded (live runs, rollouts cached before the event).\n"))
    by_name: dict[str, GroupResult] = {}
    for g in groups:
        by_name.setdefault(g.name, g)  # the first of a name, as the comparisons pair them

    def rates(a: str, b: str):
        ga, gb = by_name[a], by_name[b]
        return compare_rates(a, ga.successes, ga.episodes, b, gb.successes, gb.episodes, ga.strata_with(gb))

    def rate_rows(cmps):
        return [[a, b, c.rate_a.text(), c.rate_b.text(), f"{100 * c.diff:+.1f}", _fmt_p(c.p_fisher),
                 significance_marks(c.p_fisher),
                 "no shared seed" if c.p_stratified is None else f"{_fmt_p(c.p_stratified)} ({c.n_strata} seeds)",
                 "yes" if c.intervals_overlap else "no"] for (a, b), c in cmps.items()]

    rate_header = ["a", "b", "a", "b", "b - a [points]", "p (Fisher)", "marks", "p (stratified by seed)",
                   "intervals overlap"]
    rate_cmp = {(a, b): rates(a, b) for (a, b) in comparisons}
    if rate_cmp:
        sections.append(("Success rates: Fisher's exact test (two-sided) and Wilson intervals", STRATIFIED_NOTE
                         + markdown_table(rate_header, rate_rows(rate_cmp))))
    # Training seeds of one model against each other: a spread as large as the models' difference means the
    # comparison cannot tell a model from a training seed.
    seed_cmp = {(m[i], m[j]): rates(m[i], m[j]) for g in groups if len(m := g.members) > 1
                for i in range(len(m)) for j in range(i + 1, len(m))}
    if seed_cmp:
        sections.append(("Training seeds of each model against each other", SEED_SPREAD_NOTE
                         + markdown_table(rate_header, rate_rows(seed_cmp))))
    for (a, b), c in comparisons.items():
        rws = []
        for i, f in enumerate(FINGERS):
            e, s = c["per_episode"][i], c["per_sample"][i]
            rws.append([f, f"{e.mean_a:.3f}", f"{e.mean_b:.3f}",
                        "nan" if not np.isfinite(e.rel_diff) else f"{100 * e.rel_diff:+.1f} %",
                        _fmt_p(e.p_student), _fmt_p(e.p_welch), f"{e.cohen_d:.2f}", significance_marks(e.p_welch),
                        _fmt_p(s.p_student), _fmt_p(s.p_welch)])
        sections.append((f"{a} vs {b}: t-tests per finger", markdown_table(
            ["finger", "mean a [N]", "mean b [N]", "b vs a", "p Student (ep)", "p Welch (ep)", "Cohen d", "marks",
             "p Student (samples)", "p Welch (samples)"], rws)))
    if figs:
        sections.append(("Figures", "\n\n".join(image_link(p, out, k) for k, p in figs.items())))
    data = {"config": asdict(cfg), "seconds": seconds,
            "task": asdict(task),
            "success_comparisons": {f"{a} vs {b}": c.to_dict() for (a, b), c in rate_cmp.items()},
            "training_seed_comparisons": {f"{a} vs {b}": c.to_dict() for (a, b), c in seed_cmp.items()},
            "groups": [{"name": g.name, "source": g.source, "successes": g.successes, "episodes": g.episodes,
                        "success_rate": g.success_rate, "wilson_95": [g.rate.low, g.rate.high],
                        "members": g.members, "pooled_in": g.pooled_in, "tasks": g.tasks,
                        "peak_force_n": g.peak_forces_n, "broke": g.broke, "broke_in": broke_in(g.events, task),
                        "struck": g.struck, "reach_lead_rad": g.reach_leads, "reach_offset_m": g.reach_offsets,
                        "seeds": g.seeds, "outcomes": g.outcomes, "events": g.events, "reasons": g.reasons,
                        "act_ms_median": g.act_ms_median,
                        "episode_mean_force_n": g.episode_means.tolist(),
                        "per_finger_episode_summary": [summarize(g.episode_means[:, i]).to_dict()
                                                       for i in range(len(FINGERS))] if len(g.episode_means) else [],
                        "per_finger_sample_summary": [summarize(g.samples[:, i]).to_dict()
                                                      for i in range(len(FINGERS))] if len(g.samples) else []}
                       for g in groups],
            "comparisons": {f"{a} vs {b}": {k: [x.to_dict() for x in v] for k, v in c.items()}
                            for (a, b), c in comparisons.items()},
            "figures": {k: p.name for k, p in figs.items()}}
    title = "pick-and-place" if task.variant == "pick_place" else f"the {task.variant} pick-and-place"
    md, js = write_report(out, f"Policy evaluation: {title} in simulation", sections, data, commands)
    return {"markdown_path": str(md), "json_path": str(js), "data": data}


__all__ = ["EvalConfig", "GroupResult", "compare_groups", "evaluate", "grasp_segments", "live_group"]
