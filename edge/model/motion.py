"""Skeletons and the two coordinate modes in which the network sees motion.

``root_relative`` (the benchmark's): every joint minus the root, root dropped -> ``3 (J - 1)`` features.
``global``: feature 0 is the root trajectory relative to the last observed root position, the others
are root-relative joints -> ``3 J`` features; hypotheses can then be placed in the cell's frame.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

COORDINATES = ("root_relative", "global")
HEADINGS = ("none", "canonical")
PROPORTIONS = ("own", "canonical")
AXES = "xyz"


@dataclass(frozen=True)
class Skeleton:
    joint_names: tuple[str, ...]
    parents: tuple[int, ...]
    up_axis: str = "y"

    def __post_init__(self) -> None:
        if len(self.joint_names) != len(self.parents):
            raise ValueError(f"{len(self.joint_names)} joint names but {len(self.parents)} parents")
        if len(set(self.joint_names)) != len(self.joint_names):
            raise ValueError("joint names must be unique")
        if self.parents and self.parents[0] != -1:
            raise ValueError("joint 0 must be the root (parent -1)")
        for j, p in enumerate(self.parents[1:], start=1):
            if not 0 <= p < j:
                raise ValueError(f"joint {j} ({self.joint_names[j]}) has parent {p}; parents must precede children")
        if self.up_axis not in AXES:
            raise ValueError(f"up_axis must be one of x, y, z, got {self.up_axis!r}")

    @property
    def joints(self) -> int:
        return len(self.joint_names)

    @property
    def up_index(self) -> int:
        return AXES.index(self.up_axis)

    def mirror_permutation(self) -> np.ndarray:
        """Index of each joint's left/right twin (itself for central joints), found from the names.

        A twin is the name with a left/right prefix or suffix swapped (``LHip``/``RHip``,
        ``LeftArm``/``RightArm``, ``l_knee``/``r_knee``, ``hip.L``/``hip.R``) that exists in the skeleton.
        """
        index = {n: i for i, n in enumerate(self.joint_names)}
        pairs = [("Left", "Right"), ("left", "right"), ("L", "R"), ("l", "r")]
        pairs += [(b, a) for a, b in pairs]
        perm = np.arange(self.joints)
        for i, name in enumerate(self.joint_names):
            for a, b in pairs:
                candidates = []
                if name.startswith(a):
                    candidates.append(b + name[len(a):])
                if name.endswith(a):
                    candidates.append(name[: len(name) - len(a)] + b)
                twin = next((c for c in candidates if c in index and c != name), None)
                if twin is not None:
                    perm[i] = index[twin]
                    break
        if not np.array_equal(perm[perm], np.arange(self.joints)):
            raise ValueError("left/right joint pairing from the names is not symmetric")
        return perm

    def subset(self, names: list[str]) -> tuple[Skeleton, np.ndarray]:
        """The skeleton restricted to ``names`` (root first); parents skip removed joints."""
        index = {n: i for i, n in enumerate(self.joint_names)}
        missing = [n for n in names if n not in index]
        if missing:
            raise ValueError(f"joints not in the skeleton: {missing}")
        keep = [index[n] for n in names]
        if keep[0] != 0:
            raise ValueError("a joint subset must start with the root joint")
        parents = []
        for j in keep:
            p = self.parents[j]
            while p >= 0 and p not in keep:
                p = self.parents[p]
            parents.append(keep.index(p) if p >= 0 else -1)
        return Skeleton(tuple(names), tuple(parents), self.up_axis), np.asarray(keep)

    def hip_pair(self) -> tuple[int, int]:
        """(right, left) children of the root that are left/right twins: they define the facing direction."""
        return _hip_pair(self)

    def _find_hip_pair(self) -> tuple[int, int]:
        perm = self.mirror_permutation()
        for j, p in enumerate(self.parents):
            if p == 0 and perm[j] != j:
                a, b = sorted((j, int(perm[j])))
                name = self.joint_names[a]
                right_first = name.startswith(("R", "r")) or "Right" in name or "right" in name
                return (a, b) if right_first else (b, a)
        raise ValueError("no left/right pair of root children to define the heading (see joint names)")

    def bone_lengths(self, positions: np.ndarray) -> np.ndarray:
        """``[..., J, 3]`` -> ``[..., J - 1]`` lengths of the bones to each non-root joint."""
        child = np.arange(1, self.joints)
        parent = np.asarray(self.parents[1:])
        return np.linalg.norm(positions[..., child, :] - positions[..., parent, :], axis=-1)

    def median_bone_lengths(self, clips) -> np.ndarray:
        """Each bone's median length ``[J - 1]`` over every frame of ``clips`` (``[T, J, 3]`` arrays), float32."""
        return np.median(np.concatenate([self.bone_lengths(c) for c in clips]), axis=0).astype(np.float32)

    def to_dict(self) -> dict:
        return {"joint_names": list(self.joint_names), "parents": list(self.parents), "up_axis": self.up_axis}

    @classmethod
    def from_dict(cls, d: dict) -> Skeleton:
        return cls(tuple(d["joint_names"]), tuple(int(p) for p in d["parents"]), d.get("up_axis", "y"))


def feature_count(joints: int, coordinates: str) -> int:
    if coordinates not in COORDINATES:
        raise ValueError(f"coordinates must be one of {COORDINATES}, got {coordinates!r}")
    return 3 * (joints - 1) if coordinates == "root_relative" else 3 * joints


def to_features(positions, observed: int, coordinates: str):
    """``[..., N, J, 3]`` positions -> (``[..., N, D]`` features, ``[..., 3]`` anchor = last observed root)."""
    xp = _namespace(positions)
    root = positions[..., :, :1, :]
    rel = positions[..., :, 1:, :] - root
    anchor = positions[..., observed - 1, 0, :]
    if coordinates == "root_relative":
        feats = rel
    elif coordinates == "global":
        feats = xp.concatenate([root - anchor[..., None, None, :], rel], axis=-2) if xp is np else \
            xp.cat([root - anchor[..., None, None, :], rel], dim=-2)
    else:
        raise ValueError(f"coordinates must be one of {COORDINATES}, got {coordinates!r}")
    return feats.reshape(*feats.shape[:-2], -1), anchor


def from_features(features, anchor, coordinates: str):
    """Inverse of :func:`to_features`: ``[..., N, D]`` + anchor ``[..., 3]`` -> ``[..., N, J, 3]``.

    In ``root_relative`` mode the root is held at the anchor (the model does not predict it).
    """
    xp = _namespace(features)
    f = features.reshape(*features.shape[:-1], -1, 3)
    a = anchor[..., None, None, :]
    if coordinates == "root_relative":
        root = xp.zeros_like(f[..., :1, :]) + a
        cat = [root, f + root]
    else:
        root = f[..., :1, :] + a
        cat = [root, f[..., 1:, :] + root]
    return xp.concatenate(cat, axis=-2) if xp is np else xp.cat(cat, dim=-2)


def canonicalise(positions, observed: int, skeleton: Skeleton):
    """Rotate ``[..., N, J, 3]`` windows about the up axis so that, at the last observed frame, the
    right-to-left hip vector points along the first horizontal axis (the person faces a fixed way).
    Returns (rotated positions, ``R`` ``[..., 3, 3]``); undo with ``rotated @ R``."""
    xp = _namespace(positions)
    right, left = skeleton.hip_pair()
    up = skeleton.up_index
    h1, h2 = [a for a in range(3) if a != up]
    r = positions[..., observed - 1, left, :] - positions[..., observed - 1, right, :]
    theta = xp.arctan2(r[..., h2], r[..., h1]) if xp is np else xp.atan2(r[..., h2], r[..., h1])
    c, s = xp.cos(theta), xp.sin(theta)
    R = xp.zeros(theta.shape + (3, 3), dtype=positions.dtype) if xp is np else \
        xp.zeros(theta.shape + (3, 3), dtype=positions.dtype)
    R[..., up, up] = 1.0
    R[..., h1, h1], R[..., h1, h2] = c, s  # new h1 =  c a + s b
    R[..., h2, h1], R[..., h2, h2] = -s, c  # new h2 = -s a + c b
    rotated = positions @ xp.swapaxes(R, -1, -2)[..., None, :, :] if xp is np else \
        positions @ R.transpose(-1, -2)[..., None, :, :]
    return rotated, R


@functools.lru_cache(maxsize=16)
def _hip_pair(skeleton: Skeleton) -> tuple[int, int]:  # once per skeleton, not per prediction
    return skeleton._find_hip_pair()


def pose_features(positions):
    """Root-relative pose with the root dropped, the benchmark's evaluation space: ``[..., 3 (J - 1)]``."""
    rel = positions[..., 1:, :] - positions[..., :1, :]
    return rel.reshape(*rel.shape[:-2], -1)


def _namespace(a):
    if isinstance(a, np.ndarray):
        return np
    import torch

    return torch


@dataclass
class Normalisation:
    """Per-feature affine map applied in the time domain before the DCT (identity by default)."""

    mean: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    std: np.ndarray = field(default_factory=lambda: np.ones(0, np.float32))

    @classmethod
    def identity(cls, features: int) -> Normalisation:
        return cls(np.zeros(features, np.float32), np.ones(features, np.float32))


def envelope(hypotheses: np.ndarray, quantile: float = 0.9):
    """Per-joint, per-frame mean of ``[..., K, F, J, 3]`` hypotheses and the radius holding ``quantile`` of them
    (``np.quantile``'s linear interpolation between two order statistics over the K distances). In torch, on
    the array's memory: its reductions and top-k run on torch's threads over the hypothesis axis as it lies
    (numpy's partition needed that axis moved last, a copy of every distance), about twice as fast."""
    import torch

    h = torch.from_numpy(np.ascontiguousarray(hypotheses))
    mean = h.mean(dim=-4)
    distance = torch.linalg.vector_norm(h - mean.unsqueeze(-4), dim=-1)  # [..., K, F, J]
    k = distance.shape[-3]
    at = (k - 1) * quantile
    lo = int(np.floor(at))
    hi = min(lo + 1, k - 1)
    top = torch.topk(distance, k - lo, dim=-3).values  # the k - lo largest, descending: index k - 1 - i is the
    a, b = top.select(-3, k - 1 - lo), top.select(-3, k - 1 - hi)  # i-th smallest (0-based)
    return mean.numpy(), (a + (b - a) * (at - lo)).numpy()


def anchor_start(positions: torch.Tensor, observed: torch.Tensor, frames: int) -> torch.Tensor:
    """Continue every hypothesis from the person's current pose and velocity, in place.

    ``positions`` joint-major ``[J, 3, B, K, F]`` (as :meth:`MotionPredictor._positions` makes them) and
    ``observed`` ``[B, H, J, 3]``: the offset between each hypothesis's first frame and the constant-velocity
    step from the last observed frame (``2 x[-1] - x[-2]``) is added in full at the first frame and fades
    linearly to nothing over ``frames`` frames (0: unchanged). Returns ``positions``.
    """
    import torch

    if frames <= 0:
        return positions
    start = (2 * observed[:, -1] - observed[:, -2]).permute(1, 2, 0)  # [J, 3, B]
    offset = start[..., None] - positions[..., 0]  # [J, 3, B, K]
    n = min(frames, positions.shape[-1])  # the weight is zero from frame ``frames`` on
    weight = 1.0 - torch.arange(n, dtype=positions.dtype) / frames
    positions[..., :n] += offset[..., None] * weight
    return positions


@functools.lru_cache(maxsize=16)
def bone_paths(parents: tuple[int, ...]) -> np.ndarray:
    """``[J, J - 1]`` float32: 1 where bone ``i`` (to joint ``i + 1``) lies on the path from the root to joint
    ``j`` (each joint is the root plus this row's bones). Cached: do not write into it."""
    paths = np.zeros((len(parents), len(parents) - 1), np.float32)
    for j in range(1, len(parents)):
        i = j
        while i > 0:
            paths[j, i - 1] = 1.0
            i = parents[i]
    paths.flags.writeable = False
    return paths


@functools.lru_cache(maxsize=16)
def _paths(parents: tuple[int, ...]):
    """:func:`bone_paths` as a torch tensor."""
    import torch

    return torch.from_numpy(bone_paths(parents).copy())


def keep_bone_lengths(positions: torch.Tensor, lengths: torch.Tensor, parents) -> torch.Tensor:
    """Give every pose the person's bones: ``positions`` joint-major ``[J, 3, ...]`` and ``lengths`` ``[J - 1, ...]``
    (broadcast against the trailing axes, e.g. ``[J - 1, B, 1, 1]`` for ``[J, 3, B, K, F]``) -> new positions
    whose bones have those lengths and point where the input's do, each joint the root plus the bones on its
    path (one product with the tree's path matrix; the root stays where it is). Joint-major, so the bones'
    arithmetic runs over contiguous rows on torch's threads."""
    parents = tuple(int(p) for p in parents)
    if len(parents) < 2:  # a root alone has no bones
        return positions
    bones = positions[1:] - positions[list(parents[1:])]  # [J - 1, 3, ...]
    norm = (bones[:, 0] * bones[:, 0] + bones[:, 1] * bones[:, 1] + bones[:, 2] * bones[:, 2]).sqrt_()  # [J - 1, ...]
    bones *= (lengths.to(bones.dtype) / norm.clamp_min_(1e-9)).unsqueeze(1)  # (torch's vector_norm over this
    # axis of three is a slow reduction; the three products are not)
    laid = _paths(parents).to(bones.dtype) @ bones.reshape(len(parents) - 1, -1)
    return laid.view(positions.shape).add_(positions[:1])


def retarget(positions: torch.Tensor, lengths, parents) -> torch.Tensor:
    """Give ``positions`` ``[..., J, 3]`` the bones ``lengths`` ``[..., J - 1]`` (broadcast against the leading
    axes: ``[J - 1]`` gives every pose one skeleton): each bone keeps its direction and each pose is rebuilt from
    its root along the tree (:func:`keep_bone_lengths`); the root stays where it is. A new tensor."""
    import torch

    lengths = torch.as_tensor(lengths).broadcast_to(*positions.shape[:-2], positions.shape[-2] - 1)
    laid = keep_bone_lengths(positions.movedim((-2, -1), (0, 1)), lengths.movedim(-1, 0), parents)
    return laid.movedim((0, 1), (-2, -1)).contiguous()


def resample_at(times: np.ndarray, frames: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Linear interpolation of frames ``[T, ...]`` stamped at increasing ``times`` ``[T]`` (T >= 2) at the
    times ``query`` ``[Q]`` -> ``[Q, ...]``; a query outside ``times`` takes the nearest end frame. Frames
    keep their dtype. For jittered capture times (the edge's history, recordings); evenly spaced clips
    use :func:`resample`."""
    times, query = np.asarray(times, np.float64), np.asarray(query, np.float64)
    i1 = np.clip(np.searchsorted(times, query, side="left"), 1, len(times) - 1)
    i0 = i1 - 1
    t0, t1 = times[i0], times[i1]
    w = np.clip((query - t0) / np.maximum(t1 - t0, 1e-9), 0.0, 1.0).astype(frames.dtype)
    w = w.reshape(-1, *([1] * (frames.ndim - 1)))
    return frames[i0] + w * (frames[i1] - frames[i0])


def resample(clip: np.ndarray, src_rate: float, dst_rate: float) -> np.ndarray:
    """Linear interpolation in time of ``[T, ...]`` frames from ``src_rate`` to ``dst_rate`` (identity if equal)."""
    if abs(src_rate - dst_rate) < 1e-9 or len(clip) < 2:
        return clip
    duration = (len(clip) - 1) / src_rate
    pos = np.arange(0.0, duration + 1e-9, 1.0 / dst_rate) * src_rate
    i0 = np.clip(np.floor(pos).astype(int), 0, len(clip) - 1)
    i1 = np.clip(i0 + 1, 0, len(clip) - 1)
    w = (pos - i0).reshape(-1, *([1] * (clip.ndim - 1)))
    return ((1 - w) * clip[i0] + w * clip[i1]).astype(clip.dtype)
