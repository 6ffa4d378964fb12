"""``edge-predict --config cell.yaml``: builds the stages, wires them (the data flow is in :mod:`edge.runtime.loops`)
and owns their lifecycle. A start-up problem is a configuration error: one line naming file and key, exit 2."""

from __future__ import annotations

import logging
import threading

import zenoh

from edge import __version__
from edge.config import CellConfig
from edge.io.connectivity import Connectivity
from edge.io.decode import FrameDecoder
from edge.io.inbox import Inbox, sample_queuer
from edge.io.publisher import Publisher
from edge.io.ros2_keys import Ros2Bridge
from edge.io.view import LiveView
from edge.io.zenoh_session import open_session, session_mode, zenoh_config
from edge.pipeline.capsules import LimbModel
from edge.pipeline.clock import Clocks
from edge.pipeline.predict_stage import PredictStage
from edge.pipeline.scheduler import PredictionScheduler
from edge.pipeline.self_score import SelfScorer
from edge.pipeline.tracks import TrackTable
from edge.recording.recorder import open_recorder
from edge.recording.tap import RecordTap
from edge.runtime import loops
from edge.runtime.children import end_process_helpers
from edge.runtime.pool import ModelPool
from edge.runtime.status import Status
from edge.runtime.swap import ModelSlot
from edge.runtime.threads import start_thread

log = logging.getLogger("edge")


class EdgeApp:
    def __init__(self, cfg: CellConfig, session: zenoh.Session | None = None):
        self.cfg = cfg
        p = cfg.predictor
        from edge.recording.source import check_replay_input

        check_replay_input(cfg)  # a replay the skeleton section would refuse stops the start before anything runs
        # the models' processes, started while this one goes on (the first load waits for them)
        self.host = ModelPool.for_config(p, wait=False) if p.process else None
        try:
            self._build(cfg, PredictStage.from_config(cfg, self.host), session)  # checkpoint, sampling
        except BaseException:
            if self.host is not None:
                self.host.close()  # no model process is left behind by a configuration error
            end_process_helpers()
            raise

    def _build(self, cfg: CellConfig, stage: PredictStage, session: zenoh.Session | None) -> None:
        self.models = ModelSlot(cfg, stage, self.host)  # which model serves (hot swaps keep skeleton, rate, window)
        self.ckpt, self.rotation = stage.checkpoint, stage.rotation
        self.model_joints = list(self.ckpt.skeleton.joint_names)
        self.limbs = LimbModel.from_config(cfg, self.ckpt.skeleton)  # the predictions' occupied space
        self.decoder = FrameDecoder.from_config(cfg, self.model_joints, self.rotation)
        self.inbox = Inbox.from_config(cfg.ingest)
        m, rate = self.ckpt.model, self.ckpt.rate
        self.tracks = TrackTable(len(self.model_joints), m.observed, rate, cfg.filter, m.horizon / rate + 0.5,
                                 Clocks.from_config(cfg.skeleton, cfg.filter.max_tracks))
        self.scorer = SelfScorer(m.horizon, 1.0 / rate, lambda: self.models.stage.envelope)  # tracks keep its truth
        self.scheduler = PredictionScheduler(cfg.predictor.rate_hz, cfg.predictor.max_batch_tracks, rate)
        self.status, self.running, self.stopped = Status(cfg.predictor.rate_hz), threading.Event(), threading.Event()
        if self.host is not None:  # a model process that ended or hung (started again): counted and recorded
            self.host.on_fault = lambda detail: self.status.fault("model_process", detail)
        self._own_session, self.session = session is None, session
        self.recorder = self.publisher = self.source = self.tap = self.ros2 = self.view = None  # built by start()
        self.connectivity: Connectivity | None = None
        self.stages: loops.Stages | None = None  # what the loops are handed, once start() has built it all
        self.threads, self._declared = [], []

    def start(self) -> EdgeApp:
        try:
            return self._start()
        except BaseException:
            self.stop()  # nothing half-started is left behind (a recorder without its footer, a thread)
            raise

    def _start(self) -> EdgeApp:
        cfg, base = self.cfg, self.cfg.zenoh.base
        log.info("model warmed up at its largest batch in %.2f s", self.models.stage.warm_up())
        self.session = self.session or open_session(cfg)
        self.connectivity = Connectivity(self.session, session_mode(zenoh_config(cfg)))  # a lost router, told
        self.recorder = open_recorder(cfg, self.ckpt, self.models.stage.model_id) if cfg.recording.enabled else None
        on_raw = sample_queuer(self.inbox, self.status, self.decoder.max_payload_bytes, cfg.ingest.kept_payload_bytes)
        self.view = LiveView.open(cfg, self.ckpt.skeleton.parents, self.ckpt.rate, self.rotation, self.limbs)
        self.ros2 = Ros2Bridge.open(cfg, self.session, on_raw)  # None unless ros2.enabled
        self.publisher = Publisher(self.session, base, ros2=self.ros2, per_track_keys=cfg.ros2.per_track_keys)
        self.tap = RecordTap(self.recorder, cfg.recording, base, cfg.skeleton.frame_id, self.model_joints,
                             self.ckpt.skeleton.parents, self.rotation, self.limbs)
        for stage in (s for s in (self.scheduler, self.publisher, self.tap, self.scorer, self.view) if s is not None):
            self.tracks.listen(stage.on_track_event)
        self.tracks.listen(lambda event, track: event == "expired" and self.inbox.distrust(self.decoder.prefix + track))
        self.stages = loops.Stages(inbox=self.inbox, decoder=self.decoder, tracks=self.tracks,
                                   scheduler=self.scheduler, models=self.models, publisher=self.publisher,
                                   tap=self.tap, scorer=self.scorer, status=self.status, recorder=self.recorder,
                                   view=self.view, zenoh=self.connectivity)
        self.running.set()
        self._start_threads()
        health = f"{base}/predictor/health"
        self._declared += [self.session.declare_subscriber(f"{base}/skeleton/*", on_raw),
                           self.session.declare_queryable(health, loops.health_replier(health, self.snapshot)),
                           self.session.declare_queryable(f"{base}/predictor/model", self.models.on_query),
                           self.session.liveliness().declare_token(f"{base}/alive/predictor")]
        if cfg.source.kind == "replay":
            from edge.recording.source import ReplaySource

            self.source = ReplaySource.from_config(cfg, open_session(cfg, client_of_self=True)).start()
        log.info("edge-predict %s: %s on %s/skeleton/*%s", __version__, self.models.stage.describe(), base,
                 self.ros2 or "")
        return self

    def _start_threads(self) -> None:
        cfg, stages, frame_id = self.cfg, self.stages, self.cfg.skeleton.frame_id
        self.threads.append(start_thread("ingest", loops.ingest_loop, self.running, stages))
        self.threads.append(start_thread("predict", loops.predict_loop, self.running, stages,
                                         joint_names=self.model_joints, frame_id=frame_id, limbs=self.limbs))
        self.threads.append(start_thread("score", loops.score_loop, self.running, stages))
        self.threads.append(start_thread("status", loops.status_loop, self.stopped, stages,
                                         period=cfg.log.status_period_s, key=f"{cfg.zenoh.base}/predictor/status",
                                         frame_id=frame_id, status_line=cfg.log.status_line))
        self.threads.append(start_thread("model", self.models.watch_loop, self.stopped))

    def snapshot(self) -> dict:
        return loops.snapshot(self.stages, inbox=True)

    def stop(self) -> None:
        if self.stopped.is_set():
            return
        self.stopped.set()
        if self.connectivity is not None:
            self.connectivity.close()  # sessions closing from here on (the embedded replay's) are no outage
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
        if self.host is not None:
            self.host.close()  # the models' processes, each waited for (a restart or a hung call gives up at once)
        self.models.close()  # a swap under way refused: its gate's and its export's processes ended, waited for
        for closing in (self.view, self.ros2, self.publisher, self.recorder):
            if closing is not None:
                closing.close()
        if self._own_session and self.session is not None:
            self.session.close()
        end_process_helpers()  # no child outlives edge-predict
        if self.stages is not None:
            log.info("stopped: %s", Status.line(self.snapshot()))
