"""Publish one person's skeleton frames as a mocap system does: 17 joints, at 120 Hz, on Zenoh.

Start a predictor that listens for a mocap system (``source.kind: zenoh``, docs/connecting-mocap.md), then:

    .venv/bin/python examples/publish_skeleton.py --connect tcp/127.0.0.1:7447 --seconds 30

Each frame is a ``transfusion_msgs/msg/SkeletonFrame``, CDR-encoded by ``edge.messages``, put on
``<prefix>/<cell>/skeleton/<track>`` with the capture time as its stamp and rmw_zenoh's attachment (sequence
number, source time, publisher id). The motion is a shipped CMU clip (``--motion clip``, played forwards then
backwards so the person never jumps) or a synthetic walk (``--motion synthetic``). Ctrl-C stops it.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import zenoh

import edge
from edge import messages
from edge.recording.loaders import load_npz_clips

log = logging.getLogger("publish_skeleton")

# The model's 17 joints in the order every frame carries them (another order or other names: the cell YAML's
# skeleton.joint_names and skeleton.mapping).
JOINTS = ["Hip", "RHip", "RKnee", "RAnkle", "LHip", "LKnee", "LAnkle", "Spine", "Thorax", "Neck", "Head",
          "LShoulder", "LElbow", "LWrist", "RShoulder", "RElbow", "RWrist"]
CLIPS = Path(edge.__file__).parent / "assets" / "demo_clips.npz"  # CMU clips, 17 joints, 50 Hz, metres, y up

# A person standing at the origin, facing +z: metres in the cell frame, y up.
REST = np.array([
    [0.00, 0.95, 0.00],                                          # Hip (the root)
    [-0.10, 0.88, 0.00], [-0.11, 0.47, 0.02], [-0.12, 0.07, 0.00],  # RHip, RKnee, RAnkle
    [0.10, 0.88, 0.00], [0.11, 0.47, 0.02], [0.12, 0.07, 0.00],     # LHip, LKnee, LAnkle
    [0.00, 1.18, 0.00], [0.00, 1.31, 0.00], [0.00, 1.48, -0.02], [0.00, 1.58, -0.03],  # Spine ... Head
    [0.19, 1.36, -0.02], [0.21, 1.09, -0.03], [0.21, 0.83, 0.03],   # LShoulder, LElbow, LWrist
    [-0.19, 1.36, -0.02], [-0.21, 1.09, -0.03], [-0.21, 0.83, 0.03],  # RShoulder, RElbow, RWrist
], np.float32)


def synthetic_motion(t: float) -> np.ndarray:
    """A walk to and fro along x (1.6 m, 0.1 Hz), arms and legs swinging at 0.9 steps a second: ``[17, 3]``."""
    p = REST.copy()
    p[:, 0] += 0.8 * np.sin(2 * np.pi * 0.1 * t)
    swing = np.sin(2 * np.pi * 0.9 * t)
    p[[12, 13], 2] += np.array([0.08, 0.16]) * swing  # left arm forward while the left leg goes back
    p[[15, 16], 2] -= np.array([0.08, 0.16]) * swing
    p[[5, 6], 2] -= np.array([0.10, 0.18]) * swing
    p[[2, 3], 2] += np.array([0.10, 0.18]) * swing
    p[[5, 6], 1] += 0.05 * max(swing, 0.0)  # the foot that swings forward lifts
    p[[2, 3], 1] += 0.05 * max(-swing, 0.0)
    return p


def clip_motion(path: Path, subject: str | None) -> Callable[[float], np.ndarray]:
    """The longest clip of ``subject`` in a dataset ``.npz``, as a function of time, forwards then backwards."""
    clips, names, rate = load_npz_clips(path, subject)
    if names != JOINTS:
        raise SystemExit(f"{path}: joints {names} are not the model's {JOINTS}")
    clip = max(clips, key=len)
    last = len(clip) - 1

    def at(t: float) -> np.ndarray:
        x = t * rate % (2 * last)
        x = x if x <= last else 2 * last - x
        a = min(int(x), last - 1)
        w = x - a
        return (1 - w) * clip[a] + w * clip[a + 1]

    return at


def session_config(endpoint: str) -> zenoh.Config:
    """A peer that connects to ``endpoint`` only: no listening, no multicast scouting, no shared memory."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/shared_memory/enabled", "false")
    return conf


def publish(session: zenoh.Session, key: str, track: str, motion: Callable[[float], np.ndarray], rate: float,
            seconds: float | None) -> int:
    """Puts a frame every ``1 / rate`` s for ``seconds`` (None: until interrupted); returns the frames sent."""
    publisher = session.declare_publisher(key)
    gid = os.urandom(16)  # this publisher's id in the attachment
    start = time.time()
    sent = 0
    try:
        while seconds is None or sent < round(seconds * rate):
            due = start + sent / rate
            if (delay := due - time.time()) > 0:
                time.sleep(delay)
            # the capture time: a mocap clock ticks evenly even when this sender runs late
            frame = messages.skeleton_frame(due, track, JOINTS, motion(due - start))
            attachment = messages.Attachment(sent + 1, time.time_ns(), gid).encode()
            publisher.put(messages.encode(frame, messages.SKELETON_FRAME), attachment=attachment)
            sent += 1
            if sent % round(5 * rate) == 0:
                log.info("%d frames sent on %s", sent, key)
    except KeyboardInterrupt:
        pass
    finally:
        publisher.undeclare()
    return sent


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--connect", default="tcp/127.0.0.1:7447", help="the predictor's (or the router's) endpoint")
    p.add_argument("--prefix", default="hrc", help="zenoh.prefix of the cell YAML")
    p.add_argument("--cell", default="cell1", help="zenoh.cell of the cell YAML")
    p.add_argument("--track", default="person1", help="the person's track id: 1-64 of A-Z a-z 0-9 _ -")
    p.add_argument("--rate", type=float, default=120.0, help="frames per second")
    p.add_argument("--seconds", type=float, help="stop after this long (default: until Ctrl-C)")
    p.add_argument("--motion", choices=("clip", "synthetic"), default="clip")
    p.add_argument("--clips", type=Path, default=CLIPS, help="a dataset .npz of 17-joint clips (--motion clip)")
    p.add_argument("--subject", default="S02", help="the subject whose longest clip is played (--motion clip)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    motion = synthetic_motion if args.motion == "synthetic" else clip_motion(args.clips, args.subject)
    key = f"{args.prefix}/{args.cell}/skeleton/{args.track}"
    with zenoh.open(session_config(args.connect)) as session:
        alive = f"{args.prefix}/{args.cell}/alive/predictor"
        if not any(r.ok is not None for r in session.liveliness().get(alive, timeout=2.0)):
            log.warning("no predictor seen at %s (no liveliness token %s): publishing anyway", args.connect, alive)
        log.info("publishing %s motion on %s at %g Hz", args.motion, key, args.rate)
        sent = publish(session, key, args.track, motion, args.rate, args.seconds)
    log.info("%d frames sent", sent)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
