"""``trainer import-recordings``: edge MCAP recordings -> the dataset layout, for retraining on a cell.

Takes the *filtered* frames of every track (the model's joints), cuts each track where its capture
stamps jump by more than ``max_gap_s`` or a segment file ends, and smooths every piece offline
(:mod:`trainer.data.smooth`: the joint-frames the live filter was sure of are the measurements, a
Rauch-Tung-Striebel pass fills the rest, a track's first frames from the frames after them). A piece
with a joint that was never measured, and the frames around an implied speed beyond ``max_speed``, are
dropped (the rest of the piece is kept); pieces are resampled to the model's rate and kept from
``min_seconds``. Each recording session (``edge-...-NNN.mcap`` segments share one) is a subject, and
the sessions are split into train / validation / test: the ones the user names, or by default the
last session for test and the one before for validation (with three or more; with two, the last is the
test). A file that cannot be read is skipped with the reason. The skeleton and the rate come from the
recording's own metadata, written by ``edge-predict``. The report says what went where and how good it is.

With a cell configuration (``--config CELL.yaml``, :func:`refiltered`) the filtered frames are made afresh: every
input frame the recording holds as received (those accepted, on their key's channel, and those refused, with
their payload on the rejected channel) is decoded with that cell's skeleton section (a corrected preset, units or
transform) and run through the edge's own track table and Kalman filter, as a live cell would have.
"""

from __future__ import annotations

import fnmatch
import json
import logging
import math
import re
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from edge import messages
from edge.model.motion import Skeleton, resample_at
from edge.typedconfig import ConfigError
from edge.types import RawMessage

from .dataset import DatasetError, save_dataset
from .smooth import CONFIDENT_VAR, rts_smooth

log = logging.getLogger(__name__)

SPLITS = ("train", "validation", "test")
MAX_RATE_HZ = 10_000.0  # a model rate above this is damaged metadata (the clips would be resampled to it)
SEGMENT = re.compile(r"(.+)-\d{3}")  # edge-YYYYMMDD-HHMMSS-PID-NNN: the session is the name before -NNN


def _files(paths: list[str]) -> list[Path]:
    out, missing = [], []
    for p in map(Path, paths):
        if p.is_dir():
            out += sorted(p.rglob("*.mcap"))
        elif p.is_file():
            out.append(p)
        else:
            missing.append(str(p))
    if missing or not out:
        raise DatasetError(f"no MCAP recordings at {missing or paths}")
    return out


def session_of(path: Path) -> str:
    m = SEGMENT.fullmatch(path.stem)
    return m.group(1) if m else path.stem


def resample_stamped(times: np.ndarray, frames: np.ndarray, rate: float) -> np.ndarray:
    """Frames ``[T, J, 3]`` at (increasing) capture ``times`` -> evenly spaced at ``rate`` over the same span."""
    grid = times[0] + np.arange(0.0, times[-1] - times[0] + 1e-9, 1.0 / rate)
    return resample_at(times, np.asarray(frames, np.float32), grid)


def _skeleton(reader) -> tuple:
    """(joint names, parents, up axis, rate) from a recording's metadata, checked: a skeleton the trainer reads
    and a positive rate; DatasetError if it has none or they are not."""
    meta = {}
    for record in reader.iter_metadata():
        if record.name == "transfusion-edge":
            meta = dict(record.metadata)
    if "model_parents" not in meta:
        raise DatasetError("not an edge-predict recording (no skeleton metadata)")
    try:
        names, parents = json.loads(meta["model_joints"]), json.loads(meta["model_parents"])
        rate = float(meta["model_rate"])
        if not (isinstance(names, list) and names and all(isinstance(n, str) for n in names)
                and isinstance(parents, list) and all(type(p) is int for p in parents)):
            raise ValueError("model_joints must be a list of names, model_parents one of integers")
        up = Skeleton(tuple(names), tuple(parents), meta.get("up_axis", "y")).up_axis
    except (KeyError, ValueError) as exc:
        raise DatasetError(f"the recording's skeleton metadata is not a skeleton: {exc}") from None
    if not (math.isfinite(rate) and 0 < rate <= MAX_RATE_HZ):
        raise DatasetError(f"the recording's model_rate {rate!r} is not a rate in (0, {MAX_RATE_HZ:g}] Hz")
    return names, parents, up, rate


def raw_frames(path: Path) -> list[RawMessage]:
    """Every input frame a recording holds as received, by arrival: the accepted ones (their key's channel) and
    the refused ones whose payload was kept whole (the rejected channel; a frame used with a fault is on both)."""
    out = []
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            received = messages.from_ns(message.log_time)
            if schema.name == messages.SKELETON_FRAME and "/filtered/" not in channel.topic:
                out.append(RawMessage(channel.topic.lstrip("/"), message.data, None, received))
            elif schema.name == messages.REJECTED_FRAME:
                r = messages.decode(message.data, messages.REJECTED_FRAME)
                if "(frame used)" not in r.detail and "bytes kept)" not in r.detail:
                    out.append(RawMessage(r.key, bytes(r.payload), None, received))
    out.sort(key=lambda m: m.received)
    return out


def refiltered(path: Path, cfg, counts: dict) -> tuple[tuple, dict[str, list]]:
    """(skeleton, track -> [(stamp, positions [J, 3], variance [J])]) of one recording, its input frames decoded
    with the cell configuration ``cfg``'s skeleton section and filtered as the edge does (in the cell frame: the
    filter treats every axis alike); ``counts`` gathers the frames, those accepted and the faults by kind."""
    from edge.io.decode import FrameDecoder
    from edge.pipeline.clock import Clocks
    from edge.pipeline.tracks import TrackTable

    with open(path, "rb") as f:
        joints, parents, _, rate = _skeleton(make_reader(f))
    decoder = FrameDecoder.from_config(cfg, joints, None)
    table = TrackTable(len(joints), 2, rate, cfg.filter, 0.0, Clocks.from_config(cfg.skeleton, cfg.filter.max_tracks))
    tracks: dict[str, list] = {}
    expiry = 0.0
    for raw in raw_frames(path):
        frame, faults = decoder.decode(raw)
        out = None
        if frame is not None:
            out, more = table.accept(frame, raw.received)
            faults += more
        counts["frames"] += 1
        counts["accepted"] += out is not None
        for fault in faults:
            counts["faults"][fault.kind] = counts["faults"].get(fault.kind, 0) + 1
        if out is not None:
            tracks.setdefault(frame.track_id, []).append((out.stamp, out.positions.copy(), out.variance.copy()))
        if raw.received >= expiry:  # tracks expire as live (their places count towards filter.max_tracks)
            table.expire(raw.received)
            expiry = raw.received + 1.0
    return (joints, parents, cfg.skeleton.up_axis, rate), tracks


def _read(path: Path) -> tuple[tuple, dict[str, list]]:
    """(skeleton, track -> [(stamp, positions [J, 3], variance [J])]) of one recording; raises on a bad file."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        skeleton = _skeleton(reader)
        tracks: dict[str, list] = {}
        for _, channel, message in reader.iter_messages():
            if "/filtered/" not in channel.topic:
                continue
            m = messages.decode(message.data, messages.SKELETON_FRAME)
            j = len(m.joint_names)
            if j != len(skeleton[0]):
                raise DatasetError(f"a filtered frame of {j} joints; the recording's skeleton has {len(skeleton[0])}")
            var = np.asarray(m.variance, np.float32) if len(m.variance) == j else np.zeros(j, np.float32)
            tracks.setdefault(m.track_id, []).append((messages.seconds(m.header.stamp),
                                                      np.asarray(m.positions, np.float32).reshape(j, 3), var))
    return skeleton, tracks


def _pieces(rows: list, max_gap_s: float):
    rows.sort(key=lambda r: r[0])
    times = np.array([r[0] for r in rows])
    cuts = np.flatnonzero((np.diff(times) > max_gap_s) | (np.diff(times) <= 0)) + 1
    for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(times)]):
        yield (times[a:b], np.stack([r[1] for r in rows[a:b]]), np.stack([r[2] for r in rows[a:b]]))


def _repair(times, frames, variance, rate, confident_var, max_speed, min_seconds, quality):
    """Smoothed, resampled clips of one piece (none if it cannot be repaired); counts into ``quality``."""
    measured = variance < confident_var
    quality["joint_frames"] += measured.size
    quality["filled_joint_frames"] += int((~measured).sum())
    never = np.flatnonzero(~measured.any(0))
    if never.size:
        quality["dropped_unrepairable_s"] += times[-1] - times[0]
        return []
    smoothed, var = rts_smooth(times, frames, measured)
    clip = resample_stamped(times, smoothed, rate)
    speed = np.linalg.norm(np.diff(clip, axis=0), axis=-1).max(-1) * rate  # [T - 1] fastest joint
    bad = np.flatnonzero(speed > max_speed)
    quality["speed_outliers"] += int(bad.size)
    keep = np.ones(len(clip), bool)
    keep[bad], keep[bad + 1] = False, False
    out = []
    edges = np.flatnonzero(np.diff(np.r_[0, keep.astype(int), 0]))
    for a, b in zip(edges[::2], edges[1::2]):
        if (b - a) / rate >= min_seconds:
            out.append(clip[a:b])
        else:
            quality["dropped_short_s"] += (b - a) / rate
    return out


def _assign(sessions: list[str], validation: list[str] | None, test: list[str] | None) -> dict[str, str]:
    """session -> split: the patterns the user gave (fnmatch on the session name), else the last for test and
    the one before it for validation."""
    if validation or test:
        pick = lambda pats, s: any(fnmatch.fnmatch(s, p) for p in pats or [])  # noqa: E731
        out = {s: "test" if pick(test, s) else "validation" if pick(validation, s) else "train" for s in sessions}
        for name, pats in (("validation", validation), ("test", test)):
            if pats and name not in out.values():
                raise DatasetError(f"--{name} {' '.join(pats)} matches none of the sessions {sessions}")
        return out
    order = sorted(sessions)
    out = dict.fromkeys(order, "train")
    if len(order) >= 2:
        out[order[-1]] = "test"
    if len(order) >= 3:
        out[order[-2]] = "validation"
    return out


def import_recordings(paths: list[str], out: str | Path, min_seconds: float = 2.5, max_gap_s: float = 0.25,
                      validation: list[str] | None = None, test: list[str] | None = None,
                      confident_var: float = CONFIDENT_VAR, max_speed: float = 12.0,
                      config: str | Path | None = None) -> dict:
    """Write the dataset and return its data-quality report (also logged); with ``config`` (a cell YAML) the
    filtered frames are made afresh from the recorded input frames (:func:`refiltered`)."""
    from edge.config import load_config

    cfg = load_config(config) if config is not None else None
    reimport = {"config": str(config), "frames": 0, "accepted": 0, "faults": {}}
    files = _files(paths)
    skeleton, skipped = None, []
    by_session: dict[str, dict[str, np.ndarray]] = {}
    tracks_seen: dict[str, set] = {}
    quality = {"joint_frames": 0, "filled_joint_frames": 0, "speed_outliers": 0, "dropped_unrepairable_s": 0.0,
               "dropped_short_s": 0.0}
    for path in files:
        try:
            this, tracks = _read(path) if cfg is None else refiltered(path, cfg, reimport)
        except ConfigError:  # the configuration given, not the file: nothing can be imported with it
            raise
        except Exception as exc:  # a truncated or foreign file costs only itself  # noqa: BLE001
            skipped.append(f"{path}: {type(exc).__name__}: {exc}")
            log.warning("skipped %s: %s: %s", path, type(exc).__name__, exc)
            continue
        if skeleton is None:
            skeleton = this
        elif this[:2] != skeleton[:2]:
            skipped.append(f"{path}: a different skeleton than the recordings before it")
            log.warning("skipped %s: a different skeleton than the recordings before it", path)
            continue
        session = session_of(path)
        clips = by_session.setdefault(session, {})
        for track, rows in tracks.items():
            tracks_seen.setdefault(session, set()).add(track)
            for k, piece in enumerate(_pieces(rows, max_gap_s)):
                if piece[0][-1] - piece[0][0] < min_seconds:
                    quality["dropped_short_s"] += piece[0][-1] - piece[0][0]
                    continue
                for n, clip in enumerate(_repair(*piece, skeleton[3], confident_var, max_speed, min_seconds,
                                                 quality)):
                    clips[f"{path.stem}_{track}_{k}_{n}"] = clip
    by_session = {s: c for s, c in by_session.items() if c}
    if cfg is not None:
        log.info("decoded afresh with %s: %d input frames, %d accepted; faults %s", config, reimport["frames"],
                 reimport["accepted"], reimport["faults"] or "none")
    if skeleton is None or not by_session:
        raise DatasetError(f"no track of at least {min_seconds} s in {paths}" + (f" ({len(skipped)} files skipped: "
                                                                                 f"{skipped[:3]})" if skipped else ""))
    names, parents, up, rate = skeleton
    split_of = _assign(list(by_session), validation, test)
    split = {name: sorted(s for s, v in split_of.items() if v == name) for name in SPLITS}
    hours = lambda ss: sum(len(x) for s in ss for x in by_session[s].values()) / rate / 3600  # noqa: E731
    report = {
        "splits": {name: {"sessions": split[name], "hours": round(hours(split[name]), 4),
                          "clips": sum(len(by_session[s]) for s in split[name]),
                          "tracks": sum(len(tracks_seen.get(s, ())) for s in split[name])} for name in SPLITS},
        "filled_fraction": round(quality["filled_joint_frames"] / max(quality["joint_frames"], 1), 4),
        "speed_outliers": quality["speed_outliers"],
        "dropped_seconds": {"unrepairable": round(quality["dropped_unrepairable_s"], 2),
                            "short": round(quality["dropped_short_s"], 2)},
        "skipped_files": skipped, "confident_var": confident_var, "max_speed": max_speed,
    } | ({"reimport": reimport} if cfg is not None else {})
    if not split["test"]:
        log.warning("one session only: no held-out test data (record another session, or name one with --test)")
    meta = {"dataset": "edge-predict recordings", "fps": rate, "units": "meters", "up_axis": up,
            "joint_names": names, "parents": parents, "split": split,
            "clips": {s: {c: {"frames": len(x), "seconds": len(x) / rate} for c, x in v.items()}
                      for s, v in by_session.items()},
            "sources": [str(p) for p in files], "quality": report,
            "smoothing": "rts (trainer/data/smooth.py): joint-frames with live variance < confident_var measured"}
    if cfg is not None:
        meta["filtered"] = f"the recorded input frames decoded and filtered afresh with {config}"
    save_dataset(out, by_session, meta)
    for name in SPLITS:
        r = report["splits"][name]
        log.info("%-10s %d sessions, %.3f h, %d clips, %d tracks", name, len(r["sessions"]), r["hours"], r["clips"],
                 r["tracks"])
    log.info("filled joint-frames %.1f%%, implied-speed outliers %d, dropped %.1f s unrepairable + %.1f s short, "
             "%d files skipped; wrote %s", 100 * report["filled_fraction"], report["speed_outliers"],
             report["dropped_seconds"]["unrepairable"], report["dropped_seconds"]["short"], len(skipped), out)
    return report

