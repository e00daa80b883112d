"""Typed configurations of ACT / Haptic-ACT: the model, its training, and three named presets.

`paper()` is the published setting (Zhao et al. 2023 ACT as configured by the Haptic-ACT paper: ResNet18 per
camera, encoder 4 / decoder 7 layers, hidden 512, feed-forward 3200, 8 heads, latent 32, chunk 50, lr 1e-5,
batch 8, 2000 epochs, 480x640 images). `cpu_small()` is what fits a 2-core CPU in a few hours: the same
architecture family, with smaller images, a narrower transformer and fewer epochs; it is documented in
docs/policy.md with the figures it reached (84 % success for both models at 1200 epochs, 4-12 % at 600).
`tiny()` checks a pipeline (tests, `policy study --budget tiny`) and learns nothing useful.
`haptic` is the one switch between ACT and Haptic-ACT.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Literal


@dataclass(frozen=True)
class ModelConfig:
    haptic: bool = True  # Haptic-ACT: the 5 fingertip forces are an observation token; False: plain ACT
    cameras: tuple[str, ...] = ("front",)  # the paper's simulation uses the front camera only
    image_size: tuple[int, int] = (480, 640)  # (height, width) px the model sees
    state_dim: int = 13  # joint positions (7 arm + 6 hand), rad
    force_dim: int = 5  # fingertip forces, N
    action_dim: int = 13  # joint set-points, rad
    chunk: int = 50  # actions predicted per observation
    hidden: int = 512
    ff: int = 3200
    heads: int = 8
    enc_layers: int = 4  # the transformer encoder of the CVAE decoder (and the CVAE encoder)
    dec_layers: int = 7
    latent: int = 32
    dropout: float = 0.1
    backbone: Literal["resnet18"] = "resnet18"
    pretrained: bool = True  # ImageNet weights through torchvision (random init, with a message, when offline)

    def __post_init__(self) -> None:
        if not self.cameras:
            raise ValueError("at least one camera is needed")
        if min(self.image_size) < 32:
            raise ValueError(f"image_size {self.image_size} too small for ResNet18 (min 32x32)")
        if self.hidden % self.heads:
            raise ValueError(f"hidden {self.hidden} must be a multiple of heads {self.heads}")
        for name in ("chunk", "hidden", "ff", "heads", "enc_layers", "dec_layers", "latent"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")
        if not 0 <= self.dropout < 1:
            raise ValueError("dropout must be in [0, 1)")


@dataclass(frozen=True)
class TrainConfig:
    lr: float = 1e-5
    lr_backbone: float = 1e-5
    weight_decay: float = 1e-4
    batch_size: int = 8
    epochs: int = 2000  # one epoch = one random chunk from every training episode (as ACT)
    kl_weight: float = 10.0  # beta
    loss: Literal["mse", "l1"] = "mse"  # the paper: MSE; ACT: L1
    val_fraction: float = 0.1  # episodes held out for validation (at least one when there are >= 2)
    seed: int = 0
    checkpoint_every: int = 100  # epochs
    grad_clip: float = 10.0
    workers: int = 0  # DataLoader workers (0: in the training process)
    channels_last: bool = True  # the ResNets' weights and activations channels-last (oneDNN's native layout)
    fused_optimizer: bool = True  # AdamW's fused kernel (one pass over every parameter) where torch has it
    # mixed precision (policy/act/precision.py); fp16: CUDA only; auto: bf16 where the hardware has it, else off
    # (resolved when the training starts: a checkpoint records the mode it trained in)
    amp: Literal["off", "bf16", "fp16", "auto"] = "off"
    # DAgger: also train on recorded policy rollouts an operator corrected, on the operator's steps only
    # (policy.dataset.DatasetConfig.corrections); demonstrations are used as without it
    corrections: bool = False
    # Haptic-ACT: the share of training samples whose fingertip forces read 0 N (modality dropout, drawn per
    # sample from the seed; validation never). Against the copycat failure: a model that leans on the force to
    # tell how far the hand has closed learns the images' cues less well (docs/policy.md, fragile).
    force_dropout: float = 0.0
    # Fine-tuning (a DAgger round: policy.dagger): start from this checkpoint's weights and normalisation instead
    # of an initialisation (a fresh optimizer; the model configuration must be the checkpoint's). None: from scratch
    init_from: str | None = None
    device: str = "auto"  # auto: cuda when available, else cpu

    def __post_init__(self) -> None:
        if self.lr <= 0 or self.lr_backbone < 0:
            raise ValueError("learning rates must be > 0")
        if self.batch_size < 1 or self.epochs < 1:
            raise ValueError("batch_size and epochs must be >= 1")
        if self.loss not in ("mse", "l1"):
            raise ValueError(f"loss must be 'mse' or 'l1', got {self.loss!r}")
        if not 0 <= self.val_fraction < 1:
            raise ValueError("val_fraction must be in [0, 1)")
        if self.kl_weight < 0:
            raise ValueError("kl_weight must be >= 0")
        if self.amp not in ("off", "bf16", "fp16", "auto"):
            raise ValueError(f"amp must be 'off', 'bf16', 'fp16' or 'auto', got {self.amp!r}")
        if not 0 <= self.force_dropout <= 1:
            raise ValueError(f"force_dropout must be in [0, 1], got {self.force_dropout}")


@dataclass(frozen=True)
class PolicyConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    rate_hz: float = 50.0  # the policy's control rate (the dataset is resampled to it)
    task: str = "pick_place"  # the task variant it is trained for (teleserver.sim.task); eval rolls it out on it

    def __post_init__(self) -> None:
        from teleserver.sim.task import check_variant

        check_variant(self.task)
        if self.train.force_dropout and not self.model.haptic:
            raise ValueError("force_dropout is for Haptic-ACT (--model haptic-act): ACT does not see the forces")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "PolicyConfig":
        m = dict(d["model"])
        m["cameras"] = tuple(m["cameras"])
        m["image_size"] = tuple(m["image_size"])
        return cls(ModelConfig(**m), TrainConfig(**d["train"]), d.get("rate_hz", 50.0), d.get("task", "pick_place"))


def paper(haptic: bool = True) -> PolicyConfig:
    return PolicyConfig(ModelConfig(haptic=haptic), TrainConfig())


def cpu_small(haptic: bool = True) -> PolicyConfig:
    """Fits a 2-core CPU: 96x128 images, hidden 256 / FF 1024, encoder 2 / decoder 4 layers, 8 heads, chunk 50,
    lr 1e-4 (fewer steps need a larger rate), 1200 epochs (~2.3 h for ACT and Haptic-ACT trained at once, one
    thread each, on a 2-core VM; at 600 the policies touched the block but rarely lifted it). Same inputs, outputs,
    CVAE and losses as the paper."""
    return PolicyConfig(
        ModelConfig(haptic=haptic, image_size=(96, 128), hidden=256, ff=1024, enc_layers=2, dec_layers=4,
                    pretrained=False),
        TrainConfig(lr=1e-4, lr_backbone=1e-4, epochs=1200, checkpoint_every=50),
    )


def tiny(haptic: bool = True) -> PolicyConfig:
    """Checks a pipeline in seconds, learns nothing useful: cpu-small's 96x128 images halved to 48x64, hidden 64 /
    FF 128, 4 heads, encoder 1 / decoder 2 layers, latent 8, chunk 50 (the real chunk, so ensembling and chunk
    execution run as with the others), 20 epochs of batch 2. `policy study --budget tiny` and the tests use it (its
    numbers mean nothing); a query costs ~11 ms on one core, mostly the ResNet18 (docs/policy.md)."""
    return PolicyConfig(
        ModelConfig(haptic=haptic, image_size=(48, 64), hidden=64, ff=128, heads=4, enc_layers=1, dec_layers=2,
                    latent=8, pretrained=False),
        TrainConfig(lr=1e-4, lr_backbone=1e-4, batch_size=2, epochs=20, checkpoint_every=10),
    )


PRESETS = {"paper": paper, "cpu-small": cpu_small, "tiny": tiny}


def preset(name: str, haptic: bool, **overrides) -> PolicyConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; known: {sorted(PRESETS)}")
    cfg = PRESETS[name](haptic)
    model = {k: v for k, v in overrides.items() if k in ModelConfig.__dataclass_fields__ and v is not None}
    train = {k: v for k, v in overrides.items() if k in TrainConfig.__dataclass_fields__ and v is not None}
    return replace(cfg, model=replace(cfg.model, **model), train=replace(cfg.train, **train))


__all__ = ["ModelConfig", "PRESETS", "PolicyConfig", "TrainConfig", "cpu_small", "paper", "preset", "tiny"]
