"""A folder of BVH files -> the npz (``positions_3d``) and the ``meta.json`` beside it."""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path

import numpy as np

from edge.files import atomic_write

from .convert import DEFAULT_RATE, FLOOR_PERCENTILE, MAX_SPEED_M_S, MIN_SECONDS, Conversion, Piece, convert_bvh
from .parse import BvhError
from .scale import NOMINAL_LEG_M, UNITS
from .styles import H36M_EQUIVALENT_NAMES, JOINT_NAMES, PARENTS, STYLES

log = logging.getLogger(__package__)  # one logger for the import: trainer.data.bvh


def subject_of(stem: str, path: Path) -> str:
    """CMU take ``02_01`` -> subject ``S02`` (``131_01`` -> ``S131``)."""
    m = re.fullmatch(r"(\d+)_\w+", stem)
    if not m:
        raise BvhError(f"{path}: cannot tell the subject from the file name '{stem}' (CMU names look like "
                       "'02_01.bvh'); pass --subject")
    return f"S{m.group(1)}"


def bvh_files(folder: Path) -> tuple[list[Path], Path]:
    """The ``*.bvh`` files under ``folder`` (recursively; or the one file), and the folder their paths are
    recorded relative to."""
    if folder.is_file():
        files, base = [folder], folder.parent
    elif folder.is_dir():
        files, base = sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() == ".bvh"), folder
    else:
        raise BvhError(f"{folder}: no such file or folder")
    if not files:
        raise BvhError(f"{folder}: no .bvh files found")
    return files, base


def clip_meta(path: Path, base: Path, piece: Piece, conv: Conversion, rate: float) -> dict:
    """What ``meta.json`` records of one piece: its source, frames, scale, floor and repairs."""
    return {
        "cmu_trial": path.stem,
        "source": "bvh",
        "source_path": str(path.relative_to(base)),
        "source_file": str(path.resolve()),
        "frames": len(piece.positions),
        "seconds": round(len(piece.positions) / rate, 4),
        "source_fps": conv.source_fps,
        "source_frames": conv.source_frames,
        "kept_source_frames": [list(p.kept) for p in conv.pieces],
        "piece_source_frames": list(piece.kept),
        "dropped_fast_frames": conv.dropped_fast_frames,
        "scale_to_m": conv.scale_to_m,
        "unit": conv.unit,
        "floor_shift_m": round(piece.floor_shift_m, 4),
        "skeleton": conv.style,
        "repaired_offsets": conv.repaired_offsets,
    }


def convert_files(files: list[Path], base: Path, rate: float, subject: str | None, max_speed: float,
                  min_seconds: float, scale: float | None) -> tuple[dict, dict, list[str]]:
    """Every file's pieces: positions (subject -> clip -> ``[T, 17, 3]``), their metadata (the same keys) and
    the files of which no piece survived cleaning (relative to ``base``)."""
    positions: dict[str, dict[str, np.ndarray]] = {}
    clips_meta: dict[str, dict[str, dict]] = {}
    skipped = []
    for path in files:
        subj = subject or subject_of(path.stem, path)
        if path.stem in clips_meta.get(subj, {}) or any(
                c.get("cmu_trial") == path.stem for c in clips_meta.get(subj, {}).values()):
            raise BvhError(f"{path}: a second take named '{path.stem}' for subject {subj}")
        conv = convert_bvh(path, rate, max_speed, min_seconds, scale)
        if not conv.pieces:
            skipped.append(str(path.relative_to(base)))
            continue
        for piece in conv.pieces:
            positions.setdefault(subj, {})[piece.name] = piece.positions
            clips_meta.setdefault(subj, {})[piece.name] = clip_meta(path, base, piece, conv, rate)
        log.info("%s: %s skeleton, %s units, %d frames @ %g Hz -> %s", path.name, conv.style, conv.unit,
                 conv.source_frames, conv.source_fps,
                 ", ".join(f"{p.name} [{len(p.positions)}]" for p in conv.pieces))
    return positions, clips_meta, skipped


def dataset_meta(folder: Path, positions: dict, clips_meta: dict, skipped: list[str], rate: float,
                 max_speed: float, min_seconds: float) -> dict:
    """The ``meta.json`` of an import: the layout, the joints, how the clips were made, the split and the
    clips' own metadata."""
    subjects = sorted(positions)
    style_joint_maps = {s.name: dict(s.joints, _floor=list(s.floor)) for s in STYLES}
    return {
        "dataset": f"BVH import of {folder}",
        "format": "npz: key 'positions_3d' = dict subject -> dict clip -> float32 [T, 17, 3] (VideoPose3D layout)",
        "fps": float(rate),
        "units": "meters",
        "up_axis": "y",
        "joint_names": list(JOINT_NAMES),
        "h36m_equivalent_names": list(H36M_EQUIVALENT_NAMES),
        "parents": list(PARENTS),
        "root": "joint 0 (Hip, pelvis)",
        "head_top": "joint 10 'Head': the End Site of the BVH head joint",
        "coordinates": "right-handed, y-up world frame of the source BVH; each clip shifted so that its first-frame "
                       "root has x=z=0 and so that y=0 is the floor, estimated per take as the "
                       f"{FLOOR_PERCENTILE:g}nd percentile over its source frames of the lowest foot joint "
                       "(toe joint / its End Site); per clip: 'floor_shift_m' (added to y)",
        "resampling": "per-joint local rotations slerped, root translation linearly interpolated, then forward "
                      "kinematics: bones stay rigid",
        "cleaning": f"frames where any of the 17 joints moves faster than {max_speed:g} m/s (both frames of such a "
                    "step) are cut; clips are split at such frames (named <take>_p1, _p2, ...) and pieces shorter "
                    f"than {min_seconds:g} s dropped",
        "skeleton_repairs": "zero-length thorax OFFSETs restored as 1.0 x the upper-back OFFSET, zero-length wrist "
                            "OFFSETs as 0.5 x the lower-forearm OFFSET (3ds-Max style: the forearm OFFSET scaled by 1.5); "
                            "per clip: 'repaired_offsets'",
        "scale_rule": "metres per file unit from the rest-pose leg length (femur + tibia): the unit of "
                      f"{UNITS} that brings it closest to {NOMINAL_LEG_M} m",
        "joint_maps": style_joint_maps,
        "subjects": subjects,
        "n_clips": sum(len(v) for v in positions.values()),
        "n_frames": int(sum(len(c) for v in positions.values() for c in v.values())),
        "split": {"train": subjects, "test": [],
                  "note": "every imported subject is in 'train'; choose a test split by hand"},
        "skipped": skipped,
        "clips": clips_meta,
    }


def import_bvh_folder(folder: str | Path, out: str | Path, rate: float = DEFAULT_RATE, subject: str | None = None,
                      *, max_speed: float = MAX_SPEED_M_S, min_seconds: float = MIN_SECONDS,
                      scale: float | None = None) -> dict:
    """Convert every ``*.bvh`` under ``folder`` (recursively; or one file) into ``out`` + ``meta.json`` beside it.

    An existing ``<stem>.meta.json`` beside ``out`` (which ``load_dataset`` would read first) is rewritten
    too. Returns the metadata written. Any malformed file aborts the import with a :class:`BvhError` naming it.
    """
    folder, out = Path(folder), Path(out)
    files, base = bvh_files(folder)
    positions, clips_meta, skipped = convert_files(files, base, rate, subject, max_speed, min_seconds, scale)
    if not positions:
        raise BvhError(f"{folder}: no clip survived cleaning (all of {len(files)} files too short or too fast)")
    meta = dataset_meta(folder, positions, clips_meta, skipped, rate, max_speed, min_seconds)
    payload = np.empty((), dtype=object)
    payload[()] = positions
    atomic_write(out, lambda fh: np.savez(fh, positions_3d=payload))
    text = (json.dumps(meta, indent=1) + "\n").encode()
    meta_path = out.with_name("meta.json")
    atomic_write(meta_path, text)
    # load_dataset prefers '<stem>.meta.json' when it exists: never leave a stale one shadowing ours
    own = out.with_name(out.stem + ".meta.json")
    if own.exists():
        atomic_write(own, text)
        log.info("also updated %s, which load_dataset would read before %s", own, meta_path.name)
    log.info("wrote %s (%d clips, %d frames) and %s", out, meta["n_clips"], meta["n_frames"], meta_path)
    return meta
