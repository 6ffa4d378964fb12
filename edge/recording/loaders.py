"""What a replay reads: a dataset's clips (``.npz`` and its metadata) or an edge recording's input frames
(``.mcap``), chosen by the file's suffix (:func:`is_recording`)."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np

from edge import messages
from edge.files import dataset_meta_path
from edge.io.ros2_keys import dds_type_name

# a ROS 2 native skeletons topic's data key (edge.io.ros2_keys.topic_key), as recorded by a predictor in ROS 2 mode
ROS_SKELETONS = re.compile(r"\d+/([A-Za-z_][A-Za-z0-9_]*/)+" + re.escape(dds_type_name(messages.SKELETON_FRAME))
                           + r"/RIHS01_[0-9a-f]{64}")


def is_recording(path: str | os.PathLike) -> bool:
    """An edge recording (.mcap) rather than a dataset (.npz)."""
    return Path(path).suffix.lower() == ".mcap"



def load_npz_clips(path: str | Path, subject: str | None = None, clip: str | None = None,
                   meta: str | Path | None = None) -> tuple[list[np.ndarray], list[str], float]:
    """Clips ``[T, J, 3]`` of one subject (one clip, or all of them in order), joint names, rate."""
    path = Path(path)
    info = json.loads(dataset_meta_path(path, meta).read_text())
    with np.load(path, allow_pickle=True) as data:
        positions = data["positions_3d"].item()
    subject = subject or sorted(positions)[0]
    if subject not in positions:
        raise ValueError(f"{path}: no subject {subject!r} (have {sorted(positions)})")
    names = [clip] if clip else sorted(positions[subject])
    missing = [n for n in names if n not in positions[subject]]
    if missing:
        raise ValueError(f"{path}: subject {subject} has no clip {missing[0]!r}")
    return [np.asarray(positions[subject][n], np.float32) for n in names], list(info["joint_names"]), float(info["fps"])


def load_mcap_frames(path: str | Path) -> list[tuple[int, str, bytes]]:
    """(log time ns, key, payload) of every input skeleton frame recorded in an edge recording, by log time."""
    from mcap.reader import make_reader

    out = []
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if schema is not None and schema.name == messages.SKELETON_FRAME and (
                    "/skeleton/" in channel.topic or ROS_SKELETONS.fullmatch(channel.topic.lstrip("/"))):
                out.append((message.log_time, channel.topic.lstrip("/"), message.data))
    out.sort(key=lambda r: r[0])
    return out
