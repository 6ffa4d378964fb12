"""Offline smoothing of a recorded track: a Kalman filter forward and a Rauch-Tung-Striebel pass backward.

The live filter only knows the past, so where a track begins, or a joint is hidden, it can only guess
(a joint never seen yet sits at the centroid of the visible ones). Offline the future is known: this
runs the same per-coordinate motion model (``edge.pipeline.kalman``'s transition and process noise) forward over
the frames a recording holds, taking a joint-frame as a measurement only where the live filter was
confident in it (its recorded variance below ``confident_var``), then smooths backwards, so that a
track's first frames and a hidden joint are filled from the frames around them (before *and* after).
Vectorised over the ``3 J`` coordinates; one step per frame.
"""

from __future__ import annotations

import numpy as np

from edge.pipeline.kalman import process_noise, transition

CONFIDENT_VAR = 0.05**2  # m^2: a live-filtered joint less certain than 5 cm is not used as a measurement
UNKNOWN_VAR = 1e4  # m^2: the prior of a coordinate nothing has measured yet


def rts_smooth(times: np.ndarray, positions: np.ndarray, measured: np.ndarray, measurement_std: float = 0.01,
               process_std: float = 30.0) -> tuple[np.ndarray, np.ndarray]:
    """``times`` [T], ``positions`` [T, J, 3], ``measured`` [T, J] bool -> (smoothed positions [T, J, 3],
    their variance [T, J], the mean over the axes). A joint with no measurement at all keeps UNKNOWN_VAR."""
    t_count, j = measured.shape
    z = positions.reshape(t_count, 3 * j).astype(np.float64)
    use = np.repeat(measured, 3, axis=1)
    r = measurement_std**2
    x = np.zeros((3 * j, 2))
    P = np.zeros((3 * j, 2, 2))
    P[:, 0, 0], P[:, 1, 1] = UNKNOWN_VAR, 1.0
    xs_f, Ps_f, Fs, Qs = (np.zeros((t_count, 3 * j, 2)), np.zeros((t_count, 3 * j, 2, 2)),
                          np.zeros((t_count, 2, 2)), np.zeros((t_count, 2, 2)))
    for k in range(t_count):
        if k:
            dt = max(times[k] - times[k - 1], 1e-6)
            F, Q = transition(dt, 2), process_noise(dt, 2, process_std**2)
            x = x @ F.T
            P = F @ P @ F.T + Q
            Fs[k], Qs[k] = F, Q
        u = use[k]
        if u.any():
            s = P[u, 0, 0] + r
            gain = P[u, :, 0] / s[:, None]
            x[u] += gain * (z[k, u] - x[u, 0])[:, None]
            P[u] -= gain[:, :, None] * P[u, 0, :][:, None, :]
        xs_f[k], Ps_f[k] = x, P
    xs, Ps = xs_f.copy(), Ps_f.copy()
    for k in range(t_count - 2, -1, -1):
        F, Q = Fs[k + 1], Qs[k + 1]
        P_pred = F @ Ps_f[k] @ F.T + Q  # [3J, 2, 2]
        C = Ps_f[k] @ F.T @ np.linalg.inv(P_pred)
        xs[k] = xs_f[k] + np.einsum("nab,nb->na", C, xs[k + 1] - xs_f[k] @ F.T)
        Ps[k] = Ps_f[k] + C @ (Ps[k + 1] - P_pred) @ np.swapaxes(C, -1, -2)
    smoothed = xs[:, :, 0].reshape(t_count, j, 3).astype(np.float32)
    variance = Ps[:, :, 0, 0].reshape(t_count, j, 3).mean(-1).astype(np.float32)
    return smoothed, variance
