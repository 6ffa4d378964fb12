"""``edge-predict --config cell.yaml``: builds the stages, wires them (the data flow is in :mod:`edge.loops`)
and owns their lifecycle. A start-up problem is a configuration error: one line naming file and key, exit 2."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path

import zenoh

from . import __version__, loops
from .config import CellConfig, load_config
from .ingest import FrameDecoder, Inbox, sample_queuer
from .predict import PredictStage
from .publish import Publisher
from .record import RecordTap, open_recorder
from .ros2 import Ros2Bridge
from .schedule import PredictionScheduler
from .score import SelfScorer
from .session import init_zenoh_log, open_session
from .status import Status, setup_logging
from .tracks import TrackTable
from .typedconfig import ConfigError
from .view import LiveView

log = logging.getLogger("edge")


class EdgeApp:
    def __init__(self, cfg: CellConfig, session: zenoh.Session | None = None):
        self.cfg, self.stage = cfg, PredictStage.from_config(cfg)  # the model: checkpoint, sampling, threads
        self.ckpt, self.predictor, self.model_id = self.stage.checkpoint, self.stage.predictor, self.stage.model_id
        self.model_joints = list(self.ckpt.skeleton.joint_names)
        self.decoder = FrameDecoder.from_config(cfg, self.model_joints, self.stage.rotation)
        self.inbox = Inbox.from_config(cfg.ingest)
        p, step = self.predictor, 1.0 / self.predictor.rate
        self.tracks = TrackTable(len(self.model_joints), p.observed, p.rate, cfg.filter, p.horizon * step + 0.5)
        self.scorer = SelfScorer(p.horizon, step, self.stage.envelope)  # the tracks retain its truth (a horizon)
        self.scheduler = PredictionScheduler(cfg.predictor.rate_hz, cfg.predictor.max_batch_tracks, p.rate)
        self.status, self.running, self.stopped = Status(cfg.predictor.rate_hz), threading.Event(), threading.Event()
        self._own_session, self.session = session is None, session
        self.recorder = self.publisher = self.source = self.tap = self.ros2 = self.view = None  # built by start()
        self.threads, self._declared = [], []

    def start(self) -> EdgeApp:
        try:
            return self._start()
        except BaseException:
            self.stop()  # nothing half-started is left behind (a recorder without its footer, a thread)
            raise

    def _start(self) -> EdgeApp:
        cfg, base = self.cfg, self.cfg.zenoh.base
        log.info("model warmed up at its largest batch in %.2f s", self.stage.warm_up())
        self.session = self.session or open_session(cfg)
        self.recorder = open_recorder(cfg, self.ckpt, self.model_id) if cfg.recording.enabled else None
        on_raw = sample_queuer(self.inbox, self.status, self.decoder.max_payload_bytes, cfg.ingest.kept_payload_bytes)
        self.view = LiveView.open(cfg, self.ckpt.skeleton.parents, self.predictor.rate, self.stage.rotation)
        self.ros2 = Ros2Bridge.open(cfg, self.session, on_raw)  # None unless ros2.enabled
        self.publisher = Publisher(self.session, base, ros2=self.ros2, per_track_keys=cfg.ros2.per_track_keys)
        self.tap = RecordTap(self.recorder, cfg.recording, base, cfg.skeleton.frame_id, self.model_joints,
                             self.ckpt.skeleton.parents, self.stage.rotation)
        for stage in (s for s in (self.scheduler, self.publisher, self.tap, self.scorer, self.view) if s is not None):
            self.tracks.listen(stage.on_track_event)
        self.tracks.listen(lambda event, track: event == "expired" and self.inbox.distrust(self.decoder.prefix + track))
        self.running.set()
        for name, target, *args in (
                ("ingest", loops.ingest_loop, self.running, self.inbox, self.decoder, self.tracks, self.tap,
                 self.status, self.view),
                ("predict", loops.predict_loop, self.running, self.scheduler, self.tracks, self.stage, self.publisher,
                 self.tap, self.status, self.scorer, self.model_joints, cfg.skeleton.frame_id, self.model_id,
                 self.view),
                ("score", loops.score_loop, self.running, self.scorer, self.tracks, self.status),
                ("status", loops.status_loop, self.stopped, cfg.log.status_period_s, self.tracks, self.scheduler,
                 self.publisher, self.recorder, self.tap, self.status, self.scorer, f"{base}/predictor/status",
                 cfg.skeleton.frame_id, cfg.log.status_line, self.view)):
            self.threads.append(threading.Thread(target=target, args=args, name=name, daemon=True))
            self.threads[-1].start()
        health = f"{base}/predictor/health"
        self._declared += [self.session.declare_subscriber(f"{base}/skeleton/*", on_raw),
                           self.session.declare_queryable(health, loops.health_replier(health, self.snapshot)),
                           self.session.liveliness().declare_token(f"{base}/alive/predictor")]
        if cfg.source.kind == "replay":
            from .replay import ReplaySource

            self.source = ReplaySource.from_config(cfg, open_session(cfg, client_of_self=True)).start()
        log.info("edge-predict %s: %s on %s/skeleton/*%s", __version__, self.stage.describe(), base, self.ros2 or "")
        return self

    def snapshot(self) -> dict:
        return loops.snapshot(self.status, self.tracks, self.scheduler, self.publisher, self.recorder, self.scorer,
                              inbox=self.inbox)

    def stop(self) -> None:
        if self.stopped.is_set():
            return
        self.stopped.set()
        if self.source is not None:
            self.source.stop()
        for d in self._declared:
            try:
                d.undeclare()
            except zenoh.ZError as exc:  # the session is closing anyway
                log.debug("undeclare: %s", exc)
        self.running.clear()
        for t in self.threads:
            t.join(10)
        for closing in (self.view, self.ros2, self.publisher, self.recorder):
            if closing is not None:
                closing.close()
        if self._own_session and self.session is not None:
            self.session.close()
        if self.publisher is not None:
            log.info("stopped: %s", Status.line(self.snapshot()))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="edge-predict", description="Streaming TransFusion motion prediction.")
    p.add_argument("--config", default="configs/cell.yaml")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--listen", action="append", help="override zenoh.listen (repeatable)")
    p.add_argument("--recordings", help="override recording.folder")
    args = p.parse_args(argv)
    setup_logging()
    init_zenoh_log()
    try:
        cfg = load_config(args.config)
        cfg.zenoh.listen = args.listen or cfg.zenoh.listen
        cfg.recording.folder = str(Path(args.recordings).resolve()) if args.recordings else cfg.recording.folder
        logging.getLogger().setLevel(cfg.log.level.upper())
        app = EdgeApp(cfg).start()
    except ConfigError as exc:
        log.error("%s", exc)
        return 2
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _: (log.info("%s received, shutting down", signal.Signals(signum).name),
                                              done.set()))
    done.wait(args.duration)
    app.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
