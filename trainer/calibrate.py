"""``trainer calibrate``: fit the split-conformal envelope (:mod:`edge.model.calibration`) and store it in the
checkpoint, with the data it was fitted on.

The calibration windows must be exchangeable with the windows the envelope will be judged on and must
not have been seen in training: by default the clips the checkpoint's training held out
(``validation``), every ``stride`` frames. The model is sampled as the edge samples it (the checkpoint's
sampling, ``samples`` hypotheses), so the scale fitted is the scale of what gets published.

Cross-fitting (``cross_fit``): a model's own held-out people are few (the shipped ones: three, one of
them 97% of the windows), and a calibration fitted on few people holds on new people only as well as
those few stand for them. Each ``cross_fit`` checkpoint is the same recipe trained with other people held
out; its hypotheses on *its* held-out people are scored the same way and pooled with the checkpoint's
own, so the scale is fitted on every held-out person of every fold, each scored by a model that never saw
them. (The guarantee is then the cross-conformal one, Vovk 2015 / Barber et al. 2021's CV+: exact for
the folds' models, approximate for the checkpoint, which the folds stand in for.) Standing in for it, every
fold's model is sampled as the checkpoint is (the checkpoint's recorded sampling and the overrides: its
temperature, steps and guidance), whatever sampling the fold's model records. ``balance="person"``
weighs every person alike rather than every window; one ``balance`` per level weighs each level its own way.

Levels: ``coverage`` is one coverage or several (default :data:`~edge.model.calibration.LEVELS`, 0.9, 0.99 and
0.999); every level is the quantile of the same scores (one pass of the model over the windows), the first the
checkpoint's own. A level the windows cannot support (``ceil((n + 1) c) > n``) is stored with the largest
score's scale, marked not ``supported``, and logged.
"""

from __future__ import annotations

import hashlib
import logging
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch

from edge.model.calibration import (FLOOR_M, JOINT_SPEED, LEVELS, SPEED_FRAMES, SPEED_WEIGHT, Calibration,
                                    level_balances, motion_term, scores, spread, units)
from edge.model.checkpoint import load_checkpoint, save_checkpoint
from edge.model.predictor import MotionPredictor, SamplingConfig
from edge.model.sampling import RecordedSampling

from .evaluate import select_windows

log = logging.getLogger(__name__)


@dataclass
class HeldOut:
    """One model's envelope of its hypotheses on the windows its training held out (``[W, ...]`` each)."""

    checkpoint: str
    sha256: str
    people: np.ndarray  # [W] the subject of each window
    clips: list[str]
    names: list[str]
    mean: np.ndarray  # [W, F, J, 3]
    spread: np.ndarray  # [W, F, J]
    observed: np.ndarray  # [W, H, J, 3]
    truth: np.ndarray  # [W, F, J, 3]
    sampling: dict
    rate: float

    def scores(self, floor: float, speed_weight: float, joint_speed: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """``[W, F, J]`` scores of the model and of zero velocity (a ball around the last observed pose)."""
        motion = self._motion(speed_weight, joint_speed)
        still = np.zeros(self.truth.shape[:-1], np.float32)
        return (scores(self.mean, self.spread, self.truth, floor, motion),
                scores(self.observed[:, -1:], still, self.truth, floor, motion))

    def units(self, floor: float, speed_weight: float, joint_speed: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """``[W, F, J]`` metres a score counts in, of the model and of zero velocity: a radius is its scale
        times these."""
        motion = self._motion(speed_weight, joint_speed)
        return units(self.spread, floor, motion), units(np.zeros_like(self.spread), floor, motion)

    def _motion(self, speed_weight: float, joint_speed: float):
        return (motion_term(self.observed, self.truth.shape[1], speed_weight, joint_speed=joint_speed)
                if speed_weight else None)

    def source(self, subjects) -> dict:
        return {"checkpoint": self.checkpoint, "sha256": self.sha256, "subjects": subjects, "people": self.names,
                "clips": self.clips, "windows": len(self.people)}


def held_out(checkpoint: str | Path, data, meta=None, subjects: list[str] | None = None, samples: int = 50,
             seed: int = 0, stride: int = 5, batch_windows: int = 8, max_windows: int | None = None,
             ckpt=None, **sampling_overrides) -> HeldOut:
    """Sample ``checkpoint`` as the edge does on ``subjects`` (default: the clips its training held out);
    ``ckpt``: the file already loaded."""
    ckpt = ckpt or load_checkpoint(checkpoint)
    sampling = SamplingConfig.for_checkpoint(ckpt, **sampling_overrides)
    predictor = MotionPredictor(ckpt, sampling)
    windows, index, names = select_windows(ckpt, checkpoint, data, meta, subjects or ["validation"], stride)
    if max_windows:
        windows, index = windows[:max_windows], index[:max_windows]
    h = ckpt.model.observed
    gen = torch.Generator().manual_seed(seed)
    means, spreads = [], []
    for start in range(0, len(windows), batch_windows):
        m, s = spread(predictor.predict(windows[start:start + batch_windows, :h], samples, generator=gen))
        means.append(m)
        spreads.append(s)
    return HeldOut(str(checkpoint), hashlib.sha256(Path(checkpoint).read_bytes()).hexdigest(),
                   np.array([s for s, _, _ in index]), sorted({f"{s}/{c}" for s, c, _ in index}), list(names),
                   np.concatenate(means), np.concatenate(spreads), windows[:, :h], windows[:, h:],
                   asdict(sampling), ckpt.rate)


def stand_in_sampling(ckpt, **sampling_overrides) -> dict:
    """The recorded sampling fields of ``ckpt`` with ``sampling_overrides`` applied: the sampling a cross-fit model
    standing in for ``ckpt`` is scored with, as keyword overrides of its own."""
    sampling = SamplingConfig.for_checkpoint(ckpt, **sampling_overrides)
    return {f.name: getattr(sampling, f.name) for f in fields(RecordedSampling)} | {
        k: v for k, v in sampling_overrides.items() if v is not None}


def compatible(main, other, name: str) -> None:
    """A cross-fit model must predict the same thing: the same window, rate and joints."""
    a, b = main.model, other.model
    if (a.observed, a.horizon, main.rate, tuple(main.skeleton.joint_names)) != (
            b.observed, b.horizon, other.rate, tuple(other.skeleton.joint_names)):
        raise ValueError(f"cross-fit checkpoint {name}: predicts {b.observed} + {b.horizon} frames at {other.rate} Hz "
                         f"of {other.skeleton.joints} joints, the checkpoint {a.observed} + {a.horizon} at {main.rate} "
                         f"Hz of {main.skeleton.joints}")


def calibrate(checkpoint: str | Path, data: str | Path, out: str | Path | None = None, meta: str | Path | None = None,
              subjects: list[str] | None = None, samples: int = 50, seed: int = 0, coverage: float | tuple = LEVELS,
              floor: float = FLOOR_M, stride: int = 5, batch_windows: int = 8, max_windows: int | None = None,
              speed_weight: float = SPEED_WEIGHT, cross_fit: list[str] | tuple = (),
              balance: str | tuple | list = "window",
              joint_speed: float = JOINT_SPEED, **sampling_overrides) -> Calibration:
    """Fit on ``subjects`` (default ``["validation"]``) and each ``cross_fit`` checkpoint's own held-out
    clips, and write the calibrated checkpoint to ``out`` (default: in place). Returns the calibration."""
    coverages = (float(coverage),) if np.isscalar(coverage) else tuple(float(c) for c in coverage)
    if not coverages or not all(0 < c < 1 for c in coverages) or len(set(coverages)) != len(coverages):
        raise ValueError(f"coverage must be distinct levels in (0, 1), got {coverage}")
    if not speed_weight >= 0:
        raise ValueError(f"speed_weight must be >= 0, got {speed_weight}")
    if not 0 <= joint_speed <= 1:
        raise ValueError(f"joint_speed must be in [0, 1], got {joint_speed}")
    balances = level_balances(balance, coverages)  # checked before anything is scored
    subjects = subjects or ["validation"]
    ckpt = load_checkpoint(checkpoint)
    others = [load_checkpoint(other) for other in cross_fit]
    for path, other in zip(cross_fit, others):
        compatible(ckpt, other, str(path))
    # a final model trained on every person holds none out: the folds' models alone are scored, standing in for it
    own = subjects != ["validation"] or bool(ckpt.info.get("validation_clips"))
    if not own and not cross_fit:
        raise ValueError(f"{checkpoint} held no clips out of its training: name the people to calibrate on "
                         "(--subjects) or the models of the same recipe that held people out (--cross-fit)")
    as_checkpoint = stand_in_sampling(ckpt, **sampling_overrides)
    for path, other in zip(cross_fit, others):
        differ = {k: v for k, v in asdict(SamplingConfig.for_checkpoint(other)).items() if as_checkpoint.get(k, v) != v}
        if differ:
            log.info("cross-fit checkpoint %s is sampled as %s is: %s (it records %s)", path, checkpoint,
                     ", ".join(f"{k} {as_checkpoint[k]}" for k in differ),
                     ", ".join(f"{k} {v}" for k, v in differ.items()))
    sets = [held_out(c, data, meta, subjects if i == 0 else None, samples, seed + i, stride, batch_windows,
                     max_windows, loaded, **(sampling_overrides if i == 0 else as_checkpoint))
            for i, (c, loaded) in enumerate(zip([checkpoint, *cross_fit], [ckpt, *others])) if own or i > 0]
    seen: dict[str, str] = {}
    for s in sets:
        for person in s.names:
            if person in seen:
                raise ValueError(f"{person} is held out by both {seen[person]} and {s.checkpoint}: each person must "
                                 "be scored by one model")
            seen[person] = s.checkpoint
    model_scores, zero_scores = zip(*(s.scores(floor, speed_weight, joint_speed) for s in sets))
    people = np.concatenate([s.people for s in sets])
    sampling = asdict(SamplingConfig.for_checkpoint(ckpt, **sampling_overrides))
    fitted_on = {"data": str(data), "subjects": subjects if own else [], "clips": sets[0].clips if own else [],
                 "windows": int(len(people)), "stride": stride, "hypotheses": samples, "seed": seed,
                 "sampling": sampling,
                 "balance": balances[0] if len(set(balances)) == 1 else {f"{c:g}": b
                                                                         for c, b in zip(coverages, balances)},
                 "people": {p: int((people == p).sum()) for p in sorted(seen)}}
    if cross_fit:
        fitted_on["cross_fit"] = [s.source(subjects if own and i == 0 else ["validation"]) for i, s in enumerate(sets)]
    cal = Calibration.fit(np.concatenate(model_scores), np.concatenate(zero_scores), coverages, floor, fitted_on,
                          speed_weight, SPEED_FRAMES, people, joint_speed, balances)
    for level in (cal, *cal.levels):
        if not level.supported:
            log.warning("%d calibration windows do not support coverage %g (ceil((n + 1) c) <= n needs n >= %d): its "
                        "scale is the largest score's, a promise of n / (n + 1)", len(people), level.coverage,
                        math.ceil(round(level.coverage / (1 - level.coverage), 6)))
    ckpt.info = dict(ckpt.info) | {"calibration": cal.to_dict()}
    target = Path(out or checkpoint)
    save_checkpoint(target, ckpt)
    f = ckpt.model.horizon
    at = {s: int(round(s * ckpt.rate)) - 1 for s in (0.5, 1.0, 1.5, 2.0) if int(round(s * ckpt.rate)) - 1 < f}
    each = " / ".join(balances) if len(set(balances)) > 1 else balances[0]
    log.info("calibrated %s on %d windows of %d people (%s%s), each %s alike: scale %s; written to %s", checkpoint,
             len(people), len(seen), ", ".join(sorted(seen)),
             f"; {len(cross_fit)} cross-fit models" if cross_fit else "", each,
             "; ".join(f"{lv.coverage:g}: " + ", ".join(f"{lv.joint[i]:.2f}@{s:g}s" for s, i in at.items())
                       for lv in (cal, *cal.levels)), target)
    return cal
