"""The `policy` command: collect scripted demonstrations, train ACT / Haptic-ACT, evaluate in simulation, and serve a
trained policy to the teleoperation server over Zenoh."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from policy.act.config import PRESETS
from teleproto.messages import TASK_VARIANTS
from teleserver.settings.types import image_size

TASK_HELP = ("task variant: pick_place (the paper's), fragile (the block breaks above a force drawn per seed), "
             "heavy (a slippery block that slips below one)")


def _cameras(text: str) -> tuple[str, ...]:
    return tuple(c for c in text.split(",") if c)


def cmd_collect(a: argparse.Namespace) -> int:
    from policy.collect import CollectConfig, collect
    from policy.rollout import RolloutConfig
    from policy.scripted import ScriptedConfig

    from teleserver.sim.task import TaskConfig

    cfg = CollectConfig(a.episodes, a.seed, RolloutConfig(TaskConfig(variant=a.task), cameras=a.cameras,
                                                          camera_size=a.camera_size),
                        ScriptedConfig.noise_injected(a.closure_noise, grasp_force_n=a.grasp_force,
                                                      **preshape_option(a.preshape, a.task)))
    collect(a.out, cfg, command=a.argv)
    return 0


def preshape_option(preshape: float | None, task: str) -> dict:
    """ScriptedConfig's keyword for `--preshape` (none where not given); only the fragile demonstrator pre-shapes."""
    from policy.scripted import check_preshape_task

    check_preshape_task(preshape, task)
    return {} if preshape is None else {"fragile_preshape": preshape}


def _floats(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in text.split(",") if x)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def cmd_margin(a: argparse.Namespace) -> int:
    from policy.margin import MarginConfig, margin

    cfg = MarginConfig(a.preshape, a.lead, a.over, a.episodes, a.seed)
    margin(a.out, cfg, command=a.argv)
    print(a.out / "margin.md")
    return 0


def cmd_correct(a: argparse.Namespace) -> int:
    from policy.dagger import CorrectConfig, TakeoverConfig, correct

    takeover = TakeoverConfig(force_ratio=a.force_ratio, grip_check=a.grip_check,
                              backoff_ratio=None if a.backoff_ratio == 0 else a.backoff_ratio,
                              lead_rad=a.lead_limit, stray_m=a.stray_limit,
                              **({} if a.preshape is None else {"preshape": a.preshape}))
    cfg = CorrectConfig(a.episodes, a.seed, takeover, a.temporal_ensemble, a.camera_size, a.task, a.device,
                        a.threads)
    correct(a.checkpoint, a.out, cfg, command=a.argv)
    return 0


def cmd_train(a: argparse.Namespace) -> int:
    from policy.act.train import train
    from policy.commands import train_config

    cfg = train_config(a)
    if a.show_config:
        sys.stdout.write(_shown(cfg, a, "policy train"))
        return 0
    if not a.data or a.out is None:
        raise ValueError("give DATA (a folder of episodes) and --out DIR")
    if a.threads is not None:
        if a.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {a.threads}")
        import torch

        torch.set_num_threads(a.threads)
    r = train(a.data, a.out, cfg, resume=a.resume, progress=not a.no_progress, command=a.argv)
    last = r.history[-1] if r.history else {}
    name = "haptic-act" if cfg.model.haptic else "act"
    print(f"trained {name} for {r.epochs} epochs ({r.steps} steps) in {r.seconds:.0f} s: final loss "
          f"{last.get('loss', float('nan')):.4f}, best validation {r.best_val:.4f}; checkpoints in {r.out_dir}")
    return 0


def _shown(cfg, a: argparse.Namespace, command: str) -> str:
    from teleserver.settings import dump_config

    origin = f"{a.config}, the flags given" if a.config else "the flags given"
    if command == "policy train":
        origin = f"the {a.preset} preset, {origin}"
    return dump_config(cfg, f"{command}: the effective configuration ({origin}, the defaults).\n`{command} "
                            "--config FILE` loads it back unchanged; \"none\" stands for no value.")


def eval_config(a: argparse.Namespace):
    """`policy eval`'s EvalConfig."""
    from policy.evaluate import EvalConfig

    return EvalConfig(episodes=a.episodes, seed=a.seed, ensemble_m=a.temporal_ensemble, query_every=a.query_every,
                      camera_size=a.camera_size, device=a.device, threads=a.threads, eager=a.eager, demos=a.demos,
                      live=tuple(a.live), scripted=a.scripted, task=a.task, resume=a.resume,
                      obs_delay_s=a.obs_delay_ms / 1e3, query_hz=a.query_hz, camera_age_s=a.camera_age_ms / 1e3,
                      force_input=a.force_input, preshape=a.preshape, arm=a.arm)


def cmd_eval(a: argparse.Namespace) -> int:
    from policy.evaluate import evaluate

    report = evaluate(a.checkpoints, a.names, a.out, eval_config(a), command=a.argv)
    print(report["markdown_path"])
    return 0


def cmd_serve(a: argparse.Namespace) -> int:
    import signal
    import threading

    from policy.commands import serve_config
    from policy.worker import PolicyWorker
    from teleserver.security.zconfig import check_client_id
    from teleserver.stop_signals import stop_on

    cfg = serve_config(a)
    if a.show_config:
        sys.stdout.write(_shown(cfg, a, "policy serve"))
        return 0
    w = cfg.worker
    if (w.checkpoint is None) != w.scripted:
        raise ValueError("give --checkpoint PATH or --scripted (exactly one)")
    if w.checkpoint is not None and not w.checkpoint.is_file():
        raise FileNotFoundError(f"no checkpoint at {w.checkpoint}")
    check_client_id(w.transport.config_file, w.client_id)  # ValueError: a client id the router would refuse
    worker = PolicyWorker(w)
    stop = threading.Event()
    stop_on(stop, signal.SIGTERM)
    try:
        worker.run(stop, cfg.duration_s)
    except KeyboardInterrupt:
        pass
    return 0


def cmd_live_eval(a: argparse.Namespace) -> int:
    from policy.live_eval import LiveEvalConfig, LiveEvalError, live_evaluate, write_report
    from teleproto.session import open_session, transport_from_args

    extra = {} if a.duration is None else {"duration_s": a.duration}
    cfg = LiveEvalConfig(name=a.name, seeds=tuple(range(a.seed, a.seed + a.episodes)), client_id=a.client_id,
                         robot=a.robot, task=a.task, record=a.record, **extra)
    try:
        with open_session(transport_from_args(a, "client")) as session:
            result = live_evaluate(session, cfg)
    except LiveEvalError as e:
        print(f"policy live-eval: {e}", file=sys.stderr)
        return 2
    print(result.summary())
    if a.out is not None:
        print(write_report(result, a.out, a.argv))
    return 0


def study_config(a: argparse.Namespace):
    """`policy study`'s StudyConfig: the budget's values, each option given over them."""
    from policy.study import BUDGETS, StudyConfig

    over = {k: v for k, v in {"demos": a.demos, "train_seeds": a.train_seeds, "eval_episodes": a.episodes,
                              "eval_seed": a.seed, "preset": a.preset, "epochs": a.epochs, "batch_size": a.batch_size,
                              "device": a.device,
                              "threads": a.threads, "collect_workers": a.collect_workers,
                              "eval_workers": a.eval_workers, "train_workers": a.train_workers, "amp": a.amp,
                              "camera_size": a.camera_size, "image_size": a.image_size,
                              "force_dropout": a.force_dropout, "closure_noise": a.closure_noise,
                              "preshape": a.preshape, "models": a.models}.items()
            if v is not None}
    if a.chunk_execution:
        over["temporal_ensemble"] = None
    return StudyConfig(**({"task": a.task} | BUDGETS[a.budget] | over))


def cmd_study(a: argparse.Namespace) -> int:
    from policy.study import study

    report = study(a.out, study_config(a), command=a.argv)
    print(report["markdown_path"])
    return 0


def _task_name(text: str) -> tuple[str, str]:
    task, sep, instruction = text.partition("=")
    if not sep or not task or not instruction:
        raise argparse.ArgumentTypeError(f"expected TASK=INSTRUCTION, got {text!r}")
    return task, instruction


def cmd_export_lerobot(args: argparse.Namespace) -> int:
    from policy.dataset import DatasetConfig
    from policy.lerobot_export import ExportError, export_folder

    config = DatasetConfig(rate_hz=args.rate, cameras=tuple(args.cameras),
                           image_size=tuple(args.image_size) if args.image_size else None,
                           labels=None if args.all_labels else tuple(args.labels),
                           tasks=tuple(args.tasks) if args.tasks else None)
    try:
        report = export_folder(args.recordings, args.output, config, robot_type=args.robot_type,
                               task_names=dict(args.task_name), overwrite=args.overwrite, vcodec=args.vcodec,
                               force_in_state=args.force_in_state)
    except (ExportError, FileExistsError) as e:
        print(f"policy export-lerobot: {e}", file=sys.stderr)
        return 1
    print(f"policy export-lerobot: {report.summary()}")
    return 0


def cmd_compare(a: argparse.Namespace) -> int:
    import json
    import shlex

    from policy.compare import load_group, report
    from teleserver.provenance import provenance

    names = a.names.split(",") if a.names else [None] * len(a.groups)
    if len(names) != len(a.groups):
        raise ValueError(f"--names gives {len(names)} names for {len(a.groups)} groups")
    if a.names and not all(names):
        raise ValueError(f"--names {a.names!r} has an empty name")
    if a.out is not None and a.out.exists() and not a.out.is_dir():
        raise ValueError(f"--out {a.out} is a file, not a folder")
    md, data = report([load_group(s, n) for s, n in zip(a.groups, names)], against_first=a.against_first)
    print(md, end="")
    if a.out is not None:
        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "compare.md").write_text(f"# Success rates compared\n\n`{shlex.join(a.argv)}`\n\n{md}")
        (a.out / "compare.json").write_text(json.dumps(
            {"command": a.argv, "provenance": provenance(), "data": data}, indent=1) + "\n")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="policy", description=__doc__)
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="command", required=True)

    c = sub.add_parser("collect", help="scripted demonstrations of the pick-and-place task, as MCAP recordings")
    c.add_argument("--out", type=Path, default=Path("demos"), help="output folder (default demos/)")
    c.add_argument("-n", "--episodes", type=int, default=50)
    c.add_argument("--seed", type=int, default=0, help="episode i uses seed + i (block pose and size)")
    c.add_argument("--cameras", type=_cameras, default=("front",), help="comma-separated (front,wrist)")
    c.add_argument("--camera-size", type=image_size, default=(240, 320), help="rendered HxW (default 240x320)")
    c.add_argument("--grasp-force", type=float, default=1.0, help="the demonstrator's grasp force target [N]")
    c.add_argument("--task", choices=TASK_VARIANTS, default="pick_place", help=TASK_HELP)
    c.add_argument("--closure-noise", type=float, default=0.0, metavar="SD",
                   help="noise injection (DART): the sd of a slowly varying offset added to the hand's closure "
                        "while it closes, a fraction of the full stroke (e.g. 0.02); the demonstrator regulates on "
                        "the force it makes (and opens a finger over 1.3 x its target), and its intended set-point "
                        "is recorded as what training learns (default 0)")
    c.add_argument("--preshape", type=float, metavar="F",
                   help="fragile: how far the hand pre-closes in the reach, of the way to closed (default 0.5; 0.25 "
                        "leaves a policy's closure a margin there: policy margin)")
    c.set_defaults(func=cmd_collect)

    from policy.commands import add_serve_config_args, add_train_config_args

    t = sub.add_parser("train", help="train ACT or Haptic-ACT on recorded episodes")
    t.add_argument("data", nargs="*", help="folders (or files) of .mcap episodes: demonstrations, teleoperated "
                                           "or collected, and recorded rollouts; the successful ones are used")
    t.add_argument("--out", type=Path, help="checkpoint folder")
    add_train_config_args(t)
    t.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default torch's: one per core). Give 1 to each of several trainings "
                        "side by side: two trainings of 2 threads on 2 cores ran 2.6x slower or worse than two of 1")
    t.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    t.add_argument("--no-progress", action="store_true")
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("eval", help="roll policies out in simulation and compare them (report, t-tests, plots)")
    e.add_argument("checkpoints", nargs="*", type=Path, help="checkpoint files (.pt)")
    e.add_argument("--names", type=lambda s: s.split(","), help="comma-separated names for the checkpoints")
    e.add_argument("--out", type=Path, required=True, help="report folder")
    e.add_argument("-n", "--episodes", type=int, default=20)
    e.add_argument("--seed", type=int, default=1000, help="rollout i uses seed + i (held-out block poses)")
    e.add_argument("--task", choices=TASK_VARIANTS, default=None,
                   help="the task variant to roll out (default: the checkpoints', pick_place without any)")
    e.add_argument("--scripted", action=argparse.BooleanOptionalAction, default=True,
                   help="also roll out the scripted demonstrator on the same seeds")
    e.add_argument("--preshape", type=float, metavar="F",
                   help="the scripted demonstrator's fragile pre-shape (policy collect --preshape; default 0.5)")
    e.add_argument("--demos", type=Path, help="a folder of recorded demonstrations to include as a group")
    e.add_argument("--live", type=Path, nargs="+", default=[], metavar="RESULTS_JSON",
                   help="`policy live-eval` results to include, one group each (runs through the live server)")
    e.add_argument("--temporal-ensemble", type=float, default=None, metavar="M",
                   help="temporal ensembling with weight exp(-M i) (ACT: 0.01); default: chunk execution")
    e.add_argument("--query-every", type=int, help="chunk execution: steps between queries (default the chunk)")
    e.add_argument("--camera-size", type=image_size, default=(240, 320))
    e.add_argument("--obs-delay-ms", type=float, default=0.0, metavar="MS",
                   help="latency-aware rollouts: each chunk answers an observation MS old when used, its first "
                        "actions skipped, as the live server aligns chunks to their observation (default 0)")
    e.add_argument("--query-hz", type=float, default=None, metavar="HZ",
                   help="latency-aware rollouts: a new chunk at most HZ times a second (the live worker answers the "
                        "30 Hz robot state; default: every step)")
    e.add_argument("--camera-age-ms", type=float, default=0.0, metavar="MS",
                   help="latency-aware rollouts: the camera frames a chunk sees are MS older again than its state "
                        "and forces (live: the frames of the state's cycle, rendered before it; default 0)")
    e.add_argument("--force-input", choices=("measured", "zero"), default="measured",
                   help="what the policies are told the fingertip forces are: the sensors' (default), or 0 N "
                        "throughout (an ablation of Haptic-ACT's force input; ACT ignores it)")
    e.add_argument("--arm", choices=("policy", "scripted"), default="policy",
                   help="what drives the policies' arm: their own set-points (default), or the scripted "
                        "demonstrator's, the policy keeping the hand (the hand's skill alone, the arm's error taken "
                        "away; with --preshape, the demonstrations')")
    e.add_argument("--device", default="auto")
    e.add_argument("--threads", type=int, default=1,
                   help="torch CPU threads (default 1: on a 2-core machine with anything else running, 2 threads "
                        "made a query 2-4x slower; alone, 1.3x faster)")
    e.add_argument("--resume", action="store_true",
                   help="keep every rollout in OUT/rollouts/ and reuse the ones already there (an interrupted run)")
    e.add_argument("--eager", action="store_true",
                   help="run the eager model, not the frozen inference path (the same actions within 1e-4 rad)")
    e.set_defaults(func=cmd_eval)

    st = sub.add_parser("study", help="collect, train ACT and Haptic-ACT from several seeds, evaluate, report: "
                                      "one resumable command (docs/policy.md)")
    st.add_argument("--task", choices=TASK_VARIANTS, default="fragile", help=TASK_HELP)
    st.add_argument("--out", type=Path, required=True, help="the study's folder (run again to resume)")
    st.add_argument("--budget", choices=("tiny", "cpu"), default="cpu",
                    help="tiny: about a minute, checks the pipeline (the tiny preset); cpu: cpu-small, 50 "
                         "demonstrations, seeds 0,1, 50 held-out episodes (the options below override either)")
    st.add_argument("--preset", choices=tuple(PRESETS))
    st.add_argument("--demos", type=int, help="scripted demonstrations (seeds 0..N-1)")
    st.add_argument("--train-seeds", type=lambda s: tuple(int(x) for x in s.split(",")), help="e.g. 0,1,2")
    st.add_argument("-n", "--episodes", type=int, help="held-out evaluation episodes per checkpoint")
    st.add_argument("--seed", type=int, help="the first held-out seed (default 1000)")
    st.add_argument("--epochs", type=int)
    st.add_argument("--batch-size", type=int, help="training batch (default the preset's)")
    st.add_argument("--image-size", type=image_size, help="HxW the model sees (default the preset's)")
    st.add_argument("--camera-size", type=image_size, help="HxW rendered (default 240x320)")
    st.add_argument("--device", help="auto (default), cpu, cuda")
    st.add_argument("--threads", type=int, help="torch CPU threads (default 1)")
    st.add_argument("--collect-workers", type=int, help="parallel collection processes (default 1)")
    st.add_argument("--eval-workers", type=int, help="parallel evaluation processes (default 1)")
    st.add_argument("--amp", choices=("off", "bf16", "fp16", "auto"),
                    help="training precision (policy train --amp; default off: float32; auto: bf16 where the "
                         "hardware has it)")
    st.add_argument("--train-workers", type=int,
                    help="trainings at a time, each a process with --threads threads (default 1)")
    st.add_argument("--force-dropout", type=float, metavar="P",
                    help="Haptic-ACT's training: the share of samples whose forces read 0 N (policy train "
                         "--force-dropout; default 0)")
    st.add_argument("--closure-noise", type=float, metavar="SD",
                    help="the demonstrations with noise injection (policy collect --closure-noise; default 0)")
    st.add_argument("--preshape", type=float, metavar="F",
                    help="fragile: the demonstrator's pre-shape (policy collect --preshape; default 0.5)")
    st.add_argument("--models", type=lambda s: tuple(x for x in s.split(",") if x),
                    help="comma-separated, of act,haptic-act (default both); a study run again with both trains "
                         "the missing one and reports them together")
    st.add_argument("--chunk-execution", action="store_true", help="evaluate without temporal ensembling")
    st.set_defaults(func=cmd_study)

    co = sub.add_parser("correct", help="a DAgger round in simulation: the policy drives, the scripted demonstrator "
                                        "takes over when its grasp goes wrong, every episode recorded")
    co.add_argument("checkpoint", type=Path, help="the policy's checkpoint (.pt)")
    co.add_argument("--out", type=Path, required=True, help="the recordings' folder (run again to resume)")
    co.add_argument("-n", "--episodes", type=int, default=50)
    co.add_argument("--seed", type=int, default=2000,
                    help="rollout i uses seed + i (default 2000: apart from demonstrations and evaluation)")
    co.add_argument("--task", choices=TASK_VARIANTS, default=None, help="default: the checkpoint's")
    co.add_argument("--force-ratio", type=float, default=1.3,
                    help="take over when a grasping finger presses over this x the expert's target before the lift")
    co.add_argument("--grip-check", action=argparse.BooleanOptionalAction, default=True,
                    help="take over when the hand grips under half the expert's target as the lift starts")
    co.add_argument("--backoff-ratio", type=float, default=1.3,
                    help="the expert opens a finger over this x its target while closing (0: never; it must match "
                         "the demonstrations trained with: 1.3 is noise-injected demonstrations', 0 noise-free)")
    co.add_argument("--lead-limit", type=float, metavar="RAD",
                    help="also take over when the hand closes over RAD ahead of the expert's pre-shape in the reach "
                         "(before any contact: the error policy margin shows breaking the block; default: no such "
                         "rule)")
    co.add_argument("--stray-limit", type=float, metavar="M",
                    help="also take over when the hand's grasp point lies over M metres off the expert's way in, in "
                         "the reach (the arm taking the hand into the block; the expert reaches again from the "
                         "stand-off; default: no such rule)")
    co.add_argument("--preshape", type=float, metavar="F",
                    help="the expert's fragile pre-shape (policy collect --preshape: the demonstrations'; default 0.5)")
    co.add_argument("--temporal-ensemble", type=float, default=0.01, metavar="M",
                    help="the policy's temporal ensembling (default 0.01, as policy study)")
    co.add_argument("--camera-size", type=image_size, default=(240, 320))
    co.add_argument("--device", default="auto")
    co.add_argument("--threads", type=int, default=1)
    co.set_defaults(func=cmd_correct)

    m = sub.add_parser("margin", help="fragile: how far a closure may stray from the scripted demonstrator's before "
                                      "the block breaks (the demonstrator with that error, over held-out seeds)")
    m.add_argument("--out", type=Path, required=True, help="folder for margin.json and margin.md")
    m.add_argument("--preshape", type=_floats, default=(0.5, 0.25), metavar="F,...",
                   help="the demonstrator's pre-shapes, a sweep each (default 0.5,0.25)")
    m.add_argument("--lead", type=_floats, default=(0.05, 0.1, 0.125, 0.15, 0.2, 0.3), metavar="RAD,...",
                   help="closure errors ahead of the demonstrator in the reach, held after it (default "
                        "0.05,0.1,0.125,0.15,0.2,0.3; the error-free cell is always run)")
    m.add_argument("--over", type=_floats, default=(0.05, 0.1, 0.15, 0.2), metavar="RAD,...",
                   help="closure errors past its force target: its closure replayed blind plus this, from the close "
                        "on (default 0.05,0.1,0.15,0.2)")
    m.add_argument("-n", "--episodes", type=int, default=50, help="per cell (default 50)")
    m.add_argument("--seed", type=int, default=1000, help="episode i uses seed + i (default 1000: evaluation's)")
    m.set_defaults(func=cmd_margin)

    cp = sub.add_parser("compare", help="success rates of groups from different reports (report.json), compared")
    cp.add_argument("groups", nargs="+", metavar="REPORT.json:GROUP",
                    help="a group of a `policy eval` / `policy study` report, e.g. study/report/report.json:act")
    cp.add_argument("--names", help="comma-separated labels for the groups (default their names)")
    cp.add_argument("--against-first", action="store_true", help="compare each group with the first only")
    cp.add_argument("--out", type=Path, help="also write compare.md and compare.json there")
    cp.set_defaults(func=cmd_compare)

    from teleproto.session import add_transport_args

    s = sub.add_parser("serve", help="serve a trained policy to the teleoperation server (docs/policy-worker.md)")
    add_serve_config_args(s)
    s.set_defaults(func=cmd_serve)

    le = sub.add_parser("live-eval", help="score a running policy worker through the live server: scene reset, "
                                          "hand over, drive, score, hold (docs/policy-worker.md)")
    le.add_argument("-n", "--episodes", type=int, default=10)
    le.add_argument("--name", default="live", help="the group's name in reports, e.g. haptic-act-live")
    le.add_argument("--seed", type=int, default=1000, help="episode i uses seed + i (default 1000: held out)")
    le.add_argument("--duration", type=float, default=None,
                    help="seconds the policy drives each episode (default the task's 8: 400 steps at 50 FPS)")
    le.add_argument("--client-id", default="operator-1", help="act as this client (the holder, if an operator "
                                                              "holds control; default operator-1)")
    le.add_argument("--robot", default="xarm7")
    le.add_argument("--task", choices=TASK_VARIANTS, default="pick_place", help="every reset's " + TASK_HELP)
    le.add_argument("--out", type=Path, default=None, help="write report.md and results.json here")
    le.add_argument("--record", action="store_true",
                    help="record every episode with the server's recorder, labelled with its score (rollouts as "
                         "training data: `policy train DEMOS RECORDINGS ...` uses the successful ones)")
    add_transport_args(le)
    le.set_defaults(func=cmd_live_eval)
    ex = sub.add_parser("export-lerobot", help="export recorded episodes as a LeRobot v3.0 dataset")
    ex.add_argument("recordings", type=Path, help="a folder of .mcap recordings (or one file)")
    ex.add_argument("output", type=Path, help="the dataset folder to write")
    ex.add_argument("--rate", type=float, default=30.0, help="sampling rate = the dataset's fps, an integer")
    ex.add_argument("--cameras", nargs="*", default=["front"], help="cameras to export (none: no video)")
    ex.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"), default=None,
                    help="resize the frames (even numbers; default: as recorded)")
    ex.add_argument("--labels", nargs="+", default=["success"], help="episode labels to keep (default: success)")
    ex.add_argument("--all-labels", action="store_true", help="keep every episode whatever its label")
    ex.add_argument("--tasks", nargs="+", default=None, help="task ids to keep (default: all)")
    ex.add_argument("--task-name", type=_task_name, action="append", default=[], metavar="TASK=INSTRUCTION",
                    help="the language instruction stored for a task id (repeatable)")
    ex.add_argument("--robot-type", default="xarm7_inspire")
    ex.add_argument("--vcodec", default="auto", help="auto (AV1, else H.264, else MPEG-4), libsvtav1, h264, mpeg4")
    ex.add_argument("--force-in-state", action="store_true",
                    help="append the 5 fingertip forces to observation.state instead of observation.force")
    ex.add_argument("--overwrite", action="store_true", help="replace a previous LeRobot export in OUTPUT")
    ex.set_defaults(func=cmd_export_lerobot)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    a = build_parser().parse_args(argv)
    a.argv = ["policy", *argv]  # the command as a user would type it, for reports and checkpoints
    from policy.lifetime import die_with_parent_from_env
    from teleserver.realtime import drop_inherited_realtime

    die_with_parent_from_env()  # a part of `policy study`: ends with it
    drop_inherited_realtime("policy")
    from teleserver.provenance import provenance

    provenance()  # the code as it is now: what this run's products name, whatever the checkout becomes meanwhile
    logging.basicConfig(level=logging.DEBUG if a.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("OpenGL").setLevel(logging.WARNING)  # PyOpenGL (via mujoco) logs its optional module at INFO
    try:
        return a.func(a)
    except (ValueError, FileNotFoundError) as e:
        print(f"policy {a.command}: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
