"""The options of `policy train` and `policy serve` as typed trees, with their flag tables: `--config FILE.toml`
loads a file (the ACT presets are files too: configs/act/), the flags override it, `--show-config` prints it.

`policy train`: the tree is the PolicyConfig itself (model, training, task); its base is the `--preset` (code,
policy/act/config.py: configs/act/<preset>.toml is the same, written out) with `--model` choosing ACT or
Haptic-ACT, then the file, then the flags. `policy serve`: `ServeWorkerConfig` (the worker and how long to run).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path

from policy.act.config import PRESETS, PolicyConfig, preset
from policy.worker import WorkerConfig
from teleserver.settings import Flag, add_flags, apply_flags, flag, load_config
from teleserver.settings.transport import transport_flags
from teleserver.settings.types import image_size


def _cameras(text: str) -> tuple[str, ...]:
    names = tuple(c for c in text.split(",") if c)
    if not names:
        raise argparse.ArgumentTypeError(f"expected comma-separated camera names, got {text!r}")
    return names


def _model(text: str) -> bool:
    if text not in ("act", "haptic-act"):
        raise argparse.ArgumentTypeError(f"expected act or haptic-act, got {text!r}")
    return text == "haptic-act"


def _lr(text: str) -> tuple[float, float]:
    return float(text), float(text)  # the backbone learns at the same rate (ACT's default)


TRAIN_FLAGS: list[Flag] = [
    flag("--model", "model.haptic", "act, or haptic-act (the 5 fingertip forces are an observation token)",
         type=_model, show=lambda v: "haptic-act" if v else "act", metavar="act|haptic-act"),
    flag("--task", "task", "the task the demonstrations are of, recorded in the checkpoint (eval rolls out on it)"),
    flag("--epochs", "train.epochs", "epochs (one random chunk of every training episode each)"),
    flag("--batch-size", "train.batch_size", "episodes' chunks per step"),
    flag("--lr", ("train.lr", "train.lr_backbone"), "learning rate of the transformer and the backbone", type=_lr,
         show=lambda v: f"{v[0]:g}"),
    flag("--loss", "train.loss", "action loss (the paper: mse; ACT: l1)"),
    flag("--kl-weight", "train.kl_weight", "the CVAE's KL weight (beta)"),
    flag("--cameras", "model.cameras", "comma-separated cameras the model sees", type=_cameras),
    flag("--image-size", "model.image_size", "HxW the model sees", type=image_size, show=lambda v: f"{v[0]}x{v[1]}",
         metavar="HxW"),
    flag("--seed", "train.seed", "training seed (initialisation, batches, the validation split)"),
    flag("--checkpoint-every", "train.checkpoint_every", "epochs between checkpoints"),
    flag("--device", "train.device", "auto (cuda when present), cpu, cuda, cuda:1 ..."),
    flag("--workers", "train.workers", "DataLoader worker processes (0: in the training process)"),
    flag("--amp", "train.amp", "mixed precision: bf16 (fast on a CPU with AVX512-BF16 / AMX, or a GPU), fp16 "
         "(CUDA, scaled), auto (bf16 where the hardware has it, else off)"),
    flag("--corrections", "train.corrections", "DAgger: also the rollouts an operator took over (live-eval "
         "recordings), trained on the operator's steps only, whatever their label", const=True),
    flag("--force-dropout", "train.force_dropout", "Haptic-ACT: the share of training samples whose forces read 0 N "
         "(modality dropout; default 0)", metavar="P"),
    flag("--init", "train.init_from", "fine-tune: start from this checkpoint's weights and normalisation (a fresh "
         "optimizer; the same model configuration), e.g. a DAgger round after `policy correct`", metavar="CKPT"),
    flag("--pretrained", "model.pretrained", "ImageNet weights for ResNet18", const=True),
    flag("--no-pretrained", "model.pretrained", "random ResNet18 weights", const=False),
]


def add_train_config_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", choices=tuple(PRESETS), default="paper",
                        help="the base: paper (the published configuration), cpu-small (fits a 2-core CPU) or "
                             "tiny (checks a pipeline in seconds, learns nothing useful); "
                             "configs/act/<preset>.toml is the same as a file")
    parser.add_argument("--config", type=Path, default=None, metavar="FILE.toml",
                        help="a PolicyConfig file (configs/act/*.toml, or `--show-config` output) over the preset")
    parser.add_argument("--show-config", action="store_true", help="print the effective configuration and exit")
    add_flags(parser.add_argument_group("model and training (override the preset and the file)"), TRAIN_FLAGS,
              PolicyConfig, preset("paper", haptic=True))


def train_config(a: argparse.Namespace) -> PolicyConfig:
    base = preset(a.preset, haptic=True)
    if a.config is not None:
        base = load_config(base, a.config)
    return apply_flags(base, TRAIN_FLAGS, a)


@dataclass(frozen=True)
class ServeWorkerConfig:
    """`policy serve`: the worker (its checkpoint or the scripted demonstrator, ids, rates, transport)."""

    worker: WorkerConfig = field(default_factory=lambda: WorkerConfig(print_hz=0.2))
    duration_s: float | None = None  # stop after this long; none: until Ctrl-C / SIGTERM

    def __post_init__(self) -> None:
        if self.duration_s is not None and not self.duration_s > 0:
            raise ValueError(f"duration_s must be > 0 s (or none), got {self.duration_s}")


SERVE_FLAGS: list[Flag] = [
    flag("--checkpoint", "worker.checkpoint", "a checkpoint file (.pt) from policy train", metavar="PATH"),
    flag("--scripted", "worker.scripted", "serve the scripted demonstrator instead (simulation: it reads the block "
         "from the server's scene): checks the deployed path without a trained model", const=True),
    flag("--client-id", "worker.client_id", "this worker's id on the wire"),
    flag("--robot", "worker.robot", "the robot's key prefix tele/<robot>/"),
    flag("--max-rate", "worker.max_rate_hz", "forward passes per second at most"),
    flag("--threads", "worker.threads", "torch CPU threads"),
    flag("--device", "worker.device", "cpu, cuda, auto ..."),
    flag("--duration", "duration_s", "stop after this many seconds"),
    flag("--print-hz", "worker.print_hz", "status line rate [Hz]"),
    flag("--quiet", "worker.print_hz", "no status line", const=0.0),
    flag("--answers-out", "worker.answers_path", "at exit, write the last 10000 answers (observation, frame, "
         "publication times) as JSON lines", metavar="FILE"),
    *transport_flags("worker.transport", "client"),
]


def add_serve_config_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, default=None, metavar="FILE.toml",
                        help="a configuration file for the worker; the flags below override it")
    parser.add_argument("--show-config", action="store_true", help="print the effective configuration and exit")
    add_flags(parser, SERVE_FLAGS, ServeWorkerConfig, ServeWorkerConfig())


def serve_config(a: argparse.Namespace) -> ServeWorkerConfig:
    base = load_config(ServeWorkerConfig(), a.config) if a.config is not None else ServeWorkerConfig()
    return apply_flags(base, SERVE_FLAGS, a)
