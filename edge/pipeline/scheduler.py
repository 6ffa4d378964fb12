"""Who is predicted when: each track's prediction state and rate, owned here and nowhere else.

Per track it keeps when its next prediction is due (local monotonic clock), the stamp of the newest
frame its last prediction used (a stalled input gets no repeated predictions from stale data) and
that prediction's hypotheses (for warm starts). It hears of the track table's changes as events
(:meth:`on_track_event`): a reset forgets the last prediction, an expiry forgets the track.

Rate: a fixed schedule per track; a slow prediction is made up by starting the next at once, and
beyond one period behind, the schedule restarts from now (never a queue of stale work). Of the tracks
due now, the least recently predicted goes first. While the model keeps up, a call holds one track per
model process (``per_call``: one, or the pool's processes, :mod:`edge.runtime.pool`): with one process, tracks that
appeared together drift apart by one call each, and each prediction waits for one call, not for
everyone's. With a pool of ``n`` processes and more tracks than processes, the due track is joined by the
tracks due soonest within half a period (``PAIR_S``), up to ``n``: the pool then gives each process whole
tracks (no track's hypotheses are split, no envelope is joined in the caller) and the call is one per ``n``
tracks, where a call of one track cut into ``n`` shards waits for the slowest shard of every track. A track
taken early keeps its own schedule (its next prediction is due a period after its due time), so the pairs
stay together and every track keeps its rate. ``per_call`` is the pool's size, not how many of its processes
serve now: while the pool's own fallback (:class:`~edge.runtime.threads.ThreadTuner`) has one process serving, a
pair is one process's two tracks (the same core-time as two calls; the due track waits for both). With more
than two processes, a call of fewer tracks than processes is cut by hypotheses. When it cannot keep up
(``keeping_up`` false), every track is overdue and they are served in turn, up to ``max_batch`` per call:
all get the same reduced rate, none starves, and each prediction still uses the newest window, so latency
stays bounded (one call) instead of growing.
"""

from __future__ import annotations

import collections
import threading
from dataclasses import dataclass, field

import numpy as np

from edge.pipeline.predict_stage import PredictionJob, PredictionResult


@dataclass
class _TrackState:
    next_due: float = 0.0  # 0: never predicted
    previous: np.ndarray | None = None  # the last prediction's hypotheses (model frame)
    previous_stamp: float | None = None  # capture stamp of the newest frame it used
    last: float = 0.0  # local monotonic time of its last prediction (0: never)
    recent: collections.deque = field(default_factory=lambda: collections.deque(maxlen=11))  # last predictions' times
    stalled: bool = False  # no frame newer than its last prediction's for max(2 periods, 0.5 s): input stopped


class PredictionScheduler:
    PAIR_S = 0.5  # a track due within this fraction of a period joins the due one's call (``per_call`` > 1)

    def __init__(self, rate_hz: float, max_batch: int, model_rate: float):
        self.period = 1.0 / rate_hz
        self.max_batch = max_batch
        self.step = 1.0 / model_rate
        self._state: dict[str, _TrackState] = {}
        self._lock = threading.Lock()
        self.keeping_up = True  # every track with input predicted at 90% of the rate or more (its last 11)
        self.last_call_s = 0.0  # how long the last model call took (PredictionResult.compute_s)

    def on_track_event(self, event: str, track_id: str) -> None:
        with self._lock:
            if event == "appeared":
                self._state[track_id] = _TrackState()
            elif event == "expired":
                self._state.pop(track_id, None)
            elif event == "reset" and track_id in self._state:
                s = self._state[track_id]
                s.previous, s.previous_stamp = None, None
                s.recent.clear()  # a gap in its input is not the model falling behind

    def due(self, now: float, ready: dict[str, float], per_call: int = 1) -> list[str]:
        """Of the ready tracks (id -> newest stamp), those to predict now: the due ones least recently predicted
        first, then (``per_call`` > 1, see the module's docstring) partners soonest due first; never more than
        ``max_batch``."""
        with self._lock:
            due, soon, live = {}, [], 0
            for k, newest in ready.items():
                s = self._state.get(k)  # None: expired since the table was read
                if s is None:
                    continue
                fresh = s.previous_stamp is None or newest > s.previous_stamp
                # no frame for a while: its input stopped (or the ingest is behind; the filter resets after 0.5 s)
                s.stalled = not fresh and now - s.last > max(2 * self.period, 0.5)
                live += not s.stalled
                if s.next_due <= now and fresh:
                    due[k] = s.last
                elif per_call > 1 and fresh and s.next_due <= now + self.PAIR_S * self.period:
                    soon.append((s.next_due, k))
            order = sorted(due, key=due.__getitem__)
            if not self.keeping_up:
                return order[:self.max_batch]
            if not order or per_call <= 1 or live <= per_call:  # a track whose input stopped pairs with no one
                return order[:1]
            return (order + [k for _, k in sorted(soon)])[:min(per_call, self.max_batch)]

    def slack(self, now: float, due: list[str]) -> float:
        """Seconds until any track other than ``due`` is next due (0 for one never predicted; inf if none):
        what a round may spend waiting for a fresh frame without delaying someone else's prediction."""
        with self._lock:
            others = [s.next_due for k, s in self._state.items() if k not in due and not s.stalled]
        return max(0.0, min(others) - now) if others else float("inf")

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
        with self._lock:
            if results:
                self.last_call_s = results[0].compute_s
            for r in results:
                s = self._state.get(r.track_id)
                if s is None:  # expired while it was being predicted
                    continue
                nxt = s.next_due + self.period
                s.next_due = (nxt if nxt > done - self.period else done) if s.next_due else done + self.period
                s.previous, s.previous_stamp, s.last = r.model_frame, r.stamp, done
                s.recent.append(done)
            slow = unsure = False
            for s in self._state.values():  # a track whose frames stopped is not a sign of being behind
                if not s.recent or s.stalled:
                    continue
                waiting = done - s.recent[-1]
                if waiting > 2 * self.period:  # starved now
                    slow = True
                elif len(s.recent) >= 4:  # its rate over its last (up to 11) predictions, waiting included
                    span = s.recent[-1] - s.recent[0] + max(0.0, waiting - self.period)
                    slow |= (len(s.recent) - 1) / span < 0.9 / self.period
                else:  # too few predictions to say (one just made says nothing of its rate)
                    unsure = True
            # the verdict changes on evidence only: right after a round that served everyone behind, no track is
            # waiting, and taking that for keeping up made the next round a pair, two tracks ahead of the others
            self.keeping_up = not slow and (self.keeping_up or not unsure)
