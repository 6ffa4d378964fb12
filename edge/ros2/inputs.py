"""ROS 2 skeleton input -> the predictor's input keys on Zenoh (``<prefix>/<cell>/skeleton/<track>``), for
``edge-ros2``. No rclpy here: the node hands over plain bytes and values.

- ``transfusion_msgs/msg/SkeletonFrame`` (the ``ros2.skeletons_topic``, every track on one topic): the CDR as it
  arrived, read only as far as routing needs (its size, its framing, its track id as a whole string) and put on
  its track's key unchanged; edge-predict checks the rest, as it does for any input.
- the Azure Kinect ROS driver's ``visualization_msgs/msg/MarkerArray`` (``body_tracking_data``): one SPHERE marker
  per joint, ``id = body id * 100 + joint index`` in the Body Tracking SDK's order (K4ABT), the pose's position in
  metres in the depth camera's frame (``src/k4a_ros_device.cpp``, ``getBodyMarker``): each body becomes a
  SkeletonFrame of the ``azure_kinect32`` preset's 32 joints, in the cell's input units.

Everything is untrusted: sizes are bounded before anything is read, names are checked with ``fullmatch``, a
fault is counted by kind (the first of each kind logged, escaped) and never stops the callback.
"""

from __future__ import annotations

import collections
import logging
import os
import re
import threading
import time

import numpy as np
import zenoh

from edge import messages
from edge.messages import skeleton_cdr
from edge.types import TRACK_ID, escape

log = logging.getLogger(__name__)

KINECT_JOINTS = 32  # K4ABT_JOINT_COUNT
KINECT_ID_STRIDE = 100  # the driver's marker id: body id * 100 + joint index
KINECT_ADD = 0  # visualization_msgs/Marker ADD: the driver's action; other actions carry no joint
MAX_KINECT_MARKERS = KINECT_JOINTS * 64  # markers in one array: 32 joints of 64 bodies
FRAME_ID = re.compile(r"[A-Za-z0-9_./\-]{0,128}")  # a sensor frame name passed on (with fullmatch)
MAX_PUBLISHERS = 64  # Zenoh publishers kept declared (one per recent track), least recently used freed


class FaultLog:
    """Faults of untrusted input, counted by kind; the first of each kind is logged with its detail (escaped)."""

    def __init__(self):
        self.counts: collections.Counter[str] = collections.Counter()
        self._lock = threading.Lock()

    def __call__(self, kind: str, detail: str) -> None:
        with self._lock:
            self.counts[kind] += 1
            first = self.counts[kind] == 1
        if first:
            log.warning("%s: %s (further %s faults are counted, not logged)", kind, detail, kind)

    def guarded(self, what: str, callback):
        """``callback`` that counts an exception as an ``internal`` fault instead of raising it."""
        def call(*args):
            try:
                callback(*args)
            except Exception as exc:  # noqa: BLE001 - one message must never stop a callback
                self("internal", f"{what}: {type(exc).__name__}: {escape(str(exc), 200)}")
        return call

    def summary(self) -> str:
        with self._lock:
            return ", ".join(f"{k} {n}" for k, n in sorted(self.counts.items())) or "none"


class InputPublisher:
    """Puts SkeletonFrame payloads on ``<base>/skeleton/<track>`` with rmw_zenoh's attachment (each key numbered
    from 0, as edge-predict's publisher numbers its own); the publishers of the least recently heard tracks are
    freed beyond :data:`MAX_PUBLISHERS`."""

    def __init__(self, session: zenoh.Session, base: str):
        self.session, self.prefix = session, f"{base}/skeleton/"
        self.gid = os.urandom(16)
        self._publishers: collections.OrderedDict[str, list] = collections.OrderedDict()  # track -> [pub, seq]
        self._lock = threading.Lock()
        self.sent = 0

    def put(self, track: str, payload: bytes) -> None:
        with self._lock:
            entry = self._publishers.pop(track, None)
            if entry is None:
                entry = [self.session.declare_publisher(self.prefix + track, encoding=zenoh.Encoding.APPLICATION_CDR), 0]
            self._publishers[track] = entry
            stale = self._publishers.popitem(last=False)[1][0] if len(self._publishers) > MAX_PUBLISHERS else None
            seq = entry[1]
            entry[1] += 1
        if stale is not None:
            stale.undeclare()
        entry[0].put(payload, attachment=messages.Attachment(seq, time.time_ns(), self.gid).encode())
        self.sent += 1

    def close(self) -> None:
        with self._lock:
            pubs, self._publishers = [e[0] for e in self._publishers.values()], collections.OrderedDict()
        for p in pubs:
            try:
                p.undeclare()
            except zenoh.ZError:  # the session is closing
                pass


class FrameRouter:
    """SkeletonFrame CDR from the ROS 2 topic -> its track's key, unchanged; ``expected``: the cell's input joint
    names (read as one block of bytes); ``max_bytes``: larger payloads are refused unread."""

    def __init__(self, out: InputPublisher, expected: list[str], max_bytes: int, faults: FaultLog):
        self.out, self.max_bytes, self.faults = out, max_bytes, faults
        self.reader = skeleton_cdr.SkeletonReader(expected)

    def frame(self, payload: bytes) -> None:
        if len(payload) > self.max_bytes:
            self.faults("oversized", f"a {len(payload)}-byte SkeletonFrame, over the limit of {self.max_bytes}")
            return
        try:
            track = self.reader.read(payload).track_id
        except skeleton_cdr.CdrError as exc:
            self.faults("malformed", f"{len(payload)} bytes: not a CDR SkeletonFrame: {escape(str(exc), 200)}")
            return
        if not TRACK_ID.fullmatch(track):
            self.faults("track_id", f"track_id {escape(track)} is not 1-64 letters, digits, '_' or '-'")
            return
        self.out.put(track, payload)


class KinectConverter:
    """The Azure Kinect ROS driver's body markers -> one SkeletonFrame per body on ``<track_prefix><body id>``.

    ``joint_names``: the ``azure_kinect32`` preset's (the SDK's order); ``unit_m``: metres per unit of the cell's
    input (0.001 for mm), the driver's metres are divided by it; ``max_bodies``: bodies taken from one array."""

    def __init__(self, out: InputPublisher, joint_names: list[str], unit_m: float, track_prefix: str,
                 max_bodies: int, faults: FaultLog):
        if len(joint_names) != KINECT_JOINTS:
            raise ValueError(f"the Azure Kinect's {KINECT_JOINTS} joints expected, got {len(joint_names)}")
        self.out, self.unit_m, self.prefix, self.max_bodies, self.faults = out, unit_m, track_prefix, max_bodies, faults
        self.block = skeleton_cdr.names_block(joint_names)

    def markers(self, stamp: tuple[int, int], frame_id: str, items: list[tuple]) -> int:
        """``items``: ``(id, action, x, y, z)`` of each marker, in order (at most :data:`MAX_KINECT_MARKERS` + 1
        are looked at); ``stamp``: the array's (sec, nanosec). Returns the frames put."""
        if len(items) > MAX_KINECT_MARKERS:
            self.faults("kinect_oversized", f"a MarkerArray of more than {MAX_KINECT_MARKERS} markers; not read")
            return 0
        bodies: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for marker_id, action, x, y, z in items:
            if action != KINECT_ADD:
                continue
            body, joint = divmod(marker_id, KINECT_ID_STRIDE)
            if marker_id < 0 or joint >= KINECT_JOINTS:
                self.faults("kinect_marker_id", f"marker id {marker_id} is not body * 100 + a joint index below 32")
                continue
            if body not in bodies:
                if len(bodies) == self.max_bodies:
                    self.faults("kinect_bodies", f"more than {self.max_bodies} bodies in one MarkerArray; the rest "
                                "dropped")
                    continue
                bodies[body] = (np.zeros((KINECT_JOINTS, 3), np.float32), np.zeros(KINECT_JOINTS, np.uint8))
            pos, valid = bodies[body]
            p = np.array((x, y, z), np.float64) / self.unit_m
            finite = bool(np.isfinite(p).all() and (np.abs(p) < 3.0e38).all())  # and within float32
            pos[joint], valid[joint] = (p if finite else 0.0), finite
        frame_id = frame_id if FRAME_ID.fullmatch(frame_id) else ""
        sec, nanosec = stamp
        put = 0
        for body, (pos, valid) in bodies.items():
            track = f"{self.prefix}{body}"
            if not TRACK_ID.fullmatch(track):
                self.faults("track_id", f"body {body} gives track {escape(track)}: over 64 characters")
                continue
            if valid.any():
                self.out.put(track, skeleton_cdr.write(sec, nanosec, frame_id, track, self.block, pos, valid, None))
                put += 1
        return put
