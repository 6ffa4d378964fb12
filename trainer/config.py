"""Training configuration: YAML -> dataclasses (see ``configs/train-*.yaml``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from edge.model.network import ModelHyperparameters
from edge.model.sampling import RecordedSampling
from edge.typedconfig import ConfigFile, load_yaml, require


@dataclass
class MixConfig:
    """Another dataset sampled beside ``data.path`` (fine-tuning on a cell without forgetting the original)."""

    path: str
    weight: float = 0.5  # of each batch, this share comes from here (the rest from data.path and other mixes)
    meta: str | None = None
    train_subjects: list[str] | None = None  # default: its metadata's train split

    def __post_init__(self):
        require(0.0 < self.weight < 1.0, "weight", f"must be in (0, 1), got {self.weight}")


@dataclass
class DataConfig:
    path: str = "../shared/data/cmu/clips.npz"  # relative paths are relative to the config file
    mix: list[MixConfig] = field(default_factory=list)  # datasets mixed in by weight (same joints, any rate)
    meta: str | None = None  # default: meta.json beside the npz
    joints: list[str] | None = None  # a subset of the metadata's joints (root first); default all
    train_subjects: list[str] | None = None  # default: the metadata's train split
    validation_fraction: float = 0.1  # share of training clips held out for validation
    # leave-subjects-out: these training subjects are held out whole for validation (instead of a fraction
    # of every subject's clips): validation then measures people the model has not seen
    validation_subjects: list[str] | None = None

    def __post_init__(self):
        require(0.0 <= self.validation_fraction < 1.0, "validation_fraction", "must be in [0, 1)")
        require(self.validation_subjects is None or len(self.validation_subjects) > 0, "validation_subjects",
                "must name at least one subject, or be left out")
        require(sum(m.weight for m in self.mix) < 1.0, "mix", "the weights of the mixed datasets must sum below 1 "
                "(the rest of each batch comes from data.path)")


@dataclass(frozen=True)
class ModelSection(ModelHyperparameters):
    """The network's hyperparameters (:class:`edge.model.network.ModelHyperparameters`: their keys, defaults and
    checks) and how the trainer feeds the network."""

    coordinates: Literal["root_relative", "global"] = "root_relative"
    heading: Literal["none", "canonical"] = "none"  # canonical: turn each window to face a fixed way first
    # canonical: retarget each window to one skeleton first, the training data's median bone lengths (each bone's
    # direction and the root kept); hypotheses are given the person's own bones after sampling
    proportions: Literal["own", "canonical"] = "own"
    target: Literal["window", "residual"] = "window"  # residual: diffuse the departure from the last pose
    rate: float | None = None  # model rate in Hz; default the dataset's
    normalise: Literal["none", "features", "dct"] = "none"  # standardise per feature, or per DCT coefficient
    condition_normalise: Literal["none", "features", "dct"] | None = None  # the condition's; default: normalise

    def __post_init__(self):
        super().__post_init__()
        require(self.rate is None or self.rate > 0, "rate", f"must be positive, got {self.rate}")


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
    weight_decay: float = 0.0  # AdamW's, on the weight matrices of linear layers only (not norms, biases, embeddings)
    grad_clip: float | None = 1.0
    ema: float = 0.995
    ema_start: int = 0
    condition_drop: float = 0.2
    rotate: bool = True  # augmentation: random rotation about the up axis
    mirror: bool = True  # augmentation: left-right mirroring
    scale: float = 0.0  # augmentation: body size scaled by a random factor in [1 - scale, 1 + scale]
    speed: float = 0.0  # augmentation: motion played at a random speed in [1 - speed, 1 + speed]
    bones: float = 0.0  # augmentation: each bone's length scaled by its own factor in [1 - bones, 1 + bones]
    tilt: float = 0.0  # augmentation: degrees, rotation in [-tilt, tilt] about a random horizontal axis
    observation_noise: float = 0.0  # augmentation: metres, a filter's smoothed residual on the observed frames
    drop_joints: float = 0.0  # augmentation: probability per window that one joint coasts over its last frames

    def __post_init__(self):
        require(self.batch_size > 0, "batch_size", "must be positive")
        require(self.iterations > 0, "iterations", "must be positive")
        require(self.lr > 0, "lr", "must be positive")
        require(0.0 <= self.ema < 1.0, "ema", "must be in [0, 1)")
        require(0.0 <= self.condition_drop < 1.0, "condition_drop", "must be in [0, 1)")
        require(self.lr_decay_every > 0, "lr_decay_every", "must be positive")
        require(self.warmup >= 0, "warmup", "must be at least 0")
        require(self.weight_decay >= 0, "weight_decay", "must be at least 0")
        require(0.0 <= self.scale < 0.5, "scale", "must be in [0, 0.5)")
        require(0.0 <= self.speed < 0.5, "speed", "must be in [0, 0.5)")
        require(0.0 <= self.bones < 0.5, "bones", f"must be in [0, 0.5), got {self.bones}")
        require(0.0 <= self.tilt <= 30.0, "tilt", f"must be in [0, 30] degrees, got {self.tilt}")
        require(0.0 <= self.observation_noise <= 0.05, "observation_noise",
                f"must be in [0, 0.05] metres, got {self.observation_noise}")
        require(0.0 <= self.drop_joints < 1.0, "drop_joints", f"must be in [0, 1), got {self.drop_joints}")

    def augmentation(self) -> dict:
        """The keyword arguments of :func:`trainer.data.dataset.augment`: rotate, mirror, scale, speed, and those of
        bones, tilt, observation_noise and drop_joints that are switched on (what the checkpoint records)."""
        extra = {k: getattr(self, k) for k in ("bones", "tilt", "observation_noise", "drop_joints") if getattr(self, k)}
        return {"rotate": self.rotate, "mirror": self.mirror, "scale": self.scale, "speed": self.speed} | extra


@dataclass
class RunConfig:
    out: str = "runs/train"  # relative to the current directory
    init_from: str | None = None  # fine-tune: start from this teacher's weights and normalisation (not a student)
    seed: int = 0
    threads: int | None = None
    device: Literal["auto", "cpu", "cuda"] = "auto"  # auto: CUDA if torch sees a GPU (each rank its LOCAL_RANK's)
    log_every: int = 100
    validate_every: int = 1000
    checkpoint_every: int = 1000
    validation_windows: int = 64


@dataclass
class TrainConfig(ConfigFile):
    """``source_file``: the YAML file (relative data paths are relative to its folder)."""

    data: DataConfig = field(default_factory=DataConfig)
    model: ModelSection = field(default_factory=ModelSection)
    optim: OptimConfig = field(default_factory=OptimConfig)
    sampling: RecordedSampling = field(default_factory=RecordedSampling)  # what the checkpoint records as its default
    run: RunConfig = field(default_factory=RunConfig)


def load_train_config(path: str | Path) -> TrainConfig:
    return load_yaml(path, TrainConfig)
