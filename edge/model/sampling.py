"""How a checkpoint is sampled: the settings, their defaults and their checks, said once. Pure Python.

- :class:`RecordedSampling`: what a checkpoint records as its default sampling. The trainer's
  ``sampling:`` section is one, distill's ``teacher_sampling:`` one with other defaults.
- :class:`SamplingConfig`: that, plus how this process runs it (precision, warm start, step spacing):
  what :class:`edge.model.predictor.MotionPredictor` uses.
- :class:`SamplingOverrides`: changes to a checkpoint's recorded sampling, each ``None`` to keep it. The
  cell's ``predictor:`` keys (``edge.config.PredictorSection`` extends it).

Every check is in :func:`check_sampling` and raises :class:`~edge.model.validate.Invalid` naming the
field, so a configuration file's error names its key.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Literal, get_args

from .validate import require

SamplerName = Literal["ddim", "dpmsolver"]  # the keys of edge.model.diffusion.SCHEDULERS (a test checks)
PrecisionName = Literal["fp32", "bf16", "int8"]
BackendName = Literal["torch", "onnxruntime", "auto"]  # edge.model.backend (auto: the faster here)
SpacingName = Literal["auto", "trailing", "leading"]  # auto: leading for eps-prediction, else trailing
SAMPLERS: tuple[str, ...] = get_args(SamplerName)
PRECISIONS: tuple[str, ...] = get_args(PrecisionName)
BACKENDS: tuple[str, ...] = get_args(BackendName)
SPACINGS: tuple[str, ...] = get_args(SpacingName)

ANCHOR_FRAMES = 20  # chosen on the validation clips (trainer eval --subjects validation --anchor-frames N)
_IN = {"sampler": SAMPLERS, "precision": PRECISIONS, "spacing": SPACINGS, "backend": BACKENDS}
_AT_LEAST = {"ddim_steps": 1, "warm_start_step": 0, "anchor_frames": 0, "guidance_scale": 0.0, "eta": 0.0}


def check_sampling(settings) -> None:
    """Check every sampling field of the dataclass ``settings`` that is not ``None`` (other fields are ignored)."""
    for f in fields(settings):
        value = getattr(settings, f.name)
        if value is None:
            continue
        if f.name in _IN:
            require(value in _IN[f.name], f.name, f"{f.name} must be one of {', '.join(_IN[f.name])}, got {value!r}")
        elif f.name in ("ddim_steps", "warm_start_step", "anchor_frames"):
            require(isinstance(value, int) and not isinstance(value, bool) and value >= _AT_LEAST[f.name], f.name,
                    f"{f.name} must be an integer of at least {_AT_LEAST[f.name]}, got {value!r}")
        elif f.name in _AT_LEAST:
            require(value >= _AT_LEAST[f.name], f.name,
                    f"{f.name} must be at least {_AT_LEAST[f.name]:g}, got {value!r}")
        elif f.name == "temperature":
            require(0 < value <= 2, f.name, f"temperature must be in (0, 2], got {value!r}")
        elif f.name in ("guidance", "keep_bones"):
            require(isinstance(value, bool), f.name, f"{f.name} must be true or false, got {value!r}")


@dataclass(frozen=True)
class RecordedSampling:
    """The default sampling a checkpoint records in its ``info["sampling"]``."""

    sampler: SamplerName = "ddim"
    ddim_steps: int = 100  # network evaluations (times two with classifier-free guidance != 1)
    guidance: bool = True  # the paper's noisy-observation guidance (Eq. 11)
    guidance_scale: float = 1.0  # classifier-free guidance; 1.0 reproduces the paper
    eta: float = 0.0  # DDIM's stochasticity; 0 is deterministic
    temperature: float = 1.0  # scale of the initial noise (1.0: the paper); < 1 concentrates the hypotheses

    def __post_init__(self) -> None:
        check_sampling(self)


@dataclass(frozen=True)
class SamplingConfig(RecordedSampling):
    """A checkpoint's recorded sampling as this process runs it."""

    precision: PrecisionName = "fp32"
    # onnxruntime: the network exported to ONNX at start-up; auto: torch and that, the faster measured here
    # serving (edge.model.backend)
    backend: BackendName = "torch"
    warm_start_step: int = 0  # > 0: streaming warm start from the previous prediction noised to this step
    spacing: SpacingName = "auto"
    # after sampling: each hypothesis continues from the current pose and velocity, the offset fading out
    # over this many frames (0: off), and keeps the bone lengths of the observed window
    anchor_frames: int = ANCHOR_FRAMES
    keep_bones: bool = True

    @classmethod
    def for_checkpoint(cls, ckpt, overrides: SamplingOverrides | None = None, **changes) -> SamplingConfig:
        """The sampling ``ckpt`` records (a distilled student records its own), then ``overrides`` and then
        ``changes`` (any field of this class by keyword, e.g. ``ddim_steps=10``); ``None`` keeps a value."""
        recorded = ckpt.info.get("sampling", {})
        base = cls(**{k: v for k, v in recorded.items() if k in cls.__dataclass_fields__})
        values = overrides.values() if overrides is not None else {}
        values |= {k: v for k, v in changes.items() if v is not None}
        return replace(base, **values)


@dataclass
class SamplingOverrides:
    """Changes to a checkpoint's recorded sampling; ``None`` (the default of each) keeps what it records."""

    ddim_steps: int | None = None  # sampler steps, a network evaluation each (two with guidance_scale != 1)
    sampler: SamplerName | None = None  # the diffusion sampler
    guidance_scale: float | None = None  # classifier-free guidance; 1.0 reproduces the paper
    temperature: float | None = None  # scale of the initial noise; < 1 concentrates the hypotheses
    precision: PrecisionName | None = None  # the network's arithmetic (int8: its linear layers quantised)
    backend: BackendName | None = None  # where the network runs (auto: the faster measured here)
    warm_start_step: int | None = None  # > 0: each prediction starts from the previous one noised to this step
    # each hypothesis continues from the current pose and velocity, the offset fading out over this many frames
    anchor_frames: int | None = None
    keep_bones: bool | None = None  # each hypothesis keeps the bone lengths of the observed window

    def __post_init__(self) -> None:
        check_sampling(self)

    def values(self) -> dict:
        """The overrides that are set (a subclass's own fields are not sampling and are left out)."""
        names = [f.name for f in fields(SamplingOverrides)]
        return {k: getattr(self, k) for k in names if getattr(self, k) is not None}
