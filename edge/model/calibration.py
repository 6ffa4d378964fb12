"""The envelope a planner can trust: split-conformal radii around the hypotheses' mean. Pure numpy.

Per future frame ``f`` and joint ``j`` the envelope is the mean of the hypotheses and the radius
``r[f, j] = scale[f] * (spread[f, j] + motion[f, j] + floor)``: ``spread`` is the radius holding 90% of
the hypotheses about their mean (how unsure the model says it is), ``motion[f, j] = speed_weight * v[j] *
(f + 1)`` how far the person would go in ``f + 1`` frames at ``v``, the mean joint speed over the last
``speed_frames`` observed frames (a person who moves fast is harder to predict than the model's spread
alone says, and more so on people and motions it never saw; with ``joint_speed`` > 0 that share of
``v[j]`` is joint ``j``'s own speed: a fast hand's ball grows more than a still foot's), and ``scale[f]``
is fitted on calibration windows that no training saw, by split conformal prediction (Angelopoulos &
Bates, "A Gentle Introduction to Conformal Prediction"). A window's score is the truth's distance from
the mean in units of ``spread + motion + floor``; ``scale[f]`` is the finite-sample quantile (level
``ceil((n + 1) c) / n``) of the ``n`` calibration scores, so a new window's truth lies inside with
probability at least ``c``:

- ``joint``: each true joint position inside its own ball (scores pooled over the joints),
- ``body``: every joint of the frame inside at once (a window's score is its worst joint's).

Zero velocity gets the same treatment on the same windows (a ball around the last observed pose:
spread 0, the same motion term), the baseline whose radius the model's must beat to be worth planning
around. ``speed_weight`` 0 is the envelope of checkpoints calibrated before the motion term.

Levels: one fit stores the scales at several coverages (:data:`LEVELS`), the same scores' quantiles at
each; ``coverage`` and its scales are the first level's, :attr:`Calibration.levels` the others', and
:meth:`Calibration.at` picks one. A level needs ``n >= c / (1 - c)`` windows (``ceil((n + 1) c) <= n``:
999 for 0.999); with fewer the quantile's level is clipped to 1, the largest calibration score, which
promises only ``n / (n + 1)`` (the level is then stored as not ``supported``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from .motion import envelope

MODES = ("joint", "body")
FLOOR_M = 0.02  # metres added to the spread: the first frames' hypotheses agree almost exactly
SPEED_WEIGHT = 1.0  # the motion term's weight, chosen on held-out people (bench/calibration_transfer.py)
SPEED_FRAMES = 5  # the observed frames the speed is measured over
JOINT_SPEED = 0.0  # the share of each joint's own speed in its motion term (bench/calibration_transfer.py)
LEVELS = (0.9, 0.99, 0.999)  # the coverages trainer calibrate fits (the first is the checkpoint's own)
SCALES = ("joint", "body", "zero_velocity_joint", "zero_velocity_body")
BALANCE = ("window", "person")  # in a level's quantile every calibration window weighs alike, or every person


def spread(hypotheses: np.ndarray, quantile: float = 0.9) -> tuple[np.ndarray, np.ndarray]:
    """``[..., K, F, J, 3]`` -> (mean ``[..., F, J, 3]``, radius holding ``quantile`` of the hypotheses ``[..., F, J]``)."""
    return envelope(hypotheses, quantile)


def motion_term(observed: np.ndarray, frames: int, weight: float, span: int = SPEED_FRAMES,
                joint_speed: float = 0.0) -> np.ndarray:
    """``[..., H, J, 3]`` observed -> ``[..., F]``: ``weight`` x the mean joint speed over the last ``span``
    frames x the frames ahead (metres: how far that speed goes by each future frame). With ``joint_speed``
    > 0, ``[..., F, J]``: that share of each joint's speed is its own (1: each joint's speed alone)."""
    span = max(1, min(span, observed.shape[-3] - 1))
    speed = np.linalg.norm(observed[..., -1, :, :] - observed[..., -1 - span, :, :], axis=-1) / span  # [..., J]
    ahead = np.arange(1, frames + 1, dtype=np.float32)
    if not joint_speed:
        return (weight * speed.mean(-1))[..., None].astype(np.float32) * ahead
    step = (1.0 - joint_speed) * speed.mean(-1, keepdims=True) + joint_speed * speed  # [..., J]
    return (weight * step)[..., None, :].astype(np.float32) * ahead[:, None]


def units(spread_: np.ndarray, floor: float, motion: np.ndarray | float | None = None) -> np.ndarray:
    """``spread + motion + floor``, metres, ``[..., F, J]`` (``motion``: ``[..., F]`` or ``[..., F, J]`` from
    :func:`motion_term`, or a number; none: 0): what a score counts in and a radius is a multiple of."""
    if motion is None or np.isscalar(motion):
        return spread_ + (floor + (motion or 0.0))
    return spread_ + (motion if motion.ndim == spread_.ndim else motion[..., None]) + floor


def scores(mean: np.ndarray, spread_: np.ndarray, truth: np.ndarray, floor: float,
           motion: np.ndarray | None = None) -> np.ndarray:
    """Distance of the truth from the mean in :func:`units`: ``[..., F, J]``."""
    return np.linalg.norm(truth - mean, axis=-1) / units(spread_, floor, motion)


def conformal_quantile(values: np.ndarray, coverage: float, n: int, weights: np.ndarray | None = None) -> np.ndarray:
    """The split-conformal quantile along axis 0 of ``values`` (``n`` exchangeable windows' scores, possibly
    pooled over more values per window): level ``min(1, ceil((n + 1) coverage) / n)``, taken upwards.

    ``weights`` (one per value, e.g. one over the windows of each value's person so that every person counts
    alike): the weighted quantile at that level, ``n`` then being the effective number of windows (Kish's
    ``(sum w)^2 / sum w^2`` over windows), the caller's to compute."""
    level = min(1.0, math.ceil((n + 1) * coverage) / n)
    m = len(values)
    if weights is None:
        k = min(m, max(1, math.ceil(level * m - 1e-9)))  # the k-th smallest (for m = n: the ceil((n + 1) c)-th)
        return np.partition(values, k - 1, axis=0)[k - 1]
    order = np.argsort(values, axis=0, kind="stable")
    cum = np.cumsum(np.asarray(weights, np.float64)[order], axis=0)
    first = (cum < level * cum[-1] - 1e-9 * cum[-1]).sum(axis=0)  # the first value whose cumulative weight reaches it
    first = np.minimum(first, m - 1)
    return np.take_along_axis(values, np.take_along_axis(order, first[None], axis=0), axis=0)[0]


def supported(coverage: float, n: float) -> bool:
    """Whether ``n`` calibration windows support the level: ``ceil((n + 1) coverage) <= n``."""
    return math.ceil((n + 1) * coverage) <= n  # as conformal_quantile's level


def person_weights(people: np.ndarray) -> tuple[np.ndarray, float]:
    """``[W]`` the person of each window -> (a weight per window, one over that person's windows, so that
    every person weighs alike; the effective number of windows, Kish's ``(sum w)^2 / sum w^2``)."""
    _, inverse, counts = np.unique(people, return_inverse=True, return_counts=True)
    w = 1.0 / counts[inverse]
    return w, float(w.sum() ** 2 / (w ** 2).sum())


def level_balances(balance: str | tuple[str, ...] | list[str], coverages: tuple[float, ...]) -> tuple[str, ...]:
    """How each of ``coverages`` weighs the calibration windows (:data:`BALANCE`): ``balance`` is one for every
    level (a name, or a sequence of one) or one per level; ValueError otherwise."""
    given = (balance,) if isinstance(balance, str) else tuple(balance)
    balances = given * len(coverages) if len(given) == 1 else given
    if len(balances) != len(coverages) or not set(balances) <= set(BALANCE):
        raise ValueError(f"balance must be one of {BALANCE}, for every level or one per coverage level "
                         f"({', '.join(f'{c:g}' for c in coverages)}), got {balance!r}")
    return balances


@dataclass(frozen=True)
class Level:
    """The scales at one more coverage, fitted on the same scores as the calibration's own."""

    coverage: float
    joint: tuple[float, ...]
    body: tuple[float, ...]
    zero_velocity_joint: tuple[float, ...]
    zero_velocity_body: tuple[float, ...]
    supported: bool = True  # enough windows for the level (:func:`supported`); else the largest score's scale

    def to_dict(self) -> dict:
        return {"coverage": self.coverage} | {k: list(getattr(self, k)) for k in SCALES} | {
            "supported": self.supported}

    @classmethod
    def from_dict(cls, d: dict) -> Level:
        return cls(float(d["coverage"]), *(tuple(float(x) for x in d[k]) for k in SCALES), bool(d.get("supported", True)))


@dataclass(frozen=True)
class Calibration:
    coverage: float  # the probability the radius promises
    floor: float
    joint: tuple[float, ...]  # scale per future frame, per-joint guarantee
    body: tuple[float, ...]  # scale per future frame, whole-body guarantee
    zero_velocity_joint: tuple[float, ...]  # the same for a ball around the last observed pose (radius / floor)
    zero_velocity_body: tuple[float, ...]
    fitted_on: dict = field(default_factory=dict)  # data, clips, windows, hypotheses, seed, sampling
    speed_weight: float = 0.0  # the motion term (0: none, as before it existed)
    speed_frames: int = SPEED_FRAMES
    joint_speed: float = 0.0  # the share of the motion term from each joint's own speed (0: the mean joint's)
    levels: tuple[Level, ...] = ()  # the scales at other coverages, fitted on the same windows
    supported: bool = True  # enough windows for ``coverage`` (:func:`supported`)

    @classmethod
    def fit(cls, model_scores: np.ndarray, zero_scores: np.ndarray, coverage: float | tuple[float, ...],
            floor: float, fitted_on: dict, speed_weight: float = 0.0, speed_frames: int = SPEED_FRAMES,
            people: np.ndarray | None = None, joint_speed: float = 0.0,
            balance: str | tuple[str, ...] | None = None) -> Calibration:
        """From ``[W, F, J]`` scores of the model and of zero velocity on ``W`` calibration windows, at one
        coverage or several (the first is the calibration's own, the others its :attr:`levels`). ``balance``
        (one of :data:`BALANCE`, or one per coverage): ``"person"`` weighs every person alike
        (:func:`person_weights`, from ``people``, ``[W]``, each window's person), ``"window"`` every window; by
        default every person alike where ``people`` is given, else every window."""
        w, f, j = model_scores.shape
        coverages = (coverage,) if np.isscalar(coverage) else tuple(coverage)
        if len(set(coverages)) != len(coverages):
            raise ValueError(f"coverage levels must differ, got {coverages}")
        if balance is None:
            balance = "window" if people is None else "person"
        balances = level_balances(balance, coverages)
        if "person" in balances and people is None:
            raise ValueError("every person alike needs each window's person (people)")
        weights, n_person = (None, w) if people is None else person_weights(np.asarray(people))
        pooled = {}
        for name, s in (("joint", model_scores), ("zero_velocity_joint", zero_scores)):
            pooled[name] = s.transpose(0, 2, 1).reshape(w * j, f)  # every joint of every window
            pooled[name.replace("joint", "body")] = s.max(-1)  # a window's worst joint
        per_value = None if weights is None else {k: weights if "body" in k else np.repeat(weights, j) for k in SCALES}

        def level(c: float, by: str) -> Level:
            n = n_person if by == "person" else w
            return Level(c, *(tuple(float(x) for x in conformal_quantile(
                pooled[k], c, n, per_value[k] if by == "person" else None)) for k in SCALES), supported(c, n))

        own, *others = (level(float(c), by) for c, by in zip(coverages, balances))
        return cls(own.coverage, floor, *(getattr(own, k) for k in SCALES), fitted_on, speed_weight, speed_frames,
                   joint_speed, tuple(others), own.supported)

    @property
    def coverages(self) -> tuple[float, ...]:
        """Every coverage this calibration holds scales for, ascending."""
        return tuple(sorted((self.coverage, *(lv.coverage for lv in self.levels))))

    def at(self, coverage: float) -> Calibration:
        """The calibration at ``coverage`` (one of :attr:`coverages`; ValueError otherwise), its other levels kept."""
        own = Level(self.coverage, *(getattr(self, k) for k in SCALES), self.supported)
        every = (own, *self.levels)
        pick = [lv for lv in every if abs(lv.coverage - coverage) < 1e-9]
        if not pick:
            raise ValueError(f"the calibration holds no level {coverage:g}: it has "
                             f"{', '.join(f'{c:g}' for c in self.coverages)} (trainer calibrate --coverage)")
        if pick[0] is own:
            return self
        return replace(self, coverage=pick[0].coverage, **{k: getattr(pick[0], k) for k in SCALES},
                       supported=pick[0].supported, levels=tuple(lv for lv in every if lv is not pick[0]))

    def scale(self, mode: str = "joint", zero_velocity: bool = False) -> np.ndarray:
        if mode not in MODES:
            raise ValueError(f"envelope mode must be one of {MODES}, got {mode!r}")
        name = ("zero_velocity_" if zero_velocity else "") + mode
        return np.asarray(getattr(self, name), np.float32)

    def motion(self, observed: np.ndarray | None) -> np.ndarray | float:
        """``[..., H, J, 3]`` observed -> the motion term ``[..., F]`` (``[..., F, J]`` with ``joint_speed``; 0
        without a weight or a window)."""
        if not self.speed_weight or observed is None:
            return 0.0
        return motion_term(observed, len(self.joint), self.speed_weight, self.speed_frames, self.joint_speed)

    def radius(self, spread_: np.ndarray, mode: str = "joint", multiplier: np.ndarray | float = 1.0,
               observed: np.ndarray | None = None) -> np.ndarray:
        """``[..., F, J]`` spread (and the ``[..., H, J, 3]`` observed window it was predicted from) -> the
        calibrated radius (times an online ``multiplier`` per frame)."""
        return units(spread_, self.floor, self.motion(observed)) * (self.scale(mode) * multiplier)[:, None]

    def zero_velocity_radius(self, mode: str = "joint", observed: np.ndarray | None = None) -> np.ndarray:
        """``[..., F]`` (``[..., F, J]`` with ``joint_speed`` and a window): the radius of the calibrated ball
        around the last observed pose."""
        scale = self.scale(mode, zero_velocity=True)
        per_joint = self.joint_speed and observed is not None and self.speed_weight
        return (self.motion(observed) + self.floor) * (scale[:, None] if per_joint else scale)

    def to_dict(self) -> dict:
        return {"coverage": self.coverage, "floor": self.floor, "joint": list(self.joint), "body": list(self.body),
                "zero_velocity_joint": list(self.zero_velocity_joint),
                "zero_velocity_body": list(self.zero_velocity_body), "fitted_on": self.fitted_on,
                "speed_weight": self.speed_weight, "speed_frames": self.speed_frames, "joint_speed": self.joint_speed} | (
                    {"supported": self.supported, "levels": [lv.to_dict() for lv in self.levels]} if self.levels else {})

    @classmethod
    def from_dict(cls, d: dict, frames: int) -> Calibration:
        """Checked: ``frames`` scales per guarantee, finite and positive."""
        try:
            cal = cls(float(d["coverage"]), float(d["floor"]), *(tuple(float(x) for x in d[k]) for k in (
                "joint", "body", "zero_velocity_joint", "zero_velocity_body")), dict(d.get("fitted_on", {})),
                float(d.get("speed_weight", 0.0)), int(d.get("speed_frames", SPEED_FRAMES)),
                float(d.get("joint_speed", 0.0)), tuple(Level.from_dict(lv) for lv in d.get("levels", ())),
                bool(d.get("supported", True)))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"calibration: missing or malformed {exc}") from None
        for where, lv in (("", cal), *((f"level {lv.coverage:g} ", lv) for lv in cal.levels)):
            for name in SCALES:
                v = np.asarray(getattr(lv, name))
                if v.shape != (frames,) or not np.isfinite(v).all() or (v <= 0).any():
                    raise ValueError(f"calibration: {where}{name} must be {frames} positive numbers, got shape {v.shape}")
            if not 0 < lv.coverage < 1:
                raise ValueError(f"calibration: {where}coverage must be in (0, 1), got {lv.coverage}")
        if len(set(cal.coverages)) != len(cal.coverages):
            raise ValueError(f"calibration: coverage levels must differ, got {cal.coverages}")
        if not (math.isfinite(cal.speed_weight) and cal.speed_weight >= 0 and cal.speed_frames >= 1):
            raise ValueError(f"calibration: speed_weight must be finite and >= 0 and speed_frames >= 1, got "
                             f"{cal.speed_weight}, {cal.speed_frames}")
        if not 0 <= cal.joint_speed <= 1:
            raise ValueError(f"calibration: joint_speed must be in [0, 1], got {cal.joint_speed}")
        if not 0 < cal.coverage < 1 or not cal.floor > 0:
            raise ValueError(f"calibration: coverage must be in (0, 1) and floor positive, got {cal.coverage}, "
                             f"{cal.floor}")
        return cal


def checkpoint_calibration(ckpt) -> Calibration | None:
    """The calibration ``trainer calibrate`` stored in a checkpoint's info, or None."""
    d = ckpt.info.get("calibration")
    return None if d is None else Calibration.from_dict(d, ckpt.model.horizon)
