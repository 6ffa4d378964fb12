"""Stage 4: windows of the tracks that are due -> hypotheses in the cell frame, batched in one model call."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .config import CellConfig
from .envelope import Envelope
from .files import sha256_of
from .ingest import CellRotation
from .model.calibration import checkpoint_calibration
from .model.checkpoint import Checkpoint, CheckpointError, load_checkpoint
from .model.predictor import MotionPredictor, SamplingConfig
from .typedconfig import ConfigError

log = logging.getLogger(__name__)


def checkpoint_id(path: Path) -> str:
    """How a prediction names the model that made it: the file name and a sha256 prefix of its content."""
    return f"{path.name}@{sha256_of(path)[:12]}"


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
    radius90: np.ndarray  # [F, J] the envelope's radius (see edge.envelope)
    compute_s: float
    observed_last: np.ndarray | None = None  # [J, 3] model frame: the newest observed pose


class PredictStage:
    def __init__(self, predictor: MotionPredictor, hypotheses: int, rotation: CellRotation,
                 seed: int | None = None, model_id: str = "", max_batch: int = 1, envelope: Envelope | None = None):
        self.predictor, self.hypotheses = predictor, hypotheses
        self.rotation = rotation
        self.generator = torch.Generator()
        self.generator.manual_seed(seed if seed is not None else int(time.time_ns() % 2**62))
        self.checkpoint: Checkpoint = predictor.ckpt
        self.model_id = model_id  # how predictions name the model (checkpoint_id)
        self.max_batch = max_batch  # the most windows one call will get (the scheduler's batch)
        self.envelope = envelope or Envelope(checkpoint_calibration(self.checkpoint), predictor.horizon)

    @classmethod
    def from_config(cls, cfg: CellConfig) -> PredictStage:
        """The cell's model: its checkpoint (an unusable one is a configuration error), its sampling with the
        cell's overrides, and torch's thread count."""
        p = cfg.predictor
        path = cfg.resolve(p.checkpoint)
        try:
            ckpt = load_checkpoint(path)
        except CheckpointError as exc:
            raise ConfigError(cfg.source_file, "predictor.checkpoint", str(exc)) from None
        try:
            calibration = checkpoint_calibration(ckpt)
        except ValueError as exc:
            raise ConfigError(cfg.source_file, "predictor.checkpoint", f"{path}: {exc}") from None
        if calibration is None:
            log.warning("%s has no calibration (trainer calibrate): radius90 holds 90%% of the hypotheses, with no "
                        "promise about the truth", path.name)
        torch.set_num_threads(p.threads)
        sampling = SamplingConfig.for_checkpoint(ckpt, p)
        try:
            predictor = MotionPredictor(ckpt, sampling)  # p: the cell's overrides
        except ImportError as exc:
            raise ConfigError(cfg.source_file, "predictor.backend", f"{sampling.backend}: {exc} (pip install onnxruntime "
                              f"onnx, or backend: torch)") from None
        envelope = Envelope(calibration, ckpt.model.horizon, p.envelope, p.recalibrate, p.recalibration_rate,
                            p.envelope_scale)
        return cls(predictor, p.hypotheses, CellRotation(cfg.skeleton.up_axis, ckpt.skeleton.up_axis), p.seed,
                   checkpoint_id(path), min(p.max_batch_tracks, cfg.filter.max_tracks), envelope)

    def describe(self) -> str:
        s = self.predictor.sampling
        return (f"model {self.model_id} ({self.checkpoint.coordinates}, {self.hypotheses} hypotheses, {s.sampler} "
                f"{s.ddim_steps} steps, {s.backend}; envelope {self.envelope.guarantee})")

    def warm_up(self, batch: int | None = None) -> float:
        """One call at the largest batch the scheduler will make: the allocator reaches its working set at
        start-up, not in the middle of a session (flat memory, no first-time latency spike). Seconds taken."""
        t0, batch = time.perf_counter(), batch or self.max_batch
        joints = len(self.checkpoint.skeleton.joint_names)
        window = np.random.default_rng(0).normal(0.0, 0.3, (batch, self.predictor.observed, joints, 3))
        self.predictor.predict(window.astype(np.float32), self.hypotheses, torch.Generator().manual_seed(0))
        return time.perf_counter() - t0

    def run(self, jobs: list[PredictionJob]) -> list[PredictionResult]:
        if not jobs:
            return []
        t0 = time.perf_counter()
        observed = np.stack([j.window for j in jobs])
        warm = all(j.previous is not None for j in jobs) and self.predictor.sampling.warm_start_step > 0
        previous = np.stack([j.previous for j in jobs]) if warm else None
        shift = np.array([j.shift for j in jobs]) if warm else 0
        hyps = self.predictor.predict(observed, self.hypotheses, self.generator, previous=previous, shift=shift)
        cell = self.rotation.to_cell(hyps)
        mean, radius = self.envelope(cell)
        dt = time.perf_counter() - t0
        return [PredictionResult(j.track_id, j.stamp, cell[i], hyps[i], mean[i], radius[i], dt, observed[i, -1])
                for i, j in enumerate(jobs)]
