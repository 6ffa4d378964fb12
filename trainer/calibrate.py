"""``trainer calibrate``: fit the split-conformal envelope (:mod:`edge.model.calibration`) and store it in the
checkpoint, with the data it was fitted on.

The calibration windows must be exchangeable with the windows the envelope will be judged on and must
not have been seen in training: by default the clips the checkpoint's training held out
(``validation``), every ``stride`` frames. The model is sampled as the edge samples it (the checkpoint's
sampling, ``samples`` hypotheses), so the scale fitted is the scale of what gets published.
"""

from __future__ import annotations

import logging
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from edge.model.calibration import FLOOR_M, SPEED_FRAMES, SPEED_WEIGHT, Calibration, motion_term, scores, spread
from edge.model.checkpoint import load_checkpoint, save_checkpoint
from edge.model.predictor import MotionPredictor, SamplingConfig

from .evaluate import select_windows

log = logging.getLogger(__name__)


def calibrate(checkpoint: str | Path, data: str | Path, out: str | Path | None = None, meta: str | Path | None = None,
              subjects: list[str] | None = None, samples: int = 50, seed: int = 0, coverage: float = 0.9,
              floor: float = FLOOR_M, stride: int = 5, batch_windows: int = 8, max_windows: int | None = None,
              speed_weight: float = SPEED_WEIGHT, **sampling_overrides) -> Calibration:
    """Fit on ``subjects`` (default ``["validation"]``) and write the calibrated checkpoint to ``out``
    (default: in place). Returns the calibration."""
    if not 0 < coverage < 1:
        raise ValueError(f"coverage must be in (0, 1), got {coverage}")
    if not speed_weight >= 0:
        raise ValueError(f"speed_weight must be >= 0, got {speed_weight}")
    subjects = subjects or ["validation"]
    ckpt = load_checkpoint(checkpoint)
    sampling = SamplingConfig.for_checkpoint(ckpt, **sampling_overrides)
    predictor = MotionPredictor(ckpt, sampling)
    windows, index, names = select_windows(ckpt, checkpoint, data, meta, subjects, stride)
    if max_windows:
        windows, index = windows[:max_windows], index[:max_windows]
    h = ckpt.model.observed
    gen = torch.Generator().manual_seed(seed)
    model_scores, zero_scores = [], []
    for start in range(0, len(windows), batch_windows):
        batch = windows[start:start + batch_windows]
        mean, spread_ = spread(predictor.predict(batch[:, :h], samples, generator=gen))
        truth = batch[:, h:]
        motion = motion_term(batch[:, :h], truth.shape[1], speed_weight) if speed_weight else None
        model_scores.append(scores(mean, spread_, truth, floor, motion))
        zero_scores.append(scores(batch[:, h - 1:h], np.zeros(truth.shape[:-1], np.float32), truth, floor, motion))
    clips = sorted({f"{s}/{c}" for s, c, _ in index})
    fitted_on = {"data": str(data), "subjects": subjects, "clips": clips, "windows": len(windows), "stride": stride,
                 "hypotheses": samples, "seed": seed, "sampling": asdict(sampling)}
    cal = Calibration.fit(np.concatenate(model_scores), np.concatenate(zero_scores), coverage, floor, fitted_on,
                          speed_weight, SPEED_FRAMES)
    ckpt.info = dict(ckpt.info) | {"calibration": cal.to_dict()}
    target = Path(out or checkpoint)
    save_checkpoint(target, ckpt)
    f = ckpt.model.horizon
    at = {s: int(round(s * ckpt.rate)) - 1 for s in (0.5, 1.0, 1.5, 2.0) if int(round(s * ckpt.rate)) - 1 < f}
    log.info("calibrated %s on %d windows of %d clips (%s): scale %s; written to %s", checkpoint, len(windows),
             len(clips), ", ".join(names), ", ".join(f"{cal.joint[i]:.2f}@{s:g}s" for s, i in at.items()), target)
    return cal
