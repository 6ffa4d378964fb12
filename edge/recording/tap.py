"""What the stages hand the recorder (:class:`RecordTap`): the MCAP records of every stage, built from what
happened; predictions recorded compact unless ``recording.full_predictions`` (:func:`compact_prediction`)."""

from __future__ import annotations

import dataclasses

import numpy as np

from edge import messages
from edge.config import RecordingSection
from edge.io.axes import CellRotation
from edge.io.view import SceneState, scene_update
from edge.messages import skeleton_cdr
from edge.recording.recorder import SCENE_SCHEMA, Record, Recorder
from edge.types import Fault, RawMessage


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
        radius90=np.ascontiguousarray(np.asarray(msg.radius90, np.float32).reshape(f, j)[frames]).reshape(-1),
        centre_share=np.ascontiguousarray(np.asarray(msg.centre_share, np.float32)[frames]),
        hypotheses_share=np.ascontiguousarray(np.asarray(msg.hypotheses_share, np.float32)[frames]))


class RecordTap:
    """What the stages hand the recorder, as MCAP records: every input frame as received, the refused ones
    with the reason, the filtered frames, predictions, status and the scene. Builds the messages so that
    the stages only say what happened. With ``recorder=None`` (recording off) every call does nothing."""

    def __init__(self, recorder: Recorder | None, cfg: RecordingSection, base: str, frame_id: str,
                 model_joints: list[str], parents, rotation: CellRotation, limbs=None):
        self.recorder, self.cfg, self.base, self.frame_id = recorder, cfg, base, frame_id
        self.model_joints, self.parents, self.rotation = list(model_joints), list(parents), rotation
        self.limbs = limbs  # an edge.pipeline.capsules.LimbModel: the scene draws the occupied space's capsules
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
                           radius=result.radius90,
                           limb_radius=None if self.limbs is None else self.limbs.limb_radius(result.observed_last))
        self._put(f"/{self.base}/scene", SCENE_SCHEMA, scene_update(state, self.parents, self.frame_id, rate).encode(),
                  now, result.stamp)

    def on_track_event(self, event: str, track_id: str) -> None:
        if event == "expired":
            self._scene_due.pop(track_id, None)
