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

from edge.config import FilterSection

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
    """The state lies component-major (``_x`` [order, 3J], ``_P`` [order, order, 3J]) so that every step is a
    few operations on contiguous rows; ``x`` and ``P`` are filterpy's per-coordinate views of it."""

    def __init__(self, joints: int, cfg: FilterSection):
        self.joints, self.cfg = joints, cfg
        self.order = 2 if cfg.motion_model == "constant_velocity" else 3
        self.r = cfg.measurement_std**2
        self._r = np.full(3 * joints, self.r)  # the measurement variance when a frame gives none
        self._x: np.ndarray | None = None  # [order, 3J]
        self._P: np.ndarray | None = None  # [order, order, 3J]
        self.t: float | None = None
        self.seen = np.zeros(joints, bool)
        self.rejections = np.zeros(joints, int)

    @property
    def x(self) -> np.ndarray | None:
        """[3J, order]: each coordinate's state (a view)."""
        return None if self._x is None else self._x.T

    @property
    def P(self) -> np.ndarray | None:
        """[3J, order, order]: each coordinate's covariance (a view)."""
        return None if self._P is None else self._P.transpose(2, 0, 1)

    def _reset_coords(self, coords: np.ndarray, z: np.ndarray, pos_var: np.ndarray) -> None:
        self._x[:, coords] = 0.0
        self._x[0, coords] = z
        self._P[:, :, coords] = 0.0
        self._P[0, 0, coords] = pos_var
        self._P[1, 1, coords] = INITIAL_VELOCITY_VAR
        if self.order == 3:
            self._P[2, 2, coords] = INITIAL_ACCEL_VAR

    def step(self, t: float, positions: np.ndarray, valid: np.ndarray, measurement_var: np.ndarray | None = None
             ) -> FilterOutput:
        """One capture: ``positions`` [J, 3], ``valid`` [J] bool, optional per-joint variances [J] (m^2)."""
        j = self.joints
        valid = valid.astype(bool) & np.isfinite(positions).all(axis=1)
        z = positions.reshape(-1).astype(np.float64)
        r = self._r if measurement_var is None else np.repeat(np.maximum(measurement_var, 1e-8), 3)
        outliers, reinit = np.zeros(j, bool), np.zeros(j, bool)
        if self._x is None:
            if not valid.any():
                return FilterOutput(np.full((j, 3), np.nan), np.full(j, np.inf), outliers, reinit)
            centroid = positions[valid].mean(axis=0)
            start = np.where(valid[:, None], positions, centroid[None, :]).reshape(-1)
            self._x = np.zeros((self.order, 3 * j))
            self._P = np.zeros((self.order, self.order, 3 * j))
            self._reset_coords(np.arange(3 * j), start, np.where(np.repeat(valid, 3), r, UNSEEN_POSITION_VAR))
            self.seen = valid.copy()
            self.t = t
            return self._output(outliers, reinit)

        dt = max(t - self.t, 1e-6)
        self.t = t
        Q = process_noise(dt, self.order, self.cfg.process_std**2)
        x, P = self._x, self._P
        if self.order == 2:  # F P F^T + Q written out for F = [[1, dt], [0, 1]]: the same numbers, fewer calls
            x[0] += dt * x[1]
            P[0, 0] += dt * (P[0, 1] + P[1, 0] + dt * P[1, 1])
            P[0, 1] += dt * P[1, 1]
            P[1, 0] += dt * P[1, 1]
            P += Q[:, :, None]
        else:
            F = transition(dt, self.order)
            self._x = x = F @ x
            self._P = P = np.einsum("ab,bcn,dc->adn", F, P, F) + Q[:, :, None]

        first = valid & ~self.seen  # first measurement of a joint: take it as it is
        if first.any():
            coords = np.flatnonzero(np.repeat(first, 3))
            self._reset_coords(coords, z[coords], r[coords])
            self.seen |= first
            measured = valid & ~first
        else:
            measured = valid
        if measured.any():
            y = z - x[0]
            s = P[0, 0] + r
            d2 = (y * y / s).reshape(j, 3).sum(axis=1)
            gate = measured & (d2 > self.cfg.gate_sigma**2)
            if gate.any():
                self.rejections = np.where(gate, self.rejections + 1, np.where(measured, 0, self.rejections))
                reinit = gate & (self.rejections >= self.cfg.reinit_after)
                outliers = gate & ~reinit
                if reinit.any():
                    coords = np.flatnonzero(np.repeat(reinit, 3))
                    self._reset_coords(coords, z[coords], r[coords])
                    self.rejections[reinit] = 0
                use = np.repeat(measured & ~gate, 3)
            else:
                self.rejections[measured] = 0
                use = np.repeat(measured, 3)
            # the update on every coordinate at once, with a gain of zero where nothing is measured (no
            # fancy indexing: a frame costs a fixed, small number of array operations)
            K = P[:, 0] * (use / s)  # [order, 3J]
            x += K * np.where(use, y, 0.0)
            P -= K[:, None, :] * P[0][None, :, :]
        return self._output(outliers, reinit)

    def _output(self, outliers, reinit) -> FilterOutput:
        pos = self._x[0].reshape(self.joints, 3)
        var = self._P[0, 0].reshape(self.joints, 3).mean(axis=1)
        return FilterOutput(pos.astype(np.float32), var.astype(np.float32), outliers, reinit)
