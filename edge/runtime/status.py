"""The predictor's figures: counters, faults by kind, rates, latency percentiles; status line and JSON.

Faults are counted every time and logged sparingly: the first of a kind at once, then at most one line
per kind every ``fault_log_period_s`` that says how many more there were (an attacker who invents a
new track id per message cannot flood the log). Untrusted text reaches the log escaped only.
Thread-safe: stages report from their own threads.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import threading
import time

import numpy as np

from edge.pipeline.envelope import level_text
from edge.types import escape

log = logging.getLogger(__name__)


def _track_rates(predicted) -> dict[str, float]:
    """Predictions per second of each track from (time, latency, track) records: (n - 1) over the time from its
    first to its last (a track that came or went in the window is not diluted); tracks with one are left out."""
    times: dict[str, list[float]] = collections.defaultdict(list)
    for t, _, track in predicted:
        times[track].append(t)
    return {k: (len(v) - 1) / (v[-1] - v[0]) for k, v in times.items() if len(v) > 1 and v[-1] > v[0]}


def _figure(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


class Status:
    def __init__(self, target_rate_hz: float, window_s: float = 10.0, fault_log_period_s: float = 60.0):
        self.target_rate_hz = target_rate_hz
        self.window_s = window_s
        self.fault_log_period_s = fault_log_period_s
        self.started = time.time()
        self.frames_received = 0
        self.frames_accepted = 0
        self.predictions = 0
        self.faults: collections.Counter[str] = collections.Counter()
        self._fault_logged: dict[str, float] = {}  # kind -> monotonic time of its last log line
        self._fault_unlogged: collections.Counter[str] = collections.Counter()  # counted since that line
        self._fault_last: dict[str, str] = {}  # kind -> the latest unlogged detail
        self._accepted_times: collections.deque[float] = collections.deque()
        self._predicted: collections.deque[tuple[float, float, str]] = collections.deque()  # (time, latency s, track)
        self._compute: collections.deque[tuple[float, float, int]] = collections.deque()  # (time, s, tracks)
        self._lock = threading.Lock()

    def fault(self, kind: str, detail: str, track: str | None = None) -> None:
        """Count a fault; ``detail`` is already escaped, ``track`` (as claimed by the key) is escaped here."""
        what = (f" on track {escape(track, 64)}" if track else "") + f": {detail}"
        now = time.monotonic()
        with self._lock:
            self.faults[kind] += 1
            last = self._fault_logged.get(kind)
            if last is not None and now - last < self.fault_log_period_s:
                self._fault_unlogged[kind] += 1
                self._fault_last[kind] = what
                return
            self._fault_logged[kind] = now
            more = self._fault_unlogged.pop(kind, 0)
            self._fault_last.pop(kind, None)
        if last is None:
            log.warning("fault %s%s (further %s faults are counted, and logged at most once a minute)", kind, what,
                        kind)
        else:
            log.warning("fault %s%s (%d more since the last %s line)", kind, what, more, kind)

    def flush_fault_log(self) -> None:
        """Log the counts of faults held back for longer than the period (called once a second)."""
        now = time.monotonic()
        lines = []
        with self._lock:
            for kind, n in list(self._fault_unlogged.items()):
                if now - self._fault_logged[kind] >= self.fault_log_period_s:
                    lines.append((kind, n, self._fault_last.pop(kind, "")))
                    del self._fault_unlogged[kind]
                    self._fault_logged[kind] = now
        for kind, n, what in lines:
            log.warning("fault %s: %d in the last %.0f s, the latest%s", kind, n, self.fault_log_period_s, what)

    def received(self, now: float, accepted: bool) -> None:
        with self._lock:
            self.frames_received += 1
            if accepted:
                self.frames_accepted += 1
                self._accepted_times.append(now)

    def predicted(self, now: float, latency_s: float, track_id: str = "") -> None:
        with self._lock:
            self.predictions += 1
            self._predicted.append((now, latency_s, track_id))

    def computed(self, now: float, seconds: float, tracks: int = 1) -> None:
        """One model call of ``seconds`` for ``tracks`` tracks."""
        with self._lock:
            self._compute.append((now, seconds, tracks))

    def _trim(self, now: float) -> None:
        edge = now - self.window_s
        while self._accepted_times and self._accepted_times[0] < edge:
            self._accepted_times.popleft()
        for dq in (self._predicted, self._compute):
            while dq and dq[0][0] < edge:
                dq.popleft()

    def snapshot(self, now: float | None = None, *, active_tracks: int = 0, keeping_up: bool = True,
                 publishers: int = 0, recording: dict | None = None) -> dict:
        """The figures as plain JSON values; a figure with no value (no prediction yet) is None."""
        now = time.time() if now is None else now
        with self._lock:
            self._trim(now)
            span = min(self.window_s, max(now - self.started, 1e-3))
            lat = np.array([x[1] for x in self._predicted]) * 1e3
            comp = np.array([x[1] for x in self._compute]) * 1e3
            rates = _track_rates(self._predicted)
            return {
                "input_rate_hz": len(self._accepted_times) / span,
                "predictions_per_s": len(self._predicted) / span,
                "target_rate_hz": self.target_rate_hz,
                "keeping_up": bool(keeping_up),
                "latency_p50_ms": _figure(np.percentile(lat, 50)) if len(lat) else None,
                "latency_p99_ms": _figure(np.percentile(lat, 99)) if len(lat) else None,
                "compute_p50_ms": _figure(np.percentile(comp, 50)) if len(comp) else None,
                "compute_p99_ms": _figure(np.percentile(comp, 99)) if len(comp) else None,
                "batch_tracks_mean": _figure(np.mean([x[2] for x in self._compute])) if comp.size else None,
                # per track: its predictions per second while it was predicted in the window; the slowest
                "track_rate_hz": rates,
                "achieved_rate_hz": min(rates.values()) if rates else None,
                "active_tracks": active_tracks,
                "frames_received": self.frames_received,
                "frames_accepted": self.frames_accepted,
                "predictions_published": self.predictions,
                "faults": dict(self.faults),
                "publishers": publishers,
                "recording": recording or {"state": "off", "error": None, "failed_since": None, "dropped": 0,
                                           "channels": 0, "files": 0},
                "uptime_s": now - self.started,
            }

    @staticmethod
    def json(s: dict) -> str:
        """Strict JSON (no NaN or Infinity, which strict parsers refuse)."""
        return json.dumps(s, allow_nan=False)

    @staticmethod
    def line(s: dict) -> str:
        def ms(x):
            return "  n/a" if x is None else f"{x:5.1f}"

        faults = " ".join(f"{k}={v}" for k, v in sorted(s["faults"].items())) or "none"
        rec = s["recording"]
        recording = {"ok": "rec ok", "off": "rec off"}.get(rec["state"], f"REC FAILED ({rec['error']})")
        if rec["dropped"]:
            recording += f" dropped {rec['dropped']}"
        each = s.get("achieved_rate_hz")
        per_track = "" if each is None or s["active_tracks"] < 2 else f" ({each:4.1f}/s each)"
        return (f"in {s['input_rate_hz']:6.1f} Hz | pred {s['predictions_per_s']:5.1f}/s{per_track}"
                f"{'' if s['keeping_up'] else ' (BEHIND)'} | latency p50 {ms(s['latency_p50_ms'])} ms "
                f"p99 {ms(s['latency_p99_ms'])} ms | tracks {s['active_tracks']} | {Status.clock_line(s)}"
                f"{Status.score_line(s)}"
                f"{Status.model_line(s)}{Status.zenoh_line(s)}{recording} | faults {faults}")

    @staticmethod
    def zenoh_line(s: dict) -> str:
        """While the Zenoh session is disconnected (:mod:`edge.io.connectivity`): since when, and how long."""
        link = s.get("zenoh") or {}
        if link.get("state") != "disconnected":
            return ""
        since = link["since"]
        clock = time.strftime("%H:%M:%S", time.localtime(since))
        return f"zenoh: disconnected since {clock} ({max(time.time() - since, 0.0):.0f} s) | "

    @staticmethod
    def clock_line(s: dict) -> str:
        """The capture clock furthest from this one (:mod:`edge.pipeline.clock`), once a frame estimated it."""
        clock = s.get("clock") or {}
        offset = clock.get("offset_s")
        if offset is None:
            return ""
        if clock["mode"] == "arrival":
            return f"clock {offset:+.3f} s (arrival) | "
        beyond = f" (BEYOND {clock['max_offset_s']} s)" if abs(offset) > clock["max_offset_s"] else ""
        return f"clock {offset:+.3f} s{beyond} | "

    @staticmethod
    def model_line(s: dict) -> str:
        """After a hot swap or a refused one: which model serves, and why the last one was refused."""
        if not s.get("model_swaps") and not s.get("model_error"):
            return ""
        return f"model {s['model']} (swaps {s['model_swaps']}{'; LAST REFUSED' if s['model_error'] else ''}) | "

    @staticmethod
    def score_line(s: dict) -> str:
        """The last minute's live score: ADE against standing still, and the envelope's coverage."""
        live = (s.get("live_scores") or {}).get("last_window") or {}
        if not live.get("scored"):
            return ""
        ade, zero, cover = live["ade"], live["zero_velocity_ade"], live["coverage"]
        envelope = s.get("envelope") or {}
        target, share = envelope.get("coverage_target"), (envelope.get("model_share") or {}).get("1s")
        return (f"ADE {ade:.3f} vs still {zero:.3f} ({(ade / zero - 1) * 100:+.0f}%) | cover {cover:.2f}"
                f"{f'/{level_text(target)}' if target else ''} (still {live['still_coverage']:.2f})"
                f"{f' model {share:.0%} at 1 s' if envelope.get('safety_net') and share is not None else ''} | ")


class EscapingFormatter(logging.Formatter):
    """Log lines never hold a raw control character, whatever a message carries (tracebacks stay as they are)."""

    def formatMessage(self, record: logging.LogRecord) -> str:
        text = super().formatMessage(record)
        return text if text.isprintable() else "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def setup_logging(level: int = logging.INFO) -> None:
    handler = logging.StreamHandler()
    handler.setFormatter(EscapingFormatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    logging.basicConfig(level=level, handlers=[handler])

