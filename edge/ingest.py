"""Stage 1: raw Zenoh samples -> validated skeleton frames in the model's joint order, or faults.

The Zenoh callback only bounds and queues ``(key, payload, attachment, receive time)`` (:class:`Inbox`);
decoding and every check happen on the ingest thread, never in the callback. Everything that arrives
is untrusted, the key and the attachment as much as the payload: names are checked as whole strings
(``fullmatch``), sizes are bounded before decoding, and untrusted text is only ever shown escaped
(:func:`escape`). A frame with a few bad joints (NaN, absurd values) is kept with those joints marked
missing; a frame that cannot be used at all is refused. Either way the fault says what was wrong.
"""

from __future__ import annotations

import collections
import re
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from . import messages
from .messages.skeleton_cdr import CdrError, SkeletonReader

TRACK_ID = re.compile(r"[A-Za-z0-9_\-]{1,64}")  # always with fullmatch: '$' would accept a final newline
MAX_KEY_BYTES = 256  # a longer key cannot be ours; refused before anything else looks at it
MAX_ATTACHMENT_BYTES = 64  # rmw_zenoh's attachment is 33 bytes
KEPT_PAYLOAD_BYTES = 4096  # of a refused oversized payload, this much is kept for the record


def escape(text: str, limit: int = 96) -> str:
    """An untrusted string as it may be shown in a log line or a fault: quoted, control characters escaped,
    cut to ``limit`` characters (so a key with a newline or a NUL can never forge or break a log line)."""
    cut = text if len(text) <= limit else text[:limit]
    return repr(cut) + ("..." if len(text) > limit else "")


def frame_size_limit(joint_names: list[str], frame_id_bytes: int = 256) -> int:
    """A generous upper bound for the CDR size of a SkeletonFrame with these joints: twice the largest
    honest encoding (header with a ``frame_id`` up to 256 bytes, a 64-character track id, the names,
    positions, valid flags and variances, with CDR's length prefixes and padding) plus 1 KiB."""
    names = sum(4 + len(n.encode()) + 1 + 3 for n in joint_names) + 4
    j = len(joint_names)
    honest = 4 + 8 + 4 + frame_id_bytes + 4 + 4 + 64 + 4 + names + (4 + 12 * j) + (4 + j + 3) + (4 + 4 * j) + 16
    return 2 * honest + 1024


@dataclass
class RawMessage:
    key: str
    payload: bytes
    attachment: bytes | None
    received: float  # local wall clock, seconds since the epoch
    size: int = -1  # the payload's size on the wire (-1: len(payload)); larger when only a prefix was kept

    def __post_init__(self):
        if self.size < 0:
            self.size = len(self.payload)


@dataclass
class Frame:
    track_id: str
    stamp: float  # capture time, seconds since the epoch
    positions: np.ndarray  # [J, 3] in the model's joint order (model frame)
    valid: np.ndarray  # [J] bool
    variance: np.ndarray | None  # [J] m^2 or None
    raw: RawMessage


@dataclass
class Fault:
    kind: str
    detail: str  # what was wrong; untrusted text in it is escaped
    raw: RawMessage | None = None
    track_id: str | None = None  # as claimed by the key (untrusted: escape before showing it)
    refused: bool = True  # False: the frame was still used (e.g. a few joints masked)


class Inbox:
    """The queue between the Zenoh callback and the ingest thread, fair to every key.

    Keys of tracks the ingest stage has accepted frames from (:meth:`trust`) each have a queue of their
    own (at most ``per_key`` messages), served first, round-robin, ``quantum`` messages a key per round.
    Every other key (a new person, or a flood) has a queue of its own in a shared lane of ``untrusted``
    messages (at most ``untrusted_per_key`` a key), served round-robin one message a key, ``max(
    untrusted_quantum, trusted served)`` messages a round; a key whose first message has not been looked at
    yet goes before every other, so a person who appears during a flood is accepted within a round, and
    until then its messages take room from the longest queue that has been served (or, with none, from the
    earliest key not yet looked at). When that lane is full, the oldest message of
    the longest queue of a key already served makes room (a key is not served until the round that held
    its first message has been handled, and is never the one to make room before: that message decides
    whether it is a track), so a flood costs only its own messages: a
    known track keeps its rate and latency, and a person who appears during a flood still gets in. What is dropped is returned by
    :meth:`put` (to be counted); the ingest thread never sees it.
    """

    def __init__(self, capacity: int = 50_000, per_key: int = 1024, untrusted: int = 4096, quantum: int = 64,
                 untrusted_quantum: int = 64, untrusted_per_key: int = 256):
        self.capacity, self.per_key, self.untrusted_capacity = capacity, per_key, untrusted
        self.quantum, self.untrusted_quantum, self.untrusted_per_key = quantum, untrusted_quantum, untrusted_per_key
        self._trusted: dict[str, collections.deque[RawMessage]] = {}
        self._untrusted: dict[str, collections.deque[RawMessage]] = {}  # in service order (round-robin)
        self._untrusted_size = 0
        self._longest: str | None = None  # of the untrusted keys served before, the one with the most queued
        self._served: set[str] = set()  # untrusted keys with a queue that has been served at least once
        self._fresh: dict[str, None] = {}  # untrusted keys whose first message waits, oldest first
        # untrusted keys whose first message was handed out by the last round: the ingest stage has not yet
        # said whether they are tracks, so they do not make room yet (a person's queue grows at its frame rate
        # while the round that holds its first frame is handled, faster than a flooder's share)
        self._deciding: set[str] = set()
        self._lock = threading.Condition()
        self._size = 0
        self.overflow = 0
        # why messages were dropped: a known track's queue full; an unknown key at its own cap; the shared lane
        # full and no served queue to take from (a key not yet looked at, or an unknown key's own queue the
        # longest); an older message of the longest served queue dropped to make room
        self.drops = dict.fromkeys(("track_queue_full", "key_cap", "no_room_for_new_key", "own_queue_longest",
                                    "made_room"), 0)

    @classmethod
    def from_config(cls, cfg) -> Inbox:
        """From the cell's ``ingest`` section."""
        return cls(cfg.backlog, cfg.per_track_backlog, cfg.untrusted_backlog)

    def trust(self, key: str) -> None:
        """Give ``key`` a queue of its own among the known tracks, with what it has queued, in order."""
        if key in self._trusted:
            return
        with self._lock:
            if key not in self._trusted:
                mine = self._untrusted.pop(key, None) or collections.deque()
                self._served.discard(key)
                self._deciding.discard(key)
                self._fresh.pop(key, None)
                self._untrusted_size -= len(mine)
                self._trusted[key] = mine

    def distrust(self, key: str) -> None:
        """The track is gone: its key is one of the others again (queued messages keep their order)."""
        with self._lock:
            q = self._trusted.pop(key, None)
            if q:
                self._untrusted[key] = q
                self._untrusted_size += len(q)

    def put(self, item: RawMessage) -> RawMessage | None:
        """Queue ``item``; returns the message dropped to keep the bounds (``item`` itself, or the oldest of the
        longest untrusted queue), or None."""
        with self._lock:
            q = self._trusted.get(item.key)
            if q is not None:
                if len(q) >= self.per_key or self._size >= self.capacity:
                    self.overflow += 1
                    self.drops["track_queue_full"] += 1
                    return item
                dropped = None
            else:
                q = self._untrusted.get(item.key)
                mine = len(q) if q is not None else 0
                dropped = None
                if mine >= self.untrusted_per_key:
                    self.overflow += 1
                    self.drops["key_cap"] += 1
                    return item
                if self._untrusted_size >= self.untrusted_capacity or self._size >= self.capacity:
                    victim = self._untrusted.get(self._longest) if self._longest in self._served else None
                    # a key already served gives way only to a shorter queue; one not yet looked at (a person
                    # who just appeared, perhaps) takes room from the longest served queue whatever its length
                    if victim is None and item.key not in self._served:  # nothing served yet: a new key takes
                        dropped = self._from_fresh(item.key)  # the newest message of the longest new queue
                        if dropped is None:
                            self.overflow += 1
                            self.drops["no_room_for_new_key"] += 1
                            return item
                    elif victim is None or (len(victim) <= mine + 1 and item.key in self._served):
                        self.overflow += 1
                        self.drops["no_room_for_new_key" if victim is None else "own_queue_longest"] += 1
                        return item
                    else:
                        dropped = victim.popleft()
                    self._untrusted_size -= 1
                    self._size -= 1
                    self.overflow += 1
                    self.drops["made_room"] += 1
                    if victim is not None and not victim:  # gone: the next longest served one makes room next
                        del self._untrusted[self._longest]
                        self._served.discard(self._longest)
                        self._longest = max(self._served, key=lambda k: len(self._untrusted[k]), default=None)
                if q is None:
                    q = self._untrusted[item.key] = collections.deque()
                    if item.key not in self._served:
                        self._fresh[item.key] = None
                self._untrusted_size += 1
                if item.key in self._served:
                    longest = self._untrusted.get(self._longest) if self._longest else None
                    if longest is None or len(q) + 1 > len(longest):
                        self._longest = item.key
            q.append(item)
            self._size += 1
            if self._size == 1:  # the ingest thread only ever waits on an empty inbox
                self._lock.notify()
        return dropped

    def _from_fresh(self, key: str) -> RawMessage | None:
        """The newest message of the earliest key not yet looked at (other than ``key``) whose queue holds more
        than its first message (which decides whether the key is a track), or None. Under the lock.

        The earliest, not the longest: keys are looked at in the order they came, so the earliest is decided
        next, while the newest may be a person who appeared after a flood of new keys began (at 120 Hz its
        queue grows faster than a flooder's share, and would be the longest)."""
        for k in self._fresh:
            if k != key and len(self._untrusted[k]) >= 2:
                return self._untrusted[k].pop()
        return None

    def get_batch(self, timeout: float) -> list[RawMessage]:
        """One round: up to ``quantum`` messages of every known track, then a bounded share of the others."""
        with self._lock:
            if not self._size:
                self._lock.wait(timeout)
            # the round before was handled: a key still here whose first message was in it was not accepted
            self._served.update(k for k in self._deciding if k in self._untrusted)
            self._deciding.clear()
            out: list[RawMessage] = []
            for q in self._trusted.values():
                for _ in range(min(self.quantum, len(q))):
                    out.append(q.popleft())
            budget = min(max(self.untrusted_quantum, len(out)), self._untrusted_size)
            for _ in range(budget):
                key = next(iter(self._fresh)) if self._fresh else next(iter(self._untrusted))
                first = key in self._fresh
                self._fresh.pop(key, None)
                q = self._untrusted.pop(key)
                out.append(q.popleft())
                if q:
                    self._untrusted[key] = q  # to the end of the rotation
                    if first:  # once this round is handled it may have to make room
                        self._deciding.add(key)
                    elif key not in self._deciding:
                        self._served.add(key)
                else:
                    self._served.discard(key)
            self._untrusted_size -= budget
            self._size -= len(out)
            # the longest served queue, looked for once a round (serving shortens queues)
            self._longest = max(self._served, key=lambda k: len(self._untrusted[k]), default=None)
        return out

    def drain(self) -> list[RawMessage]:
        """Everything still queued (at shutdown)."""
        with self._lock:
            out = [m for q in self._trusted.values() for m in q] + [m for q in self._untrusted.values() for m in q]
            for q in self._trusted.values():
                q.clear()
            self._untrusted.clear()
            self._served.clear()
            self._deciding.clear()
            self._fresh.clear()
            self._size = self._untrusted_size = 0
        return out

    def __len__(self) -> int:
        return self._size


def sample_queuer(inbox: Inbox, status, max_payload_bytes: int, kept_payload_bytes: int = KEPT_PAYLOAD_BYTES):
    """The Zenoh subscriber callback: bounds what arrived and queues it, nothing more (decoding is the ingest
    thread's). Of a payload over ``max_payload_bytes`` only a prefix is kept, for the record of its refusal."""
    def on_sample(sample) -> None:
        size, att = len(sample.payload), sample.attachment
        payload = sample.payload.to_bytes()
        if size > max_payload_bytes:
            payload = payload[:kept_payload_bytes]
        raw = RawMessage(str(sample.key_expr)[:1024], payload, att.to_bytes()[:1024] if att else None, time.time(),
                         size)
        dropped = inbox.put(raw)
        if dropped is not None:
            status.fault("backlog", f"ingest queue full for {escape(dropped.key)}: message dropped unrecorded (a "
                         f"flood costs its own messages)")

    return on_sample


def parse_attachment(raw: RawMessage) -> tuple[messages.Attachment | None, Fault | None]:
    """The rmw_zenoh attachment if it is one, with plausible values; otherwise None and a fault (the frame
    itself is still used: the attachment only numbers messages and stamps their sending)."""
    if raw.attachment is None:
        return None, None
    att = messages.Attachment.decode(raw.attachment) if len(raw.attachment) <= MAX_ATTACHMENT_BYTES else None
    if att is None:
        why = f"{len(raw.attachment)} bytes, not rmw_zenoh's 33-byte layout"
    elif att.sequence_number < 0 or att.source_timestamp <= 0:
        why = f"sequence number {att.sequence_number}, source timestamp {att.source_timestamp} ns"
        att = None
    else:
        return att, None
    return None, Fault("attachment", f"attachment on {escape(raw.key)} ignored: {why}", raw, refused=False)


class CellRotation:
    """The one place that turns positions between the cell's frame and the model's (90 degrees about the
    remaining axis when their up axes differ; the identity, at no cost, when they agree)."""

    def __init__(self, cell_up: str, model_up: str):
        self.matrix = up_rotation(cell_up, model_up)
        if self.matrix is not None:  # a signed permutation of the axes: a gather and a sign, exact in x's dtype
            R = self.matrix  # (x @ R)[..., j] = x[..., i] R[i, j] for the one i where R[i, j] != 0
            self._to_cell = (np.abs(R).argmax(axis=0), R.sum(axis=0))
            self._to_model = (np.abs(R).argmax(axis=1), R.sum(axis=1))

    def to_model(self, x: np.ndarray) -> np.ndarray:
        """``x @ matrix.T`` (the identity when the up axes agree), in ``x``'s dtype."""
        return x if self.matrix is None else _signed_take(x, *self._to_model)

    def to_cell(self, x: np.ndarray) -> np.ndarray:
        """``x @ matrix``: a prediction's ~1 MB of hypotheses in a gather, not a float64 product per point."""
        return x if self.matrix is None else _signed_take(x, *self._to_cell)


def _signed_take(x: np.ndarray, take: np.ndarray, sign: np.ndarray) -> np.ndarray:
    out = x[..., take]
    out *= sign.astype(out.dtype)
    return out


@dataclass
class FrameDecoder:
    """Decodes SkeletonFrame payloads arriving on ``<base>/skeleton/<track>`` and checks their content."""

    base: str
    model_joints: list[str]
    input_joints: list[str]  # the names (and order) every input frame must carry
    mapping: dict[str, str] = field(default_factory=dict)  # input name -> model name
    max_abs_coordinate: float = 50.0
    rotation: CellRotation | None = None  # cell frame -> model frame (None: the same up axis)
    max_payload_bytes: int | None = None  # None: derived from the input joints (frame_size_limit)
    ros_key: str | None = None  # ROS 2 native mode: the skeletons topic's data key (every track on one key)

    def __post_init__(self):
        mapped = [self.mapping.get(n, n) for n in self.input_joints]
        missing = [n for n in self.model_joints if n not in mapped]
        if missing:
            raise ValueError(f"input joints do not provide the model's joints {missing}")
        # input position i -> model joint order[i]; take[j] = input index of model joint j
        self.take = np.array([mapped.index(n) for n in self.model_joints])
        self.prefix = f"{self.base}/skeleton/"
        self.expected = list(self.input_joints)
        self.reader = SkeletonReader(self.expected)  # the configured names take its fast path
        if self.max_payload_bytes is None:
            self.max_payload_bytes = frame_size_limit(self.expected)

    @classmethod
    def from_config(cls, cfg, model_joints: list[str], rotation: CellRotation) -> FrameDecoder:
        """For the cell's skeleton section (``cfg``: the CellConfig); a mismatch is a configuration error."""
        from .typedconfig import ConfigError

        inverse = {v: k for k, v in cfg.skeleton.mapping.items()}
        input_joints = cfg.skeleton.joint_names or [inverse.get(n, n) for n in model_joints]
        ros_key = None
        if cfg.ros2.enabled:
            from .ros2 import topic_key

            ros_key = topic_key(cfg.ros2.domain_id, cfg.ros2.skeletons_topic, messages.SKELETON_FRAME)
        try:
            return cls(cfg.zenoh.base, list(model_joints), input_joints, cfg.skeleton.mapping,
                       cfg.filter.max_abs_coordinate, rotation, cfg.ingest.max_payload_bytes, ros_key)
        except ValueError as exc:
            raise ConfigError(cfg.source_file, "skeleton", str(exc)) from None

    def key_track(self, key: str) -> str | None:
        """The track a key names, if the key is ``<base>/skeleton/<track id>`` as a whole."""
        if len(key) > MAX_KEY_BYTES or not key.startswith(self.prefix):
            return None
        track = key[len(self.prefix):]
        return track if TRACK_ID.fullmatch(track) else None

    def decode(self, raw: RawMessage) -> tuple[Frame | None, list[Fault]]:
        faults: list[Fault] = []
        key_track = self.key_track(raw.key)
        ros = key_track is None and self.ros_key is not None and raw.key == self.ros_key
        if key_track is None and not ros:
            if self.ros_key and raw.key.rsplit("/", 1)[0] == self.ros_key.rsplit("/", 1)[0]:
                return None, [Fault("type_hash", f"key {escape(raw.key)}: a SkeletonFrame of another definition "
                                    f"(type hash differs from {self.ros_key.rsplit('/', 1)[1]}); not decoded", raw)]
            return None, [Fault("unknown_key", f"key {escape(raw.key)} is not {self.prefix}<track> with a track of "
                                f"1-64 letters, digits, '_' or '-'", raw)]
        if raw.size > self.max_payload_bytes:
            return None, [Fault("oversized", f"{raw.size} bytes on {raw.key}, over the limit of "
                                f"{self.max_payload_bytes} (ingest.max_payload_bytes); not decoded", raw, key_track)]
        try:
            msg = self.reader.read(raw.payload)
        except CdrError as exc:
            return None, [Fault("malformed", f"{len(raw.payload)} bytes on {raw.key}: not a CDR SkeletonFrame: "
                                f"{escape(str(exc), 200)}", raw, key_track)]
        track = msg.track_id
        if ros:  # one topic carries every track: the message names its own, checked as a whole string
            if not TRACK_ID.fullmatch(track):
                return None, [Fault("unknown_track", f"track_id {escape(track)} on the ROS 2 topic is not 1-64 "
                                    f"letters, digits, '_' or '-'", raw)]
        elif track != key_track:
            return None, [Fault("unknown_track", f"track_id {escape(track)} does not match the key's track "
                                f"{key_track!r}", raw, key_track)]
        j = len(self.expected)
        names = msg.joint_names  # None: the configured ones, byte for byte
        if names is not None and len(names) != j:
            return None, [Fault("joint_count", f"{len(names)} joint names, expected {j}", raw, track)]
        if names is not None and names != self.expected:
            wrong = [f"{i}:{escape(a, 32)}!={b!r}" for i, (a, b) in enumerate(zip(names, self.expected)) if a != b][:4]
            return None, [Fault("joint_names", f"joint names differ from the configured ones at {', '.join(wrong)}",
                                raw, track)]
        if len(msg.positions) != 3 * j:
            return None, [Fault("joint_count", f"{len(msg.positions)} coordinates for {j} joints (expected {3 * j})",
                                raw, track)]
        if len(msg.valid) != j or len(msg.variance) not in (0, j):
            return None, [Fault("malformed", f"valid has {len(msg.valid)} and variance {len(msg.variance)} entries "
                                f"for {j} joints", raw, track)]
        t = messages.from_ns(msg.sec * messages.NS_PER_S + msg.nanosec)
        pos = msg.positions.reshape(j, 3)[self.take]
        valid = msg.valid[self.take] != 0
        variance = msg.variance[self.take] if len(msg.variance) else None
        finite = np.isfinite(pos).all(axis=1)
        bad = valid & ~finite
        if bad.any():
            faults.append(Fault("nan", f"non-finite coordinates at joints {self._names(bad)}; used as missing", raw,
                                track, refused=False))
        absurd = valid & finite & (np.abs(pos) > self.max_abs_coordinate).any(axis=1)  # NaN compares false
        if absurd.any():
            faults.append(Fault("absurd", f"|coordinate| > {self.max_abs_coordinate} m at joints "
                                f"{self._names(absurd)}; used as missing", raw, track, refused=False))
        valid &= ~bad & ~absurd
        if variance is not None and not np.isfinite(variance).all():
            faults.append(Fault("nan", "non-finite variance; ignored", raw, track, refused=False))
            variance = None
        if self.rotation is not None:
            pos = self.rotation.to_model(pos)
        return Frame(track, t, np.where(valid[:, None], pos, 0.0).astype(np.float32), valid, variance, raw), faults

    def _names(self, mask: np.ndarray) -> list[str]:
        return [self.model_joints[i] for i in np.flatnonzero(mask)][:6]


def up_rotation(cell_up: str, model_up: str) -> np.ndarray | None:
    """The 90-degree rotation about the third axis that takes the cell's up axis to the model's (None if equal)."""
    if cell_up == model_up:
        return None
    a, b = "xyz".index(cell_up), "xyz".index(model_up)
    R = np.zeros((3, 3))
    R[3 - a - b, 3 - a - b] = 1.0
    R[b, a], R[a, b] = 1.0, -1.0  # e_a -> e_b, e_b -> -e_a: a proper rotation (det +1)
    return R
