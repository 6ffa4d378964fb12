"""The predictor's figures: counters, faults by kind, rates, latency percentiles; status line and JSON.

A fault is logged (WARNING, with what was wrong) the first time its kind is seen for a track; every
occurrence is counted. Thread-safe: stages report from their own threads.
"""

from __future__ import annotations

import collections
import logging
import threading
import time

import numpy as np

from . import messages

log = logging.getLogger(__name__)


class Status:
    def __init__(self, target_rate_hz: float, window_s: float = 10.0):
        self.target_rate_hz = target_rate_hz
        self.window_s = window_s
        self.started = time.time()
        self.frames_received = 0
        self.frames_accepted = 0
        self.predictions = 0
        self.faults: collections.Counter[str] = collections.Counter()
        self.active_tracks = 0
        self.keeping_up = True
        self.recorder_dropped = 0
        self._logged: set[tuple[str, str | None]] = set()
        self._accepted_times: collections.deque[float] = collections.deque()
        self._predicted: collections.deque[tuple[float, float]] = collections.deque()  # (time, latency s)
        self._compute: collections.deque[tuple[float, float]] = collections.deque()
        self._lock = threading.Lock()

    def fault(self, kind: str, detail: str, track: str | None = None) -> None:
        with self._lock:
            self.faults[kind] += 1
            first = (kind, track) not in self._logged
            if first:
                self._logged.add((kind, track))
        if first:
            log.warning("fault %s%s: %s (further %s faults are counted in the status, not logged)", kind,
                        f" on track {track}" if track else "", detail, kind)

    def received(self, n: int = 1) -> None:
        with self._lock:
            self.frames_received += n

    def accepted(self, now: float) -> None:
        with self._lock:
            self.frames_accepted += 1
            self._accepted_times.append(now)

    def predicted(self, now: float, latency_s: float) -> None:
        with self._lock:
            self.predictions += 1
            self._predicted.append((now, latency_s))

    def computed(self, now: float, seconds: float) -> None:
        with self._lock:
            self._compute.append((now, seconds))

    def _trim(self, now: float) -> None:
        edge = now - self.window_s
        while self._accepted_times and self._accepted_times[0] < edge:
            self._accepted_times.popleft()
        for dq in (self._predicted, self._compute):
            while dq and dq[0][0] < edge:
                dq.popleft()

    def snapshot(self, now: float | None = None) -> dict:
        now = time.time() if now is None else now
        with self._lock:
            self._trim(now)
            span = min(self.window_s, max(now - self.started, 1e-3))
            lat = np.array([x[1] for x in self._predicted]) * 1e3
            comp = np.array([x[1] for x in self._compute]) * 1e3
            return {
                "input_rate_hz": len(self._accepted_times) / span,
                "predictions_per_s": len(self._predicted) / span,
                "target_rate_hz": self.target_rate_hz,
                "keeping_up": bool(self.keeping_up),
                "latency_p50_ms": float(np.percentile(lat, 50)) if len(lat) else float("nan"),
                "latency_p99_ms": float(np.percentile(lat, 99)) if len(lat) else float("nan"),
                "compute_p50_ms": float(np.percentile(comp, 50)) if len(comp) else float("nan"),
                "active_tracks": self.active_tracks,
                "frames_received": self.frames_received,
                "frames_accepted": self.frames_accepted,
                "predictions_published": self.predictions,
                "faults": dict(self.faults),
                "recorder_dropped": self.recorder_dropped,
                "uptime_s": now - self.started,
            }

    @staticmethod
    def line(s: dict) -> str:
        faults = " ".join(f"{k}={v}" for k, v in sorted(s["faults"].items())) or "none"
        return (f"in {s['input_rate_hz']:6.1f} Hz | pred {s['predictions_per_s']:5.1f}/s"
                f"{'' if s['keeping_up'] else ' (BEHIND)'} | latency p50 {s['latency_p50_ms']:5.1f} ms "
                f"p99 {s['latency_p99_ms']:5.1f} ms | tracks {s['active_tracks']} | faults {faults}")

    @staticmethod
    def message(s: dict, t: float, frame_id: str):
        return messages.msg_class(messages.PREDICTOR_STATUS)(
            header=messages.header(t, frame_id), input_rate_hz=s["input_rate_hz"],
            predictions_per_s=s["predictions_per_s"], target_rate_hz=s["target_rate_hz"],
            keeping_up=s["keeping_up"], latency_p50_ms=s["latency_p50_ms"], latency_p99_ms=s["latency_p99_ms"],
            compute_p50_ms=s["compute_p50_ms"], active_tracks=s["active_tracks"],
            frames_received=s["frames_received"], frames_accepted=s["frames_accepted"],
            predictions_published=s["predictions_published"], fault_kinds=list(s["faults"]),
            fault_counts=np.array(list(s["faults"].values()), np.uint64))
