"""The occupied space of several people's predictions, stacked for queries that are vectorised over people, bones
and robot points at once (numpy only).

Each person's space is a capsule per bone at each future frame (:func:`edge.pipeline.capsules.bone_capsules`:
the segment between the envelope's centres of the bone's two joints, radius the larger of their radii plus the
limb's). A query time ``t`` (seconds, the predictions' clock: their stamps') between two future frames takes the
capsules interpolated linearly between them (ends and radius); a time before the first future frame takes the
first, after the last the last, and the result says so (``outside_horizon``). Distances are signed: from a robot
point (or the surface of a robot sphere) to the nearest capsule's surface, negative inside.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from edge.client.cdr import Prediction
from edge.pipeline.capsules import bone_capsules, bones

FAR = 1e9  # where a person's padding bones lie (a skeleton with fewer bones than another's)


@dataclass(frozen=True, eq=False)
class Clearance:
    """The smallest distance a query found and where: ``distance`` (m, negative inside a capsule; ``inf`` with
    no one), at ``time``, to ``track``'s ``bone`` (named by its child joint), from the query's point ``index``;
    ``distances`` holds every point's (``[N]``); ``stale``: the people left out as too old."""

    distance: float
    time: float
    track: str | None
    bone: str | None
    index: int
    distances: np.ndarray
    outside_horizon: bool = False
    stale: tuple[str, ...] = ()


@dataclass(frozen=True, eq=False)
class Proximity:
    """Per person (``tracks``) and query point: ``share`` ``[P, N]`` of the person's hypotheses with a bone (to its
    limb radius) within the distance of the point (NaN for a prediction that carries no hypotheses), and
    ``bound`` ``[P, N]``: the most the calibrated envelope allows for the probability that the person's true body
    comes that close (1: no bound: a capsule is that close, or the envelope promises nothing; see
    docs/planning.md for what holds)."""

    tracks: tuple[str, ...]
    share: np.ndarray
    bound: np.ndarray
    outside_horizon: bool = False
    stale: tuple[str, ...] = ()


@dataclass(frozen=True, eq=False)
class Swept:
    """The occupied space over an interval, as capsules a collision checker takes: ``start``, ``end``
    ``[C, 3]``, ``radius`` ``[C]``, their ``time`` ``[C]``, ``track`` ``[C]`` (an index into ``tracks``) and
    ``bone`` ``[C]`` (an index into ``bone_names`` of that track). Each radius is padded
    (:meth:`OccupiedSpace.swept`) so that their union holds the interpolated capsules at every moment of the
    interval, not only at their times."""

    start: np.ndarray
    end: np.ndarray
    radius: np.ndarray
    time: np.ndarray
    track: np.ndarray
    bone: np.ndarray
    tracks: tuple[str, ...]
    bone_names: tuple[tuple[str, ...], ...]
    outside_horizon: bool = False
    stale: tuple[str, ...] = ()


def segment_distance(x: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points ``x`` to segments ``a``-``b`` (``[..., 3]``, broadcast against each other)."""
    x, a, b = (np.moveaxis(np.asarray(v, np.float32), -1, 0) for v in (x, a, b))
    return _distance(x, a, b - a)


def _distance(x: np.ndarray, a: np.ndarray, d: np.ndarray) -> np.ndarray:
    """The same, coordinates first (``[3, ...]``) and each segment as its start ``a`` and its direction ``d``:
    arithmetic on whole arrays, one coordinate at a time."""
    ax, ay, az = x[0] - a[0], x[1] - a[1], x[2] - a[2]
    dd = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    s = np.clip((ax * d[0] + ay * d[1] + az * d[2]) / np.maximum(dd, 1e-18), 0.0, 1.0)
    ax -= s * d[0]
    ay -= s * d[1]
    az -= s * d[2]
    return np.sqrt(ax * ax + ay * ay + az * az)


def _hypotheses_within(h: np.ndarray, parent: np.ndarray, child: np.ndarray, reach: np.ndarray,
                       x: np.ndarray) -> np.ndarray:
    """The share of each person's hypotheses ``h`` ``[G, K, J, 3]`` with a bone within its ``reach`` ``[G, B]`` (the
    query's distance plus the limb radius) of each point ``x`` ``[N, 3]``: ``[G, N]``. The bones are
    ``parent``-``child`` ``[G, B]`` (joint indices). A point measures only the bones whose hull is within reach (the
    ball around the bone's centre over the hypotheses that holds all of its segments), and those over every
    hypothesis; the pairs are gathered coordinates first, as :func:`_distance` takes them."""
    g, n = len(h), len(x)
    h3 = np.ascontiguousarray(h.transpose(3, 0, 2, 1))  # [3, G, J, K]
    people = np.arange(g)[:, None]
    a, e = h3[:, people, parent], h3[:, people, child]  # [3, G, B, K]
    d = e - a
    centre = 0.5 * (a + e).mean(axis=-1)  # [3, G, B]
    ra, re = a - centre[..., None], e - centre[..., None]
    hull = np.sqrt(np.maximum(ra[0] * ra[0] + ra[1] * ra[1] + ra[2] * ra[2],
                              re[0] * re[0] + re[1] * re[1] + re[2] * re[2]).max(axis=-1)) + reach  # [G, B]
    q = [x[:, i][None, :, None] - centre[i][:, None, :] for i in range(3)]  # [G, N, B] each
    person, point, bone = np.nonzero(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] <= (hull * np.abs(hull))[:, None, :])
    share = np.zeros((g, n))
    if not len(person):
        return share
    close = _distance(x.T[:, point, None], a[:, person, bone], d[:, person, bone]) <= reach[person, bone][:, None]
    pair = person * n + point  # the candidates come ordered by person, point and bone: one run per (person, point)
    first = np.flatnonzero(np.r_[True, pair[1:] != pair[:-1]])
    share[person[first], point[first]] = np.logical_or.reduceat(close, first, axis=0).mean(axis=1)  # [runs, K]
    return share


class OccupiedSpace:
    """The capsules of ``predictions`` (one per person), each person's at its own stamps. Held coordinates first:
    ``start`` and ``direction`` (end - start) ``[3, P, F, B]``, ``radius`` ``[P, F, B]`` (a person with fewer
    frames or bones than another is padded: its last frame repeated, bones far away)."""

    def __init__(self, predictions: list[Prediction]):
        self.predictions = list(predictions)
        self.tracks = tuple(p.track_id for p in self.predictions)
        n, f = len(self.predictions), max((p.horizon for p in self.predictions), default=1)
        self._bones = [bones(p.parents) for p in self.predictions]  # each person's (parent, child) joint indices
        b = max((len(child) for _, child in self._bones), default=1)
        self.start = np.full((3, n, f, b), FAR, np.float32)
        self.direction = np.zeros((3, n, f, b), np.float32)
        self.radius = np.zeros((n, f, b), np.float32)
        self.stamp = np.array([p.stamp for p in self.predictions], np.float64)
        self.step = np.array([p.step for p in self.predictions], np.float64)
        self.frames = np.array([p.horizon for p in self.predictions], np.intp)
        self.bone_names = []
        for i, p in enumerate(self.predictions):
            a, e, r = bone_capsules(p.mean, p.radius90, p.parents, p.limb_radius)
            fp, bp = r.shape
            self.start[:, i, :fp, :bp] = a.transpose(2, 0, 1)
            self.direction[:, i, :fp, :bp] = (e - a).transpose(2, 0, 1)
            self.radius[i, :fp, :bp] = r
            for x in (self.start[:, i], self.direction[:, i]):
                x[:, fp:] = x[:, fp - 1:fp]
            self.radius[i, fp:] = self.radius[i, fp - 1]
            self.bone_names.append(tuple(p.joint_names[c] for c in self._bones[i][1]))
        rows = np.concatenate([self.start, self.direction, self.radius[None]])  # [7, P, F, B]
        self._rows = np.ascontiguousarray(rows.transpose(1, 2, 0, 3)).reshape(n * f, 7, b)  # one gather for all

    def __len__(self) -> int:
        return len(self.predictions)

    def _frames_at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Times ``[M]`` -> per person the frame before (``[P, M]``), the weight of the one after, and which
        times lay outside that person's future frames."""
        u = (np.asarray(t, np.float64)[None, :] - self.stamp[:, None]) / self.step[:, None] - 1.0
        last = (self.frames - 1)[:, None]
        outside = (u < -1e-9) | (u > last + 1e-9)
        u = np.clip(u, 0.0, last)
        i0 = np.minimum(np.floor(u).astype(np.intp), np.maximum(last - 1, 0))
        return i0, (u - i0).astype(np.float32), outside

    def at(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The capsules at times ``t`` ``[M]``: (start, direction ``[3, P, M, B]``, radius ``[P, M, B]``, outside
        ``[P, M]``), each linearly between the future frames around its time."""
        i0, w, outside = self._frames_at(np.atleast_1d(t))
        first = (np.arange(len(self)) * self.radius.shape[1])[:, None]
        k0, k1 = first + i0, first + np.minimum(i0 + 1, self.frames[:, None] - 1)
        x0 = self._rows[k0]  # [P, M, 7, B]
        x = x0 + w[..., None, None] * (self._rows[k1] - x0)
        x = np.moveaxis(x, 2, 0)  # [7, P, M, B]
        return x[:3], x[3:6], x[6], outside

    def _nearest(self, d: np.ndarray, times: np.ndarray, outside: np.ndarray) -> Clearance:
        """The smallest of distances ``d`` ``[P, M, B]`` from the query's points ``M`` at ``times`` ``[M]``."""
        p, m, b = np.unravel_index(int(np.argmin(d)), d.shape)
        return Clearance(float(d[p, m, b]), float(times[m]), self.tracks[p], self.bone_names[p][b], int(m),
                         d.min(axis=(0, 2)), bool(outside.any()))

    @staticmethod
    def _nobody(times: np.ndarray) -> Clearance:
        return Clearance(float("inf"), float(times[0]) if len(times) else float("nan"), None, None, 0,
                         np.full(len(times), np.inf))

    def min_distance(self, points, t: float) -> Clearance:
        """The smallest signed distance from robot points ``[N, 3]`` to the occupied space at time ``t``."""
        x = np.asarray(points, np.float32).reshape(-1, 3)
        if not len(self) or not len(x):
            return self._nobody(np.full(len(x), float(t)))
        a, d, r, outside = self.at(t)  # [3, P, 1, B]
        dist = _distance(x.T[:, None, :, None], a, d) - r  # [P, N, B]
        return self._nearest(dist, np.full(len(x), float(t)), outside)

    def clearance_along(self, times, points, radius=0.0) -> Clearance:
        """A robot trajectory, points ``[M, 3]`` (spheres of ``radius``, one or ``[M]``) at ``times`` ``[M]``: the
        smallest clearance between a sphere at its time and the occupied space then, when and to whom."""
        t = np.asarray(times, np.float64).reshape(-1)
        x = np.asarray(points, np.float32).reshape(-1, 3)
        if len(t) != len(x):
            raise ValueError(f"{len(t)} times for {len(x)} points")
        if not len(self) or not len(x):
            return self._nobody(t)
        a, d, r, outside = self.at(t)  # [3, P, M, B]
        dist = _distance(x.T[:, None, :, None], a, d) - r - np.asarray(radius, np.float32).reshape(-1, 1)
        return self._nearest(dist, t, outside)

    def probability_within(self, points, distance: float, t: float) -> Proximity:
        """For each person and robot point ``[N, 3]`` at time ``t``: the share of the hypotheses with a bone within
        ``distance`` of the point, and the calibrated bound (:class:`Proximity`)."""
        x = np.asarray(points, np.float32).reshape(-1, 3)
        share, bound = np.full((len(self), len(x)), np.nan), np.ones((len(self), len(x)))
        if not len(self):
            return Proximity((), share, bound)
        a, d, r, outside = self.at(t)
        near = (_distance(x.T[:, None, :, None], a, d) - r <= distance).any(axis=-1)  # [P, N]: a capsule that close
        i0, w, _ = self._frames_at(np.array([t]))
        groups: dict[tuple[int, ...], list[int]] = {}  # the people whose hypotheses stack: usually everyone
        for i, p in enumerate(self.predictions):
            bound[i] = np.where(near[i], 1.0, p.guarantee.body_miss(len(p.joint_names)))
            if p.hypotheses:
                groups.setdefault((p.hypotheses, len(p.joint_names), len(self._bones[i][1])), []).append(i)
        for members in groups.values():
            h = []
            for i in members:
                p, f0 = self.predictions[i], int(i0[i, 0])
                x0 = p.positions[:, f0]
                h.append(x0 + w[i, 0] * (p.positions[:, min(f0 + 1, p.horizon - 1)] - x0))  # [K, J, 3]
            parent, child = (np.stack(v) for v in zip(*(self._bones[i] for i in members)))
            limb = np.stack([self.predictions[i].limb_radius[c] for i, c in zip(members, child)])  # [G, B]
            share[members] = _hypotheses_within(np.stack(h), parent, child, np.float32(distance) + limb, x)
        return Proximity(self.tracks, share, bound, bool(outside.any()))

    @cached_property
    def _rows_by_bone(self) -> np.ndarray:
        """``[P * F, B, 7]``: each frame's capsules as start, direction and radius, the layout :meth:`swept`
        gathers rows of (built on its first call)."""
        return np.ascontiguousarray(self._rows.transpose(0, 2, 1))

    def swept(self, t0: float, t1: float) -> Swept:
        """Every person's capsules at ``t0``, at each future frame inside ``[t0, t1]`` and at ``t1``; each radius
        padded by half the largest move of an end plus half the change of radius to the neighbouring capsules of
        the same bone, so that the capsules between two of them (interpolated) lie in their union.

        All people at once: each person's row of capsules ``[t0, its frames inside, t1]`` is laid out in one
        array, the gaps taken along it and not across two people's rows."""
        if t1 < t0:
            raise ValueError(f"t1 ({t1}) is before t0 ({t0})")
        n, f, b = self.radius.shape
        rows = self._rows_by_bone
        ends = np.array([t0, t1], np.float64)
        i0, w, outside = self._frames_at(ends)  # [P, 2]
        first = (np.arange(n) * f)[:, None]
        x0 = rows[first + i0]
        x = x0 + w[..., None, None] * (rows[first + np.minimum(i0 + 1, self.frames[:, None] - 1)] - x0)  # [P, 2, B, 7]
        when = self.stamp[:, None] + (np.arange(f) + 1.0) * self.step[:, None]  # [P, F]
        inside = (np.arange(f) < self.frames[:, None]) & (when > t0) & (when < t1)
        count, lo = inside.sum(axis=1), np.argmax(inside, axis=1)  # the frames inside are a run: how many, the first
        size = count + (2 if t1 > t0 else 1)  # t1 is a capsule of its own only when later than t0
        offset = np.cumsum(size) - size
        owner = np.repeat(np.arange(n), count)
        k = np.arange(len(owner)) - np.repeat(np.cumsum(count) - count, count)
        src, dst = owner * f + lo[owner] + k, offset[owner] + 1 + k
        total = int(size.sum())
        out = np.empty((total, b, 7), np.float32)
        out[dst] = rows[src]
        out[offset + size - 1] = x[:, 1]
        out[offset] = x[:, 0]
        times = np.empty(total)
        times[dst] = when.reshape(-1)[src]
        times[offset + size - 1] = t1
        times[offset] = t0
        start, end, radius = out[..., 0:3], out[..., 0:3] + out[..., 3:6], out[..., 6]
        move = np.maximum(((start[1:] - start[:-1]) ** 2).sum(axis=-1), ((end[1:] - end[:-1]) ** 2).sum(axis=-1))
        gap = (np.sqrt(move) + np.abs(radius[1:] - radius[:-1])) / 2  # [R - 1, B]
        gap[offset[1:] - 1] = 0.0  # from one person's row to the next's
        pad = np.zeros_like(radius)  # each capsule's: the larger gap of the two intervals it bounds
        pad[:-1] = gap
        pad[1:] = np.maximum(pad[1:], gap)
        track = np.repeat(np.arange(n), size * b)
        bone = np.tile(np.arange(b), total)
        nb = np.array([len(names) for names in self.bone_names], np.intp).reshape(n)
        keep = slice(None) if (nb == b).all() else bone < nb[track]  # the padding bones left out
        return Swept(np.ascontiguousarray(start.reshape(-1, 3)[keep]), end.reshape(-1, 3)[keep],
                     (radius + pad).reshape(-1)[keep], np.repeat(times, b)[keep], track[keep], bone[keep],
                     self.tracks, tuple(self.bone_names), bool(outside.any()))
