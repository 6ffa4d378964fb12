"""Training configuration: YAML -> dataclasses (see ``configs/train-*.yaml``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from edge.typedconfig import load_yaml, require


@dataclass
class DataConfig:
    path: str = "../shared/data/cmu/clips.npz"  # relative paths are relative to the config file
    meta: str | None = None  # default: meta.json beside the npz
    joints: list[str] | None = None  # a subset of the metadata's joints (root first); default all
    train_subjects: list[str] | None = None  # default: the metadata's train split
    validation_fraction: float = 0.1  # share of training clips held out for validation

    def __post_init__(self):
        require(0.0 <= self.validation_fraction < 1.0, "validation_fraction", "must be in [0, 1)")


@dataclass
class ModelSection:
    observed: int = 25
    horizon: int = 100
    dct_rows: int = 20
    width: int = 512
    heads: int = 8
    depth: int = 9
    ff_width: int = 1024
    dropout: float = 0.2
    se_reduction: int = 4
    prediction: Literal["eps", "x0", "v"] = "eps"
    condition_rows: bool = False  # beyond the paper: each observation DCT row also conditions its motion token
    diffusion_steps: int = 1000
    schedule: Literal["cosine", "linear"] = "cosine"
    coordinates: Literal["root_relative", "global"] = "root_relative"
    heading: Literal["none", "canonical"] = "none"  # canonical: turn each window to face a fixed way first
    target: Literal["window", "residual"] = "window"  # residual: diffuse the departure from the last pose
    rate: float | None = None  # model rate in Hz; default the dataset's
    normalise: Literal["none", "features", "dct"] = "none"  # standardise per feature, or per DCT coefficient
    condition_normalise: Literal["none", "features", "dct"] | None = None  # the condition's; default: normalise

    def __post_init__(self):
        for name in ("observed", "horizon", "dct_rows", "width", "heads", "depth", "ff_width", "diffusion_steps"):
            require(getattr(self, name) > 0, name, f"must be positive, got {getattr(self, name)}")
        require(self.dct_rows <= self.observed + self.horizon, "dct_rows", "cannot exceed observed + horizon")
        require(self.width % self.heads == 0, "width", f"must be divisible by heads ({self.heads})")
        require(0.0 <= self.dropout < 1.0, "dropout", "must be in [0, 1)")


@dataclass
class OptimConfig:
    batch_size: int = 64
    iterations: int = 100_000
    time_budget_minutes: float | None = None  # stop (and save) when this much wall time has passed
    lr: float = 3e-4
    lr_schedule: Literal["step", "cosine", "constant"] = "step"
    lr_decay: float = 0.8  # step schedule: multiply by this ...
    lr_decay_every: int = 10_000  # ... every this many iterations
    warmup: int = 0
    weight_decay: float = 0.0
    grad_clip: float | None = 1.0
    ema: float = 0.995
    ema_start: int = 0
    condition_drop: float = 0.2
    rotate: bool = True  # augmentation: random rotation about the up axis
    mirror: bool = True  # augmentation: left-right mirroring

    def __post_init__(self):
        require(self.batch_size > 0, "batch_size", "must be positive")
        require(self.iterations > 0, "iterations", "must be positive")
        require(self.lr > 0, "lr", "must be positive")
        require(0.0 <= self.ema < 1.0, "ema", "must be in [0, 1)")
        require(0.0 <= self.condition_drop < 1.0, "condition_drop", "must be in [0, 1)")
        require(self.lr_decay_every > 0, "lr_decay_every", "must be positive")


@dataclass
class SamplingSection:
    """The sampling recorded in the checkpoint as its default (what ``trainer eval`` and the edge use)."""

    sampler: Literal["ddim", "dpmsolver"] = "ddim"
    ddim_steps: int = 100
    guidance: bool = True
    guidance_scale: float = 1.0
    eta: float = 0.0
    temperature: float = 1.0

    def __post_init__(self):
        require(self.ddim_steps > 0, "ddim_steps", "must be positive")
        require(0 < self.temperature <= 2, "temperature", "must be in (0, 2]")


@dataclass
class RunConfig:
    out: str = "runs/train"  # relative to the current directory
    init_from: str | None = None  # fine-tune: start from this checkpoint's weights and normalisation
    seed: int = 0
    threads: int | None = None
    log_every: int = 100
    validate_every: int = 1000
    checkpoint_every: int = 1000
    validation_windows: int = 64


@dataclass
class TrainConfig:
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelSection = field(default_factory=ModelSection)
    optim: OptimConfig = field(default_factory=OptimConfig)
    sampling: SamplingSection = field(default_factory=SamplingSection)
    run: RunConfig = field(default_factory=RunConfig)
    source: str = field(default="", init=False)  # set by load_train_config: the file it came from

    def resolve(self, path: str) -> Path:
        p = Path(path)
        return p if p.is_absolute() or not self.source else Path(self.source).parent / p


def load_train_config(path: str | Path) -> TrainConfig:
    cfg = load_yaml(path, TrainConfig)
    cfg.source = str(path)
    return cfg
