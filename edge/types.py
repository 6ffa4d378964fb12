"""The types every stage shares: a raw message as it arrived, a decoded frame, a fault, and the one way
untrusted text is shown (:func:`escape`)."""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

TRACK_ID = re.compile(r"[A-Za-z0-9_\-]{1,64}")  # always with fullmatch: '$' would accept a final newline


def escape(text: str, limit: int = 96) -> str:
    """An untrusted string as it may be shown in a log line or a fault: quoted, control characters escaped,
    cut to ``limit`` characters (so a key with a newline or a NUL can never forge or break a log line)."""
    cut = text if len(text) <= limit else text[:limit]
    return repr(cut) + ("..." if len(text) > limit else "")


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
