"""Stage 4: windows of the tracks that are due -> hypotheses in the cell frame, batched in one model call."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from .model.motion import envelope
from .model.predictor import MotionPredictor


@dataclass
class PredictionJob:
    track_id: str
    stamp: float  # capture time of the newest observed frame
    window: np.ndarray  # [H, J, 3] model frame
    previous: np.ndarray | None = None  # the track's last hypotheses (model frame) for a warm start
    shift: int = 0  # model frames since them


@dataclass
class PredictionResult:
    track_id: str
    stamp: float
    hypotheses: np.ndarray  # [K, F, J, 3] cell frame
    model_frame: np.ndarray  # [K, F, J, 3] model frame (kept for the next warm start)
    mean: np.ndarray  # [F, J, 3]
    radius90: np.ndarray  # [F, J]
    compute_s: float


class PredictStage:
    def __init__(self, predictor: MotionPredictor, hypotheses: int, up_rotation: np.ndarray | None = None,
                 seed: int | None = None):
        self.predictor, self.hypotheses = predictor, hypotheses
        self.up_rotation = up_rotation
        self.generator = torch.Generator()
        self.generator.manual_seed(seed if seed is not None else int(time.time_ns() % 2**62))

    def run(self, jobs: list[PredictionJob]) -> list[PredictionResult]:
        if not jobs:
            return []
        t0 = time.perf_counter()
        observed = np.stack([j.window for j in jobs])
        warm = all(j.previous is not None for j in jobs) and self.predictor.sampling.warm_start_step > 0
        previous = np.stack([j.previous for j in jobs]) if warm else None
        shift = np.array([j.shift for j in jobs]) if warm else 0
        hyps = self.predictor.predict(observed, self.hypotheses, self.generator, previous=previous, shift=shift)
        cell = hyps if self.up_rotation is None else hyps @ self.up_rotation  # model -> cell: R^T applied to rows
        mean, radius = envelope(cell)
        dt = time.perf_counter() - t0
        return [PredictionResult(j.track_id, j.stamp, cell[i], hyps[i], mean[i], radius[i], dt)
                for i, j in enumerate(jobs)]
