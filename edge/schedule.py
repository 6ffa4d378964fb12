"""Who is predicted when: each track's prediction state and rate, owned here and nowhere else.

Per track it keeps when its next prediction is due (local monotonic clock), the stamp of the newest
frame its last prediction used (a stalled input gets no repeated predictions from stale data) and
that prediction's hypotheses (for warm starts). It hears of the track table's changes as events
(:meth:`on_track_event`): a reset forgets the last prediction, an expiry forgets the track.

Rate: a fixed schedule per track; a slow prediction is made up by starting the next at once, and
beyond one period behind, the schedule restarts from now (never a queue of stale work). Tracks due
within half a period are batched into one model call.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from .predict import PredictionJob, PredictionResult


@dataclass
class _TrackState:
    next_due: float = 0.0  # 0: never predicted
    previous: np.ndarray | None = None  # the last prediction's hypotheses (model frame)
    previous_stamp: float | None = None  # capture stamp of the newest frame it used


class PredictionScheduler:
    def __init__(self, rate_hz: float, max_batch: int, model_rate: float):
        self.period = 1.0 / rate_hz
        self.max_batch = max_batch
        self.step = 1.0 / model_rate
        self._state: dict[str, _TrackState] = {}
        self._lock = threading.Lock()
        self._behind_since: float | None = None
        self.keeping_up = True

    def on_track_event(self, event: str, track_id: str) -> None:
        with self._lock:
            if event == "appeared":
                self._state[track_id] = _TrackState()
            elif event == "expired":
                self._state.pop(track_id, None)
            elif event == "reset" and track_id in self._state:
                s = self._state[track_id]
                s.previous, s.previous_stamp = None, None

    def due(self, now: float, ready: dict[str, float]) -> list[str]:
        """Of the ready tracks (id -> newest stamp), those to predict now, most overdue first."""
        with self._lock:
            fresh = {}
            for k, newest in ready.items():
                s = self._state.get(k)  # None: expired since the table was read
                if s is not None and (s.previous_stamp is None or newest > s.previous_stamp):
                    fresh[k] = s.next_due
            if not any(d <= now for d in fresh.values()):
                return []
            due = sorted((k for k, d in fresh.items() if d <= now + 0.5 * self.period), key=fresh.__getitem__)
            return due[: self.max_batch]

    def jobs(self, windows: dict[str, tuple[float, np.ndarray]]) -> list[PredictionJob]:
        with self._lock:
            out = []
            for k, (stamp, window) in windows.items():
                s = self._state.get(k) or _TrackState()
                shift = int(round((stamp - s.previous_stamp) / self.step)) if s.previous_stamp is not None else 0
                out.append(PredictionJob(k, stamp, window, s.previous, shift))
            return out

    def finished(self, results: list[PredictionResult], done: float) -> None:
        """Book the predictions made (``done``: local monotonic time when they were)."""
        late = False
        with self._lock:
            for r in results:
                s = self._state.get(r.track_id)
                if s is None:  # expired while it was being predicted
                    continue
                late |= done > s.next_due + self.period
                nxt = s.next_due + self.period
                s.next_due = (nxt if nxt > done - self.period else done) if s.next_due else done + self.period
                s.previous, s.previous_stamp = r.model_frame, r.stamp
            self._behind_since = (self._behind_since or done) if late else None
            self.keeping_up = self._behind_since is None or done - self._behind_since < 1.0
