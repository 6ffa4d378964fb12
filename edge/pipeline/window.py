"""Stage 3: a track's recent filtered motion, resampled to the model's rate on demand.

Frames arrive at any rate (30-240 Hz, jittered) stamped with their capture time. ``window()``
interpolates the ``observed`` frames the model needs at the model's spacing, ending exactly at the
newest frame, so a prediction is never older than the newest frame it was made from.
"""

from __future__ import annotations

import numpy as np

from edge.model.motion import resample_at


class MotionHistory:
    """Capture times and filtered positions of one track, oldest first, in a compacting buffer."""

    def __init__(self, joints: int, observed: int, rate: float, capacity: int = 1024, retain_s: float = 0.0):
        self.observed, self.rate = observed, rate
        self.span = (observed - 1) / rate  # seconds a window covers
        self.retain = max(1.5 * self.span + 0.1, retain_s)  # seconds kept (the self-scorer's truth needs a horizon)
        self.times = np.zeros(capacity)
        self.frames = np.zeros((capacity, joints, 3), np.float32)
        self.n = 0

    def clear(self) -> None:
        self.n = 0

    @property
    def newest(self) -> float | None:
        return float(self.times[self.n - 1]) if self.n else None

    def latest(self) -> np.ndarray:
        """The newest frame ``[J, 3]`` (a view: copy it to keep it)."""
        return self.frames[self.n - 1]

    def push(self, t: float, positions: np.ndarray) -> None:
        if self.n == len(self.times):  # drop what no window needs any more, or grow if everything is needed
            keep_from = int(np.searchsorted(self.times[: self.n], t - self.retain))
            if keep_from < self.n // 4:
                self.times = np.concatenate([self.times, np.zeros_like(self.times)])
                self.frames = np.concatenate([self.frames, np.zeros_like(self.frames)])
            else:
                m = self.n - keep_from
                self.times[:m] = self.times[keep_from:self.n]
                self.frames[:m] = self.frames[keep_from:self.n]
                self.n = m
        self.times[self.n] = t
        self.frames[self.n] = positions
        self.n += 1

    def ready(self) -> bool:
        return self.n >= 2 and self.times[self.n - 1] - self.times[0] >= self.span - 1e-9

    def between(self, query: np.ndarray) -> np.ndarray | None:
        """Frames interpolated at the increasing capture times ``query`` if the history spans them, else None."""
        if self.n < 2 or query[0] < self.times[0] or query[-1] > self.times[self.n - 1]:
            return None
        return resample_at(self.times[: self.n], self.frames[: self.n], query)

    def window(self) -> tuple[float, np.ndarray]:
        """(capture time of the newest frame, ``[observed, J, 3]`` frames at the model's rate ending there)."""
        if not self.ready():
            raise ValueError("not enough history for a window")
        end = self.times[self.n - 1]
        query = end - (self.observed - 1 - np.arange(self.observed)) / self.rate
        return float(end), resample_at(self.times[: self.n], self.frames[: self.n], query)
