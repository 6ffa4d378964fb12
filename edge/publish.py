"""Stage 5: predictions and status onto Zenoh, each put with an rmw_zenoh-style attachment."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import zenoh

from . import messages
from .predict import PredictionResult


def prediction_message(result: PredictionResult, joint_names: list[str], step_s: float, frame_id: str,
                       model_id: str):
    k, f = result.hypotheses.shape[:2]
    return messages.msg_class(messages.PREDICTION)(
        header=messages.header(result.stamp, frame_id), track_id=result.track_id, joint_names=list(joint_names),
        step=messages.duration(step_s), hypotheses=k, horizon=f,
        positions=np.ascontiguousarray(result.hypotheses, np.float32).reshape(-1),
        mean=np.ascontiguousarray(result.mean, np.float32).reshape(-1),
        radius90=np.ascontiguousarray(result.radius90, np.float32).reshape(-1), model=model_id)


class Publisher:
    """Declares one Zenoh publisher per key on first use; numbers each key's messages from 0."""

    def __init__(self, session: zenoh.Session, gid: bytes | None = None):
        self.session = session
        self.gid = gid or os.urandom(16)
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._sequence: dict[str, int] = {}
        self._lock = threading.Lock()

    def put(self, key: str, payload: bytes) -> messages.Attachment:
        with self._lock:
            pub = self._publishers.get(key)
            if pub is None:
                pub = self._publishers[key] = self.session.declare_publisher(
                    key, encoding=zenoh.Encoding("application/cdr"), congestion_control=zenoh.CongestionControl.DROP)
            seq = self._sequence.get(key, 0)
            self._sequence[key] = seq + 1
        att = messages.Attachment(seq, time.time_ns(), self.gid)
        pub.put(payload, attachment=att.encode())
        return att

    def forget(self, key: str) -> None:
        with self._lock:
            pub = self._publishers.pop(key, None)
        if pub is not None:
            pub.undeclare()

    def close(self) -> None:
        with self._lock:
            pubs, self._publishers = list(self._publishers.values()), {}
        for p in pubs:
            try:
                p.undeclare()
            except zenoh.ZError:
                pass
