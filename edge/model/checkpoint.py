"""One-file checkpoints: safetensors weights + JSON metadata. Loading never executes pickled code.

The file holds the model configuration, the skeleton, the data rate, the coordinate mode, the
normalisation, the canonical proportions' bone lengths (if any) and the (EMA) weights, plus free-form
``info`` (how it was trained, the sampling it was made for).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save

from ..files import atomic_write
from .codec import TARGETS
from .motion import COORDINATES, HEADINGS, PROPORTIONS, Normalisation, Skeleton, feature_count
from .network import ModelConfig, TransFusion

FORMAT = "transfusion-edge/1"


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used; the message says which file and what is wrong, on one line (a control
    character from the file, in a tensor's name say, is shown escaped)."""

    def __init__(self, message: str):
        super().__init__("".join(c if c.isprintable() else repr(c)[1:-1] for c in message))


@dataclass
class Checkpoint:
    model: ModelConfig
    skeleton: Skeleton
    rate: float
    coordinates: str
    normalisation: Normalisation
    state: dict[str, torch.Tensor]
    info: dict = field(default_factory=dict)
    heading: str = "none"  # "canonical": windows are turned to face a fixed way before the model sees them
    target: str = "window"  # "residual": the diffusion runs on the departure from the padded observation
    condition_normalisation: Normalisation | None = None  # default: the same as ``normalisation``
    # proportions "canonical": the bone lengths [J - 1] every window is retargeted to before the model sees it
    # (the training data's medians); None: proportions "own", windows as they come
    bone_lengths: np.ndarray | None = None

    @property
    def proportions(self) -> str:
        return "own" if self.bone_lengths is None else "canonical"

    def build(self) -> TransFusion:
        net = TransFusion(self.model)
        net.load_state_dict(self.state)
        return net.eval()


def save_checkpoint(path: str | Path, ckpt: Checkpoint) -> None:
    """Write atomically (:func:`edge.files.atomic_write`): a reader never sees a partial checkpoint."""
    tensors = {f"net.{k}": v.detach().float().contiguous().cpu() for k, v in ckpt.state.items()}
    tensors["normalisation.mean"] = torch.as_tensor(np.asarray(ckpt.normalisation.mean, np.float32))
    tensors["normalisation.std"] = torch.as_tensor(np.asarray(ckpt.normalisation.std, np.float32))
    cond = ckpt.condition_normalisation or ckpt.normalisation
    tensors["condition_normalisation.mean"] = torch.tensor(np.asarray(cond.mean, np.float32))
    tensors["condition_normalisation.std"] = torch.tensor(np.asarray(cond.std, np.float32))
    if ckpt.bone_lengths is not None:
        tensors["proportions.bone_lengths"] = torch.tensor(np.asarray(ckpt.bone_lengths, np.float32))
    meta = {
        "format": FORMAT,
        "model": json.dumps(ckpt.model.to_dict()),
        "skeleton": json.dumps(ckpt.skeleton.to_dict()),
        "rate": repr(float(ckpt.rate)),
        "coordinates": ckpt.coordinates,
        "heading": ckpt.heading,
        "target": ckpt.target,
        "proportions": ckpt.proportions,
        "info": json.dumps(ckpt.info),
    }
    atomic_write(path, save(tensors, metadata=meta))


def load_checkpoint(path: str | Path) -> Checkpoint:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        tensors = load_file(str(path))
        from safetensors import safe_open

        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: not a readable safetensors checkpoint (truncated or corrupt?): {exc}") from exc
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{path}: format is {meta.get('format')!r}, expected {FORMAT!r}")
    odd = sorted(k for k, v in tensors.items() if v.dtype != torch.float32)
    if odd:
        raise CheckpointError(f"{path}: tensors {odd[:5]} are not float32 (every tensor of a checkpoint is)")
    try:
        model = ModelConfig.from_dict(json.loads(meta["model"]))
        skeleton = Skeleton.from_dict(json.loads(meta["skeleton"]))
        rate = float(meta["rate"])
        coordinates = meta["coordinates"]
        heading = meta.get("heading", "none")
        target = meta.get("target", "window")
        proportions = meta.get("proportions", "own")
        info = json.loads(meta.get("info", "{}"))
    except (KeyError, ValueError, TypeError, OverflowError) as exc:  # (OverflowError: int() of an infinite parent)
        raise CheckpointError(f"{path}: bad metadata: {exc}") from exc
    if not (math.isfinite(rate) and rate > 0):
        raise CheckpointError(f"{path}: rate {rate!r} must be a positive number of frames per second")
    if coordinates not in COORDINATES:
        raise CheckpointError(f"{path}: coordinates {coordinates!r} not one of {COORDINATES}")
    if heading not in HEADINGS:
        raise CheckpointError(f"{path}: heading {heading!r} not one of {HEADINGS}")
    if target not in TARGETS:
        raise CheckpointError(f"{path}: target {target!r} not one of {TARGETS}")
    if proportions not in PROPORTIONS:
        raise CheckpointError(f"{path}: proportions {proportions!r} not one of {PROPORTIONS}")
    expected = feature_count(skeleton.joints, coordinates)
    if model.features != expected:
        raise CheckpointError(f"{path}: model has {model.features} features but a {skeleton.joints}-joint skeleton "
                              f"in {coordinates} coordinates needs {expected}")
    state = _weights(path, model, tensors)
    norms = []
    for name in ("normalisation", "condition_normalisation"):
        if f"{name}.mean" not in tensors and name == "condition_normalisation":
            norms.append(norms[0])
            continue
        try:
            norm = Normalisation(tensors[f"{name}.mean"].numpy(), tensors[f"{name}.std"].numpy())
        except KeyError as exc:
            raise CheckpointError(f"{path}: missing tensor {exc}") from exc
        shapes = ((model.features,), (model.dct_rows, model.features))
        if norm.mean.shape not in shapes or norm.std.shape != norm.mean.shape or (norm.std <= 0).any():
            raise CheckpointError(f"{path}: {name} must be means and positive deviations of shape {shapes[0]} "
                                  f"or {shapes[1]}, got {norm.mean.shape} and {norm.std.shape}")
        norms.append(norm)
    lengths = _bone_lengths(path, tensors, skeleton) if proportions == "canonical" else None
    return Checkpoint(model, skeleton, rate, coordinates, norms[0], state, info, heading, target, norms[1], lengths)


def _weights(path: Path, model: ModelConfig, tensors: dict) -> dict[str, torch.Tensor]:
    """The network's tensors, checked against the names and shapes ``model`` has, and finite."""
    state = {k[4:]: v for k, v in tensors.items() if k.startswith("net.")}
    blocks = {k.split(".", 2)[1] for k in state if k.startswith("blocks.")}
    if model.depth != len(blocks):  # before the reference is made: its size is what the configuration says
        raise CheckpointError(f"{path}: the model configuration has {model.depth} blocks, the weights {len(blocks)}")
    try:
        with torch.device("meta"):  # the reference's names and shapes only: no memory, however large it claims
            reference = TransFusion(model).state_dict()
    except (RuntimeError, TypeError, OverflowError, ValueError) as exc:  # sizes past what a tensor can hold, or
        # past a C long (torch's TypeError, its message followed by a C++ stack trace: the first line is kept)
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:300]
        raise CheckpointError(f"{path}: the model configuration cannot be built: {first}") from None
    missing = sorted(set(reference) - set(state))
    unexpected = sorted(set(state) - set(reference))
    wrong = [f"{k}: {tuple(state[k].shape)} != {tuple(v.shape)}" for k, v in reference.items()
             if k in state and state[k].shape != v.shape]
    if missing or unexpected or wrong:
        raise CheckpointError(f"{path}: weights do not match the model configuration: missing {missing[:5]}, "
                              f"unexpected {unexpected[:5]}, wrong shapes {wrong[:5]}")
    for k, v in state.items():
        if not torch.isfinite(v).all():
            raise CheckpointError(f"{path}: weight {k} holds NaN or infinite values")
    return state


def _bone_lengths(path: Path, tensors: dict, skeleton: Skeleton) -> np.ndarray:
    """The canonical proportions' bone lengths, checked: one finite length of at least 0 per bone."""
    if "proportions.bone_lengths" not in tensors:
        raise CheckpointError(f"{path}: proportions canonical but no tensor proportions.bone_lengths")
    lengths = tensors["proportions.bone_lengths"].numpy()
    if lengths.shape != (skeleton.joints - 1,) or not (np.isfinite(lengths) & (lengths >= 0)).all():
        raise CheckpointError(f"{path}: proportions.bone_lengths must be {skeleton.joints - 1} finite lengths of "
                              f"at least 0 (one per bone), got shape {lengths.shape}")
    return lengths
