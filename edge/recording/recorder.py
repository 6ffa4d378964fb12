"""Stage 6: every session to MCAP (zstd chunks, schemas embedded), flushed every second, rotated.

A writer thread owns the file; stages hand it records through :class:`RecordTap` (which builds the
messages) and :meth:`Recorder.write`, which never blocks. Each channel carries its ``ros2msg`` schema
and ``cdr`` payloads so Foxglove and any MCAP tool decode it without this project; the optional
scene channel is the Foxglove SDK's official ``foxglove.SceneUpdate`` (protobuf). A segment's header
is on disk as soon as it opens; a flush at least every ``flush_s`` ends the open chunk and writes it
out, so a killed process loses at most the last second; ``edge-recover`` turns such a truncated file into a valid one.

No single record stops the recorder: one that cannot be written (a time outside MCAP's range, say) is
counted and skipped. A failing disk puts the recorder in the ``failed`` state (with the reason and
since when, in the status); it then drops and counts what it is handed, instead of queueing it, and
tries a new segment every ``RETRY_S``. The queue is bounded in bytes as well as in records.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer

from edge import messages
from edge.messages import skeleton_cdr
from edge.runtime.threads import name_this_thread
from edge.config import CellConfig, RecordingSection
from edge.io.axes import CellRotation
from edge.types import Fault, RawMessage, escape
from edge.io.view import SceneState, scene_schema, scene_update

log = logging.getLogger(__name__)

SCENE_SCHEMA = "foxglove.SceneUpdate"
U64 = 1 << 64
RETRY_S = 10.0  # after a disk failure, how often a new segment is tried
WAKE_AT = 64  # records queued before a writer wakes the recorder thread; fewer wait for its next look ...
POLL_S = 0.05  # ... at most this long (a wake-up per record cost the ingest thread a GIL hand-over per frame)


@dataclass
class Record:
    topic: str
    schema: str  # a messages typename, or SCENE_SCHEMA
    data: bytes
    log_time: int  # ns, when the predictor received/made it
    publish_time: int  # ns, the source timestamp
    sequence: int = 0


def compact_prediction(msg, frame_every: int, hypotheses: int):
    """The same Prediction, smaller: every ``frame_every``-th future frame (the last one of each group, so that
    ``step`` x ``frame_every`` keeps "frame f is at stamp + (f + 1) x step" true), its envelope (mean and
    radius), and the first ``hypotheses`` of its hypotheses (0: the envelope only)."""
    k, f = int(msg.hypotheses), int(msg.horizon)
    j = len(msg.joint_names)
    frames = np.arange(frame_every - 1, f, frame_every)
    kept = min(hypotheses, k)
    positions = np.asarray(msg.positions, np.float32).reshape(k, f, j, 3)[:kept, frames]
    return dataclasses.replace(
        msg, step=messages.duration(messages.seconds(msg.step) * frame_every), hypotheses=kept, horizon=len(frames),
        positions=np.ascontiguousarray(positions).reshape(-1),
        mean=np.ascontiguousarray(np.asarray(msg.mean, np.float32).reshape(f, j, 3)[frames]).reshape(-1),
        radius90=np.ascontiguousarray(np.asarray(msg.radius90, np.float32).reshape(f, j)[frames]).reshape(-1))


class Recorder:
    """Writes :class:`Record` s to ``folder/<session>-NNN.mcap`` from its own thread."""

    def __init__(self, folder: str | Path, cfg: RecordingSection, session: str, metadata: dict[str, str] | None = None,
                 max_queue: int = 100_000, max_queue_bytes: int = 256 << 20, max_channels: int = 1024):
        self.folder = Path(folder)
        self.cfg, self.session = cfg, session
        self.metadata = metadata or {}
        self.max_queue, self.max_queue_bytes, self.max_channels = max_queue, max_queue_bytes, max_channels
        self.files: list[Path] = []
        self.deleted: list[Path] = []  # old segments removed to keep the folder under recording.max_total_gb
        self.dropped = 0  # records not written: queue full, disk failed, or invalid
        self.invalid = 0  # of which invalid (e.g. a time outside MCAP's range)
        self.state = "ok"  # ok | failed
        self.error: str | None = None
        self.failed_since: float | None = None
        self._queue: collections.deque[Record | None] = collections.deque()
        self._queued_bytes = 0
        self._cv = threading.Condition()
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._writer: Writer | None = None
        self._stream = None
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._opened = 0.0
        self._logged_invalid = 0.0
        self.failed_since_monotonic = 0.0

    def start(self) -> Recorder:
        """Create the folder and open the first segment; raises OSError when it cannot be written."""
        self.folder.mkdir(parents=True, exist_ok=True)
        self._open()
        self._thread.start()
        return self

    def write(self, record: Record) -> None:
        with self._cv:
            if (self.state != "ok" or len(self._queue) >= self.max_queue
                    or self._queued_bytes + len(record.data) > self.max_queue_bytes):
                self.dropped += 1
                return
            self._queue.append(record)
            self._queued_bytes += len(record.data)
            if len(self._queue) >= WAKE_AT:  # else the recorder finds it within POLL_S: no wake-up per record
                self._cv.notify()

    def status(self) -> dict:
        with self._cv:
            return {"state": self.state, "error": self.error, "failed_since": self.failed_since,
                    "dropped": self.dropped, "channels": len(self._channels), "files": len(self.files),
                    "deleted": len(self.deleted)}

    def close(self, timeout: float = 10.0) -> None:
        if self._thread.is_alive():
            with self._cv:
                self._queue.append(None)
                self._cv.notify()
            self._thread.join(timeout)
        elif self._writer is not None:
            self._finish()

    # -- writer thread -------------------------------------------------------------------------------
    def _open(self) -> None:
        path = self.folder / f"{self.session}-{len(self.files):03d}.mcap"
        self._stream = open(path, "wb")
        self.files.append(path)
        self._writer = Writer(self._stream, chunk_size=4 * 1024 * 1024, compression=CompressionType.ZSTD)
        self._writer.start(profile="ros2", library="transfusion-edge")
        if self.metadata:
            self._writer.add_metadata("transfusion-edge", self.metadata)
        self._stream.flush()  # the header is on disk at once: a kill in the first second leaves a valid start
        self._channels, self._schemas = {}, {}
        self._opened = time.monotonic()
        log.info("recording to %s", path)
        self._retain()

    def _retain(self) -> None:
        """Delete the oldest finished segments (edge-*.mcap, this session's or earlier ones) while the folder
        holds more than ``max_total_gb``; the open segment is never deleted."""
        if self.cfg.max_total_gb is None:
            return
        try:
            segments = sorted((p for p in self.folder.glob("edge-*.mcap") if p != self.files[-1]),
                              key=lambda p: p.stat().st_mtime)
            total = sum(p.stat().st_size for p in segments) + self.files[-1].stat().st_size
        except OSError as exc:  # a segment vanished meanwhile, say: try again at the next one
            log.debug("retention: %s", exc)
            return
        while segments and total > self.cfg.max_total_gb * 1e9:
            old = segments.pop(0)
            try:
                size = old.stat().st_size
                old.unlink()
            except OSError as exc:
                log.warning("retention: cannot delete %s: %s", old, exc)
                return
            total -= size
            self.deleted.append(old)
            log.info("retention: deleted %s (%.1f MB; the folder stays under recording.max_total_gb = %g GB)",
                     old.name, size / 1e6, self.cfg.max_total_gb)

    def _finish(self) -> None:
        writer, stream, self._writer, self._stream = self._writer, self._stream, None, None
        try:
            writer.finish()
            stream.flush()
            os.fsync(stream.fileno())
        finally:
            stream.close()

    def _abandon(self) -> None:
        """Close a segment that cannot be finished (the disk failed): what was flushed stays recoverable."""
        stream, self._writer, self._stream = self._stream, None, None
        if stream is not None:
            try:
                stream.close()
            except (OSError, ValueError):
                pass

    def _channel(self, record: Record) -> int:
        cid = self._channels.get(record.topic)
        if cid is not None:
            return cid
        sid = self._schemas.get(record.schema)
        if sid is None:
            if record.schema == SCENE_SCHEMA:
                s = scene_schema()  # the Foxglove SDK's own: foxglove.SceneUpdate, protobuf
                sid = self._writer.register_schema(s.name, s.encoding, s.data)
            else:
                sid = self._writer.register_schema(record.schema, "ros2msg",
                                                   messages.schema_text(record.schema).encode())
            self._schemas[record.schema] = sid
        encoding = "protobuf" if record.schema == SCENE_SCHEMA else "cdr"
        cid = self._writer.register_channel(record.topic, encoding, sid)
        self._channels[record.topic] = cid
        return cid

    def _invalid(self, record: Record, why: str) -> None:
        with self._cv:
            self.dropped += 1
            self.invalid += 1
        now = time.monotonic()
        if now - self._logged_invalid > 60.0:
            self._logged_invalid = now
            log.warning("record on %s not written: %s (%d invalid records so far)", escape(record.topic), why,
                        self.invalid)

    def _add(self, record: Record) -> None:
        if not (0 <= record.log_time < U64 and 0 <= record.publish_time < U64):
            return self._invalid(record, f"log time {record.log_time} / publish time {record.publish_time} ns "
                                         f"outside MCAP's range")
        if (record.topic not in self._channels and len(self._channels) >= self.max_channels):
            log.info("%d channels in %s: starting a new segment", len(self._channels), self.files[-1].name)
            self._finish()
            self._open()
        self._writer.add_message(self._channel(record), record.log_time, record.data, record.publish_time,
                                 record.sequence & 0xFFFFFFFF)

    def _fail(self, exc: BaseException) -> None:
        reason = f"{type(exc).__name__}: {getattr(exc, 'strerror', None) or exc}"
        path = self.files[-1] if self.files else self.folder
        log.error("recording to %s failed: %s; records are dropped and counted, a new segment is tried every "
                  "%.0f s", path, reason, RETRY_S)
        self._abandon()
        with self._cv:
            self.state, self.error, self.failed_since = "failed", reason, time.time()
            self.dropped += sum(1 for r in self._queue if r is not None)
            stop = any(r is None for r in self._queue)
            self._queue.clear()
            if stop:
                self._queue.append(None)
            self._queued_bytes = 0

    def _retry(self) -> None:
        try:
            self._open()
        except OSError as exc:
            self._abandon()
            log.debug("recording still failing: %s", exc)
            return
        with self._cv:
            self.state, self.error, self.failed_since = "ok", None, None
        log.info("recording resumed in %s (%d records dropped meanwhile)", self.files[-1], self.dropped)

    def _next(self, timeout: float):
        with self._cv:
            if not self._queue:
                self._cv.wait(min(timeout, POLL_S))
            if not self._queue:
                return ...
            record = self._queue.popleft()
            if record is not None:
                self._queued_bytes -= len(record.data)
            return record

    def _run(self) -> None:
        name_this_thread("edge-recorder")
        last_flush = time.monotonic()
        while True:
            record = self._next(max(0.0, self.cfg.flush_s - (time.monotonic() - last_flush)))
            if record is None:
                break
            now = time.monotonic()
            if self._writer is None:  # failed: try again now and then
                if now - self.failed_since_monotonic >= RETRY_S:
                    self.failed_since_monotonic = now
                    self._retry()
                if record is not ...:
                    with self._cv:
                        self.dropped += 1
                continue
            try:
                if record is not ...:
                    self._add(record)
                if now - last_flush >= self.cfg.flush_s:
                    self._writer.flush()
                    self._stream.flush()
                    last_flush = now
                    if (self._stream.tell() > self.cfg.segment_mb * 1e6
                            or now - self._opened > self.cfg.segment_minutes * 60):
                        self._finish()
                        self._open()
            except OSError as exc:  # a full or failing disk must not take the predictor down; say it loudly
                self.failed_since_monotonic = now
                self._fail(exc)
            except Exception as exc:  # one record the writer choked on: skip it, and leave a segment it may have
                self._invalid(record, f"{type(exc).__name__}: {exc}")  # left inconsistent for a new one
                self._abandon()
                try:
                    self._open()
                except OSError as exc2:
                    self.failed_since_monotonic = now
                    self._fail(exc2)
        if self._writer is not None:
            try:
                self._finish()
            except Exception as exc:
                log.error("recording could not be finalised: %s (edge-recover keeps every complete chunk of %s)",
                          exc, self.files[-1])
                self._abandon()


def open_recorder(cfg: CellConfig, ckpt, model_id: str) -> Recorder:
    """The session's recorder, started, its metadata saying what made it (version, model, configuration);
    a folder that cannot be created or written is a configuration error."""
    from edge import __version__

    metadata = {"version": __version__, "model": model_id, "config": json.dumps(dataclasses.asdict(cfg)),
                "model_joints": json.dumps(list(ckpt.skeleton.joint_names)), "model_rate": repr(ckpt.rate),
                "model_parents": json.dumps(list(ckpt.skeleton.parents)), "up_axis": cfg.skeleton.up_axis}
    folder = cfg.resolve(cfg.recording.folder)
    name = time.strftime("edge-%Y%m%d-%H%M%S", time.gmtime()) + f"-{os.getpid()}"
    try:
        return Recorder(folder, cfg.recording, name, metadata).start()
    except OSError as exc:
        from edge.typedconfig import ConfigError

        raise ConfigError(cfg.source_file, "recording.folder",
                          f"cannot record to {folder}: {exc.strerror or exc}") from None


class RecordTap:
    """What the stages hand the recorder, as MCAP records: every input frame as received, the refused ones
    with the reason, the filtered frames, predictions, status and the scene. Builds the messages so that
    the stages only say what happened. With ``recorder=None`` (recording off) every call does nothing."""

    def __init__(self, recorder: Recorder | None, cfg: RecordingSection, base: str, frame_id: str,
                 model_joints: list[str], parents, rotation: CellRotation):
        self.recorder, self.cfg, self.base, self.frame_id = recorder, cfg, base, frame_id
        self.model_joints, self.parents, self.rotation = list(model_joints), list(parents), rotation
        self._all_valid = np.ones(len(self.model_joints), np.uint8)
        self._names_block = skeleton_cdr.names_block(self.model_joints)  # every filtered frame's joint names
        self._scene_due: dict[str, float] = {}

    def _put(self, topic: str, schema: str, data: bytes, log_time: float, publish_time: float | None = None,
             seq: int = 0) -> None:
        self.recorder.write(Record(topic, schema, data, messages.to_ns(log_time),
                                   messages.to_ns(log_time if publish_time is None else publish_time), seq))

    def frame(self, raw: RawMessage, attachment: messages.Attachment | None) -> None:
        """An accepted input frame, byte for byte, on its own key's channel."""
        if self.recorder:
            sent = messages.from_ns(attachment.source_timestamp) if attachment else None
            self._put("/" + raw.key, messages.SKELETON_FRAME, raw.payload, raw.received, sent,
                      attachment.sequence_number if attachment else 0)

    def rejected(self, fault: Fault, now: float) -> None:
        if self.recorder and fault.raw is not None:
            raw = fault.raw
            cut = f" (first {len(raw.payload)} of {raw.size} bytes kept)" if raw.size > len(raw.payload) else ""
            msg = messages.msg_class(messages.REJECTED_FRAME)(
                header=messages.header(now, self.frame_id), key=raw.key, reason=fault.kind,
                detail=fault.detail + ("" if fault.refused else " (frame used)") + cut,
                payload=np.frombuffer(raw.payload, np.uint8))
            self._put(f"/{self.base}/rejected", messages.REJECTED_FRAME, messages.encode(msg, messages.REJECTED_FRAME),
                      now)

    def filtered(self, track_id: str, stamp: float, positions: np.ndarray, variance: np.ndarray, now: float) -> None:
        if self.recorder and self.cfg.filtered:
            sec, nanosec = divmod(messages.to_ns(stamp), messages.NS_PER_S)
            payload = skeleton_cdr.write(sec, nanosec, self.frame_id, track_id, self._names_block,
                                         self.rotation.to_cell(positions), self._all_valid, variance)
            self._put(f"/{self.base}/filtered/{track_id}", messages.SKELETON_FRAME, payload, now, stamp)

    def prediction(self, key: str, payload: bytes, attachment: messages.Attachment, msg=None) -> None:
        """A published prediction (``payload``, and ``msg``, its message before encoding): as published with
        ``full_predictions`` (or without ``msg``), else compact (:func:`compact_prediction`)."""
        seq = attachment.sequence_number
        if self.recorder and seq % self.cfg.prediction_every == 0:
            sent = messages.from_ns(attachment.source_timestamp)
            if msg is not None and not self.cfg.full_predictions:
                k = self.cfg.hypotheses if seq % self.cfg.hypotheses_every == 0 else 0
                payload = messages.encode(compact_prediction(msg, self.cfg.frame_every, k), messages.PREDICTION)
            self._put("/" + key, messages.PREDICTION, payload, sent, sent, seq)

    def status(self, key: str, payload: bytes, attachment: messages.Attachment, now: float) -> None:
        if self.recorder:
            self._put("/" + key, messages.PREDICTOR_STATUS, payload, now, now, attachment.sequence_number)

    def wants_scene(self, track_id: str, now: float) -> bool:
        return bool(self.recorder and self.cfg.scene) and now >= self._scene_due.get(track_id, 0.0)

    def scene(self, result, newest: np.ndarray, rate: float, now: float) -> None:
        """``result``: a PredictionResult (cell frame); ``newest``: the track's newest filtered pose (model frame)."""
        self._scene_due[result.track_id] = now + 1.0 / self.cfg.scene_rate_hz
        state = SceneState(result.track_id, result.stamp, self.rotation.to_cell(newest),
                           hypotheses=result.hypotheses[: self.cfg.scene_hypotheses], mean=result.mean,
                           radius=result.radius90)
        self._put(f"/{self.base}/scene", SCENE_SCHEMA, scene_update(state, self.parents, self.frame_id, rate).encode(),
                  now, result.stamp)

    def on_track_event(self, event: str, track_id: str) -> None:
        if event == "expired":
            self._scene_due.pop(track_id, None)
