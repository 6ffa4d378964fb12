"""The optimisation loop of ``trainer train`` and ``trainer distill``: the learning rate, the step, the EMA, the
time budget, the periodic log line, validation and checkpoint, and the state a run resumes from.

Each logged record (a line of the run's ``*_log.jsonl`` and an ``iteration=... loss=...`` log line) holds
``iteration``, ``loss`` (the mean over the iterations since the last record), ``lr``, ``it_per_s`` (where
asked for), ``minutes`` (the run's wall time, the resumed runs' included) and, every ``validate_every``
iterations, ``val_loss``.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np
import torch
from torch import nn

from edge.files import atomic_write

from .optim import EMA, set_learning_rate

log = logging.getLogger(__name__)


@dataclass
class Step:
    """One optimiser step at iteration ``it``: the learning rate ``lr(it)`` set, the batch's ``loss(it)``
    (drawn and computed there), its gradients clipped to the norm ``grad_clip`` (None or 0: not clipped),
    the optimiser's step and the EMA moved with the decay ``ema_decay(it)``."""

    net: nn.Module
    opt: torch.optim.Optimizer
    ema: EMA
    loss: Callable[[int], torch.Tensor]
    lr: Callable[[int], float]
    ema_decay: Callable[[int], float]
    grad_clip: float | None = None

    def __call__(self, it: int) -> tuple[float, float]:
        """The step's loss and learning rate."""
        lr = self.lr(it)
        set_learning_rate(self.opt, lr)
        loss = self.loss(it)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if self.grad_clip:
            torch.nn.utils.clip_grad_norm_(self.net.parameters(), self.grad_clip)
        self.opt.step()
        self.ema.update(self.net, self.ema_decay(it))
        return loss.item(), lr


@dataclass
class Loop:
    """Iterations ``start`` to ``iterations``, stopped early once ``budget_minutes`` of this run's wall time
    (from ``t0``) have passed. ``log_file`` None: this rank neither logs nor validates. ``budget_note``
    ends the budget's warning (``%(start)d``: the iteration this run started at). ``metrics``: the last
    logged ``iteration``, ``loss`` and ``val_loss``."""

    iterations: int
    log_every: int
    validate_every: int
    checkpoint_every: int
    logger: logging.Logger = log
    log_file: IO[str] | None = None
    start: int = 0
    elapsed_before: float = 0.0  # seconds, of the runs this one resumes
    budget_minutes: float | None = None
    budget_note: str = ""
    speed: bool = False  # records hold ``it_per_s``
    metrics: dict = field(default_factory=dict)
    t0: float = field(default_factory=time.perf_counter)

    def elapsed(self) -> float:
        """Seconds of wall time, the resumed runs' included."""
        return self.elapsed_before + time.perf_counter() - self.t0

    def run(self, step: Callable[[int], tuple[float, float]], save: Callable[[int, float], object],
            validate: Callable[[], float] | None = None, agree: Callable[[bool], bool] = bool) -> int:
        """``step(it)`` for each iteration, ``save(iterations done, elapsed seconds)`` every ``checkpoint_every``
        iterations and at the end; ``agree(over budget)``: whether every rank stops. Returns the iterations
        done."""
        running: list[float] = []
        it = self.start
        for it in range(self.start, self.iterations):
            over = self.budget_minutes is not None and time.perf_counter() - self.t0 > self.budget_minutes * 60
            if agree(over):
                self.logger.warning("time budget of %(budget).1f min reached at iteration %(it)d of %(iterations)d"
                                    + self.budget_note, {"budget": self.budget_minutes, "it": it,
                                                         "iterations": self.iterations, "start": self.start})
                break
            loss, lr = step(it)
            running.append(loss)
            done = it + 1
            if self.log_file is not None and done % self.log_every == 0:
                self.record(done, float(np.mean(running)), lr, validate)
                running = []
            if done % self.checkpoint_every == 0:
                save(done, self.elapsed())
        else:
            it = self.iterations
        save(it, self.elapsed())
        return it

    def record(self, done: int, loss: float, lr: float, validate: Callable[[], float] | None) -> None:
        """Logs the record of iteration ``done`` and appends it to ``log_file``."""
        record = {"iteration": done, "loss": loss, "lr": lr}
        if self.speed:
            record["it_per_s"] = (done - self.start) / max(time.perf_counter() - self.t0, 1e-9)
        record["minutes"] = self.elapsed() / 60
        if validate is not None and done % self.validate_every == 0:
            record["val_loss"] = validate()
        self.metrics.update({k: record[k] for k in ("iteration", "loss", "val_loss") if k in record})
        self.logger.info(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in record.items()))
        self.log_file.write(json.dumps(record) + "\n")
        self.log_file.flush()


def save_state(path: Path, net: nn.Module, ema: EMA, opt: torch.optim.Optimizer, extra: dict, it: int,
               elapsed: float) -> None:
    """Writes ``path`` atomically: the weights (``net``, ``ema``), the optimiser (``opt``), the tensors of
    ``extra``, ``iteration`` and ``elapsed`` (seconds); tensors and plain values only."""
    state = {"net": net.state_dict(), "ema": ema.model.state_dict(), "opt": opt.state_dict(), **extra,
             "iteration": it, "elapsed": elapsed}
    atomic_write(path, lambda fh: torch.save(state, fh))


def load_state(path: Path, net: nn.Module, ema: EMA, opt: torch.optim.Optimizer, device: torch.device) -> dict:
    """Loads what :func:`save_state` wrote into ``net``, ``ema`` and ``opt``; returns the whole state."""
    state = torch.load(path, map_location=device, weights_only=True)
    net.load_state_dict(state["net"])
    ema.model.load_state_dict(state["ema"])
    opt.load_state_dict(state["opt"])
    return state
