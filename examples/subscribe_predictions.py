"""Receive the predictor's predictions and log one line for each.

Needs eclipse-zenoh, rosbags and numpy and the message definition (``edge/messages/msg/Prediction.msg``), not
this project. With the demo running (``edge-predict --config configs/cell.yaml``), in another terminal:

    .venv/bin/python examples/subscribe_predictions.py --connect tcp/127.0.0.1:7447

Each line: the track, the hypotheses' shape, how long after the newest observed frame's capture the prediction
arrived, the envelope's radius at +1 s and +2 s (the mean over the joints), the model's share of the envelope's
centre at +2 s (the safety net's), and the model. Gaps in the attachment's sequence numbers are counted as
dropped predictions.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import struct
import threading
import time
from pathlib import Path

import numpy as np
import zenoh
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

log = logging.getLogger("subscribe_predictions")

PREDICTION = "transfusion_msgs/msg/Prediction"
MSG = Path(__file__).resolve().parents[1] / "edge" / "messages" / "msg" / "Prediction.msg"


def seconds(t) -> float:
    """A builtin_interfaces Time or Duration in seconds."""
    return t.sec + t.nanosec * 1e-9


def summary(p, received: float) -> str:
    """One line about one prediction ``p`` (a decoded Prediction) that arrived at ``received`` (epoch seconds)."""
    joints = len(p.joint_names)
    futures = np.asarray(p.positions).reshape(p.hypotheses, p.horizon, joints, 3)  # metres, the cell frame
    radius = np.asarray(p.radius90).reshape(p.horizon, joints)  # metres around the centre, p.mean
    step = seconds(p.step)  # future frame f is at header.stamp + (f + 1) * step
    at_1s = min(p.horizon, max(1, round(1.0 / step))) - 1
    return (f"{p.track_id}: {futures.shape[0]} x {futures.shape[1]} x {futures.shape[2]} to "
            f"+{p.horizon * step:.2f} s, {1e3 * (received - seconds(p.header.stamp)):.0f} ms after capture | "
            f"mean radius +1 s {radius[at_1s].mean():.2f} m, +{p.horizon * step:.0f} s {radius[-1].mean():.2f} m "
            f"({p.envelope.split(' (')[0]}) | model's share at +{p.horizon * step:.0f} s: centre "
            f"{p.centre_share[-1]:.2f}, hypotheses {p.hypotheses_share[-1]:.2f} | {p.model}")


class Counter:
    """Predictions received by track, and those missing from the sequence numbers (counted per publisher and key)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.by_track: dict[str, int] = {}
        self.last_sequence: dict[tuple[bytes, str], int] = {}
        self.dropped = 0

    def count(self, track: str, key: str, attachment: bytes | None) -> int:
        """Counts one prediction; returns how many have arrived in all."""
        with self.lock:
            self.by_track[track] = self.by_track.get(track, 0) + 1
            if attachment is not None and len(attachment) == 33:  # rmw_zenoh: int64 seq, int64 time, 16-byte id
                sequence, source = struct.unpack_from("<q", attachment)[0], (bytes(attachment[17:33]), key)
                last = self.last_sequence.get(source)
                if last is not None and sequence > last + 1:
                    self.dropped += sequence - last - 1
                self.last_sequence[source] = sequence
            return sum(self.by_track.values())


def session_config(endpoint: str) -> zenoh.Config:
    """A peer that connects to ``endpoint`` only: no listening, no multicast scouting, no shared memory."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/shared_memory/enabled", "false")
    return conf


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--connect", default="tcp/127.0.0.1:7447", help="the predictor's (or the router's) endpoint")
    p.add_argument("--key", default="hrc/cell1/prediction/*", help="the key expression to subscribe to")
    p.add_argument("--msg", type=Path, default=MSG, help="the Prediction.msg file")
    p.add_argument("--count", type=int, help="stop after this many predictions")
    p.add_argument("--seconds", type=float, help="stop after this long (default: until Ctrl-C)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    store = get_typestore(Stores.ROS2_HUMBLE)  # the ROS 2 standard types, and ours from its .msg file
    store.register(get_types_from_msg(args.msg.read_text(), PREDICTION))
    counter, done = Counter(), threading.Event()

    def on_prediction(sample: zenoh.Sample) -> None:
        received = time.time()
        try:
            prediction = store.deserialize_cdr(sample.payload.to_bytes(), PREDICTION)
        except Exception as exc:  # noqa: BLE001  (rosbags raises assorted errors on a payload that is not one)
            log.warning("%s: not a Prediction (%s: %s)", sample.key_expr, type(exc).__name__, exc)
            return
        log.info("%s", summary(prediction, received))
        attachment = sample.attachment.to_bytes() if sample.attachment is not None else None
        if counter.count(prediction.track_id, str(sample.key_expr), attachment) == args.count:
            done.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    with zenoh.open(session_config(args.connect)) as session:
        subscriber = session.declare_subscriber(args.key, on_prediction)
        log.info("subscribed to %s via %s", args.key, args.connect)
        done.wait(args.seconds)
        subscriber.undeclare()
    tracks = ", ".join(f"{t} {n}" for t, n in sorted(counter.by_track.items())) or "none"
    log.info("%d predictions (%s), %d dropped", sum(counter.by_track.values()), tracks, counter.dropped)
    return 0 if counter.by_track else 1


if __name__ == "__main__":
    raise SystemExit(main())
