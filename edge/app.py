"""``edge-predict --config cell.yaml``: wires the stages, threads, signals and shutdown.

    Zenoh callback -> Inbox -> [ingest thread] decode/validate -> tracks (Kalman filter, history)
                                         \\-> recorder (raw, rejected, filtered)
    [predictor thread] due tracks' newest windows -> model -> publish predictions -> recorder
    [status thread]    once a second: status message, status line, track expiry
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import signal
import sys
import threading
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import zenoh

from . import __version__, messages
from .config import CellConfig, load_config
from .ingest import FrameDecoder, Inbox, RawMessage, up_rotation
from .model.checkpoint import CheckpointError, load_checkpoint
from .model.predictor import MotionPredictor, SamplingConfig
from .predict import PredictionJob, PredictStage
from .publish import Publisher, prediction_message
from .record import SCENE_SCHEMA, Record, Recorder, scene_update
from .status import Status
from .tracks import TrackTable
from .typedconfig import ConfigError

log = logging.getLogger("edge")


def zenoh_config(cfg: CellConfig) -> zenoh.Config:
    z = cfg.zenoh
    if z.config_file:
        path = cfg.resolve(z.config_file)
        try:
            return zenoh.Config.from_file(str(path))
        except Exception as exc:
            raise ConfigError(cfg.source_file, "zenoh.config_file", f"{path}: {exc}") from None
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(z.mode))
    conf.insert_json5("listen/endpoints", json.dumps(z.listen))
    conf.insert_json5("connect/endpoints", json.dumps(z.connect))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(z.multicast_scouting))
    return conf


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:12]


class EdgeApp:
    def __init__(self, cfg: CellConfig, session: zenoh.Session | None = None):
        self.cfg = cfg
        p = cfg.predictor
        ckpt_path = cfg.resolve(p.checkpoint)
        try:
            self.ckpt = load_checkpoint(ckpt_path)
        except CheckpointError as exc:
            raise ConfigError(cfg.source_file, "predictor.checkpoint", str(exc)) from None
        torch.set_num_threads(p.threads)
        sampling = SamplingConfig.for_checkpoint(self.ckpt, ddim_steps=p.ddim_steps, sampler=p.sampler,
                                                 guidance_scale=p.guidance_scale, precision=p.precision,
                                                 warm_start_step=p.warm_start_step, temperature=p.temperature)
        self.predictor = MotionPredictor(self.ckpt, sampling)
        self.model_id = f"{ckpt_path.name}@{_file_digest(ckpt_path)}"
        self.model_joints = list(self.ckpt.skeleton.joint_names)
        inverse = {v: k for k, v in cfg.skeleton.mapping.items()}
        input_joints = cfg.skeleton.joint_names or [inverse.get(n, n) for n in self.model_joints]
        self.rotation = up_rotation(cfg.skeleton.up_axis, self.ckpt.skeleton.up_axis)
        try:
            self.decoder = FrameDecoder(cfg.zenoh.base, self.model_joints, input_joints, cfg.skeleton.mapping,
                                        cfg.filter.max_abs_coordinate, self.rotation)
        except ValueError as exc:
            raise ConfigError(cfg.source_file, "skeleton", str(exc)) from None
        self.stage = PredictStage(self.predictor, p.hypotheses, self.rotation, p.seed)
        self.tracks = TrackTable(len(self.model_joints), self.predictor.observed, self.predictor.rate, cfg.filter)
        self.status = Status(p.rate_hz)
        self.inbox = Inbox()
        self.lock = threading.Lock()
        self.running = threading.Event()
        self.stopped = threading.Event()
        self._own_session = session is None
        self.session = session
        self.recorder: Recorder | None = None
        self.publisher: Publisher | None = None
        self.replayer = None
        self.threads: list[threading.Thread] = []
        self._scene_due: dict[str, float] = {}
        self._declared = []

    # -- lifecycle --------------------------------------------------------------------------------------
    def start(self) -> EdgeApp:
        cfg, base = self.cfg, self.cfg.zenoh.base
        if self.session is None:
            self.session = zenoh.open(zenoh_config(cfg))
        self.publisher = Publisher(self.session)
        if cfg.recording.enabled:
            session_name = time.strftime("edge-%Y%m%d-%H%M%S", time.gmtime()) + f"-{os.getpid()}"
            meta = {"version": __version__, "model": self.model_id, "config": json.dumps(asdict(cfg)),
                    "model_joints": json.dumps(self.model_joints),
                    "model_parents": json.dumps(list(self.ckpt.skeleton.parents)),
                    "model_rate": repr(self.ckpt.rate), "up_axis": cfg.skeleton.up_axis}
            self.recorder = Recorder(cfg.resolve(cfg.recording.folder), cfg.recording, session_name, meta).start()
        self.running.set()
        for target, name in ((self._ingest_loop, "ingest"), (self._predict_loop, "predict"),
                             (self._status_loop, "status")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self.threads.append(t)
        self._declared.append(self.session.declare_subscriber(f"{base}/skeleton/*", self._on_sample))
        self._declared.append(self.session.declare_queryable(f"{base}/predictor/health", self._on_health))
        self._declared.append(self.session.liveliness().declare_token(f"{base}/alive/predictor"))
        if cfg.source.kind == "replay":
            self._start_replay()
        log.info("edge-predict %s: model %s (%s, %d hypotheses, %s %d steps) on %s/skeleton/*", __version__,
                 self.model_id, self.ckpt.coordinates, cfg.predictor.hypotheses, self.predictor.sampling.sampler,
                 self.predictor.sampling.ddim_steps, base)
        return self

    def _start_replay(self) -> None:
        from .replay import Replayer, ReplayOptions, load_mcap_frames, load_npz_clips, replay_recording

        r = self.cfg.source.replay
        path = self.cfg.resolve(r.path)
        conf = zenoh.Config()
        # a client of the predictor's own session, which then routes the frames to every subscriber connected
        # to it (a second peer's data would not be forwarded to the other peers)
        conf.insert_json5("mode", '"client"')
        endpoints = [e.replace("0.0.0.0", "127.0.0.1") for e in self.cfg.zenoh.listen]
        conf.insert_json5("connect/endpoints", json.dumps(endpoints))
        conf.insert_json5("listen/endpoints", "[]")
        conf.insert_json5("scouting/multicast/enabled", "false")
        self._replay_session = zenoh.open(conf)
        if str(path).endswith(".mcap"):
            stop = threading.Event()
            frames = load_mcap_frames(path)
            t = threading.Thread(target=lambda: replay_recording(self._replay_session, frames, r.speed, True, stop),
                                 name="replay", daemon=True)
            t.start()
            self.replayer = (t, stop)
            return
        clips, names, rate = load_npz_clips(path, r.subject, r.clip)
        opts = ReplayOptions(rate_hz=r.rate_hz, speed=r.speed, loop=r.loop, tracks=r.tracks,
                             frame_id=self.cfg.skeleton.frame_id)
        self.replayer = Replayer(self._replay_session, self.cfg.zenoh.base, clips, names, rate, opts).start()

    def stop(self) -> None:
        if self.stopped.is_set():
            return
        self.stopped.set()
        if self.replayer is not None:
            if isinstance(self.replayer, tuple):
                self.replayer[1].set()
                self.replayer[0].join(5)
            else:
                self.replayer.stop()
            self._replay_session.close()
        for d in self._declared:
            try:
                d.undeclare()
            except zenoh.ZError:
                pass
        self.running.clear()
        for t in self.threads:
            t.join(10)
        if self.publisher:
            self.publisher.close()
        if self.recorder:
            self.recorder.close()
        if self._own_session and self.session is not None:
            self.session.close()
        log.info("stopped: %s", Status.line(self.status.snapshot()))

    # -- zenoh callbacks: no work here ------------------------------------------------------------------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        att = sample.attachment
        raw = RawMessage(str(sample.key_expr), sample.payload.to_bytes(), att.to_bytes() if att else None,
                         time.time())
        if not self.inbox.put(raw):
            self.status.fault("flood", f"ingest backlog of {self.inbox.capacity} messages; message dropped")

    def _on_health(self, query: zenoh.Query) -> None:
        query.reply(f"{self.cfg.zenoh.base}/predictor/health", json.dumps(self.status.snapshot()))

    # -- ingest ---------------------------------------------------------------------------------------------
    def _record(self, topic: str, schema: str, data: bytes, log_time: float, publish_time: float | None = None,
                seq: int = 0) -> None:
        if self.recorder:
            self.recorder.write(Record(topic, schema, data, int(log_time * 1e9),
                                       int((publish_time if publish_time is not None else log_time) * 1e9), seq))

    def _reject(self, fault, now: float) -> None:
        self.status.fault(fault.kind, fault.detail, fault.track_id)
        if self.recorder and fault.raw is not None:
            msg = messages.msg_class(messages.REJECTED_FRAME)(
                header=messages.header(now, self.cfg.skeleton.frame_id), key=fault.raw.key, reason=fault.kind,
                detail=fault.detail + ("" if fault.refused else " (frame used)"),
                payload=np.frombuffer(fault.raw.payload, np.uint8))
            self._record(f"/{self.cfg.zenoh.base}/rejected", messages.REJECTED_FRAME,
                         messages.encode(msg, messages.REJECTED_FRAME), now)

    def _ingest_loop(self) -> None:
        base = self.cfg.zenoh.base
        record_filtered = self.recorder is not None and self.cfg.recording.filtered
        while self.running.is_set():
            batch = self.inbox.get_all(timeout=0.05)
            for raw in batch:
                self.status.received()
                frame, faults = self.decoder.decode(raw)
                att = messages.Attachment.decode(raw.attachment)
                if frame is not None or not any(f.kind in ("malformed", "unknown_key") for f in faults):
                    self._record("/" + raw.key, messages.SKELETON_FRAME, raw.payload, raw.received,
                                 att.source_timestamp / 1e9 if att else None, att.sequence_number if att else 0)
                if frame is not None:
                    now = time.time()
                    with self.lock:
                        out, more = self.tracks.accept(frame, now)
                    faults += more
                    if out is not None:
                        self.status.accepted(now)
                        if record_filtered:
                            msg = messages.skeleton_frame(frame.stamp, frame.track_id, self.model_joints,
                                                          out.positions if self.rotation is None
                                                          else out.positions @ self.rotation,
                                                          np.ones(len(self.model_joints), np.uint8), out.variance,
                                                          self.cfg.skeleton.frame_id)
                            self._record(f"/{base}/filtered/{frame.track_id}", messages.SKELETON_FRAME,
                                         messages.encode(msg, messages.SKELETON_FRAME), now, frame.stamp)
                for fault in faults:
                    self._reject(fault, raw.received)
        # drain on shutdown so that nothing received is lost from the recording
        for raw in self.inbox.get_all(timeout=0):
            self._record("/" + raw.key, messages.SKELETON_FRAME, raw.payload, raw.received)

    # -- predict --------------------------------------------------------------------------------------------
    def _predict_loop(self) -> None:
        p = self.cfg.predictor
        period = 1.0 / p.rate_hz
        step = 1.0 / self.predictor.rate
        base = self.cfg.zenoh.base
        behind_since = None
        while self.running.is_set():
            now = time.monotonic()
            with self.lock:
                # a track is ready with a full window and a frame newer than its last prediction's: a stalled
                # input gets no repeated predictions from stale data (their stamps would only grow older)
                ready = [t for t in self.tracks.tracks.values() if t.history.ready()
                         and (t.previous_stamp is None or t.history.newest > t.previous_stamp)]
                due = []
                if any(t.next_due <= now for t in ready):  # batch with it the tracks due within half a period
                    due = sorted((t for t in ready if t.next_due <= now + 0.5 * period), key=lambda t: t.next_due)
                    due = due[: p.max_batch_tracks]
                jobs = []
                for t in due:
                    stamp, window = t.history.window()
                    shift = int(round((stamp - t.previous_stamp) / step)) if t.previous_stamp is not None else 0
                    jobs.append(PredictionJob(t.track_id, stamp, window, t.previous, shift))
            if not jobs:
                time.sleep(0.002)
                continue
            results = self.stage.run(jobs)
            done = time.monotonic()
            wall = time.time()
            self.status.computed(wall, results[0].compute_s)
            late = False
            with self.lock:
                for t in due:
                    late |= done > t.next_due + period  # we could not keep the rate for this track
                    # fixed rate: one slow prediction is made up by starting the next at once; beyond one period
                    # behind, the schedule restarts from now (never a queue of stale work)
                    nxt = t.next_due + period
                    t.next_due = (nxt if nxt > done - period else done) if t.next_due else done + period
            for r in results:
                msg = prediction_message(r, self.model_joints, step, self.cfg.skeleton.frame_id, self.model_id)
                payload = messages.encode(msg, messages.PREDICTION)
                key = f"{base}/prediction/{r.track_id}"
                att = self.publisher.put(key, payload)
                sent = att.source_timestamp / 1e9
                self.status.predicted(sent, sent - r.stamp)
                if att.sequence_number % self.cfg.recording.prediction_every == 0:
                    self._record("/" + key, messages.PREDICTION, payload, sent, sent, att.sequence_number)
                with self.lock:
                    t = self.tracks.tracks.get(r.track_id)
                    if t is not None:
                        t.previous, t.previous_stamp = r.model_frame, r.stamp
                self._maybe_scene(r, wall)
            behind_since = (behind_since or done) if late else None
            self.status.keeping_up = behind_since is None or done - behind_since < 1.0

    def _maybe_scene(self, r, wall: float) -> None:
        rc = self.cfg.recording
        if not (self.recorder and rc.scene) or wall < self._scene_due.get(r.track_id, 0.0):
            return
        self._scene_due[r.track_id] = wall + 1.0 / rc.scene_rate_hz
        with self.lock:
            t = self.tracks.tracks.get(r.track_id)
            newest = None if t is None or not t.history.n else t.history.frames[t.history.n - 1].copy()
        if newest is None:
            return
        if self.rotation is not None:
            newest = newest @ self.rotation
        data = scene_update(r.stamp, self.cfg.skeleton.frame_id, r.track_id, self.ckpt.skeleton.parents, newest,
                            r.hypotheses[: rc.scene_hypotheses])
        self._record(f"/{self.cfg.zenoh.base}/scene", SCENE_SCHEMA, data, wall, r.stamp)

    # -- status ---------------------------------------------------------------------------------------------
    def _status_loop(self) -> None:
        period = self.cfg.log.status_period_s
        key = f"{self.cfg.zenoh.base}/predictor/status"
        interactive = self.cfg.log.status_line and sys.stderr.isatty()
        while self.running.is_set():
            if self.stopped.wait(period):
                break
            now = time.time()
            with self.lock:
                gone = self.tracks.expire(now)
                self.status.active_tracks = len(self.tracks.tracks)
            for g in gone:
                self._scene_due.pop(g, None)
            if self.recorder:
                self.status.recorder_dropped = self.recorder.dropped
            snap = self.status.snapshot(now)
            payload = messages.encode(Status.message(snap, now, self.cfg.skeleton.frame_id), messages.PREDICTOR_STATUS)
            att = self.publisher.put(key, payload)
            self._record("/" + key, messages.PREDICTOR_STATUS, payload, now, now, att.sequence_number)
            if self.cfg.log.status_line:
                line = Status.line(snap)
                if interactive:
                    sys.stderr.write("\r\033[K" + line)
                    sys.stderr.flush()
                else:
                    log.info("%s", line)
        if interactive:
            sys.stderr.write("\n")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="edge-predict", description="Streaming TransFusion motion prediction.")
    p.add_argument("--config", default="configs/cell.yaml")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--listen", action="append", help="override zenoh.listen (repeatable)")
    p.add_argument("--recordings", help="override recording.folder")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        cfg = load_config(args.config)
        if args.listen:
            cfg.zenoh.listen = args.listen
        if args.recordings:
            cfg.recording.folder = str(Path(args.recordings).resolve())
        logging.getLogger().setLevel(cfg.log.level.upper())
        app = EdgeApp(cfg)
        app.start()
    except ConfigError as exc:
        log.error("%s", exc)
        return 2
    done = threading.Event()

    def on_signal(signum, _frame):
        log.info("%s received, shutting down", signal.Signals(signum).name)
        done.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    done.wait(args.duration)
    app.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
