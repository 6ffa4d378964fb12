"""The four threads of ``edge-predict``: how data flows between the stages, one way.

    Zenoh callback -> Inbox -> [ingest]  decode/validate -> tracks (Kalman filter, history) -> tap
    [predict]  scheduler: who is due -> tracks' windows -> model (envelope) -> publisher -> tap, scorer
    [score]    4 times a second: predictions whose horizon has passed -> scored against the tracks' filtered
               frames -> the envelope's online recalibration, the live scores
    [status]   once a second: track expiry (events to the listeners), status message and line, fault log

Each loop only hands objects from one stage to the next; every stage keeps its own state.
A loop survives any one record: an exception is counted as an ``internal`` fault and logged, and the
loop goes on.
"""

from __future__ import annotations

import logging
import sys
import threading
import time

from edge import messages
from edge.io.decode import FrameDecoder, parse_attachment
from edge.io.inbox import Inbox
from edge.types import RawMessage, escape
from edge.io.publisher import Publisher, prediction_message, status_message
from edge.recording.recorder import RecordTap
from edge.pipeline.scheduler import PredictionScheduler
from edge.pipeline.self_score import SelfScorer
from edge.runtime.status import Status
from edge.runtime.swap import ModelSlot
from edge.runtime.threads import release_memory
from edge.pipeline.tracks import TrackTable

log = logging.getLogger("edge")

ALIGN_S = 0.012  # a round waits for its track's next frame when that is due within this (a 120 Hz frame: 8 ms)
# and no other track is due before this wait and one call are over


def _internal(status: Status, where: str, exc: BaseException) -> None:
    status.fault("internal", f"{where}: {type(exc).__name__}: {escape(str(exc), 200)}")
    log.debug("internal error in %s", where, exc_info=True)


def ingest_loop(running: threading.Event, inbox: Inbox, decoder: FrameDecoder, tracks: TrackTable, tap: RecordTap,
                status: Status, view=None) -> None:
    def handle(raw: RawMessage) -> None:
        frame, faults = decoder.decode(raw)
        att, att_fault = parse_attachment(raw)
        if att_fault:
            faults.append(att_fault)
        out, now = None, time.time()
        if frame is not None:
            out, more = tracks.accept(frame, now)
            faults += more
            if out is not None:
                inbox.trust(raw.key)
                tap.frame(raw, att)
                tap.filtered(frame.track_id, frame.stamp, out.positions, out.variance, now)
                if view is not None:
                    view.frame(frame.track_id, frame.positions, frame.valid)
        status.received(now, accepted=out is not None)  # both counts in one step: a snapshot never splits them
        for fault in faults:
            status.fault(fault.kind, fault.detail, fault.track_id)
            tap.rejected(fault, raw.received)

    def guarded(raw: RawMessage) -> None:
        try:
            handle(raw)
        except Exception as exc:  # never let one record stop the thread
            status.received(time.time(), accepted=False)
            _internal(status, "ingest", exc)

    while running.is_set():
        for raw in inbox.get_batch(timeout=0.05):
            guarded(raw)
    for raw in inbox.drain():  # on shutdown: what was received is still checked and recorded
        guarded(raw)


def predict_loop(running: threading.Event, scheduler: PredictionScheduler, tracks: TrackTable, models: ModelSlot,
                 publisher: Publisher, tap: RecordTap, status: Status, scorer: SelfScorer, joint_names: list[str],
                 frame_id: str, view=None) -> None:
    step = scheduler.step
    while running.is_set():
        try:
            with models.serving() as stage:  # the serving model, for this round (a hot swap: at the next)
                busy = _round(stage, scheduler, tracks, publisher, tap, status, scorer, joint_names, frame_id, step,
                              view)
            if not busy:
                time.sleep(0.002)
        except Exception as exc:
            _internal(status, "predict", exc)
            time.sleep(0.1)


def _round(stage, scheduler: PredictionScheduler, tracks: TrackTable, publisher: Publisher, tap: RecordTap,
           status: Status, scorer: SelfScorer, joint_names: list[str], frame_id: str, step: float, view) -> bool:
    """One round of the predict loop: the due tracks' windows -> the model -> published, recorded, scored.
    False when no track was due."""
    ready, now = tracks.ready(), time.monotonic()
    due = scheduler.due(now, ready, stage.parallel)
    # start on a fresh frame, not one up to a frame period old, when that delays no other track's round
    if due and scheduler.keeping_up and scheduler.slack(now, due) > ALIGN_S + scheduler.last_call_s:
        tracks.wait_for_frame({k: ready[k] for k in due}, ALIGN_S)
    jobs = scheduler.jobs(tracks.windows(due)) if due else []
    if not jobs:
        return False
    results = stage.run(jobs)
    done, wall = time.monotonic(), time.time()
    status.computed(wall, results[0].compute_s, len(results))
    for r in results:
        msg = prediction_message(r, joint_names, step, frame_id, stage.model_id, stage.envelope.guarantee)
        payload = messages.encode(msg, messages.PREDICTION)
        key, att = publisher.put_prediction(r.track_id, payload)
        sent = messages.from_ns(att.source_timestamp)
        status.predicted(sent, sent - r.stamp, r.track_id)
        tap.prediction(key, payload, att, msg)
        recorded = tap.wants_scene(r.track_id, wall)
        newest = tracks.newest_pose(r.track_id) if recorded or view is not None else None
        if newest is not None and recorded:
            tap.scene(r, newest, 1.0 / step, wall)
        if view is not None:
            view.prediction(r, newest, wall)
    scheduler.finished(results, done)
    scorer.submit(results)
    return True


def score_loop(running: threading.Event, scorer: SelfScorer, tracks: TrackTable, status: Status,
               period: float = 0.25) -> None:
    while running.is_set():
        time.sleep(period)
        try:
            scorer.score(tracks.truth, tracks.newest_stamps(), time.time())
        except Exception as exc:
            _internal(status, "score", exc)


def health_replier(key: str, snapshot):
    """The ``<base>/predictor/health`` queryable's callback: the status snapshot as JSON."""
    import zenoh

    return lambda query: query.reply(key, Status.json(snapshot()), encoding=zenoh.Encoding.APPLICATION_JSON)


def status_loop(stopped: threading.Event, period: float, tracks: TrackTable, scheduler: PredictionScheduler,
                publisher: Publisher, recorder, tap: RecordTap, status: Status, scorer: SelfScorer, key: str,
                frame_id: str, status_line: bool, view=None, models: ModelSlot | None = None) -> None:
    interactive = status_line and sys.stderr.isatty()
    trimmed = time.monotonic()
    while not stopped.wait(period):
        try:
            now = time.time()
            tracks.expire(now)
            if time.monotonic() - trimmed > 60.0:  # hand freed heap back to the OS (a flood's buffers, say)
                trimmed = time.monotonic()
                release_memory()
            snap = snapshot(status, tracks, scheduler, publisher, recorder, scorer, now, models=models)
            payload = messages.encode(status_message(snap, now, frame_id), messages.PREDICTOR_STATUS)
            att = publisher.put_status(key, payload)
            tap.status(key, payload, att, now)
            if view is not None:
                view.status(snap, now)
            status.flush_fault_log()
            if status_line:
                line = Status.line(snap)
                if interactive:
                    sys.stderr.write("\r\033[K" + line)
                    sys.stderr.flush()
                else:
                    log.info("%s", line)
        except Exception as exc:
            _internal(status, "status", exc)
    if interactive:
        sys.stderr.write("\n")


def snapshot(status: Status, tracks: TrackTable, scheduler: PredictionScheduler, publisher: Publisher | None,
             recorder, scorer: SelfScorer | None = None, now: float | None = None, inbox: Inbox | None = None,
             models: ModelSlot | None = None) -> dict:
    """The status figures with what the other stages say of themselves (recorder: None when not recording)."""
    now = time.time() if now is None else now
    snap = status.snapshot(now, active_tracks=len(tracks), keeping_up=scheduler.keeping_up,
                           publishers=len(publisher) if publisher else 0,
                           recording=recorder.status() if recorder else None)
    if inbox is not None:
        snap["inbox"] = {"queued": len(inbox), "dropped": dict(inbox.drops)}
    if models is not None:
        snap |= models.snapshot()
    if scorer is not None:
        snap["envelope"] = scorer.envelope.state(scorer.step)
        snap["live_scores"] = scorer.snapshot(now)
    return snap
