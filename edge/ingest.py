"""Stage 1: raw Zenoh samples -> validated skeleton frames in the model's joint order, or faults.

The Zenoh callback only appends ``(key, payload, attachment, receive time)`` to a queue
(:class:`Inbox`); decoding and every check happen on the ingest thread, never in the callback.
A frame with a few bad joints (NaN, absurd values) is kept with those joints marked missing; a frame
that cannot be used at all is refused. Either way the fault is reported with what was wrong.
"""

from __future__ import annotations

import collections
import re
import threading
from dataclasses import dataclass, field

import numpy as np

from . import messages

TRACK_ID = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


@dataclass
class RawMessage:
    key: str
    payload: bytes
    attachment: bytes | None
    received: float  # local wall clock, seconds since the epoch


@dataclass
class Frame:
    track_id: str
    stamp: float  # capture time, seconds since the epoch
    positions: np.ndarray  # [J, 3] in the model's joint order (cell frame)
    valid: np.ndarray  # [J] bool
    variance: np.ndarray | None  # [J] m^2 or None
    raw: RawMessage


@dataclass
class Fault:
    kind: str
    detail: str
    raw: RawMessage | None = None
    track_id: str | None = None
    refused: bool = True  # False: the frame was still used (e.g. a few joints masked)


class Inbox:
    """Unbounded-until-``capacity`` FIFO filled by the Zenoh callback; beyond capacity it counts a flood."""

    def __init__(self, capacity: int = 50_000):
        self._items: collections.deque[RawMessage] = collections.deque()
        self._ready = threading.Condition()
        self.capacity = capacity
        self.overflow = 0

    def put(self, item: RawMessage) -> bool:
        if len(self._items) >= self.capacity:
            self.overflow += 1
            return False
        self._items.append(item)  # deque.append is atomic; the notify is cheap
        with self._ready:
            self._ready.notify()
        return True

    def get_all(self, timeout: float) -> list[RawMessage]:
        with self._ready:
            if not self._items:
                self._ready.wait(timeout)
        out = []
        while self._items:
            out.append(self._items.popleft())
        return out

    def __len__(self) -> int:
        return len(self._items)


@dataclass
class FrameDecoder:
    """Decodes SkeletonFrame payloads arriving on ``<base>/skeleton/<track>`` and checks their content."""

    base: str
    model_joints: list[str]
    input_joints: list[str]  # the names (and order) every input frame must carry
    mapping: dict[str, str] = field(default_factory=dict)  # input name -> model name
    max_abs_coordinate: float = 50.0
    up_rotation: np.ndarray | None = None  # 3x3: cell frame -> model frame (None: same up axis)

    def __post_init__(self):
        model_index = {n: i for i, n in enumerate(self.model_joints)}
        mapped = [self.mapping.get(n, n) for n in self.input_joints]
        missing = [n for n in self.model_joints if n not in mapped]
        if missing:
            raise ValueError(f"input joints do not provide the model's joints {missing}")
        # input position i -> model joint order[i]; take[j] = input index of model joint j
        self.take = np.array([mapped.index(n) for n in self.model_joints])
        self.prefix = f"{self.base}/skeleton/"
        self.expected = list(self.input_joints)
        self._model_index = model_index

    def decode(self, raw: RawMessage) -> tuple[Frame | None, list[Fault]]:
        faults: list[Fault] = []
        if not raw.key.startswith(self.prefix):
            return None, [Fault("unknown_key", f"key {raw.key!r} is not under {self.prefix}", raw)]
        key_track = raw.key[len(self.prefix):]
        try:
            msg = messages.decode(raw.payload, messages.SKELETON_FRAME)
        except messages.MessageError as exc:
            return None, [Fault("malformed", f"{len(raw.payload)} bytes on {raw.key}: {exc}", raw, key_track)]
        track = msg.track_id
        if not TRACK_ID.match(track) or track != key_track:
            return None, [Fault("unknown_track", f"track_id {track!r} does not match the key's track {key_track!r}"
                                f" (1-64 letters, digits, '_' or '-')", raw, key_track)]
        names = list(msg.joint_names)
        j = len(self.expected)
        if len(names) != j:
            return None, [Fault("joint_count", f"{len(names)} joint names, expected {j}", raw, track)]
        if names != self.expected:
            wrong = [f"{i}:{a}!={b}" for i, (a, b) in enumerate(zip(names, self.expected)) if a != b][:4]
            return None, [Fault("joint_names", f"joint names differ from the configured ones at {wrong}", raw, track)]
        if len(msg.positions) != 3 * j:
            return None, [Fault("joint_count", f"{len(msg.positions)} coordinates for {j} joints (expected {3 * j})",
                                raw, track)]
        if len(msg.valid) != j or len(msg.variance) not in (0, j):
            return None, [Fault("malformed", f"valid has {len(msg.valid)} and variance {len(msg.variance)} entries "
                                f"for {j} joints", raw, track)]
        t = messages.seconds(msg.header.stamp)
        pos = np.asarray(msg.positions, np.float32).reshape(j, 3)[self.take]
        valid = (np.asarray(msg.valid)[self.take] != 0)
        variance = np.asarray(msg.variance, np.float32)[self.take] if len(msg.variance) else None
        finite = np.isfinite(pos).all(axis=1)
        bad = valid & ~finite
        if bad.any():
            faults.append(Fault("nan", f"non-finite coordinates at joints {self._names(bad)}; used as missing", raw,
                                track, refused=False))
        absurd = valid & finite & (np.abs(np.nan_to_num(pos)) > self.max_abs_coordinate).any(axis=1)
        if absurd.any():
            faults.append(Fault("absurd", f"|coordinate| > {self.max_abs_coordinate} m at joints "
                                f"{self._names(absurd)}; used as missing", raw, track, refused=False))
        valid &= ~bad & ~absurd
        if variance is not None and not np.isfinite(variance).all():
            faults.append(Fault("nan", "non-finite variance; ignored", raw, track, refused=False))
            variance = None
        if self.up_rotation is not None:
            pos = pos @ self.up_rotation.T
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
