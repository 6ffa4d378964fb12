"""One BVH file -> cleaned, resampled, placed 17-joint pieces (metres, y-up): the cleaning at the source rate
(fast steps cut, short pieces dropped), the resampling to the output rate and the floor."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .kinematics import forward_kinematics, local_motion, quat_to_matrix, resample_motion
from .parse import BvhError, parse_bvh
from .scale import detect_scale
from .styles import JOINT_NAMES, detect_style, repair_offsets

log = logging.getLogger(__package__)  # one logger for the import: trainer.data.bvh

DEFAULT_RATE = 50.0
MAX_SPEED_M_S = 12.0
MIN_SECONDS = 1.0
FLOOR_PERCENTILE = 2.0


@dataclass
class Piece:
    name: str
    positions: np.ndarray  # [T, 17, 3] float32 metres
    kept: tuple[int, int]  # source frames [start, stop)
    floor_shift_m: float  # added to y (metres) to put the estimated floor at y = 0


@dataclass
class Conversion:
    path: Path
    style: str
    source_fps: float
    source_frames: int
    scale_to_m: float
    unit: str
    repaired_offsets: list[str]
    dropped_fast_frames: int
    pieces: list[Piece]


def fast_frames(positions: np.ndarray, fps: float, max_speed: float) -> np.ndarray:
    """Frames ``[F]`` bool: both ends of every step where some joint moves faster than ``max_speed``."""
    bad = np.zeros(len(positions), bool)
    if len(positions) > 1:
        speed = np.linalg.norm(np.diff(positions, axis=0), axis=-1).max(axis=1) * fps
        step = speed > max_speed
        bad[:-1] |= step
        bad[1:] |= step
    return bad


def good_runs(bad: np.ndarray, fps: float, min_seconds: float) -> list[tuple[int, int]]:
    """``[start, stop)`` runs of good frames whose span ``(n - 1) / fps`` is at least ``min_seconds``."""
    runs, start = [], None
    for k, b in enumerate(np.append(bad, True)):
        if not b and start is None:
            start = k
        elif b and start is not None:
            if (k - 1 - start) / fps >= min_seconds - 1e-9:
                runs.append((start, k))
            start = None
    return runs


def convert_bvh(path: str | Path, rate: float = DEFAULT_RATE, max_speed: float = MAX_SPEED_M_S,
                min_seconds: float = MIN_SECONDS, scale: float | None = None,
                clip_name: str | None = None) -> Conversion:
    """One BVH file -> cleaned, resampled, placed 17-joint pieces (metres, y-up)."""
    bvh = parse_bvh(path)
    if not rate > 0:
        raise BvhError(f"{bvh.path}: the output rate must be positive, got {rate}")
    style = detect_style(bvh.names, bvh.path)
    offsets, repaired = repair_offsets(bvh, style)
    unit = "given"
    if scale is None:
        scale, unit = detect_scale(offsets, bvh, style)
    fps = bvh.fps
    quats, chan_trans = local_motion(bvh)
    trans = (offsets[None] + chan_trans) * scale  # local translations in metres
    out_idx = [bvh.index(style.joints[n]) for n in JOINT_NAMES]
    floor_idx = [bvh.index(n) for n in style.floor]

    # at the source rate: the floor (over all the take's frames) and the cleaning (17 joints)
    src = forward_kinematics(quat_to_matrix(quats), trans, bvh.parents)
    floor = float(np.percentile(src[:, floor_idx, 1].min(axis=1), FLOOR_PERCENTILE))
    bad = fast_frames(src[:, out_idx], fps, max_speed)
    runs = good_runs(bad, fps, min_seconds)
    name = clip_name or bvh.path.stem
    pieces = []
    for k, (a, b) in enumerate(runs):
        q, t = resample_motion(quats[a:b], trans[a:b], fps, rate)
        pos = forward_kinematics(quat_to_matrix(q), t, bvh.parents)
        shift = np.array([pos[0, out_idx[0], 0], floor, pos[0, out_idx[0], 2]])
        clip = (pos[:, out_idx] - shift).astype(np.float32)
        pieces.append(Piece(f"{name}_p{k + 1}" if len(runs) > 1 else name, clip, (a, b), -floor))
    if not runs:
        log.warning("%s: no piece of at least %.2f s survives cleaning (%d fast frames of %d)", bvh.path,
                    min_seconds, int(bad.sum()), bvh.frames)
    return Conversion(bvh.path, style.name, fps, bvh.frames, scale, unit, repaired, int(bad.sum()), pieces)
