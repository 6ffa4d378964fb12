"""Live self-scoring: every published prediction against the truth that arrives a horizon later.

The predict loop hands each prediction over (:meth:`SelfScorer.submit`); once its track's filtered
frames cover the whole horizon, the scorer resamples them at the prediction's future frame times and
scores it as ``trainer eval`` scores a window: ADE, FDE and ADE-M (median of K) of the root-relative
pose of the hypotheses as published, zero velocity's ADE and FDE on the same window, the coverage of the true joint positions by the
envelope that was published (each joint, and the whole body at once; over the whole horizon and at 0.5,
1 and 2 s, with the mean radius there), and the coverage by a ball of the same radii around the last
observed pose (standing still), with the distance of the published centre and of that pose from the
truth. Each scored prediction also feeds the envelope's online recalibration and its safety net. Figures
are kept per track and for the cell, over the last ``window_s`` seconds and the whole session; a
prediction whose track resets or expires before its truth is complete is counted as unscored. The truth
is the filtered motion, not the raw frames.
"""

from __future__ import annotations

import collections
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from edge.pipeline.envelope import Envelope
from edge.model.motion import pose_features

COVERAGE_HORIZONS_S = (0.5, 1.0, 2.0)  # those within the model's horizon get fields of their own
FIELDS = ("ade", "fde", "ade_median", "zero_velocity_ade", "zero_velocity_fde", "coverage", "body_coverage",
          "still_coverage", "centre_error", "still_error")
MAX_PENDING_PER_TRACK = 256  # 25 s of predictions at 10/s: beyond that the input has stalled

TruthFn = Callable[[str, np.ndarray], "np.ndarray | None"]  # (track, capture times [F]) -> [F, J, 3] or None


@dataclass
class _Pending:
    stamp: float
    hypotheses: torch.Tensor  # [K, F, J, 3] model frame, float16 (0.5 mm at 1 m: half the memory of 2 s in flight;
    # converted by torch, which does it in a fraction of numpy's time in the predict thread)
    radius: np.ndarray  # [F, J] as published
    last: np.ndarray  # [J, 3] the newest observed pose (zero velocity's prediction)
    share: np.ndarray | None  # [F] the model's share of the published centre (None: all of it)
    hypotheses_share: np.ndarray | None = None  # [F] the model's share of each published hypothesis (None: all)


class SelfScorer:
    def __init__(self, horizon: int, step_s: float, envelope, window_s: float = 60.0):
        """``envelope``: an Envelope, or a function returning the serving model's (it changes on a hot swap)."""
        self.horizon, self.step, self.window_s = horizon, step_s, window_s
        self._envelope = (lambda: envelope) if isinstance(envelope, Envelope) else envelope
        self._offsets = (np.arange(horizon) + 1) * step_s
        at = {f"{s:g}s": int(round(s / step_s)) - 1 for s in COVERAGE_HORIZONS_S}
        at = {s: i for s, i in at.items() if 0 <= i < horizon}
        self._at = list(at.values())
        self.fields = FIELDS + tuple(f"{name}_{s}" for name in ("coverage", "still_coverage", "radius") for s in at)
        self._pending: dict[str, collections.deque[_Pending]] = {}
        self._recent: collections.deque[tuple[float, str, np.ndarray]] = collections.deque()
        self._session: dict[str, list] = {}  # track (or "" for the cell) -> [sum of FIELDS, count]
        self._lock = threading.Lock()
        self.unscored = 0

    def submit(self, results) -> None:
        """Predictions just published (:class:`edge.pipeline.predict_stage.PredictionResult`): kept until their truth is in."""
        with self._lock:
            for r in results:
                q = self._pending.setdefault(r.track_id, collections.deque())
                if len(q) >= MAX_PENDING_PER_TRACK:
                    q.popleft()
                    self.unscored += 1
                half = torch.from_numpy(np.ascontiguousarray(r.model_frame, np.float32)).to(torch.float16)
                q.append(_Pending(r.stamp, half, r.radius90, r.observed_last, r.centre_share,
                                  r.hypotheses_share))

    def on_track_event(self, event: str, track_id: str) -> None:
        if event in ("reset", "expired"):  # the truth of what is pending will never be complete
            with self._lock:
                self.unscored += len(self._pending.pop(track_id, ()))
                if event == "expired":
                    self._session.pop(track_id, None)

    def score(self, truth: TruthFn, newest: dict[str, float], wall: float) -> int:
        """Score every pending prediction whose horizon the track's newest frame (``newest``: track -> stamp)
        has passed; ``truth`` gives the filtered frames. Returns how many were scored."""
        with self._lock:
            due = []
            for k, q in self._pending.items():
                while q and k in newest and q[0].stamp + self._offsets[-1] <= newest[k]:
                    due.append((k, q.popleft()))
        rows = []
        for k, p in due:
            future = truth(k, p.stamp + self._offsets)
            if future is None:
                rows.append(None)
                continue
            rows.append((k, self._score(p, future)))
        with self._lock:
            for row in rows:
                if row is None:
                    self.unscored += 1
                    continue
                k, values = row
                self._recent.append((wall, k, values))
                for key in (k, ""):
                    acc = self._session.setdefault(key, [np.zeros(len(self.fields)), 0])
                    acc[0] += values
                    acc[1] += 1
            while self._recent and self._recent[0][0] < wall - self.window_s:
                self._recent.popleft()
        return sum(r is not None for r in rows)

    def _score(self, p: _Pending, future: np.ndarray) -> np.ndarray:
        hyps = p.hypotheses.float()  # [K, F, J, 3] the model's; the pose vector's arithmetic in torch (one thread
        # in edge-predict when the model has its own process)
        mean, raw = hyps.mean(0).numpy(), hyps.numpy()
        if p.hypotheses_share is not None:  # score the hypotheses as they were published
            w = torch.from_numpy(np.asarray(p.hypotheses_share, np.float32))[:, None, None]
            hyps = w * hyps + (1.0 - w) * torch.from_numpy(np.asarray(p.last, np.float32))
        true_pose = pose_features(future)  # [F, D]
        hyp_pose = pose_features(hyps)  # [K, F, D]
        dist = torch.linalg.vector_norm(hyp_pose - torch.from_numpy(np.asarray(true_pose, np.float32)), dim=-1)
        ade_k = dist.mean(1).numpy()  # [K]
        final = dist[:, -1].numpy()
        zero = np.linalg.norm(pose_features(p.last) - true_pose, axis=-1)  # [F]
        envelope = self.envelope
        centre = mean
        if p.share is not None:  # the centre that was published (the safety net's share of the model's mean)
            w = p.share[:, None, None]
            centre = w * mean + (1.0 - w) * p.last
        inside = envelope.inside(centre, p.radius, future)  # [F, J]
        envelope.update(envelope.miss(inside))
        envelope.learn_centre(mean, p.last, future, p.radius, raw)
        still = np.linalg.norm(future - p.last, axis=-1)  # [F, J]
        still_inside = still <= p.radius
        return np.array([ade_k.min(), final.min(), np.sort(ade_k)[(len(ade_k) - 1) // 2], zero.mean(),
                         zero[-1], inside.mean(), inside.all(-1).mean(), still_inside.mean(),
                         np.linalg.norm(future - centre, axis=-1).mean(), still.mean(),
                         *inside[self._at].mean(-1), *still_inside[self._at].mean(-1), *p.radius[self._at].mean(-1)])

    @property
    def envelope(self) -> Envelope:
        return self._envelope()

    def snapshot(self, wall: float) -> dict:
        """Figures over the last ``window_s`` and the session, for the cell and per track (None: nothing scored)."""
        def figures(values: np.ndarray | None, n: int) -> dict:
            out = {"scored": n}
            out |= {f: (None if values is None else round(float(v), 4)) for f, v in
                    zip(self.fields, values if values is not None else [None] * len(self.fields))}
            return out

        with self._lock:
            recent = [(k, v) for t, k, v in self._recent if t >= wall - self.window_s]
            session = {k: (acc[0] / acc[1], acc[1]) for k, acc in self._session.items() if acc[1]}
            pending = sum(len(q) for q in self._pending.values())
            unscored = self.unscored
        by_track: dict[str, list] = {}
        for k, v in recent:
            by_track.setdefault(k, []).append(v)
        minute = np.mean([v for _, v in recent], axis=0) if recent else None
        cell_session = session.get("")
        return {
            "window_s": self.window_s, "pending": pending, "unscored": unscored,
            "last_window": figures(minute, len(recent)),
            "session": figures(*(cell_session if cell_session else (None, 0))),
            "tracks": {k: figures(np.mean(v, axis=0), len(v)) for k, v in sorted(by_track.items())},
        }
