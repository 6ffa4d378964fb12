"""Mocap datasets in the benchmark layout (Human3.6M / HumanEva-I / our CMU conversion).

An ``.npz`` whose ``positions_3d`` maps subject -> clip -> ``[T, J, 3]`` metres, and a ``meta.json``
(beside it, or given) with ``joint_names``, ``parents``, ``fps``, ``up_axis`` and ``split``
(``train``/``test`` subject lists). Skeletons come from the metadata, never from a table here.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edge.files import atomic_write, dataset_meta_path
from edge.model.motion import Skeleton, bone_paths, resample

log = logging.getLogger(__name__)


class DatasetError(ValueError):
    pass


@dataclass
class MotionDataset:
    clips: dict[str, dict[str, np.ndarray]]  # subject -> clip -> [T, J, 3] float32 at ``rate``
    skeleton: Skeleton
    rate: float
    split: dict[str, list[str]] = field(default_factory=dict)
    source: str = ""

    def subjects(self, which: str | list[str] | None) -> list[str]:
        """``'train'``/``'test'`` from the metadata's split (all subjects if it names none), or a list."""
        if which is None or which == "test":
            if "test" in self.split and not self.split["test"]:  # never score the training data by mistake
                raise DatasetError(f"{self.source}: the metadata's test split is empty (name the subjects to use)")
            names = self.split.get("test") or sorted(self.clips)
        elif which == "train":
            names = self.split.get("train") or sorted(self.clips)
        else:
            names = list(which)
        missing = [s for s in names if s not in self.clips]
        if missing:
            raise DatasetError(f"{self.source}: subjects not in the dataset: {missing} (have {sorted(self.clips)})")
        return names

    def sequences(self, subjects: list[str]) -> list[tuple[str, str, np.ndarray]]:
        return [(s, c, self.clips[s][c]) for s in subjects for c in sorted(self.clips[s])]

    def without(self, clips: list[str]) -> MotionDataset:
        """The dataset less the ``SUBJECT/CLIP`` clips named (e.g. a checkpoint's held-out validation clips)."""
        drop = set(clips)
        kept = {s: {c: x for c, x in v.items() if f"{s}/{c}" not in drop} for s, v in self.clips.items()}
        return MotionDataset({s: v for s, v in kept.items() if v}, self.skeleton, self.rate, self.split, self.source)


def load_meta(path: Path) -> dict:
    try:
        meta = json.loads(path.read_text())
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read the dataset metadata ({exc.strerror}); pass --meta") from None
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: not valid JSON: {exc}") from None
    for key in ("joint_names", "parents", "fps"):
        if key not in meta:
            raise DatasetError(f"{path}: metadata lacks '{key}'")
    return meta


def load_dataset(npz_path: str | Path, meta_path: str | Path | None = None, rate: float | None = None,
                 joints: list[str] | None = None) -> MotionDataset:
    """Read the npz + metadata; resample to ``rate`` and keep ``joints`` (names, root first) if given."""
    npz_path = Path(npz_path)
    meta_path = dataset_meta_path(npz_path, meta_path)
    meta = load_meta(meta_path)
    try:
        skeleton = Skeleton(tuple(meta["joint_names"]), tuple(int(p) for p in meta["parents"]),
                            meta.get("up_axis", "y"))
    except ValueError as exc:
        raise DatasetError(f"{meta_path}: bad skeleton: {exc}") from None
    try:
        with np.load(npz_path, allow_pickle=True) as data:  # the benchmark layout is a pickled dict
            positions = data["positions_3d"].item()
    except (OSError, KeyError, ValueError) as exc:
        raise DatasetError(f"{npz_path}: not a positions_3d dataset: {exc}") from None
    src_rate = float(meta["fps"])
    dst_rate = float(rate or src_rate)
    keep = None
    if joints:
        try:
            skeleton, keep = skeleton.subset(list(joints))
        except ValueError as exc:
            raise DatasetError(f"{meta_path}: {exc}") from None
    clips: dict[str, dict[str, np.ndarray]] = {}
    for subject, takes in positions.items():
        for name, clip in takes.items():
            clip = np.asarray(clip, np.float32)
            if clip.ndim != 3 or clip.shape[1:] != (len(meta["joint_names"]), 3):
                raise DatasetError(f"{npz_path}: {subject}/{name} has shape {clip.shape}, expected "
                                   f"[T, {len(meta['joint_names'])}, 3]")
            if not np.isfinite(clip).all():
                raise DatasetError(f"{npz_path}: {subject}/{name} holds NaN or infinite coordinates")
            if keep is not None:
                clip = clip[:, keep]
            clips.setdefault(subject, {})[name] = resample(clip, src_rate, dst_rate)
    split = {k: list(v) for k, v in meta.get("split", {}).items() if k in ("train", "validation", "test")}
    return MotionDataset(clips, skeleton, dst_rate, split, str(npz_path))


def evaluation_windows(dataset: MotionDataset, subjects: list[str], observed: int, horizon: int,
                       stride: int | None = None):
    """The paper's test protocol: windows of ``observed + horizon`` frames starting every ``observed`` frames
    (or every ``stride``).

    As in the published code (DLow, GSPS, TransFusion), starts run over ``range(0, T - N, observed)``:
    the last possible start ``T - N`` is excluded. Returns (windows ``[W, N, J, 3]``, list of (subject, clip, start)).
    """
    n = observed + horizon
    windows, index = [], []
    for subject, clip_name, clip in dataset.sequences(subjects):
        for start in range(0, len(clip) - n, stride or observed):
            windows.append(clip[start:start + n])
            index.append((subject, clip_name, start))
    if not windows:
        raise DatasetError(f"{dataset.source}: no clip of subjects {subjects} is {n} frames long")
    return np.stack(windows).astype(np.float32), index


class WindowSampler:
    """Uniformly random training windows of ``frames`` frames from the given subjects' clips."""

    def __init__(self, dataset: MotionDataset, subjects: list[str], frames: int):
        parts, starts, offset = [], [], 0
        for _, _, clip in dataset.sequences(subjects):
            if len(clip) >= frames:
                parts.append(clip)
                starts.append(offset + np.arange(len(clip) - frames + 1))
            offset += len(clip) if len(clip) >= frames else 0
        if not parts:
            raise DatasetError(f"{dataset.source}: no clip of subjects {subjects} is {frames} frames long")
        self.frames_all = np.concatenate(parts).astype(np.float32)
        self.starts = np.concatenate(starts)
        self.frames = frames

    def __len__(self) -> int:
        return len(self.starts)

    def sample(self, batch: int, rng: np.random.Generator) -> np.ndarray:
        s = self.starts[rng.integers(0, len(self.starts), batch)]
        return self.frames_all[s[:, None] + np.arange(self.frames)]  # [B, N, J, 3]


def window_frames(frames: int, speed: float = 0.0) -> int:
    """Frames a sampled window needs so that :func:`augment` can play it up to ``1 + speed`` times as fast."""
    return frames if speed <= 0 else int(np.floor((frames - 1) * (1 + speed))) + 2


def change_speed(windows: np.ndarray, frames: int, rng: np.random.Generator, speed: float) -> np.ndarray:
    """Each window played at a random speed in ``[1 - speed, 1 + speed]`` (linear interpolation), cut to
    ``frames``: the same motion, done faster or slower. ``windows`` [B, >= window_frames(frames, speed), J, 3]."""
    if speed <= 0:
        return windows[:, :frames]
    v = rng.uniform(1 - speed, 1 + speed, len(windows))
    t = v[:, None] * np.arange(frames)[None]  # [B, frames] source frame of each output frame
    i = np.minimum(np.floor(t).astype(np.int64), windows.shape[1] - 2)
    w = (t - i)[..., None, None].astype(np.float32)
    rows = np.arange(len(windows))[:, None]
    return (1 - w) * windows[rows, i] + w * windows[rows, i + 1]


NOISE_FRAMES = 3.0  # time constant (frames) of the observation noise's smoothing


def scale_bones(windows: np.ndarray, skeleton: Skeleton, factor: np.ndarray) -> np.ndarray:
    """``[B, N, J, 3]`` windows with the bone to each non-root joint scaled by ``factor`` ``[B, J - 1]``, each bone
    keeping its direction: every frame rebuilt from its root along the tree (one product with the tree's path
    matrix); the root trajectory is unchanged."""
    parents = skeleton.parents
    bones = (windows[..., 1:, :] - windows[..., list(parents[1:]), :]) * factor[:, None, :, None]
    return windows[..., :1, :] + bone_paths(parents) @ bones


def bone_factors(skeleton: Skeleton, rng: np.random.Generator, windows: int, bones: float) -> np.ndarray:
    """``[windows, J - 1]`` random factors in ``[1 - bones, 1 + bones]``, one per bone, a left/right twin's the
    same as its twin's."""
    drawn = rng.uniform(1 - bones, 1 + bones, (windows, skeleton.joints - 1)).astype(np.float32)
    twin = skeleton.mirror_permutation()
    return drawn[:, np.minimum(np.arange(1, skeleton.joints), twin[1:]) - 1]


def tilt_windows(windows: np.ndarray, skeleton: Skeleton, rng: np.random.Generator, tilt: float) -> np.ndarray:
    """Each window rotated by a random angle in ``[-tilt, tilt]`` degrees about a random horizontal axis through
    its first frame's root (Rodrigues' formula)."""
    b = len(windows)
    angle = np.deg2rad(rng.uniform(-tilt, tilt, b))
    azimuth = rng.uniform(0, 2 * np.pi, b)
    up = skeleton.up_index
    h1, h2 = [a for a in range(3) if a != up]
    u = np.zeros((b, 3))
    u[:, h1], u[:, h2] = np.cos(azimuth), np.sin(azimuth)
    cross = np.zeros((b, 3, 3))  # [u]_x
    cross[:, 0, 1], cross[:, 0, 2], cross[:, 1, 2] = -u[:, 2], u[:, 1], -u[:, 0]
    cross -= cross.transpose(0, 2, 1)
    c, s = np.cos(angle)[:, None, None], np.sin(angle)[:, None, None]
    R = (c * np.eye(3) + s * cross + (1 - c) * u[:, :, None] * u[:, None, :]).astype(np.float32)
    root = windows[:, :1, :1]
    return root + ((windows - root).reshape(b, -1, 3) @ R.transpose(0, 2, 1)).reshape(windows.shape)


def smoothed_noise(rng: np.random.Generator, shape: tuple[int, ...], sigma: float) -> np.ndarray:
    """``[B, H, J, 3]`` noise smoothed in time as a filter's residual: per coordinate a stationary first-order
    autoregressive process ``e[t] = a e[t - 1] + sqrt(1 - a^2) sigma w[t]``, ``a = exp(-1 / NOISE_FRAMES)``,
    ``e[0] = sigma w[0]``, ``w`` white unit gaussian (exponentially smoothed white noise, rescaled): standard
    deviation ``sigma`` at every frame, correlation ``a^k`` between frames ``k`` apart."""
    b, h = shape[:2]
    a = np.exp(-1.0 / NOISE_FRAMES)
    t = np.arange(h)
    lag = t[:, None] - t[None]
    gain = np.where(t == 0, 1.0, np.sqrt(1 - a * a))[None]
    kernel = np.where(lag >= 0, a ** np.maximum(lag, 0), 0.0) * gain  # [H, H], e = kernel @ w
    w = rng.standard_normal((b, h, int(np.prod(shape[2:]))))
    return (sigma * kernel @ w).astype(np.float32).reshape(shape)


def drop_joints_window(windows: np.ndarray, rng: np.random.Generator, observed: int, drop: float) -> np.ndarray:
    """With probability ``drop`` per window, one random non-root joint is missing for its last ``n`` observed
    frames (``n`` uniform in ``1 .. observed // 2``), filled as the edge's filter coasts: on at the velocity of
    its last two seen frames. In place; returns ``windows``."""
    b, _, joints = windows.shape[:3]
    hit = rng.random(b) < drop
    joint = rng.integers(1, joints, b)
    n = rng.integers(1, observed // 2 + 1, b)
    rows = np.flatnonzero(hit)
    if not len(rows):
        return windows
    joint, seen = joint[rows], observed - n[rows] - 1  # the last seen frame
    last = windows[rows, seen, joint]  # [R, 3]
    velocity = last - windows[rows, seen - 1, joint]
    t = np.arange(observed)
    k = t[None] - seen[:, None]  # [R, observed] frames since the last seen one
    track = windows[rows[:, None], t[None], joint[:, None]]  # [R, observed, 3]
    fill = last[:, None] + k[..., None].astype(np.float32) * velocity[:, None]
    windows[rows[:, None], t[None], joint[:, None]] = np.where((k > 0)[..., None], fill, track)
    return windows


def augment(windows: np.ndarray, skeleton: Skeleton, rng: np.random.Generator, rotate: bool = True,
            mirror: bool = True, scale: float = 0.0, speed: float = 0.0, frames: int | None = None, *,
            bones: float = 0.0, tilt: float = 0.0, observation_noise: float = 0.0, drop_joints: float = 0.0,
            observed: int | None = None) -> np.ndarray:
    """Per window: a random playback speed in ``[1 - speed, 1 + speed]`` (then cut to ``frames``), body size
    scaled by a random factor in ``[1 - scale, 1 + scale]`` about the first frame's root (taller or smaller
    people, every bone and step in proportion), left-right mirroring and rotation about the up axis;
    ``[B, N, J, 3]``.

    Then, each off at 0 (no random numbers drawn, the above unchanged): ``bones``, every bone's length scaled by
    its own factor in ``[1 - bones, 1 + bones]`` (left/right twins alike, directions and the root trajectory
    kept: other proportions); ``tilt``, a rotation by an angle in ``[-tilt, tilt]`` degrees about a random
    horizontal axis through the first frame's root (a tilted camera or floor); ``observation_noise``, a filter's
    residual of that standard deviation in metres on the first ``observed`` frames only (:func:`smoothed_noise`:
    white noise smoothed over ``NOISE_FRAMES`` frames); ``drop_joints``, the probability that one non-root joint
    coasts at constant velocity over its last observed frames (:func:`drop_joints_window`).
    """
    frames = frames or windows.shape[1]
    out = change_speed(windows, frames, rng, speed) if speed > 0 or windows.shape[1] != frames else windows.copy()
    b = len(out)
    if scale > 0:
        factor = rng.uniform(1 - scale, 1 + scale, b).astype(np.float32)[:, None, None, None]
        root = out[:, :1, :1]
        out = root + factor * (out - root)
    up = skeleton.up_index
    h1, h2 = [a for a in range(3) if a != up]  # the two horizontal axes, right-handed order below
    if mirror:
        flip = rng.random(b) < 0.5
        if flip.any():
            perm = skeleton.mirror_permutation()
            m = out[flip][:, :, perm]
            m[..., h1] = -m[..., h1]
            out[flip] = m
    if rotate:
        theta = rng.uniform(0, 2 * np.pi, b).astype(np.float32)
        c, s = np.cos(theta)[:, None, None], np.sin(theta)[:, None, None]
        a, bb = out[..., h1].copy(), out[..., h2].copy()
        out[..., h1] = c * a - s * bb
        out[..., h2] = s * a + c * bb
    if (observation_noise > 0 or drop_joints > 0) and not (observed and 3 <= observed <= frames):
        raise ValueError(f"observation_noise and drop_joints need observed in [3, {frames}], got {observed}")
    if bones > 0:
        out = scale_bones(out, skeleton, bone_factors(skeleton, rng, b, bones))
    if tilt > 0:
        out = tilt_windows(out, skeleton, rng, tilt)
    if observation_noise > 0:
        out[:, :observed] += smoothed_noise(rng, out[:, :observed].shape, observation_noise)
    if drop_joints > 0:
        out = drop_joints_window(out, rng, observed, drop_joints)
    return out


def save_dataset(path: str | Path, clips: dict[str, dict[str, np.ndarray]], meta: dict) -> None:
    """Write ``path`` (npz, compressed) and ``<stem>.meta.json`` beside it, each atomically."""
    path = Path(path)
    obj = np.empty((), dtype=object)
    obj[()] = {s: {c: np.asarray(x, np.float32) for c, x in v.items()} for s, v in clips.items()}
    atomic_write(path, lambda fh: np.savez_compressed(fh, positions_3d=obj))
    atomic_write(path.with_name(path.stem + ".meta.json"), (json.dumps(meta, indent=1) + "\n").encode())


def subset_dataset(src: str | Path, out: str | Path, picks: list[str], meta_path: str | Path | None = None) -> dict:
    """Copy clips ``SUBJECT/CLIP`` (or whole ``SUBJECT``) of a dataset into a new, smaller one."""
    src = Path(src)
    meta = load_meta(dataset_meta_path(src, meta_path))
    with np.load(src, allow_pickle=True) as data:
        positions = data["positions_3d"].item()
    clips: dict[str, dict[str, np.ndarray]] = {}
    for pick in picks:
        subject, _, clip = pick.partition("/")
        if subject not in positions or (clip and clip not in positions[subject]):
            raise DatasetError(f"{src}: no {pick}")
        for name in ([clip] if clip else sorted(positions[subject])):
            clips.setdefault(subject, {})[name] = positions[subject][name]
    split = {k: [s for s in v if s in clips] for k, v in meta.get("split", {}).items() if k in ("train", "test")}
    keep = {k: meta[k] for k in ("dataset", "fps", "units", "up_axis", "coordinates", "joint_names", "parents",
                                 "license", "acknowledgment") if k in meta}
    described = {s: {c: meta.get("clips", {}).get(s, {}).get(c, {}) for c in v} for s, v in clips.items()}
    save_dataset(out, clips, keep | {"split": split, "clips": described, "subset_of": str(src.name)})
    return {"subjects": len(clips), "clips": sum(len(v) for v in clips.values())}
