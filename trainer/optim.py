"""What ``trainer train`` and ``trainer distill`` share about optimising: the device, the learning-rate
schedule, AdamW's parameter groups and the EMA of the weights."""

from __future__ import annotations

import copy
import math
import os

import torch
from torch import nn

from edge.typedconfig import ConfigError


def pick_device(name: str, source: str = "", key: str = "device") -> torch.device:
    """``cpu``, ``cuda`` (this rank's GPU: ``LOCAL_RANK`` under torchrun) or ``auto`` (``cuda`` if torch sees a
    GPU, else ``cpu``). Asking for ``cuda`` without one is a :class:`ConfigError` naming ``source`` and ``key``."""
    if name not in ("auto", "cpu", "cuda"):
        raise ConfigError(source, key, f"must be one of 'auto', 'cpu', 'cuda', got {name!r}")
    if name == "cpu" or (name == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ConfigError(source, key, "is 'cuda' but torch sees no CUDA device (is this the CPU build of torch?)")
    return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))


def learning_rate(base: float, it: int, iterations: int, schedule: str = "cosine", warmup: int = 0,
                  decay: float = 0.8, decay_every: int = 10_000) -> float:
    """The learning rate at iteration ``it`` (from 0): linear warm-up over ``warmup`` iterations, then ``step``
    (times ``decay`` every ``decay_every``), ``cosine`` (half a cosine from ``base`` to 0 at ``iterations``)
    or ``constant``."""
    warm = min(1.0, (it + 1) / warmup) if warmup else 1.0
    if schedule == "step":
        return base * warm * decay ** (it // decay_every)
    if schedule == "cosine":
        return base * warm * 0.5 * (1 + math.cos(math.pi * min(it, iterations) / iterations))
    if schedule == "constant":
        return base * warm
    raise ValueError(f"unknown learning-rate schedule {schedule!r} (expected 'step', 'cosine' or 'constant')")


def set_learning_rate(opt: torch.optim.Optimizer, lr: float) -> None:
    for group in opt.param_groups:
        group["lr"] = lr


def parameter_groups(net: nn.Module, weight_decay: float) -> list[dict]:
    """AdamW's groups: ``weight_decay`` on the weight matrices of the linear layers only; LayerNorm weights,
    biases and the positional embedding are not decayed (decay would pull their scales and offsets to 0)."""
    matrices = {id(m.weight) for m in net.modules() if isinstance(m, nn.Linear)}
    decay = [p for p in net.parameters() if id(p) in matrices]
    rest = [p for p in net.parameters() if id(p) not in matrices]
    groups = ({"params": decay, "weight_decay": weight_decay}, {"params": rest, "weight_decay": 0.0})
    return [g for g in groups if g["params"]]


class EMA:
    """An exponential moving average of a network's weights: ``ema.model``, a copy in eval mode without
    gradients, moved a step ``1 - decay`` of the way to the network's weights by each :meth:`update`."""

    def __init__(self, net: nn.Module):
        self.model = copy.deepcopy(net).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, net: nn.Module, decay: float) -> None:
        for pe, p in zip(self.model.parameters(), net.parameters()):
            pe.lerp_(p, 1.0 - decay)
