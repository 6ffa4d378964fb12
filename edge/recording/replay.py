"""``edge-replay``: publish a dataset clip (npz) or a recording (mcap) onto Zenoh as a mocap system would.

At real time or any speed, with faults on demand: drop joints or whole frames, add noise, jitter
the timestamps, offset the clock, make people come and go. The tool for demos, tests and reproducing
a field problem; the embedded demo runs the same :class:`ReplaySource` in-process, on its own Zenoh
session, and so does this command line.

Everything is prepared before the replay clock starts (clips resampled, recordings decoded, the
typestore built, publishers declared), so the first frame leaves on time and no frames bunch up
behind it. A frame's capture stamp is the time it is scheduled to leave: a consumer that measures
"arrival minus capture stamp" sees only the transport's latency.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import re
import struct
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edge import messages
from edge.config import CellConfig, ReplaySection
from edge.files import dataset_meta_path
from edge.types import TRACK_ID
from edge.io.ros2_keys import dds_type_name
from edge.model.motion import resample
from edge.typedconfig import ConfigError

# a ROS 2 native skeletons topic's data key (edge.io.ros2_keys.topic_key), as recorded by a predictor in ROS 2 mode
ROS_SKELETONS = re.compile(r"\d+/([A-Za-z_][A-Za-z0-9_]*/)+" + re.escape(dds_type_name(messages.SKELETON_FRAME))
                           + r"/RIHS01_[0-9a-f]{64}")
log = logging.getLogger(__name__)

NS = 1_000_000_000


def is_recording(path: str | os.PathLike) -> bool:
    """An edge recording (.mcap) rather than a dataset (.npz)."""
    return Path(path).suffix.lower() == ".mcap"


@dataclass
class ReplayOptions:
    rate_hz: float | None = None  # npz: publish rate; default the clip's
    speed: float = 1.0
    loop: bool = False  # npz
    tracks: int = 1  # npz: this many people, the same clips shifted 1.5 m sideways and 1 s in time
    track_prefix: str = "person"  # npz: track ids person1, person2, ...
    track_period_s: float | None = None  # npz: every this many seconds a track's id is replaced by a fresh one
    track_pause_s: float = 4.0  # npz: ... after a pause this long without its frames (the old one expires)
    drop_joints: float = 0.0  # npz: probability that a joint is reported missing in a frame
    drop_frames: float = 0.0  # npz: probability that a frame is not sent at all
    noise_std: float = 0.0  # npz: m, Gaussian noise on every coordinate
    jitter_std: float = 0.0  # npz: s, Gaussian noise on the capture stamps
    clock_offset: float = 0.0  # npz: s added to every capture stamp
    duration: float | None = None  # stop after this many seconds (wall)
    seed: int = 0
    frame_id: str = "cell"  # npz
    subject: str | None = None  # npz: default the first subject
    clip: str | None = None  # npz: default every clip of the subject, one after another
    meta: str | None = None  # npz: its metadata; default <stem>.meta.json or meta.json beside it
    restamp: bool = True  # mcap: capture stamps moved to the replay's clock (False: sent as recorded)

    #: the options a recording does not use, and why (a recording is replayed once, as recorded)
    NPZ_ONLY = {**ReplaySection.NPZ_ONLY, "meta": "a recording carries its own metadata",
                **{k: "a recording is replayed as recorded, without injected faults"
                   for k in ("drop_joints", "drop_frames", "noise_std", "jitter_std", "clock_offset")},
                **{k: "it replays the recorded tracks" for k in ("track_prefix", "track_period_s", "track_pause_s")}}

    def __post_init__(self):
        def check(ok, name, why):
            if not ok:
                raise ValueError(f"{name}: {why}, got {getattr(self, name)!r}")

        check(self.speed > 0, "speed", "must be positive")
        check(self.rate_hz is None or 1 <= self.rate_hz <= 1000, "rate_hz", "must be in 1..1000 Hz")
        check(self.tracks >= 1, "tracks", "must be at least 1")
        check(bool(re.fullmatch(r"[A-Za-z0-9_-]{1,40}", self.track_prefix)), "track_prefix",
              "must be 1-40 letters, digits, '_' or '-'")
        check(self.track_period_s is None or self.track_period_s > 0, "track_period_s", "must be positive")
        check(self.track_pause_s >= 0, "track_pause_s", "must not be negative")
        for name in ("drop_joints", "drop_frames"):
            check(0 <= getattr(self, name) <= 1, name, "must be a probability in [0, 1]")
        for name in ("noise_std", "jitter_std"):
            check(getattr(self, name) >= 0, name, "must not be negative")
        check(self.duration is None or self.duration > 0, "duration", "must be positive")

    @classmethod
    def from_section(cls, section: ReplaySection, frame_id: str = "cell") -> ReplayOptions:
        """The options of the cell's ``source.replay`` (npz defaults: loop, one track, the clip's rate)."""
        npz = not is_recording(section.path)
        return cls(rate_hz=section.rate_hz, speed=section.speed,
                   loop=(True if section.loop is None else section.loop) if npz else bool(section.loop),
                   tracks=section.tracks or 1, subject=section.subject, clip=section.clip, frame_id=frame_id)

    def recording_conflicts(self) -> list[str]:
        """``"name: not used for a .mcap recording (why)"`` for each npz-only option set to other than its default."""
        defaults = ReplayOptions()
        return [f"{name}: not used for a .mcap recording ({why})" for name, why in self.NPZ_ONLY.items()
                if getattr(self, name) != getattr(defaults, name)]


# -- sources ----------------------------------------------------------------------------------------------------
def load_npz_clips(path: str | Path, subject: str | None = None, clip: str | None = None,
                   meta: str | Path | None = None) -> tuple[list[np.ndarray], list[str], float]:
    """Clips ``[T, J, 3]`` of one subject (one clip, or all of them in order), joint names, rate."""
    path = Path(path)
    info = json.loads(dataset_meta_path(path, meta).read_text())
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
    """(log time ns, key, payload) of every input skeleton frame recorded in an edge recording, by log time."""
    from mcap.reader import make_reader

    out = []
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if schema is not None and schema.name == messages.SKELETON_FRAME and (
                    "/skeleton/" in channel.topic or ROS_SKELETONS.fullmatch(channel.topic.lstrip("/"))):
                out.append((message.log_time, channel.topic.lstrip("/"), message.data))
    out.sort(key=lambda r: r[0])
    return out


def declare_frame_publisher(session, key: str):
    """A mocap-like publisher that blocks rather than drops when a subscriber's link is congested (Zenoh's
    default for put is to drop): a replay is a measurement source, and a frame it loses is a frame no
    subscriber could have recorded."""
    import zenoh

    return session.declare_publisher(key, encoding=zenoh.Encoding.APPLICATION_CDR,
                                     congestion_control=zenoh.CongestionControl.BLOCK)


class _Threaded:
    """``start()`` runs :meth:`run` on a daemon thread and returns self; ``stop()`` stops and joins it
    (idempotent, also before start); ``published`` counts the frames sent."""

    thread_name = "replay"

    def __init__(self):
        self.published = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    def start(self):
        if self._thread is None and not self._stop.is_set():
            self._thread = threading.Thread(target=self._guarded, name=self.thread_name, daemon=True)
            self._thread.start()
        return self

    def _guarded(self) -> None:
        try:
            self.run()
        except Exception as exc:  # a replay that fails (its session closed under it) says so and ends
            self.error = exc
            log.exception("replay stopped: %s", exc)

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout)

    def wait(self, timeout: float | None = None) -> bool:
        """Until the replay has ended by itself (a pass without loop, ``duration``) or was stopped; True if it has."""
        if self._thread is None:
            return True
        self._thread.join(timeout)
        return not self._thread.is_alive()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def run(self) -> None:
        raise NotImplementedError


class Replayer(_Threaded):
    """Dataset clips as ``options.tracks`` people on ``<base>/skeleton/<track>``, with the faults asked for.

    One pass is the clips one after another with a second without frames between them (the person
    leaves and comes back, rather than teleporting), and after the last when looping. Track ``k``
    (from 0) is the same pass shifted ``1.5 k`` m sideways and ``k`` seconds in time: played once, it
    starts ``k`` s after the first; looping, every track starts at once, ``k`` s into the pass. Faults
    (dropped joints and frames, noise, jitter, clock offset) are drawn per track and frame. With
    ``track_period_s`` each track is present that long, then absent ``track_pause_s``, then back under a
    fresh id (``person1``, ``person1-r1``, ``person1-r2``, ...), the tracks staggered over the period:
    people come and go."""

    def __init__(self, session, base: str, clips: list[np.ndarray], joint_names: list[str], rate: float,
                 options: ReplayOptions | None = None):
        super().__init__()
        self.session, self.base = session, base
        self.options = options or ReplayOptions()
        self.joint_names = list(joint_names)
        o = self.options
        self.rate = o.rate_hz or rate
        self.clips = [resample(c, rate, self.rate) for c in clips]
        gap = int(self.rate)
        # one pass as (clip, frame) indices, -1 for the pauses
        which, index = [], []
        for c, clip in enumerate(self.clips):
            if c:
                which += [-1] * gap
                index += [0] * gap
            which += [c] * len(clip)
            index += range(len(clip))
        if o.loop:
            which += [-1] * gap
            index += [0] * gap
        self._which, self._index = np.array(which, np.int64), np.array(index, np.int64)
        self.gid = os.urandom(16)
        messages.typestore()  # built now, not on the first frame's clock

    def frames(self):
        """Endless (or one pass of) the first track's poses; ``None`` marks a step of a pause."""
        n = 0
        while self.options.loop or n < len(self._which):
            c = self._which[n % len(self._which)]
            yield None if c < 0 else self.clips[c][self._index[n % len(self._which)]]
            n += 1

    def track_id(self, k: int, t: float) -> str | None:
        """Track ``k``'s id at ``t`` s into the replay, or None while it is away (``track_period_s``)."""
        o = self.options
        name = f"{o.track_prefix}{k + 1}"
        if o.track_period_s is None:
            return name
        cycle = o.track_period_s + o.track_pause_s
        u = t + k * o.track_period_s / o.tracks
        generation, into = divmod(u, cycle)
        if into >= o.track_period_s:
            return None
        return name if generation == 0 else f"{name}-r{int(generation)}"

    def run(self) -> None:
        o = self.options
        rng = np.random.default_rng(o.seed)
        j = len(self.joint_names)
        length = len(self._which)
        lag = int(self.rate)  # track k is the pass k seconds apart from the first
        end = None if o.loop else length + (o.tracks - 1) * lag
        step = 1.0 / (self.rate * o.speed)
        offsets = [np.array([1.5 * k, 0.0, 0.0], np.float32) for k in range(o.tracks)]
        pubs: dict[str, object] = {}
        seq: dict[str, int] = {}
        current: list[str | None] = [None] * o.tracks

        def publisher(track: str):
            pub = pubs.get(track)
            if pub is None:
                pub = pubs[track] = declare_frame_publisher(self.session, f"{self.base}/skeleton/{track}")
                seq[track] = 0
            return pub

        for k in range(o.tracks):  # declared before the clock starts
            current[k] = self.track_id(k, 0.0)
            if current[k] is not None:
                publisher(current[k])
        start = time.monotonic()
        wall0 = time.time()
        n = 0
        try:
            while end is None or n < end:
                t = n * step  # s into the replay (wall)
                if o.duration is not None and t > o.duration:
                    break
                due = start + t
                delay = due - time.monotonic()
                if delay > 0 and self._stop.wait(delay):
                    break
                if self._stop.is_set():
                    break
                capture = wall0 + t + o.clock_offset
                for k in range(o.tracks):
                    track = self.track_id(k, t)
                    if track != current[k]:  # away, or back under a new id: the old id's publisher goes
                        old = current[k]
                        if old is not None and old in pubs:
                            pubs.pop(old).undeclare()
                            seq.pop(old, None)
                        current[k] = track
                    if track is None:
                        continue
                    if end is None:
                        p = (n + k * lag) % length  # looping: every track from the start, k s further on
                    else:
                        p = n - k * lag  # once: every track plays the whole pass, k s after the first
                        if not 0 <= p < length:
                            continue
                    c = self._which[p]
                    if c < 0:
                        continue
                    if o.drop_frames and rng.random() < o.drop_frames:
                        continue
                    pos = self.clips[c][self._index[p]] + offsets[k]
                    if o.noise_std:
                        pos = pos + rng.normal(0, o.noise_std, pos.shape).astype(np.float32)
                    valid = np.ones(j, np.uint8)
                    if o.drop_joints:
                        valid[rng.random(j) < o.drop_joints] = 0
                    stamp = capture + (rng.normal(0, o.jitter_std) if o.jitter_std else 0.0)
                    msg = messages.skeleton_frame(stamp, track, self.joint_names, pos, valid, frame_id=o.frame_id)
                    payload = messages.encode(msg, messages.SKELETON_FRAME)
                    pub = publisher(track)
                    att = messages.Attachment(seq[track], time.time_ns(), self.gid).encode()
                    seq[track] += 1
                    pub.put(payload, attachment=att)
                    self.published += 1
                n += 1
        finally:
            for p in pubs.values():
                p.undeclare()


@dataclass
class _Prepared:
    key: str
    payload: bytes
    due_ns: int  # after the replay clock's origin
    stamp_ns: int | None  # restamped: the new capture stamp after the wall clock's origin; None: sent as recorded
    patch: str | None  # struct format that writes (sec, nanosec) at byte 4 of the CDR payload; None: re-encode
    msg: object = None  # the decoded frame, for re-encoding when the payload cannot be patched


class RecordingReplayer(_Threaded):
    """The input frames of an edge recording, replayed once in the recorded order.

    ``restamp`` (the default) moves each capture stamp onto the replay's clock: a frame is scheduled to
    leave at ``origin + (its recorded capture stamp - anchor) / speed`` and carries exactly that time as
    its new stamp, so its stamp is its send time and the stamps keep their recorded spacing (divided by
    ``speed``). Each key's frames keep their recorded order; the keys are merged by that schedule. The
    anchor is the first frame's expected capture stamp (its log time plus the median of "capture stamp -
    log time" over the recording), which makes the first frames leave at once rather than wait for, or
    bunch up behind, one frame's latency. Frames whose stamp strays more than
    ``STRAY_S`` from that (a clock fault recorded) keep their place in the arrival schedule and their
    offset; undecodable payloads are sent unchanged at their recorded arrival times. Without
    ``restamp`` every payload is sent byte for byte as recorded, with the recorded arrival spacing.
    ``base`` (e.g. ``hrc/cell2``) publishes every track on ``<base>/skeleton/<track>`` instead of its
    recorded key."""

    STRAY_S = 1.0

    def __init__(self, session, frames: list[tuple[int, str, bytes]], base: str | None = None, speed: float = 1.0,
                 restamp: bool = True, duration: float | None = None):
        super().__init__()
        if speed <= 0:
            raise ValueError(f"speed: must be positive, got {speed!r}")
        self.session, self.base, self.speed, self.restamp, self.duration = session, base, speed, restamp, duration
        self.gid = os.urandom(16)
        self.frames = self._prepare(frames)

    def _key(self, key: str, payload: bytes) -> str:
        if self.base is None:
            return key
        if "/skeleton/" in key:
            return f"{self.base}/skeleton/{key.rsplit('/skeleton/', 1)[1]}"
        if ROS_SKELETONS.fullmatch(key):  # a ROS 2 topic carries every track: the message names its own
            try:
                track = messages.decode(payload, messages.SKELETON_FRAME).track_id
            except messages.MessageError:
                return key
            return f"{self.base}/skeleton/{track}" if TRACK_ID.fullmatch(track) else key
        return key

    def _prepare(self, frames: list[tuple[int, str, bytes]]) -> list[_Prepared]:
        if not frames:
            return []
        decoded = []  # (log_ns, key, payload, stamp_ns | None, patch, msg)
        for log_ns, key, payload in frames:
            stamp_ns = patch = msg = None
            if self.restamp:
                try:
                    msg = messages.decode(payload, messages.SKELETON_FRAME)
                except messages.MessageError:
                    pass  # replayed exactly as recorded
                else:
                    s = msg.header.stamp
                    stamp_ns = s.sec * NS + s.nanosec
                    fmt = {b"\x00\x01": "<iI", b"\x00\x00": ">iI"}.get(bytes(payload[:2]))
                    if fmt and len(payload) >= 12 and struct.unpack_from(fmt, payload, 4) == (s.sec, s.nanosec):
                        patch, msg = fmt, None  # the stamp is bytes 4-11: patched in place, the rest as recorded
            decoded.append((int(log_ns), self._key(key, payload), bytes(payload), stamp_ns, patch, msg))
        log0 = decoded[0][0]
        stamped = [(s - lg) for lg, _, _, s, _, _ in decoded if s is not None]
        offset = int(np.median(stamped)) if stamped else 0  # typical capture stamp - log time
        anchor = log0 + offset
        out = []
        for lg, key, payload, s, patch, msg in decoded:
            arrival = lg - log0
            if s is None:
                out.append(_Prepared(key, payload, round(arrival / self.speed), None, None))
                continue
            since = round((s - anchor) / self.speed)
            stray = abs((s - anchor) - arrival) > self.STRAY_S * NS
            due = round(arrival / self.speed) if stray else since
            out.append(_Prepared(key, payload, due, since, patch, msg))
        lead = max(0, -min(p.due_ns for p in out))  # no frame is due before the origin
        last: dict[str, int] = {}
        for p in out:
            p.due_ns += lead
            if p.stamp_ns is not None:
                p.stamp_ns += lead
            # a key's frames leave in their recorded order (a recorded out-of-order stamp stays out of order,
            # sent right after its predecessor); the keys are merged by due time (arrival jitter between two
            # tracks would otherwise hold one track's frame behind the other's)
            p.due_ns = last[p.key] = max(p.due_ns, last.get(p.key, p.due_ns))
        order = sorted(range(len(out)), key=lambda i: (out[i].due_ns, i))
        return [out[i] for i in order]

    def _payload(self, p: _Prepared, wall0_ns: int) -> bytes:
        if p.stamp_ns is None:
            return p.payload
        sec, nanosec = divmod(wall0_ns + p.stamp_ns, NS)
        if p.patch is not None:
            buf = bytearray(p.payload)
            struct.pack_into(p.patch, buf, 4, sec, nanosec)
            return bytes(buf)
        p.msg.header.stamp = messages.msg_class("builtin_interfaces/msg/Time")(sec=sec, nanosec=nanosec)
        return messages.encode(p.msg, messages.SKELETON_FRAME)

    def run(self) -> None:
        pubs = {}
        seq: dict[str, int] = {}
        for p in self.frames:  # declared before the clock starts
            if p.key not in pubs:
                pubs[p.key] = declare_frame_publisher(self.session, p.key)
                seq[p.key] = 0
        # the origin of both clocks, read together: frame i leaves at mono0 + due and carries wall0 + stamp
        mono0, wall0 = time.monotonic_ns(), time.time_ns()
        end = None if self.duration is None else mono0 + int(self.duration * NS)
        try:
            for p in self.frames:
                due = mono0 + p.due_ns
                if end is not None and due > end:
                    break
                delay = (due - time.monotonic_ns()) / NS
                if delay > 0 and self._stop.wait(delay):
                    break
                if self._stop.is_set():
                    break
                att = messages.Attachment(seq[p.key], time.time_ns(), self.gid).encode()
                seq[p.key] += 1
                pubs[p.key].put(self._payload(p, wall0), attachment=att)
                self.published += 1
        finally:
            for pub in pubs.values():
                pub.undeclare()


class ReplaySource:
    """The one replay source, for ``edge-predict``'s embedded replay and for ``edge-replay``: a dataset
    ``.npz`` (its clips through :class:`Replayer`) or an edge recording ``.mcap`` (its frames through
    :class:`RecordingReplayer`), chosen by the file's suffix.

    ``ReplaySource(session, base, path, options, frame_id).start()`` publishes from a daemon thread and
    returns the source; ``.stop()`` stops and joins it (idempotent; with ``close_session`` it then closes
    the session, which the source owns); ``.run()`` replays in the calling thread instead; ``.wait()``
    waits for a replay that ends by itself; ``.published`` counts frames sent. ``options`` is the cell's
    ``source.replay`` section or :class:`ReplayOptions`; ``base`` is ``<prefix>/<cell>`` (for a recording,
    None keeps the recorded keys). Raises ValueError for an option a recording does not use, or a
    subject or clip the dataset lacks. Everything is loaded and prepared here, before any clock starts."""

    def __init__(self, session, base: str | None, path: str | os.PathLike,
                 options: ReplaySection | ReplayOptions | None = None, frame_id: str | None = None,
                 close_session: bool = False):
        self.session, self.path, self.close_session = session, Path(path), close_session
        if isinstance(options, ReplaySection):
            options = ReplayOptions.from_section(options, frame_id or "cell")
        elif frame_id is not None:
            options = dataclasses.replace(options or ReplayOptions(), frame_id=frame_id)
        self.options = o = options or ReplayOptions()
        if is_recording(self.path):
            conflicts = o.recording_conflicts()
            if conflicts:
                raise ValueError(f"{self.path}: {conflicts[0]}")
            self.player: Replayer | RecordingReplayer = RecordingReplayer(
                session, load_mcap_frames(self.path), base, o.speed, o.restamp, o.duration)
        else:
            clips, names, rate = load_npz_clips(self.path, o.subject, o.clip, o.meta)
            self.player = Replayer(session, base or "hrc/cell1", clips, names, rate, o)

    @classmethod
    def from_config(cls, cfg: CellConfig, session, close_session: bool = True) -> ReplaySource:
        """The cell's ``source.replay`` on ``session`` (which :meth:`stop` closes, unless ``close_session`` is
        False); a file it cannot replay is a ConfigError naming the key (and the session is closed)."""
        r = cfg.source.replay
        try:
            return cls(session, cfg.zenoh.base, cfg.resolve(r.path), r, cfg.skeleton.frame_id, close_session)
        except (ValueError, OSError, KeyError) as exc:
            if close_session:
                session.close()
            text = str(exc)
            key = next((f"source.replay.{k}" for k in ("subject", "clip") if f"no {k}" in text), "source.replay.path")
            raise ConfigError(cfg.source_file, key, text) from None

    @property
    def published(self) -> int:
        return self.player.published

    @property
    def error(self) -> BaseException | None:
        return self.player.error

    running = property(lambda self: self.player.running, doc="whether the player's thread is sending")

    def start(self) -> ReplaySource:
        self.player.start()
        return self

    def run(self) -> None:
        self.player.run()

    def wait(self, timeout: float | None = None) -> bool:
        return self.player.wait(timeout)

    def stop(self, timeout: float = 5.0) -> None:
        self.player.stop(timeout)
        if self.close_session and self.session is not None:
            session, self.session = self.session, None
            session.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="edge-replay", description=__doc__.split("\n\n")[0])
    p.add_argument("source", help="a dataset .npz (positions_3d layout) or an edge recording .mcap")
    p.add_argument("--meta", help="npz metadata (default: <stem>.meta.json or meta.json beside it)")
    p.add_argument("--subject")
    p.add_argument("--clip")
    p.add_argument("--connect", help="Zenoh endpoint to connect to (default tcp/127.0.0.1:7447, or the "
                   "--zenoh-config file's)")
    p.add_argument("--zenoh-config", help="a Zenoh JSON5 configuration file (TLS, auth); --connect goes over it")
    p.add_argument("--prefix", help="key prefix (default hrc; a recording: its recorded keys)")
    p.add_argument("--cell", help="cell name (default cell1; a recording: its recorded keys)")
    p.add_argument("--rate", type=float, help="publish rate in Hz (interpolated); default the clip's")
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument("--loop", action="store_true")
    p.add_argument("--tracks", type=int, default=1)
    p.add_argument("--track-period", type=float, metavar="S",
                   help="every S seconds each track leaves and comes back under a new id (person1-r1, ...)")
    p.add_argument("--track-pause", type=float, default=4.0, metavar="S",
                   help="with --track-period: seconds a track is away before its new id appears (default 4)")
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
    try:
        opts = ReplayOptions(rate_hz=args.rate, speed=args.speed, loop=args.loop, tracks=args.tracks,
                             track_period_s=args.track_period, track_pause_s=args.track_pause,
                             drop_joints=args.drop_joints, drop_frames=args.drop_frames, noise_std=args.noise,
                             jitter_std=args.jitter, clock_offset=args.clock_offset, duration=args.duration,
                             seed=args.seed, subject=args.subject, clip=args.clip, meta=args.meta,
                             restamp=not args.no_restamp)
    except ValueError as exc:
        p.error(str(exc))
    if is_recording(args.source):
        conflicts = opts.recording_conflicts()
        if conflicts:
            p.error(conflicts[0])
        base = None if args.prefix is None and args.cell is None else f"{args.prefix or 'hrc'}/{args.cell or 'cell1'}"
    else:
        if args.no_restamp:
            p.error("--no-restamp: only for a .mcap recording")
        base = f"{args.prefix or 'hrc'}/{args.cell or 'cell1'}"

    import zenoh

    from edge.io.zenoh_session import init_zenoh_log, open_peer

    init_zenoh_log()
    try:
        connect = [args.connect] if args.connect else None if args.zenoh_config else ["tcp/127.0.0.1:7447"]
        session = open_peer(connect, file=args.zenoh_config)
    except (zenoh.ZError, ValueError) as exc:
        log.error("cannot open the Zenoh session (%s): %s", args.zenoh_config or args.connect, exc)
        return 2
    try:
        try:
            source = ReplaySource(session, base, args.source, opts)
        except (ValueError, OSError) as exc:
            log.error("%s", exc)
            return 2
        try:
            source.run()
        except KeyboardInterrupt:
            pass
        log.info("published %d frames", source.published)
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
