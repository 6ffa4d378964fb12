"""``trainer import-recordings``: edge MCAP recordings -> the dataset layout, for retraining on a cell.

Takes the *filtered* frames of every track (the model's joints, gaps filled by the Kalman filter),
cuts each track where its capture stamps jump by more than ``max_gap_s`` or a segment file ends,
resamples every piece from its capture stamps to the model's rate, and keeps pieces of at least
``min_seconds``. The skeleton (joint names, parents, up axis) and the rate come from the recording's
own metadata, written by ``edge-predict``.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from edge import messages
from edge.model.motion import resample_at

from .dataset import DatasetError, save_dataset

log = logging.getLogger(__name__)


def _files(paths: list[str]) -> list[Path]:
    out = []
    for p in map(Path, paths):
        out += sorted(p.glob("*.mcap")) if p.is_dir() else [p]
    missing = [str(p) for p in out if not p.is_file()]
    if missing or not out:
        raise DatasetError(f"no MCAP recordings at {missing or paths}")
    return out


def resample_stamped(times: np.ndarray, frames: np.ndarray, rate: float) -> np.ndarray:
    """Frames ``[T, J, 3]`` at (increasing) capture ``times`` -> evenly spaced at ``rate`` over the same span."""
    grid = times[0] + np.arange(0.0, times[-1] - times[0] + 1e-9, 1.0 / rate)
    return resample_at(times, np.asarray(frames, np.float32), grid)


def import_recordings(paths: list[str], out: str | Path, subject: str = "cell", min_seconds: float = 2.5,
                      max_gap_s: float = 0.25) -> dict:
    clips: dict[str, np.ndarray] = {}
    skeleton = None
    for path in _files(paths):
        with open(path, "rb") as f:
            reader = make_reader(f)
            meta = {}
            for record in reader.iter_metadata():
                if record.name == "transfusion-edge":
                    meta = dict(record.metadata)
            if "model_parents" not in meta:
                log.warning("%s: not an edge-predict recording (no skeleton metadata); skipped", path)
                continue
            this = (json.loads(meta["model_joints"]), json.loads(meta["model_parents"]), meta.get("up_axis", "y"),
                    float(meta["model_rate"]))
            if skeleton is None:
                skeleton = this
            elif this[:2] != skeleton[:2]:
                raise DatasetError(f"{path}: a different skeleton than the recordings before it")
            tracks: dict[str, list] = {}
            for _, channel, message in reader.iter_messages():
                if "/filtered/" not in channel.topic:
                    continue
                m = messages.decode(message.data, messages.SKELETON_FRAME)
                tracks.setdefault(m.track_id, []).append((messages.seconds(m.header.stamp),
                                                          np.asarray(m.positions, np.float32).reshape(-1, 3)))
        for track, rows in tracks.items():
            rows.sort(key=lambda r: r[0])
            times = np.array([r[0] for r in rows])
            frames = np.stack([r[1] for r in rows])
            cuts = np.flatnonzero((np.diff(times) > max_gap_s) | (np.diff(times) <= 0)) + 1
            for k, (a, b) in enumerate(zip(np.r_[0, cuts], np.r_[cuts, len(times)])):
                if times[b - 1] - times[a] < min_seconds:
                    continue
                clips[f"{path.stem}_{track}_{k}"] = resample_stamped(times[a:b], frames[a:b], skeleton[3])
    if skeleton is None or not clips:
        raise DatasetError(f"no track of at least {min_seconds} s in {paths}")
    names, parents, up, rate = skeleton
    meta = {"dataset": "edge-predict recordings", "fps": rate, "units": "meters", "up_axis": up,
            "joint_names": names, "parents": parents, "split": {"train": [subject], "test": []},
            "clips": {subject: {c: {"frames": len(x), "seconds": len(x) / rate} for c, x in clips.items()}},
            "sources": [str(p) for p in _files(paths)]}
    save_dataset(out, {subject: clips}, meta)
    log.info("wrote %s: %d clips, %.1f s", out, len(clips), sum(len(x) for x in clips.values()) / rate)
    return {"clips": len(clips), "seconds": sum(len(x) for x in clips.values()) / rate}
