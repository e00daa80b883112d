"""`policy study`: the whole comparison from seeds, resumable: collect scripted demonstrations of a task, train
ACT and Haptic-ACT from several training seeds, evaluate every checkpoint (and the scripted demonstrator) on
held-out seeds, and write the report (per seed and pooled per model: Wilson intervals, Fisher's exact test, the
force statistics of `policy eval`).

OUT/demos/part-K (collection; `collect_workers` processes, each a contiguous range of seeds), OUT/ckpt/MODEL-sSEED
(training; `train_workers` trainings at a time, each in a process of its own), OUT/report (evaluation, its
rollouts kept in OUT/report/rollouts/ as they finish). Run it again after an interruption and it goes on where it
stopped: a part whose summary.json is written is done, a training resumes
from its last.pt (a finished one is skipped), an evaluation reuses the rollouts already on disk. Every process it
starts ends with it (policy.lifetime), however it ends: a study killed and started again never has two
trainings of one checkpoint running at once.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Literal

from policy.lifetime import child_env, die_with_parent
from policy.scripted import LEGACY_PRESHAPE, MAX_CLOSURE_NOISE, ScriptedConfig, check_preshape_task, resolve_preshape
from teleserver.sim.task import check_variant
from teleserver.provenance import provenance

log = logging.getLogger(__name__)

MODELS = ("act", "haptic-act")


@dataclass(frozen=True)
class StudyConfig:
    task: str = "fragile"
    demos: int = 50  # scripted demonstrations, seeds 0..demos-1
    train_seeds: tuple[int, ...] = (0, 1)  # every model is trained once per seed
    eval_episodes: int = 50  # per checkpoint, seeds eval_seed.. (held out)
    eval_seed: int = 1000
    preset: str = "cpu-small"
    epochs: int | None = None  # None: the preset's
    image_size: tuple[int, int] | None = None  # None: the preset's
    batch_size: int | None = None
    device: str = "auto"
    threads: int | None = 1  # torch CPU threads in training and evaluation
    temporal_ensemble: float | None = 0.01  # evaluation (the live server's default); None: chunk execution
    camera_size: tuple[int, int] = (240, 320)  # rendered (collection and evaluation)
    collect_workers: int = 1  # parallel collection processes
    eval_workers: int = 1  # parallel evaluation processes (each a contiguous range of the held-out seeds)
    train_workers: int = 1  # trainings at a time (model x seed), each a spawned process with `threads` threads
    amp: Literal["off", "bf16", "fp16", "auto"] = "off"  # training precision (TrainConfig.amp); fp16: CUDA only
    force_dropout: float = 0.0  # Haptic-ACT's training (TrainConfig.force_dropout); ACT ignores the forces
    closure_noise: float = 0.0  # the demonstrations' noise injection (ScriptedConfig.closure_noise, DART)
    preshape: float | None = None  # fragile: the demonstrator's pre-shape (ScriptedConfig.fragile_preshape; None: 0.5)
    models: tuple[str, ...] = MODELS  # which to train and evaluate (a screening run: one; run again with both)

    def __post_init__(self) -> None:
        check_variant(self.task)
        if (self.demos < 1 or self.eval_episodes < 1 or not self.train_seeds or self.collect_workers < 1
                or self.eval_workers < 1 or self.train_workers < 1):
            raise ValueError("demos, eval_episodes, collect_workers, eval_workers, train_workers >= 1 and at least "
                             "one training seed needed")
        if not 0 <= self.force_dropout <= 1:
            raise ValueError(f"force_dropout must be in [0, 1], got {self.force_dropout}")
        if not 0 <= self.closure_noise <= MAX_CLOSURE_NOISE:
            raise ValueError(f"closure_noise must be in [0, {MAX_CLOSURE_NOISE}], got {self.closure_noise}")
        if self.preshape is not None:
            check_preshape_task(self.preshape, self.task)
            ScriptedConfig(fragile_preshape=self.preshape)  # its range check
        if not self.models or len(set(self.models)) != len(self.models) or set(self.models) - set(MODELS):
            raise ValueError(f"models must be distinct names from {MODELS}, got {self.models}")
        if len(set(self.train_seeds)) != len(self.train_seeds):
            raise ValueError(f"training seeds repeat: {self.train_seeds}")

    @property
    def scripted_preshape(self) -> float:
        """The demonstrator's fragile pre-shape, as its summaries record it."""
        return resolve_preshape(self.preshape)


# Budgets: `tiny` checks the pipeline end to end in a few minutes of a 2-core CPU (its numbers mean nothing).
BUDGETS = {
    "tiny": dict(demos=2, train_seeds=(0,), eval_episodes=2, preset="tiny", epochs=2, camera_size=(96, 128)),
    "cpu": dict(),  # the defaults: cpu-small, 50 demonstrations, 2 seeds, 50 held-out episodes
}


def _ranges(n: int, k: int) -> list[tuple[int, int, int]]:
    """(part, first, end) of `n` items split into `k` contiguous, non-empty parts of near-equal size."""
    bounds = [round(i * n / k) for i in range(k + 1)]
    return [(i, bounds[i], bounds[i + 1]) for i in range(k) if bounds[i + 1] > bounds[i]]


def _start(cmd: list[str], env: dict[str, str]) -> subprocess.Popen:
    """A part's process (`policy collect` / `policy eval`), ended with the study (policy.lifetime)."""
    return subprocess.Popen(cmd, env=child_env(env), stdout=subprocess.DEVNULL)


def _collection_plan(out: Path, cfg: StudyConfig) -> list[tuple[Path, list[str] | None]]:
    """Each demonstration part and the `policy collect` command still to run for it (None: done: its summary has the
    study's task, noise and seeds). Raises, before anything is written, where a part holds other demonstrations and
    checkpoints were trained on them (a study never swaps its demonstrations)."""
    plan: list[tuple[Path, list[str] | None]] = []
    trained = any((out / "ckpt").glob("*/last.pt"))
    for i, lo, hi in _ranges(cfg.demos, cfg.collect_workers):
        part = out / "demos" / f"part-{i}"
        summary = part / "summary.json"
        if summary.exists():
            done = json.loads(summary.read_text())
            task = done.get("task", "pick_place")
            scripted = done.get("config", {}).get("scripted", {})
            noise = scripted.get("closure_noise", 0.0)
            preshape = scripted.get("fragile_preshape", LEGACY_PRESHAPE)
            seeds = [r["seed"] for r in done.get("rows", [])]
            if (task == cfg.task and noise == cfg.closure_noise and preshape == cfg.scripted_preshape
                    and seeds == list(range(lo, hi))):
                plan.append((part, None))
                continue
            if trained:
                held = f"seeds {seeds[0]}..{seeds[-1]}" if seeds else "no seeds"
                raise ValueError(f"{part} holds {task} demonstrations with closure noise {noise} and pre-shape "
                                 f"{preshape} ({held}), and checkpoints were trained on them; this study asks for "
                                 f"{cfg.task} with {cfg.closure_noise} and {cfg.scripted_preshape} (seeds "
                                 f"{lo}..{hi - 1}): give the study another folder")
        cmd = [sys.executable, "-m", "policy.cli", "collect", "--out", str(part), "-n", str(hi - lo), "--seed",
               str(lo), "--task", cfg.task, "--camera-size", f"{cfg.camera_size[0]}x{cfg.camera_size[1]}"]
        if cfg.closure_noise:
            cmd += ["--closure-noise", repr(cfg.closure_noise)]
        if cfg.preshape is not None:
            cmd += ["--preshape", repr(cfg.preshape)]
        plan.append((part, cmd))
    return plan


def _collect(out: Path, cfg: StudyConfig, log_fn, plan: list[tuple[Path, list[str] | None]] | None = None
             ) -> list[Path]:
    """The demonstrations' files; each part still to do is collected by `policy collect` in a process of its own."""
    plan = _collection_plan(out, cfg) if plan is None else plan
    procs = []
    for part, cmd in plan:
        if cmd is None:
            continue
        for stale in part.glob("*.mcap"):  # an interrupted part starts again
            stale.unlink()
        (part / "summary.json").unlink(missing_ok=True)
        lo, n = int(cmd[cmd.index("--seed") + 1]), int(cmd[cmd.index("-n") + 1])
        log_fn(f"collect: seeds {lo}..{lo + n - 1} -> {part}")
        env = os.environ | {"OMP_NUM_THREADS": "1"}
        procs.append((_start(cmd, env), part))
    for p, part in procs:
        if p.wait() != 0:
            raise RuntimeError(f"collecting {part} failed (exit {p.returncode}); run the study again to retry")
    return sorted(f for part, _ in plan for f in part.glob("*.mcap"))


def _train(files: list[Path], out: Path, cfg: StudyConfig, model: str, seed: int, log_fn) -> Path:
    import torch

    from policy.act.config import preset
    from policy.act.train import check_same_training, train

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    pcfg = preset(cfg.preset, haptic=model == "haptic-act", epochs=cfg.epochs, image_size=cfg.image_size,
                  batch_size=cfg.batch_size, seed=seed, device=cfg.device)
    dropout = cfg.force_dropout if model == "haptic-act" else 0.0
    pcfg = replace(pcfg, task=cfg.task, train=replace(pcfg.train, amp=cfg.amp, force_dropout=dropout))
    folder = out / "ckpt" / f"{model}-s{seed}"
    last = folder / "last.pt"
    if last.exists():
        ckpt = torch.load(last, map_location="cpu", weights_only=False)
        try:  # (the training's resume refuses it too, but a finished one is never resumed)
            check_same_training(ckpt, pcfg.train, last, whose="study's")
        except ValueError as e:
            raise ValueError(f"{e}: give the study another folder") from None
        if ckpt["epoch"] + 1 >= pcfg.train.epochs:
            log_fn(f"train {model} seed {seed}: done ({last})")
            return last
    log_fn(f"train {model} seed {seed}: {pcfg.train.epochs} epochs -> {folder}")
    # the equivalent `policy train` command, for the report
    command = ["policy", "train", str(out / "demos"), "--out", str(folder), "--model", model, "--task", cfg.task,
               "--preset", cfg.preset, "--seed", str(seed), "--epochs", str(pcfg.train.epochs), "--amp", cfg.amp]
    command += ["--batch-size", str(pcfg.train.batch_size), "--image-size", "{}x{}".format(*pcfg.model.image_size)]
    if dropout:
        command += ["--force-dropout", repr(dropout)]
    r = train(files, folder, pcfg, resume=True, progress=False, command=command)
    log_fn(f"train {model} seed {seed}: {r.epochs} epochs in {r.seconds:.0f} s, best validation {r.best_val:.4f}")
    return last


def _name_log_lines(job: str) -> None:
    """In a spawned training process (no logging configured), log INFO lines to stderr named by `job`; a pool
    process runs several jobs, so each renames them."""
    root = logging.getLogger()
    handler = next((h for h in root.handlers if getattr(h, "study_job", False)), None)
    if handler is None:
        if root.handlers:  # configured by someone else (a training in this process): leave it
            return
        handler = logging.StreamHandler()
        handler.study_job = True  # type: ignore[attr-defined]
        root.addHandler(handler)
        root.setLevel(logging.INFO)
    handler.setFormatter(logging.Formatter(f"%(levelname)s [{job}] %(name)s: %(message)s"))


def _worker_init(threads: int, parent_pid: int) -> None:
    """A training process: ended with the study; its torch threads (parallel trainings share the cores: one each
    unless asked)."""
    import torch

    die_with_parent(parent_pid)
    torch.set_num_threads(threads)


def _timed_train(files: list[Path], out: Path, cfg: StudyConfig, model: str, seed: int) -> tuple[Path, float]:
    """One training in a worker process (spawned: nothing of the parent's torch or renderer state); its log lines
    are prefixed with the model and seed so that parallel trainings stay readable."""
    _name_log_lines(f"{model} s{seed}")
    t = time.perf_counter()
    last = _train(files, out, cfg, model, seed, lambda line: print(line, flush=True))
    return last, time.perf_counter() - t


def _train_all(files: list[Path], out: Path, cfg: StudyConfig, log_fn, cost: dict[str, float]
               ) -> tuple[list[Path], list[str]]:
    """Every model x training seed, in MODELS x train_seeds order; up to `train_workers` at a time."""
    jobs = [(model, seed) for model in MODELS if model in cfg.models for seed in cfg.train_seeds]
    names = [m for m, _ in jobs]
    if cfg.train_workers == 1 or len(jobs) == 1:
        ckpts = []
        for model, seed in jobs:
            t = time.perf_counter()
            ckpts.append(_train(files, out, cfg, model, seed, log_fn))
            cost[f"train_{model}_s{seed}_s"] = time.perf_counter() - t
        return ckpts, names
    import multiprocessing

    log_fn(f"train: {len(jobs)} trainings, {cfg.train_workers} at a time")
    with ProcessPoolExecutor(cfg.train_workers, mp_context=multiprocessing.get_context("spawn"),
                             initializer=_worker_init, initargs=(cfg.threads or 1, os.getpid())) as pool:
        futures = [pool.submit(_timed_train, files, out, cfg, model, seed) for model, seed in jobs]
        results = [f.result() for f in futures]  # a failed training raises here; run the study again to resume
    for (model, seed), (_, seconds) in zip(jobs, results):
        cost[f"train_{model}_s{seed}_s"] = seconds
    return [last for last, _ in results], names


def _eval_config(cfg: StudyConfig):
    """The study's evaluation (policy.evaluate.EvalConfig): its seeds, ensembling, sizes, task and pre-shape."""
    from policy.evaluate import EvalConfig

    return EvalConfig(episodes=cfg.eval_episodes, seed=cfg.eval_seed, ensemble_m=cfg.temporal_ensemble,
                      camera_size=cfg.camera_size, device=cfg.device, threads=cfg.threads, demos=None,
                      task=cfg.task, resume=True, preshape=cfg.preshape)


def _eval_args(ckpts: list[Path], names: list[str], part: Path, cfg: StudyConfig, lo: int, hi: int) -> list[str]:
    """`policy eval`'s arguments for the held-out seeds lo..hi-1 into `part`: the evaluation of _eval_config, so
    the rows it caches are the final evaluation's (the same keys)."""
    args = ["eval", *map(str, ckpts), "--names", ",".join(names), "--out", str(part), "-n", str(hi - lo), "--seed",
            str(cfg.eval_seed + lo), "--task", cfg.task, "--camera-size", f"{cfg.camera_size[0]}x{cfg.camera_size[1]}",
            "--device", cfg.device, "--resume"]
    if cfg.threads:
        args += ["--threads", str(cfg.threads)]
    if cfg.temporal_ensemble is not None:
        args += ["--temporal-ensemble", repr(cfg.temporal_ensemble)]
    if cfg.preshape is not None:  # the scripted group's demonstrator, the reach lead's reference
        args += ["--preshape", repr(cfg.preshape)]
    return args


def _evaluate_parts(ckpts: list[Path], names: list[str], out: Path, cfg: StudyConfig, log_fn) -> None:
    """The rollouts of `eval_workers` `policy eval` processes, each a contiguous range of the held-out seeds into
    OUT/report/parts/part-K (resumable as any evaluation), merged into OUT/report/rollouts, where the final
    evaluation reads them back under the same keys instead of rolling them out again."""
    procs = []
    for i, lo, hi in _ranges(cfg.eval_episodes, cfg.eval_workers):
        part = out / "report" / "parts" / f"part-{i}"
        cmd = [sys.executable, "-m", "policy.cli", *_eval_args(ckpts, names, part, cfg, lo, hi)]
        log_fn(f"evaluate: seeds {cfg.eval_seed + lo}..{cfg.eval_seed + hi - 1} -> {part}")
        env = os.environ | {"OMP_NUM_THREADS": str(cfg.threads or 1)}
        procs.append((_start(cmd, env), part))
    for p, part in procs:
        if p.wait() != 0:
            raise RuntimeError(f"evaluating {part} failed (exit {p.returncode}); run the study again to retry")
    merged = out / "report" / "rollouts"
    merged.mkdir(parents=True, exist_ok=True)
    for _, part in procs:  # a seed merged twice (a resumed study) is read once: the rows are keyed by seed
        for f in sorted((part / "rollouts").glob("*.jsonl")):
            with (merged / f.name).open("a") as dst:
                dst.write(f.read_text())


def study(out_dir: str | Path, cfg: StudyConfig = StudyConfig(), log_fn=print, command: list[str] | None = None
          ) -> dict:
    """Run (or resume) the study into `out_dir`; returns `policy eval`'s report (markdown_path, json_path, data)."""
    from policy.evaluate import evaluate

    out = Path(out_dir)
    plan = _collection_plan(out, cfg)  # refuses a mismatched folder before anything is written
    out.mkdir(parents=True, exist_ok=True)
    (out / "study.json").write_text(json.dumps({"config": asdict(cfg), "command": command or sys.argv,
                                                "provenance": provenance()}, indent=1))
    cost: dict[str, float] = {}
    t = time.perf_counter()
    files = _collect(out, cfg, log_fn, plan)
    if not files:
        raise RuntimeError("no demonstrations were collected")
    cost["collect_s"] = time.perf_counter() - t
    ckpts, names = _train_all(files, out, cfg, log_fn, cost)
    t = time.perf_counter()
    if cfg.eval_workers > 1:
        _evaluate_parts(ckpts, names, out, cfg, log_fn)
    report = evaluate(ckpts, names, out / "report", _eval_config(cfg), log=log_fn, command=command or sys.argv)
    cost["evaluate_s"] = time.perf_counter() - t
    # this run's cost (a resumed run counts only what it did)
    (out / "cost.json").write_text(json.dumps({k: round(v, 1) for k, v in cost.items()}, indent=1))
    log_fn(f"study: report {report['markdown_path']}; this run's cost [s]: "
           + ", ".join(f"{k} {v:.0f}" for k, v in cost.items()))
    if line := headline(report):
        log_fn(f"study: {line}")
    return report


def headline(report: dict) -> str:
    """The study's answer in one line: Haptic-ACT's success rate against ACT's (pooled over the training seeds),
    the difference, Fisher's p and whether the Wilson intervals overlap; with one model (`--models`), each group's
    rate (pooled over the training seeds; the scripted demonstrator's); "" without any."""
    from teleserver.analysis.stats import Rate, wilson

    c = report["data"]["success_comparisons"].get("act vs haptic-act")
    if c is None:
        return "; ".join(f"{g['name']} {wilson(g['successes'], g['episodes']).text()}"
                         for g in report["data"].get("groups", []) if not g.get("pooled_in"))
    act, haptic = Rate(**c["rate_a"]), Rate(**c["rate_b"])
    strat = "" if c.get("p_stratified") is None else f" (stratified by evaluation seed {c['p_stratified']:.2g})"
    return (f"haptic-act {haptic.text()} vs act {act.text()}: {100 * c['diff']:+.1f} points, Fisher p "
            f"{c['p_fisher']:.2g}{strat}, intervals {'overlap' if c['intervals_overlap'] else 'do not overlap'}")


__all__ = ["BUDGETS", "MODELS", "StudyConfig", "headline", "study"]
