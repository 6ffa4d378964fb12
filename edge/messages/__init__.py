"""The project's ROS 2 message types and their CDR encoding: the one schema of wire and recording.

The ``.msg`` files in ``msg/`` are the source of truth; they are registered with a pure-Python
typestore (rosbags), so neither ROS nor generated code is needed. Payloads are little-endian CDR,
exactly what a ROS 2 node (via rmw_zenoh or zenoh-bridge-ros2dds) would send for these types.
Every Zenoh message also carries an rmw_zenoh-style attachment (sequence number, source
timestamp, publisher id); see :class:`Attachment`.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

PACKAGE = "transfusion_msgs"
MSG_DIR = Path(__file__).with_name("msg")
NAMES = ("SkeletonFrame", "Prediction", "PredictorStatus", "RejectedFrame")
SKELETON_FRAME = f"{PACKAGE}/msg/SkeletonFrame"
PREDICTION = f"{PACKAGE}/msg/Prediction"
PREDICTOR_STATUS = f"{PACKAGE}/msg/PredictorStatus"
REJECTED_FRAME = f"{PACKAGE}/msg/RejectedFrame"


class MessageError(ValueError):
    """A payload that is not a valid CDR encoding of the expected type."""


@lru_cache(maxsize=1)
def typestore():
    store = get_typestore(Stores.ROS2_HUMBLE)
    types = {}
    for name in NAMES:
        types.update(get_types_from_msg((MSG_DIR / f"{name}.msg").read_text(), f"{PACKAGE}/msg/{name}"))
    store.register(types)
    return store


def msg_class(typename: str):
    return typestore().types[typename]


def schema_text(typename: str) -> str:
    """The ``ros2msg`` schema with its dependencies, as MCAP and Foxglove expect it."""
    return typestore().generate_msgdef(typename, ros_version=2)[0]


def encode(msg, typename: str) -> bytes:
    return bytes(typestore().serialize_cdr(msg, typename))


def decode(data: bytes | bytearray | memoryview, typename: str):
    try:
        return typestore().deserialize_cdr(bytes(data), typename)
    except Exception as exc:  # rosbags raises assorted errors on bad input
        raise MessageError(f"not a CDR {typename.rsplit('/', 1)[-1]}: {type(exc).__name__}: {exc}") from None


NS_PER_S = 1_000_000_000


def to_ns(seconds_: float) -> int:
    """Float seconds -> integer nanoseconds (rounded): MCAP log times, attachment timestamps, stamps."""
    return int(round(seconds_ * NS_PER_S))


def from_ns(ns: int) -> float:
    """Integer nanoseconds -> float seconds."""
    return ns / NS_PER_S


def stamp(seconds_: float):
    """builtin_interfaces/Time from float seconds."""
    sec, nanosec = divmod(to_ns(seconds_), NS_PER_S)
    return msg_class("builtin_interfaces/msg/Time")(sec=sec, nanosec=nanosec)


def seconds(t) -> float:
    """Float seconds of a builtin_interfaces/Time or Duration."""
    return from_ns(t.sec * NS_PER_S + t.nanosec)


def duration(seconds_: float):
    """builtin_interfaces/Duration from float seconds."""
    sec, nanosec = divmod(to_ns(seconds_), NS_PER_S)
    return msg_class("builtin_interfaces/msg/Duration")(sec=sec, nanosec=nanosec)


def header(t: float, frame_id: str):
    return msg_class("std_msgs/msg/Header")(stamp=stamp(t), frame_id=frame_id)


def skeleton_frame(t: float, track_id: str, joint_names, positions: np.ndarray, valid: np.ndarray | None = None,
                   variance: np.ndarray | None = None, frame_id: str = "cell"):
    j = len(joint_names)
    return msg_class(SKELETON_FRAME)(
        header=header(t, frame_id), track_id=track_id, joint_names=list(joint_names),
        positions=np.ascontiguousarray(positions, np.float32).reshape(-1),
        valid=np.ones(j, np.uint8) if valid is None else np.ascontiguousarray(valid, np.uint8),
        variance=np.zeros(0, np.float32) if variance is None else np.ascontiguousarray(variance, np.float32).reshape(-1))


@dataclass(frozen=True)
class Attachment:
    """rmw_zenoh's per-message attachment: int64 sequence number, int64 source timestamp (ns since the
    epoch), and a 16-byte publisher id, serialised as zenoh-ext does (little-endian integers, then the id
    as a length-prefixed byte sequence). Lets any consumer detect drops and measure latency."""

    sequence_number: int
    source_timestamp: int
    source_gid: bytes

    def encode(self) -> bytes:
        if len(self.source_gid) != 16:
            raise ValueError("source_gid must be 16 bytes")
        return struct.pack("<qqB", self.sequence_number, self.source_timestamp, 16) + self.source_gid

    @classmethod
    def decode(cls, data: bytes | None) -> Attachment | None:
        if data is None or len(data) != 33 or data[16] != 16:
            return None
        seq, ts = struct.unpack_from("<qq", data)
        return cls(seq, ts, bytes(data[17:33]))
