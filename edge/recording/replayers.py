"""The replayers: :class:`Replayer` (dataset clips as people, with faults) and :class:`RecordingReplayer`
(an edge recording's input frames, in the recorded order), each publishing from its own thread."""

from __future__ import annotations

import logging
import os
import struct
import threading
import time
from dataclasses import dataclass

import numpy as np

from edge import messages
from edge.model.motion import resample
from edge.recording.loaders import ROS_SKELETONS
from edge.recording.options import ReplayOptions
from edge.runtime.threads import start_thread
from edge.types import TRACK_ID

log = logging.getLogger(__name__)

NS = 1_000_000_000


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
            self._thread = start_thread(self.thread_name, self._guarded)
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
