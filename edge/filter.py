"""Stage 2: a Kalman filter per track that smooths the skeleton and fills missing joints.

Each joint coordinate is an independent constant-velocity (or constant-acceleration) process that
shares the transition ``F(dt)`` and the process noise ``Q(dt)`` (filterpy's discrete white-noise
model, ``filterpy.common.Q_discrete_white_noise``, in closed form because dt changes every frame),
so the ``3 J`` filters run together as one vectorised update — exactly the equations of
``filterpy.kalman.KalmanFilter`` for each coordinate (``tests/test_filter.py`` checks both). Missing joints
are predict-only (their variance grows); a measurement further than ``gate_sigma`` (Mahalanobis,
over the joint's three axes) is rejected as an outlier, and a joint rejected ``reinit_after`` times
in a row is re-initialised on its measurement (the person really moved; the filter was wrong).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import FilterSection

INITIAL_VELOCITY_VAR = 1.0  # (m/s)^2
INITIAL_ACCEL_VAR = 100.0  # (m/s^2)^2
UNSEEN_POSITION_VAR = 1.0  # m^2: a joint never measured is placed at the centroid with this variance


def transition(dt: float, order: int) -> np.ndarray:
    if order == 2:
        return np.array([[1.0, dt], [0.0, 1.0]])
    return np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])


def process_noise(dt: float, order: int, var: float) -> np.ndarray:
    """filterpy's ``Q_discrete_white_noise(dim=order, dt=dt, var=var)`` without its per-call overhead."""
    if order == 2:
        q = [[0.25 * dt**4, 0.5 * dt**3], [0.5 * dt**3, dt**2]]
    else:
        q = [[0.25 * dt**4, 0.5 * dt**3, 0.5 * dt**2], [0.5 * dt**3, dt**2, dt], [0.5 * dt**2, dt, 1.0]]
    return np.array(q) * var


@dataclass
class FilterOutput:
    positions: np.ndarray  # [J, 3] filtered
    variance: np.ndarray  # [J] position variance (mean over the axes), m^2
    outliers: np.ndarray  # [J] bool: measurement rejected by the gate this frame
    reinitialised: np.ndarray  # [J] bool


class JointFilter:
    def __init__(self, joints: int, cfg: FilterSection):
        self.joints, self.cfg = joints, cfg
        self.order = 2 if cfg.motion_model == "constant_velocity" else 3
        self.r = cfg.measurement_std**2
        self.x: np.ndarray | None = None  # [3J, order]
        self.P: np.ndarray | None = None  # [3J, order, order]
        self.t: float | None = None
        self.seen = np.zeros(joints, bool)
        self.rejections = np.zeros(joints, int)

    def _initial_cov(self, pos_var: np.ndarray) -> np.ndarray:
        n = len(pos_var)
        P = np.zeros((n, self.order, self.order))
        P[:, 0, 0] = pos_var
        P[:, 1, 1] = INITIAL_VELOCITY_VAR
        if self.order == 3:
            P[:, 2, 2] = INITIAL_ACCEL_VAR
        return P

    def _reset_coords(self, coords: np.ndarray, z: np.ndarray, pos_var: np.ndarray) -> None:
        self.x[coords] = 0.0
        self.x[coords, 0] = z
        self.P[coords] = self._initial_cov(pos_var)

    def step(self, t: float, positions: np.ndarray, valid: np.ndarray, measurement_var: np.ndarray | None = None
             ) -> FilterOutput:
        """One capture: ``positions`` [J, 3], ``valid`` [J] bool, optional per-joint variances [J] (m^2)."""
        j = self.joints
        valid = valid.astype(bool) & np.isfinite(positions).all(axis=1)
        z = positions.reshape(-1).astype(np.float64)
        r = np.full(3 * j, self.r) if measurement_var is None else np.repeat(np.maximum(measurement_var, 1e-8), 3)
        outliers = np.zeros(j, bool)
        reinit = np.zeros(j, bool)
        if self.x is None:
            if not valid.any():
                return FilterOutput(np.full((j, 3), np.nan), np.full(j, np.inf), outliers, reinit)
            centroid = positions[valid].mean(axis=0)
            start = np.where(valid[:, None], positions, centroid[None, :]).reshape(-1)
            self.x = np.zeros((3 * j, self.order))
            self.P = np.zeros((3 * j, self.order, self.order))
            self._reset_coords(np.arange(3 * j), start, np.where(np.repeat(valid, 3), r, UNSEEN_POSITION_VAR))
            self.seen = valid.copy()
            self.t = t
            return self._output(outliers, reinit)

        dt = max(t - self.t, 1e-6)
        self.t = t
        Q = process_noise(dt, self.order, self.cfg.process_std**2)
        if self.order == 2:  # F P F^T + Q written out for F = [[1, dt], [0, 1]]: the same numbers, fewer calls
            x, P = self.x, self.P
            x[:, 0] += dt * x[:, 1]
            P[:, 0, 0] += dt * (P[:, 0, 1] + P[:, 1, 0] + dt * P[:, 1, 1])
            P[:, 0, 1] += dt * P[:, 1, 1]
            P[:, 1, 0] += dt * P[:, 1, 1]
            P += Q
        else:
            F = transition(dt, self.order)
            self.x = self.x @ F.T
            self.P = F @ self.P @ F.T + Q

        first = valid & ~self.seen  # first measurement of a joint: take it as it is
        if first.any():
            coords = np.flatnonzero(np.repeat(first, 3))
            self._reset_coords(coords, z[coords], r[coords])
            self.seen |= first
        measured = valid & ~first
        if measured.any():
            y = z - self.x[:, 0]
            s = self.P[:, 0, 0] + r
            d2 = (y * y / s).reshape(j, 3).sum(axis=1)
            gate = measured & (d2 > self.cfg.gate_sigma**2)
            self.rejections = np.where(gate, self.rejections + 1, np.where(measured, 0, self.rejections))
            reinit = gate & (self.rejections >= self.cfg.reinit_after)
            outliers = gate & ~reinit
            if reinit.any():
                coords = np.flatnonzero(np.repeat(reinit, 3))
                self._reset_coords(coords, z[coords], r[coords])
                self.rejections[reinit] = 0
            # the update on every coordinate at once, with a gain of zero where nothing is measured (no
            # fancy indexing: a frame costs a fixed, small number of array operations)
            use = np.repeat(measured & ~gate, 3)
            K = self.P[:, :, 0] * (use / s)[:, None]  # [3J, order]
            self.x += K * np.where(use, y, 0.0)[:, None]
            self.P -= K[:, :, None] * self.P[:, 0, None, :]
        return self._output(outliers, reinit)

    def _output(self, outliers, reinit) -> FilterOutput:
        pos = self.x[:, 0].reshape(self.joints, 3)
        var = self.P[:, 0, 0].reshape(self.joints, 3).mean(axis=1)
        return FilterOutput(pos.astype(np.float32), var.astype(np.float32), outliers, reinit)
