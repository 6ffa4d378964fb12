"""A prediction drawn for RViz with no plugin: what ``edge-ros2`` publishes as ``visualization_msgs/MarkerArray``.

Per track, each in a namespace of its own (``<track>/<part>``), with stable ids so that each prediction's
markers replace the last one's:

- ``current``: the skeleton (a LINE_LIST of the bones, from the message's ``parents``) at the first future frame,
  one ``step`` after the newest observed frame: the envelope's centre there, the pose now;
- ``hypotheses``: the first ``hypotheses`` hypotheses' skeletons at the last future frame (the horizon);
- ``centre``: the envelope's centre skeleton at each of ``horizons_s``;
- ``envelope``: a SPHERE per joint at each of ``horizons_s``, its diameter twice ``radius90`` (the calibrated
  radius at the cell's coverage level), centred on the envelope's centre;
- ``capsules``: the occupied space (:mod:`edge.pipeline.capsules`, from the message's ``parents`` and
  ``limb_radius``) at each of ``capsules_s``: per bone a CYLINDER along it and a SPHERE at each end, all of the
  capsule's diameter (ids ``3 * bone``, ``3 * bone + 1``, ``3 * bone + 2``, then ``3 * bones`` more per time).

A bone or sphere with a non-finite coordinate or radius is left out. :class:`MarkerBook` remembers what each
track shows: what a prediction no longer draws, and every marker of a track that has gone silent, is deleted.
No rclpy here: shapes are plain arrays (``edge.ros2.node`` makes them messages).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from edge.pipeline.capsules import bone_capsules, capsule_poses
from edge.pipeline.capsules import bones as bone_pairs

SPHERE, CYLINDER, LINE_LIST = 2, 3, 5  # visualization_msgs/msg/Marker type constants
CAPSULE_ALPHA = 0.15

# one colour per track (by its name), ColorBrewer's Set1 (RGB in 0..1)
PALETTE = ((0.89, 0.10, 0.11), (0.22, 0.49, 0.72), (0.30, 0.69, 0.29), (0.60, 0.31, 0.64), (1.00, 0.50, 0.00),
           (0.65, 0.34, 0.16), (0.97, 0.51, 0.75), (0.60, 0.60, 0.60))


class Shape(NamedTuple):
    ns: str
    id: int
    kind: int  # SPHERE or LINE_LIST
    points: np.ndarray  # [n, 3]: a LINE_LIST's segment ends in pairs; a SPHERE's or CYLINDER's centre [1, 3]
    scale: tuple[float, float, float]  # LINE_LIST: (line width, 0, 0); SPHERE: its diameters; CYLINDER: (d, d, length)
    color: tuple[float, float, float, float]  # r, g, b, a in 0..1
    orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)  # x, y, z, w (a CYLINDER's axis is z)


@dataclass(frozen=True)
class Drawing:
    """What is drawn of a prediction."""

    hypotheses: int = 5
    horizons_s: tuple[float, ...] = (0.5, 1.0)
    capsules_s: tuple[float, ...] = (0.5,)
    line_width: float = 0.02  # m; the hypotheses' lines are half as wide


@dataclass(frozen=True)
class Predicted:
    """The fields of a Prediction message that are drawn, checked (:func:`predicted`)."""

    track: str
    stamp: tuple[int, int]  # header.stamp (sec, nanosec): the newest observed frame's capture time
    step_s: float
    parents: np.ndarray  # [J] int
    hypotheses: np.ndarray  # [K, F, J, 3]
    mean: np.ndarray  # [F, J, 3]
    radius: np.ndarray  # [F, J]
    limb_radius: np.ndarray | None = None  # [J]; None: the message has none (no capsules drawn)


def predicted(msg, track: str) -> Predicted:
    """The drawn fields of a decoded Prediction ``msg``; ValueError naming the field whose size does not match
    ``hypotheses``, ``horizon`` and the joints, or a parent that is not a joint."""
    k, f, j = int(msg.hypotheses), int(msg.horizon), len(msg.joint_names)
    step = msg.step.sec + msg.step.nanosec * 1e-9
    if not (k >= 1 and f >= 1 and j >= 1 and step > 0):
        raise ValueError(f"{k} hypotheses, horizon {f}, {j} joints and step {step} s: each must be positive")
    sizes = {"positions": k * f * j * 3, "mean": f * j * 3, "radius90": f * j, "parents": j}
    for name, size in sizes.items():
        if len(getattr(msg, name)) != size:
            raise ValueError(f"{name} has {len(getattr(msg, name))} values, {size} expected")
    if len(msg.limb_radius) not in (0, j):
        raise ValueError(f"limb_radius has {len(msg.limb_radius)} values, 0 or {j} expected")
    parents = np.asarray(msg.parents, np.int64)
    if ((parents < -1) | (parents >= j)).any():
        raise ValueError(f"parents must be -1 or a joint index below {j}")
    as_f = np.asarray
    limb = as_f(msg.limb_radius, np.float32) if len(msg.limb_radius) else None
    return Predicted(track, (int(msg.header.stamp.sec), int(msg.header.stamp.nanosec)), step, parents,
                     as_f(msg.positions, np.float32).reshape(k, f, j, 3), as_f(msg.mean, np.float32).reshape(f, j, 3),
                     as_f(msg.radius90, np.float32).reshape(f, j), limb)


def colour(track: str) -> tuple[float, float, float]:
    return PALETTE[zlib.crc32(track.encode()) % len(PALETTE)]


def bones(pose: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """A LINE_LIST's points ``[2B, 3]``: each joint and its parent, the bones with a non-finite end left out."""
    child = np.flatnonzero(parents >= 0)
    ends = np.stack([pose[child], pose[parents[child]]], axis=1)  # [B, 2, 3]
    ends = ends[np.isfinite(ends).all(axis=(1, 2))]
    return ends.reshape(-1, 3).astype(np.float64)


def frame_at(seconds: float, step_s: float, horizon: int) -> int:
    """The future frame (0-based: frame f is ``(f + 1) * step`` ahead) nearest ``seconds`` ahead, within the horizon."""
    return int(min(max(round(seconds / step_s) - 1, 0), horizon - 1))


def shapes(p: Predicted, drawing: Drawing) -> list[Shape]:
    """The markers of one prediction (the module's docstring says which)."""
    rgb, w, t = colour(p.track), drawing.line_width, p.track
    out = [Shape(f"{t}/current", 0, LINE_LIST, bones(p.mean[0], p.parents), (w, 0.0, 0.0), (*rgb, 1.0))]
    last = p.mean.shape[0] - 1
    for i in range(min(drawing.hypotheses, p.hypotheses.shape[0])):
        out.append(Shape(f"{t}/hypotheses", i, LINE_LIST, bones(p.hypotheses[i, last], p.parents), (w / 2, 0.0, 0.0),
                         (*rgb, 0.35)))
    frames = sorted({frame_at(h, p.step_s, p.mean.shape[0]) for h in drawing.horizons_s})
    j = p.parents.shape[0]
    for h, f in enumerate(frames):
        fade = 0.6 / (1 + h)
        out.append(Shape(f"{t}/centre", h, LINE_LIST, bones(p.mean[f], p.parents), (w / 2, 0.0, 0.0), (*rgb, fade)))
        for joint in range(j):
            centre, r = p.mean[f, joint], float(p.radius[f, joint])
            if np.isfinite(centre).all() and np.isfinite(r) and r > 0:
                out.append(Shape(f"{t}/envelope", h * j + joint, SPHERE, centre[None].astype(np.float64),
                                 (2 * r, 2 * r, 2 * r), (*rgb, 0.12)))
    out += capsule_shapes(p, drawing, rgb)
    return [s for s in out if len(s.points)]


def capsule_shapes(p: Predicted, drawing: Drawing, rgb: tuple[float, float, float]) -> list[Shape]:
    """The occupied space's capsules at each of ``drawing.capsules_s`` (the module's docstring says how), a capsule
    with a non-finite end or radius left out."""
    if p.limb_radius is None or not drawing.capsules_s:
        return []
    out, colour_a = [], (*rgb, CAPSULE_ALPHA)
    n = len(bone_pairs(p.parents)[0])
    frames = sorted({frame_at(h, p.step_s, p.mean.shape[0]) for h in drawing.capsules_s})
    for h, f in enumerate(frames):
        a, b, r = bone_capsules(p.mean[f].astype(np.float64), p.radius[f].astype(np.float64), p.parents,
                                p.limb_radius)
        centre, length, q = capsule_poses(a, b)
        ok = np.isfinite(a).all(-1) & np.isfinite(b).all(-1) & np.isfinite(r) & (r > 0)
        for bone in np.flatnonzero(ok):
            d, first = 2.0 * float(r[bone]), 3 * (h * n + bone)
            out.append(Shape(f"{p.track}/capsules", first, CYLINDER, centre[bone][None],
                             (d, d, max(float(length[bone]), 1e-4)), colour_a, tuple(float(v) for v in q[bone])))
            out += [Shape(f"{p.track}/capsules", first + 1 + e, SPHERE, end[bone][None], (d, d, d), colour_a)
                    for e, end in enumerate((a, b))]
    return out


@dataclass
class MarkerBook:
    """The (ns, id) each track shows and when it last drew: what a new drawing leaves out, and a silent track's
    markers, are to be deleted. At most ``max_tracks`` tracks are kept (the least recently drawn is dropped)."""

    max_tracks: int = 64
    shown: dict[str, set[tuple[str, int]]] = field(default_factory=dict)
    drawn_at: dict[str, float] = field(default_factory=dict)

    def draw(self, track: str, drawn: list[Shape], now: float) -> list[tuple[str, int]]:
        """Records ``drawn`` as ``track``'s markers; returns the (ns, id) to delete (no longer drawn, or of a
        track dropped to stay within ``max_tracks``)."""
        ids = {(s.ns, s.id) for s in drawn}
        gone = sorted(self.shown.pop(track, set()) - ids)
        self.drawn_at.pop(track, None)
        self.shown[track], self.drawn_at[track] = ids, now
        while len(self.shown) > self.max_tracks:
            oldest = min(self.drawn_at, key=self.drawn_at.__getitem__)
            gone += sorted(self.forget(oldest))
        return gone

    def silent(self, now: float, after_s: float) -> list[tuple[str, int]]:
        """The markers of every track that drew nothing for ``after_s``, forgotten."""
        gone: list[tuple[str, int]] = []
        for track in [t for t, at in self.drawn_at.items() if now - at > after_s]:
            gone += sorted(self.forget(track))
        return gone

    def forget(self, track: str) -> set[tuple[str, int]]:
        self.drawn_at.pop(track, None)
        return self.shown.pop(track, set())
