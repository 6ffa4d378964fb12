"""Stage 6: every session to MCAP (zstd chunks, schemas embedded), flushed every second, rotated.

A writer thread owns the file; stages hand it messages through :meth:`Recorder.write`, which never
blocks. Each channel carries its ``ros2msg`` schema and ``cdr`` payloads so Foxglove and any MCAP
tool decode it without this project; the optional scene channel is ``foxglove.SceneUpdate`` in JSON.
A flush at least every ``flush_s`` ends the open chunk and writes it out, so a killed process loses
at most the last second; ``edge-recover`` turns such a truncated file into a valid one.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer

from . import messages
from .config import RecordingSection

log = logging.getLogger(__name__)

SCENE_SCHEMA = "foxglove.SceneUpdate"


@dataclass
class Record:
    topic: str
    schema: str  # a messages typename, or SCENE_SCHEMA
    data: bytes
    log_time: int  # ns, when the predictor received/made it
    publish_time: int  # ns, the source timestamp
    sequence: int = 0


def scene_schema() -> bytes:
    """A JSON schema for the subset of foxglove.SceneUpdate this project writes (entities of spheres and lines)."""
    vec = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
    color = {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}}
    pose = {"type": "object", "properties": {"position": vec, "orientation": {
        "type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}}}
    time_ = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
    line = {"type": "object", "properties": {"type": {"type": "integer"}, "pose": pose, "thickness": {"type": "number"},
                                             "scale_invariant": {"type": "boolean"},
                                             "points": {"type": "array", "items": vec}, "color": color,
                                             "colors": {"type": "array", "items": color},
                                             "indices": {"type": "array", "items": {"type": "integer"}}}}
    sphere = {"type": "object", "properties": {"pose": pose, "size": vec, "color": color}}
    entity = {"type": "object", "properties": {
        "timestamp": time_, "frame_id": {"type": "string"}, "id": {"type": "string"},
        "lifetime": time_, "frame_locked": {"type": "boolean"},
        "lines": {"type": "array", "items": line}, "spheres": {"type": "array", "items": sphere}}}
    schema = {"title": SCENE_SCHEMA, "type": "object", "properties": {
        "deletions": {"type": "array"}, "entities": {"type": "array", "items": entity}}}
    return json.dumps(schema).encode()


def scene_update(t: float, frame_id: str, track: str, skeleton_parents, observed: np.ndarray,
                 hypotheses: np.ndarray | None, lifetime_s: float = 0.5) -> bytes:
    """The newest skeleton (white) and a few hypotheses' final poses and joint paths (orange), as JSON."""
    ns = int(t * 1e9)
    stamp = {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}
    life = {"sec": int(lifetime_s), "nsec": int((lifetime_s % 1) * 1e9)}
    ident = {"position": {"x": 0, "y": 0, "z": 0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}
    child = [j for j, p in enumerate(skeleton_parents) if p >= 0]
    pairs = [i for j in child for i in (skeleton_parents[j], j)]

    def pt(p):
        return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}

    def bones(pose, color, thickness):
        return {"type": 2, "pose": ident, "thickness": thickness, "scale_invariant": False,
                "points": [pt(p) for p in pose], "color": color, "colors": [], "indices": pairs}

    lines = [bones(observed, {"r": 1, "g": 1, "b": 1, "a": 1}, 0.02)]
    if hypotheses is not None:
        for h in hypotheses:  # [F, J, 3]
            lines.append(bones(h[-1], {"r": 1, "g": 0.5, "b": 0, "a": 0.6}, 0.01))
            lines.append({"type": 0, "pose": ident, "thickness": 0.005, "scale_invariant": False,
                          "points": [pt(p) for p in h[::10, 0]], "color": {"r": 1, "g": 0.5, "b": 0, "a": 0.4},
                          "colors": [], "indices": []})
    entity = {"timestamp": stamp, "frame_id": frame_id, "id": f"track/{track}", "lifetime": life,
              "frame_locked": False, "metadata": [], "arrows": [], "cubes": [], "spheres": [], "cylinders": [],
              "lines": lines, "triangles": [], "texts": [], "models": []}
    return json.dumps({"deletions": [], "entities": [entity]}).encode()


class Recorder:
    """Writes :class:`Record` s to ``folder/<session>-NNN.mcap`` from its own thread."""

    def __init__(self, folder: str | Path, cfg: RecordingSection, session: str, metadata: dict[str, str] | None = None,
                 max_queue: int = 100_000):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.cfg, self.session = cfg, session
        self.metadata = metadata or {}
        self.queue: queue.Queue[Record | None] = queue.Queue(maxsize=max_queue)
        self.files: list[Path] = []
        self.dropped = 0
        self.written = 0
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._writer: Writer | None = None
        self._stream = None
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._opened = 0.0
        self._error: Exception | None = None

    def start(self) -> Recorder:
        self._open()
        self._thread.start()
        return self

    def write(self, record: Record) -> None:
        try:
            self.queue.put_nowait(record)
        except queue.Full:
            self.dropped += 1

    def close(self, timeout: float = 10.0) -> None:
        if self._thread.is_alive():
            self.queue.put(None)
            self._thread.join(timeout)
        elif self._writer is not None:
            self._finish()

    # -- writer thread -------------------------------------------------------------------------------
    def _open(self) -> None:
        path = self.folder / f"{self.session}-{len(self.files):03d}.mcap"
        self._stream = open(path, "wb")
        self._writer = Writer(self._stream, chunk_size=4 * 1024 * 1024, compression=CompressionType.ZSTD)
        self._writer.start(profile="ros2", library="transfusion-edge")
        if self.metadata:
            self._writer.add_metadata("transfusion-edge", self.metadata)
        self._channels, self._schemas = {}, {}
        self._opened = time.monotonic()
        self.files.append(path)
        log.info("recording to %s", path)

    def _finish(self) -> None:
        try:
            self._writer.finish()
        finally:
            self._stream.close()
            self._writer = None

    def _channel(self, record: Record) -> int:
        cid = self._channels.get(record.topic)
        if cid is not None:
            return cid
        sid = self._schemas.get(record.schema)
        if sid is None:
            if record.schema == SCENE_SCHEMA:
                sid = self._writer.register_schema(SCENE_SCHEMA, "jsonschema", scene_schema())
            else:
                sid = self._writer.register_schema(record.schema, "ros2msg",
                                                   messages.schema_text(record.schema).encode())
            self._schemas[record.schema] = sid
        encoding = "json" if record.schema == SCENE_SCHEMA else "cdr"
        cid = self._writer.register_channel(record.topic, encoding, sid)
        self._channels[record.topic] = cid
        return cid

    def _run(self) -> None:
        last_flush = time.monotonic()
        try:
            while True:
                timeout = max(0.0, self.cfg.flush_s - (time.monotonic() - last_flush))
                try:
                    record = self.queue.get(timeout=timeout)
                except queue.Empty:
                    record = ...
                if record is None:
                    break
                if record is not ...:
                    self._writer.add_message(self._channel(record), record.log_time, record.data,
                                             record.publish_time, record.sequence & 0xFFFFFFFF)
                    self.written += 1
                now = time.monotonic()
                if now - last_flush >= self.cfg.flush_s:
                    self._writer.flush()
                    last_flush = now
                    if (self._stream.tell() > self.cfg.segment_mb * 1e6
                            or now - self._opened > self.cfg.segment_minutes * 60):
                        self._finish()
                        self._open()
        except Exception as exc:  # a full disk must not take the predictor down; say it loudly
            self._error = exc
            log.exception("recording stopped: %s", exc)
        finally:
            if self._writer is not None:
                self._finish()
