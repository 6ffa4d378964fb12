"""The published envelope (mean and radius of the hypotheses) and its online recalibration.

With a calibrated checkpoint (``trainer calibrate``), the radius is the split-conformal one
(:mod:`edge.model.calibration`) times a multiplier per future frame that adapts to the cell: every
prediction's truth arrives a horizon later (:mod:`edge.pipeline.self_score`), and each scored prediction moves the
log-multiplier of each future frame by ``rate * (miss - (1 - coverage))``, where ``miss`` is the
fraction of the true joint positions outside the radius that was published (``joint``), or 1 if any
joint was (``body``). This is online quantile tracking, the adaptive conformal inference of Gibbs &
Candes (NeurIPS 2021) run on the radius itself (Angelopoulos, Candes & Tibshirani, "Conformal PID
control", NeurIPS 2023): whatever the cell's distribution, the long-run miss rate goes to
``1 - coverage``. Without a calibration the radius is the one holding 90% of the hypotheses (no
guarantee about the truth), and no adaptation runs.

The multiplier is this object's state, behind its own lock: the predict stage reads it, the scorer
feeds it, neither writes into the other.
"""

from __future__ import annotations

import threading

import numpy as np

from edge.model.calibration import Calibration, spread

MAX_LOG_MULTIPLIER = np.log(20.0)  # the adaptation never takes the radius beyond 20x or below 1/20 of its fit


class Envelope:
    def __init__(self, calibration: Calibration | None, frames: int, mode: str = "joint", online: bool = True,
                 rate: float = 0.03, initial_scale: float = 1.0):
        self.calibration, self.mode, self.rate = calibration, mode, rate
        self.online = online and calibration is not None
        self.coverage = calibration.coverage if calibration else None
        self._log = np.full(frames, np.log(initial_scale), np.float64)
        self._lock = threading.Lock()
        self.updates = 0

    @property
    def guarantee(self) -> str:
        """What the radius promises, as the prediction message states it."""
        if self.calibration is None:
            return "hypotheses 0.90 (uncalibrated: 90% of the hypotheses, no promise about the truth)"
        return (f"{self.mode} {self.calibration.coverage:.2f} (conformal{', adapted online' if self.online else ''}: "
                f"{'each true joint position' if self.mode == 'joint' else 'the whole body'} inside with this "
                f"probability)")

    def multiplier(self) -> np.ndarray:
        with self._lock:
            return np.exp(self._log)

    def __call__(self, hypotheses: np.ndarray, observed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``[B, K, F, J, 3]`` (and the ``[B, H, J, 3]`` observed windows) -> (mean ``[B, F, J, 3]``, radius
        ``[B, F, J]``)."""
        return self.of_spread(*spread(hypotheses), observed)

    def of_spread(self, mean: np.ndarray, spread_: np.ndarray,
                  observed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The same from the hypotheses' mean and spread (:func:`~edge.model.calibration.spread`), computed where
        the hypotheses were (the model's process), and the observed windows (the calibration's motion term;
        without them, none)."""
        if self.calibration is None:
            return mean, spread_
        return mean, self.calibration.radius(spread_, self.mode, self.multiplier().astype(np.float32), observed)

    def inside(self, mean: np.ndarray, radius: np.ndarray, truth: np.ndarray) -> np.ndarray:
        """``[F, J]``: which true joint positions lie in the ball."""
        return np.linalg.norm(truth - mean, axis=-1) <= radius

    def miss(self, inside: np.ndarray) -> np.ndarray:
        """``[F]`` the miss of one scored prediction, as the guarantee counts it."""
        return 1.0 - (inside.all(-1) if self.mode == "body" else inside.mean(-1))

    def update(self, miss: np.ndarray) -> None:
        """One scored prediction's ``[F]`` misses (see the module's docstring)."""
        if not self.online:
            return
        with self._lock:
            self._log += self.rate * (np.asarray(miss, np.float64) - (1.0 - self.coverage))
            np.clip(self._log, -MAX_LOG_MULTIPLIER, MAX_LOG_MULTIPLIER, out=self._log)
            self.updates += 1

    def state(self, step_s: float) -> dict:
        """For the status: the mode, the promise and the multiplier at 0.5/1/1.5/2 s."""
        m = self.multiplier()
        at = {s: int(round(s / step_s)) - 1 for s in (0.5, 1.0, 1.5, 2.0)}
        return {"mode": self.mode if self.calibration else "hypotheses", "coverage_target": self.coverage,
                "online": self.online, "updates": self.updates,
                "multiplier": {f"{s:g}s": round(float(m[i]), 4) for s, i in at.items() if 0 <= i < len(m)}}
