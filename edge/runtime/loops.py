"""The four threads of ``edge-predict``: how data flows between the stages, one way.

    Zenoh callback -> Inbox -> [ingest]  decode/validate -> tracks (Kalman filter, history) -> tap
    [predict]  scheduler: who is due -> tracks' windows -> model (envelope) -> publisher -> tap, scorer
    [score]    4 times a second: predictions whose horizon has passed -> scored against the tracks' filtered
               frames -> the envelope's online recalibration, the live scores
    [status]   once a second: track expiry (events to the listeners), status message and line, fault log

Each loop only hands objects from one stage to the next (the stages, by name: :class:`Stages`); every stage
keeps its own state. A loop survives any one record: an exception is counted as an ``internal`` fault and
logged, and the loop goes on.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from dataclasses import dataclass

from edge import messages
from edge.io.connectivity import Connectivity
from edge.io.decode import FrameDecoder, parse_attachment
from edge.io.inbox import Inbox
from edge.io.publisher import Publisher, prediction_message, status_message
from edge.io.view import LiveView
from edge.pipeline.capsules import LimbModel
from edge.pipeline.predict_stage import PredictStage
from edge.pipeline.scheduler import PredictionScheduler
from edge.pipeline.self_score import SelfScorer
from edge.pipeline.tracks import TrackTable
from edge.recording.recorder import Recorder
from edge.recording.tap import RecordTap
from edge.runtime.status import Status
from edge.runtime.swap import ModelSlot
from edge.runtime.threads import release_memory
from edge.types import RawMessage, escape

log = logging.getLogger("edge")

ALIGN_S = 0.012  # a round waits for its track's next frame when that is due within this (a 120 Hz frame: 8 ms)
# and no other track is due before this wait and one call are over
TRIM_PERIOD_S = 60.0  # freed heap handed back to the OS at most this often (a flood's buffers, say)


@dataclass(frozen=True)
class Stages:
    """The stages the loops hand data between, built and wired by :class:`edge.runtime.app.EdgeApp`
    (``recorder``: None when not recording; ``view``: None without a live view; ``zenoh``: the session's
    connectivity, None without one)."""

    inbox: Inbox
    decoder: FrameDecoder
    tracks: TrackTable
    scheduler: PredictionScheduler
    models: ModelSlot
    publisher: Publisher
    tap: RecordTap
    scorer: SelfScorer
    status: Status
    recorder: Recorder | None = None
    view: LiveView | None = None
    zenoh: Connectivity | None = None


def _internal(status: Status, where: str, exc: BaseException) -> None:
    status.fault("internal", f"{where}: {type(exc).__name__}: {escape(str(exc), 200)}")
    log.debug("internal error in %s", where, exc_info=True)


def ingest_loop(running: threading.Event, stages: Stages) -> None:
    """Inbox -> decoder -> tracks -> tap and view, until ``running`` is cleared; then what is queued still."""
    s = stages

    def handle(raw: RawMessage) -> None:
        frame, faults = s.decoder.decode(raw)
        att, att_fault = parse_attachment(raw)
        if att_fault:
            faults.append(att_fault)
        out, now = None, time.time()
        if frame is not None:
            out, more = s.tracks.accept(frame, now)
            faults += more
            if out is not None:
                s.inbox.trust(raw.key)
                s.tap.frame(raw, att)
                s.tap.filtered(frame.track_id, out.stamp, out.positions, out.variance, now)
                if s.view is not None:
                    s.view.frame(frame.track_id, frame.positions, frame.valid)
        s.status.received(now, accepted=out is not None)  # both counts in one step: a snapshot never splits them
        for fault in faults:
            s.status.fault(fault.kind, fault.detail, fault.track_id)
            s.tap.rejected(fault, raw.received)

    def guarded(raw: RawMessage) -> None:
        try:
            handle(raw)
        except Exception as exc:  # never let one record stop the thread
            s.status.received(time.time(), accepted=False)
            _internal(s.status, "ingest", exc)

    while running.is_set():
        for raw in s.inbox.get_batch(timeout=0.05):
            guarded(raw)
    for raw in s.inbox.drain():  # on shutdown: what was received is still checked and recorded
        guarded(raw)


def predict_loop(running: threading.Event, stages: Stages, joint_names: list[str], frame_id: str,
                 limbs: LimbModel) -> None:
    """Rounds of the serving model on the due tracks, until ``running`` is cleared (``joint_names``,
    ``frame_id``: what each prediction message names; ``limbs``: its occupied space's limb radii)."""
    while running.is_set():
        try:
            with stages.models.serving() as serving:  # the serving model, for this round (a hot swap: at the next)
                busy = _round(stages, serving, joint_names, frame_id, limbs)
            if not busy:
                time.sleep(0.002)
        except Exception as exc:
            _internal(stages.status, "predict", exc)
            time.sleep(0.1)


def _round(stages: Stages, serving: PredictStage, joint_names: list[str], frame_id: str, limbs: LimbModel) -> bool:
    """One round of the predict loop: the due tracks' windows -> the model -> published, recorded, scored.
    False when no track was due."""
    s, step = stages, stages.scheduler.step
    ready, now = s.tracks.ready(), time.monotonic()
    due = s.scheduler.due(now, ready, serving.parallel)
    # start on a fresh frame, not one up to a frame period old, when that delays no other track's round
    if due and s.scheduler.keeping_up and s.scheduler.slack(now, due) > ALIGN_S + s.scheduler.last_call_s:
        s.tracks.wait_for_frame({k: ready[k] for k in due}, ALIGN_S)
    jobs = s.scheduler.jobs(s.tracks.windows(due)) if due else []
    if not jobs:
        return False
    results = serving.run(jobs)
    done, wall = time.monotonic(), time.time()
    s.status.computed(wall, results[0].compute_s, len(results))
    for r in results:
        msg = prediction_message(r, joint_names, step, frame_id, serving.model_id, serving.envelope.guarantee, limbs)
        payload = messages.encode(msg, messages.PREDICTION)
        key, att = s.publisher.put_prediction(r.track_id, payload)
        sent = messages.from_ns(att.source_timestamp)
        s.status.predicted(sent, sent - r.stamp, r.track_id)
        s.tap.prediction(key, payload, att, msg)
        recorded = s.tap.wants_scene(r.track_id, wall)
        newest = s.tracks.newest_pose(r.track_id) if recorded or s.view is not None else None
        if newest is not None and recorded:
            s.tap.scene(r, newest, 1.0 / step, wall)
        if s.view is not None:
            s.view.prediction(r, newest, wall)
    s.scheduler.finished(results, done)
    s.scorer.submit(results)
    return True


def score_loop(running: threading.Event, stages: Stages, period: float = 0.25) -> None:
    """Every ``period``: the predictions whose horizon has passed scored against the tracks' truth."""
    while running.is_set():
        time.sleep(period)
        try:
            stages.scorer.score(stages.tracks.truth, stages.tracks.newest_stamps(), time.time())
        except Exception as exc:
            _internal(stages.status, "score", exc)


def health_replier(key: str, snapshot):
    """The ``<base>/predictor/health`` queryable's callback: the status snapshot as JSON."""
    import zenoh

    return lambda query: query.reply(key, Status.json(snapshot()), encoding=zenoh.Encoding.APPLICATION_JSON)


def status_loop(stopped: threading.Event, stages: Stages, period: float, key: str, frame_id: str,
                status_line: bool) -> None:
    """Every ``period`` until ``stopped``: track expiry, the status message on ``key`` (to the tap and the view
    too), the fault log, and with ``status_line`` the status line (rewritten in place on a terminal)."""
    interactive = status_line and sys.stderr.isatty()
    trimmed = time.monotonic()
    while not stopped.wait(period):
        try:
            now = time.time()
            stages.tracks.expire(now)
            if time.monotonic() - trimmed > TRIM_PERIOD_S:  # hand freed heap back to the OS
                trimmed = time.monotonic()
                release_memory()
            snap = snapshot(stages, now)
            payload = messages.encode(status_message(snap, now, frame_id), messages.PREDICTOR_STATUS)
            att = stages.publisher.put_status(key, payload)
            stages.tap.status(key, payload, att, now)
            if stages.view is not None:
                stages.view.status(snap, now)
            stages.status.flush_fault_log()
            if status_line:
                line = Status.line(snap)
                if interactive:
                    sys.stderr.write("\r\033[K" + line)
                    sys.stderr.flush()
                else:
                    log.info("%s", line)
        except Exception as exc:
            _internal(stages.status, "status", exc)
    if interactive:
        sys.stderr.write("\n")


def snapshot(stages: Stages, now: float | None = None, inbox: bool = False) -> dict:
    """The status figures with what the other stages say of themselves (``inbox``: with the inbox's queue and
    drops, as the health query answers)."""
    now = time.time() if now is None else now
    s = stages
    snap = s.status.snapshot(now, active_tracks=len(s.tracks), keeping_up=s.scheduler.keeping_up,
                             publishers=len(s.publisher), recording=s.recorder.status() if s.recorder else None)
    if inbox:
        snap["inbox"] = {"queued": len(s.inbox), "dropped": dict(s.inbox.drops)}
    snap |= s.models.snapshot()
    snap["envelope"] = s.scorer.envelope.state(s.scorer.step)
    snap["live_scores"] = s.scorer.snapshot(now)
    snap["clock"] = s.tracks.clocks(now)
    if s.zenoh is not None:
        snap["zenoh"] = s.zenoh.state()
    return snap
