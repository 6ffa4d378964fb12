"""``edge-replay``: publish a dataset clip (npz) or a recording (mcap) onto Zenoh as a mocap system would.

At real time or any speed, with faults on demand: drop joints or whole frames, add noise, jitter
the timestamps, offset the clock. The tool for demos, tests and reproducing a field problem; the
embedded demo runs the same :class:`Replayer` in-process, on its own Zenoh session.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import messages
from .model.motion import resample

log = logging.getLogger(__name__)


@dataclass
class ReplayOptions:
    rate_hz: float | None = None  # publish rate; default the clip's
    speed: float = 1.0
    loop: bool = False
    tracks: int = 1
    track_prefix: str = "person"
    drop_joints: float = 0.0  # probability that a joint is reported missing in a frame
    drop_frames: float = 0.0  # probability that a frame is not sent at all
    noise_std: float = 0.0  # m, Gaussian noise on every coordinate
    jitter_std: float = 0.0  # s, Gaussian noise on the capture stamps
    clock_offset: float = 0.0  # s added to every capture stamp
    duration: float | None = None  # stop after this many seconds (wall)
    seed: int = 0
    frame_id: str = "cell"


def load_npz_clips(path: str | Path, subject: str | None = None, clip: str | None = None,
                   meta: str | Path | None = None) -> tuple[list[np.ndarray], list[str], float]:
    """Clips ``[T, J, 3]`` of one subject (one clip, or all of them in order), joint names, rate."""
    path = Path(path)
    meta_path = Path(meta) if meta else path.with_name(path.stem + ".meta.json")
    if not meta_path.exists():
        meta_path = path.with_name("meta.json")
    info = json.loads(meta_path.read_text())
    with np.load(path, allow_pickle=True) as data:
        positions = data["positions_3d"].item()
    subject = subject or sorted(positions)[0]
    if subject not in positions:
        raise ValueError(f"{path}: no subject {subject!r} (have {sorted(positions)})")
    names = [clip] if clip else sorted(positions[subject])
    missing = [n for n in names if n not in positions[subject]]
    if missing:
        raise ValueError(f"{path}: subject {subject} has no clip {missing[0]!r}")
    return [np.asarray(positions[subject][n], np.float32) for n in names], list(info["joint_names"]), float(info["fps"])


def load_mcap_frames(path: str | Path) -> list[tuple[int, str, bytes]]:
    """(log time ns, key, payload) of every input skeleton frame recorded in an edge recording."""
    from mcap.reader import make_reader

    out = []
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if schema is not None and schema.name == messages.SKELETON_FRAME and "/skeleton/" in channel.topic:
                out.append((message.log_time, channel.topic.lstrip("/"), message.data))
    out.sort(key=lambda r: r[0])
    return out


class Replayer:
    """Publishes frames on ``<base>/skeleton/<track>`` from its own thread (or :meth:`run` in the foreground)."""

    def __init__(self, session, base: str, clips: list[np.ndarray], joint_names: list[str], rate: float,
                 options: ReplayOptions | None = None):
        self.session, self.base = session, base
        self.options = options or ReplayOptions()
        self.joint_names = list(joint_names)
        o = self.options
        self.rate = o.rate_hz or rate
        self.clips = [resample(c, rate, self.rate) for c in clips]
        self.published = 0
        self.payloads: list[tuple[str, bytes]] | None = None  # set to [] to keep what was sent (tests)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.gid = os.urandom(16)

    def start(self) -> Replayer:
        self._thread = threading.Thread(target=self.run, name="replay", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread:
            self._thread.join(5)

    def frames(self):
        """Endless (or one pass of) frames of every clip in turn; ``None`` marks a pause between clips
        (one second without frames: the person leaves and comes back, rather than teleporting)."""
        gap = [None] * int(self.rate)
        first = True
        while True:
            for clip in self.clips:
                if not first:
                    yield from gap
                first = False
                yield from clip
            if not self.options.loop:
                return

    def run(self) -> None:
        o = self.options
        rng = np.random.default_rng(o.seed)
        tracks = [f"{o.track_prefix}{i + 1}" for i in range(o.tracks)]
        pubs = {t: self.session.declare_publisher(f"{self.base}/skeleton/{t}") for t in tracks}
        seq = dict.fromkeys(tracks, 0)
        period = 1.0 / (self.rate * o.speed)
        start = time.monotonic()
        wall0 = time.time()
        offsets = [np.array([1.5 * i, 0.0, 0.0], np.float32) for i in range(o.tracks)]
        frames = self.frames()
        history = []
        j = len(self.joint_names)
        i = 0
        while not self._stop.is_set():
            try:
                pose = next(frames)
            except StopIteration:
                break
            due = start + i * period
            i += 1
            if pose is None:
                history.clear()
                continue
            history.append(pose)
            delay = due - time.monotonic()
            if delay > 0 and self._stop.wait(delay):
                break
            if o.duration is not None and time.monotonic() - start > o.duration:
                break
            capture = wall0 + (due - start) + o.clock_offset
            for k, track in enumerate(tracks):
                # track k replays the clip k seconds behind the first, shifted sideways
                lag = int(k * self.rate)
                src = history[-1 - lag] if lag < len(history) else None
                if src is None or (o.drop_frames and rng.random() < o.drop_frames):
                    continue
                pos = src + offsets[k]
                if o.noise_std:
                    pos = pos + rng.normal(0, o.noise_std, pos.shape).astype(np.float32)
                valid = np.ones(j, np.uint8)
                if o.drop_joints:
                    valid[rng.random(j) < o.drop_joints] = 0
                stamp = capture + (rng.normal(0, o.jitter_std) if o.jitter_std else 0.0)
                msg = messages.skeleton_frame(stamp, track, self.joint_names, pos, valid, frame_id=o.frame_id)
                payload = messages.encode(msg, messages.SKELETON_FRAME)
                att = messages.Attachment(seq[track], time.time_ns(), self.gid).encode()
                seq[track] += 1
                pubs[track].put(payload, attachment=att)
                if self.payloads is not None:
                    self.payloads.append((f"{self.base}/skeleton/{track}", payload))
                self.published += 1
            if len(history) > 10 * self.rate * max(o.tracks, 1):
                del history[: len(history) // 2]
        for p in pubs.values():
            p.undeclare()


def replay_recording(session, frames: list[tuple[int, str, bytes]], speed: float = 1.0, restamp: bool = True,
                     stop: threading.Event | None = None) -> int:
    """Publish recorded payloads with their recorded spacing; ``restamp`` shifts capture stamps to now."""
    if not frames:
        return 0
    stop = stop or threading.Event()
    t0_log = frames[0][0]
    start = time.monotonic()
    shift = None
    pubs = {}
    sent = 0
    for log_time, key, payload in frames:
        due = start + (log_time - t0_log) / 1e9 / speed
        delay = due - time.monotonic()
        if delay > 0 and stop.wait(delay):
            break
        if restamp:
            try:
                msg = messages.decode(payload, messages.SKELETON_FRAME)
            except messages.MessageError:
                pass  # replay bad bytes exactly as recorded
            else:
                t = messages.seconds(msg.header.stamp)
                if shift is None:
                    shift = time.time() - t
                msg.header.stamp = messages.stamp(t + shift)
                payload = messages.encode(msg, messages.SKELETON_FRAME)
        pub = pubs.get(key) or pubs.setdefault(key, session.declare_publisher(key))
        pub.put(payload)
        sent += 1
    for p in pubs.values():
        p.undeclare()
    return sent


def main(argv: list[str] | None = None) -> int:
    import zenoh

    p = argparse.ArgumentParser(prog="edge-replay", description=__doc__.split("\n\n")[0])
    p.add_argument("source", help="a dataset .npz (positions_3d layout) or an edge recording .mcap")
    p.add_argument("--meta", help="npz metadata (default: <stem>.meta.json or meta.json beside it)")
    p.add_argument("--subject")
    p.add_argument("--clip")
    p.add_argument("--connect", default="tcp/127.0.0.1:7447", help="Zenoh endpoint to connect to")
    p.add_argument("--zenoh-config", help="a full Zenoh JSON5 configuration file instead of --connect")
    p.add_argument("--prefix", default="hrc")
    p.add_argument("--cell", default="cell1")
    p.add_argument("--rate", type=float, help="publish rate in Hz (interpolated); default the clip's")
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument("--loop", action="store_true")
    p.add_argument("--tracks", type=int, default=1)
    p.add_argument("--drop-joints", type=float, default=0.0)
    p.add_argument("--drop-frames", type=float, default=0.0)
    p.add_argument("--noise", type=float, default=0.0, help="m")
    p.add_argument("--jitter", type=float, default=0.0, help="s")
    p.add_argument("--clock-offset", type=float, default=0.0, help="s")
    p.add_argument("--duration", type=float)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-restamp", action="store_true", help="mcap: send recorded capture stamps unchanged")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.zenoh_config:
        conf = zenoh.Config.from_file(args.zenoh_config)
    else:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
        conf.insert_json5("listen/endpoints", "[]")
        conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    try:
        if args.source.endswith(".mcap"):
            n = replay_recording(session, load_mcap_frames(args.source), args.speed, not args.no_restamp)
        else:
            clips, names, rate = load_npz_clips(args.source, args.subject, args.clip, args.meta)
            opts = ReplayOptions(rate_hz=args.rate, speed=args.speed, loop=args.loop, tracks=args.tracks,
                                 drop_joints=args.drop_joints, drop_frames=args.drop_frames, noise_std=args.noise,
                                 jitter_std=args.jitter, clock_offset=args.clock_offset, duration=args.duration,
                                 seed=args.seed)
            r = Replayer(session, f"{args.prefix}/{args.cell}", clips, names, rate, opts)
            try:
                r.run()
            except KeyboardInterrupt:
                pass
            n = r.published
        log.info("published %d frames", n)
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
