"""Rotations (quaternions, w x y z), resampling and forward kinematics of BVH motion; numpy, vectorised over
frames."""

from __future__ import annotations

import numpy as np

from .parse import CHANNELS, Bvh


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of ``[..., 4]`` quaternions (w, x, y, z)."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """``[..., 4]`` unit quaternions -> ``[..., 3, 3]`` rotation matrices."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def slerp(q0: np.ndarray, q1: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Shortest-path spherical interpolation of ``[..., 4]`` unit quaternions; ``w`` broadcasts to ``[...]``."""
    dot = np.sum(q0 * q1, axis=-1)
    q1 = np.where((dot < 0)[..., None], -q1, q1)
    dot = np.clip(np.abs(dot), 0.0, 1.0)
    theta = np.arccos(dot)
    s = np.sin(theta)
    small = s < 1e-8
    s_safe = np.where(small, 1.0, s)
    w = np.broadcast_to(w, dot.shape)
    w0 = np.where(small, 1.0 - w, np.sin((1.0 - w) * theta) / s_safe)
    w1 = np.where(small, w, np.sin(w * theta) / s_safe)
    q = w0[..., None] * q0 + w1[..., None] * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def local_motion(bvh: Bvh) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame local rotations ``[F, J, 4]`` (quaternions) and position-channel values ``[F, J, 3]``.

    Rotation channels compose in the order listed (``Zrotation Yrotation Xrotation`` -> Rz Ry Rx, the
    BVH convention), angles in degrees. Joints without channels get the identity and zero translation.
    """
    f, j = bvh.frames, len(bvh.names)
    quats = np.zeros((f, j, 4))
    quats[..., 0] = 1.0
    trans = np.zeros((f, j, 3))
    for k, chans in enumerate(bvh.channels):
        q = None
        for c, chan in enumerate(chans):
            kind, axis = CHANNELS[chan]
            col = bvh.motion[:, bvh.channel_start[k] + c]
            if kind == "position":
                trans[:, k, axis] = col
                continue
            half = np.radians(col) / 2
            qa = np.zeros((f, 4))
            qa[:, 0] = np.cos(half)
            qa[:, 1 + axis] = np.sin(half)
            q = qa if q is None else quat_mul(q, qa)
        if q is not None:
            quats[:, k] = q
    return quats, trans


def forward_kinematics(rot: np.ndarray, trans: np.ndarray, parents) -> np.ndarray:
    """Global positions ``[F, J, 3]`` from local rotation matrices ``[F, J, 3, 3]`` and translations ``[F, J, 3]``.

    Parents must precede children (BVH order does). ``x_parent = R_local @ x_local + t_local``.
    """
    f, j = trans.shape[:2]
    g_rot = np.empty((f, j, 3, 3))
    g_pos = np.empty((f, j, 3))
    for k, p in enumerate(parents):
        if p < 0:
            g_rot[:, k] = rot[:, k]
            g_pos[:, k] = trans[:, k]
        else:
            g_rot[:, k] = g_rot[:, p] @ rot[:, k]
            g_pos[:, k] = g_pos[:, p] + np.einsum("fab,fb->fa", g_rot[:, p], trans[:, k])
    return g_pos


def rest_positions(offsets: np.ndarray, parents) -> np.ndarray:
    """Global joint positions of the rest pose (all rotations zero), ``[J, 3]``."""
    pos = np.zeros_like(offsets)
    for k, p in enumerate(parents):
        pos[k] = offsets[k] + (pos[p] if p >= 0 else 0.0)
    return pos


def resample_motion(quats: np.ndarray, trans: np.ndarray, src_rate: float, dst_rate: float):
    """Slerp rotations ``[F, J, 4]`` and lerp translations ``[F, J, 3]`` onto ``t = 0, 1/dst, ...``."""
    f = len(quats)
    duration = (f - 1) / src_rate
    n = int(np.floor(duration * dst_rate + 1e-9)) + 1
    s = np.arange(n) * (src_rate / dst_rate)
    i0 = np.clip(np.floor(s + 1e-9).astype(int), 0, f - 1)
    i1 = np.minimum(i0 + 1, f - 1)
    w = np.clip(s - i0, 0.0, 1.0)
    q = slerp(quats[i0], quats[i1], w[:, None])
    t = (1 - w)[:, None, None] * trans[i0] + w[:, None, None] * trans[i1]
    return q, t
