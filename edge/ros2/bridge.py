"""What ``edge-ros2`` bridges, read from the cell configuration, and its Zenoh side: a client session of
edge-predict, and its predictions and status checked and handed on. No rclpy here.

The node's session is a Zenoh client (``zenoh.config_file`` first, as edge-predict reads it, for its TLS and
credentials): of the cell's ``zenoh.connect`` endpoints (the router) when edge-predict is itself a client, else of
edge-predict's own listen endpoints (``0.0.0.0`` read as ``127.0.0.1``); ``--connect`` names others. Predictions
come from ``<prefix>/<cell>/prediction/<track>`` (or, in ROS 2 native mode with ``ros2.per_track_keys`` false, from
the predictions topic's rmw_zenoh key) and the status from ``<prefix>/<cell>/predictor/status``.
"""

from __future__ import annotations

import json
import logging
import threading
from dataclasses import dataclass

import zenoh

from edge import messages
from edge.config import CellConfig
from edge.io.decode import frame_size_limit
from edge.io.zenoh_session import layered_config, listen_endpoints
from edge.io.zenoh_session import zenoh_config as predictor_config
from edge.ros2.inputs import KINECT_JOINTS, FaultLog
from edge.ros2.markers import Drawing, predicted
from edge.typedconfig import ConfigError
from edge.types import TRACK_ID, escape

log = logging.getLogger(__name__)

MAX_PREDICTION_BYTES = 64 << 20  # 1000 hypotheses of 100 frames of 32 joints are 38 MB
MAX_STATUS_BYTES = 1 << 20
UNKNOWN_INPUT_BYTES = 1 << 20  # the SkeletonFrame size bound when the cell's input joints cannot be told here
KINECT_PRESET = "azure_kinect32"


@dataclass(frozen=True)
class KinectInput:
    topic: str
    joint_names: list[str]
    unit_m: float  # metres per unit of the cell's input
    track_prefix: str
    max_bodies: int


@dataclass(frozen=True)
class BridgePlan:
    """The node's names, keys and limits, from the cell configuration (:meth:`from_config`)."""

    base: str
    frame_id: str
    node: str
    namespace: str
    predictions_topic: str
    status_topic: str
    markers_topic: str
    skeletons_topic: str
    prediction_key: str  # a key expression
    per_track_keys: bool  # the prediction key ends in the track id
    status_key: str
    input_joints: list[str]  # the cell's input joint names ([]: not known here)
    frame_bytes: int  # SkeletonFrame payloads above this are refused
    drawing: Drawing
    marker_period_s: float
    silent_s: float  # a track without a prediction for this long has its markers deleted
    max_tracks: int
    kinect: KinectInput | None
    native_mode: bool  # ros2.enabled: edge-predict is itself a node on rmw_zenoh with these topics

    @classmethod
    def from_config(cls, cfg: CellConfig) -> BridgePlan:
        """Raises ConfigError naming the key and the file."""
        r, b = cfg.ros2, cfg.ros2.bridge
        bad = r.fill(cfg.zenoh)
        if bad:
            raise ConfigError(cfg.source_file, f"ros2.{bad}", f"/{cfg.zenoh.base}/... is not a ROS 2 name (letters, "
                              "digits and '_' only, not starting with a digit); set the topic explicitly")
        base = cfg.zenoh.base
        if r.enabled and not r.per_track_keys:
            from edge.io.ros2_keys import topic_key

            key, per_track = topic_key(r.domain_id, r.predictions_topic, messages.PREDICTION), False
        else:
            key, per_track = f"{base}/prediction/*", True
        joints, scale, why = _input_skeleton(cfg)
        size = cfg.ingest.max_payload_bytes or (frame_size_limit(joints) if joints else UNKNOWN_INPUT_BYTES)
        return cls(base, cfg.skeleton.frame_id, b.node, r.namespace, r.predictions_topic, r.status_topic,
                   b.markers_topic, r.skeletons_topic, key, per_track, f"{base}/predictor/status", joints, size,
                   Drawing(b.marker_hypotheses, tuple(b.marker_horizons_s), tuple(b.marker_capsules_s)), 1.0 / b.marker_rate_hz,
                   cfg.filter.track_timeout_s, cfg.filter.max_tracks, _kinect(cfg, joints, scale, why), r.enabled)


def _input_skeleton(cfg: CellConfig) -> tuple[list[str], float, str]:
    """The cell's input joint names and metres per input unit, as edge-predict reads its skeleton section with the
    shipped models' joints; ([], 1.0, why) where that section does not map onto them."""
    from edge.io.skeletons import SkeletonMap

    try:
        m = SkeletonMap.from_config(cfg)
    except ConfigError as exc:
        return [], 1.0, str(exc)
    return list(m.input_joints), float(m.scale), ""


def _kinect(cfg: CellConfig, joints: list[str], scale: float, why: str) -> KinectInput | None:
    b = cfg.ros2.bridge
    if b.azure_kinect_topic is None:
        return None
    from edge.io.skeletons import load_preset

    preset = load_preset(KINECT_PRESET).joints
    if joints != preset:
        said = why or f"its {len(joints)} input joints begin {', '.join(joints[:3])}"
        raise ConfigError(cfg.source_file, "ros2.bridge.azure_kinect_topic", f"the Azure Kinect's frames carry the "
                          f"{KINECT_PRESET} preset's {KINECT_JOINTS} joints, which this cell does not take ({said}); "
                          f"set skeleton.preset: {KINECT_PRESET}")
    return KinectInput(b.azure_kinect_topic, preset, scale, b.azure_kinect_track_prefix, cfg.filter.max_tracks)


def _endpoints(conf: zenoh.Config, key: str, mode: str) -> list[str]:
    raw = json.loads(conf.get_json(key) or "[]")
    return list((raw.get(mode, []) if isinstance(raw, dict) else raw) or [])


def node_zenoh_config(cfg: CellConfig, connect: list[str] | None = None) -> zenoh.Config:
    """The node's Zenoh session: a client of edge-predict (the module's docstring says of which endpoints)."""
    own = predictor_config(cfg)  # ConfigError for a broken zenoh.config_file
    if connect is None:
        mode = json.loads(own.get_json("mode") or '"peer"') or "peer"
        connect = _endpoints(own, "connect/endpoints", mode) if mode == "client" else [
            e.replace("0.0.0.0", "127.0.0.1") for e in listen_endpoints(own)]
    if not connect:
        raise ConfigError(cfg.source_file, "zenoh.listen", "edge-ros2 connects to edge-predict's listen endpoints (or, "
                          "for a client, to its zenoh.connect router) and there are none; give edge-ros2 --connect")
    file = cfg.resolve(cfg.zenoh.config_file) if cfg.zenoh.config_file else None
    keys = cfg.zenoh.cell_keys() | {"mode": "client", "connect": connect, "listen": [], "multicast_scouting": False}
    return layered_config(file, **keys)  # the cell's other keys (shared memory, ...) as edge-predict has them


def open_zenoh(make_config, stop: threading.Event, retry_s: float = 1.0) -> zenoh.Session | None:
    """A session of ``make_config()``, tried again every ``retry_s`` while edge-predict (or the router) is not
    there yet; None once ``stop`` is set."""
    waiting = False
    while not stop.is_set():
        try:
            return zenoh.open(make_config())
        except zenoh.ZError as exc:
            if not waiting:
                log.warning("waiting for edge-predict: %s", " ".join(str(exc).split()))
                waiting = True
            stop.wait(retry_s)
    return None


class PredictionFeed:
    """edge-predict's predictions and status from Zenoh, each checked before it is handed on unchanged:
    ``on_prediction(payload, predicted)`` (:class:`edge.ros2.markers.Predicted`) and ``on_status(payload)``."""

    def __init__(self, session: zenoh.Session, plan: BridgePlan, on_prediction, on_status, faults: FaultLog):
        self.plan, self.on_prediction, self.on_status, self.faults = plan, on_prediction, on_status, faults
        self.prefix = plan.prediction_key[:-1] if plan.per_track_keys else ""
        self.predictions = self.statuses = 0
        self._subs = [session.declare_subscriber(plan.prediction_key, faults.guarded("prediction", self._prediction)),
                      session.declare_subscriber(plan.status_key, faults.guarded("status", self._status))]

    def _prediction(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if len(sample.payload) > MAX_PREDICTION_BYTES:
            self.faults("oversized", f"a {len(sample.payload)}-byte prediction on {escape(key)}; not decoded")
            return
        payload = sample.payload.to_bytes()
        try:
            msg = messages.decode(payload, messages.PREDICTION)
            track = msg.track_id
            if not TRACK_ID.fullmatch(track) or (self.plan.per_track_keys and key != self.prefix + track):
                raise ValueError(f"track_id {escape(track)} is not the key's, or not 1-64 letters, digits, '_' or '-'")
            drawn = predicted(msg, track)
        except (messages.MessageError, ValueError) as exc:
            self.faults("prediction", f"on {escape(key)}: {escape(str(exc), 200)}")
            return
        self.predictions += 1
        self.on_prediction(payload, drawn)

    def _status(self, sample: zenoh.Sample) -> None:
        if len(sample.payload) > MAX_STATUS_BYTES:
            self.faults("oversized", f"a {len(sample.payload)}-byte status; not decoded")
            return
        payload = sample.payload.to_bytes()
        try:
            messages.decode(payload, messages.PREDICTOR_STATUS)
        except messages.MessageError as exc:
            self.faults("status", escape(str(exc), 200))
            return
        self.statuses += 1
        self.on_status(payload)

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except zenoh.ZError:  # the session is closing
                pass

