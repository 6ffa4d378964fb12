"""Real Zenoh sessions on loopback for the tests (peer mode, tcp/127.0.0.1, multicast scouting off)."""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from edge import messages
from edge.io.zenoh_session import open_peer


def free_port() -> int:
    """A TCP port on loopback that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def open_client(port: int, listen_port: int | None = None) -> zenoh.Session:
    return open_peer([f"tcp/127.0.0.1:{port}"], [f"tcp/127.0.0.1:{listen_port}"] if listen_port else [])


@dataclass
class Collector:
    """Subscribes to a key expression and keeps (key, payload, attachment, receive time)."""

    session: zenoh.Session
    key_expr: str
    samples: list = field(default_factory=list)

    def __post_init__(self):
        self._lock = threading.Lock()
        self._sub = self.session.declare_subscriber(self.key_expr, self._on)

    def _on(self, s: zenoh.Sample) -> None:
        with self._lock:
            self.samples.append((str(s.key_expr), s.payload.to_bytes(),
                                 s.attachment.to_bytes() if s.attachment else None, time.time()))

    def wait(self, n: int, timeout: float) -> bool:
        end = time.time() + timeout
        while time.time() < end:
            if len(self.samples) >= n:
                return True
            time.sleep(0.02)
        return len(self.samples) >= n

    def close(self) -> None:
        self._sub.undeclare()


def wait_connected(session: zenoh.Session, key: str, timeout: float = 10.0) -> None:
    """Until a liveliness token on ``key`` is visible (the predictor is up and routed)."""
    end = time.time() + timeout
    while time.time() < end:
        replies = list(session.liveliness().get(key, timeout=0.5))
        if any(r.ok is not None for r in replies):
            return
        time.sleep(0.1)
    raise TimeoutError(f"no liveliness token {key}")


class Streamer:
    """Publishes clip frames at ``rate`` Hz in real time on ``<base>/skeleton/<track>``; keeps every payload."""

    def __init__(self, session: zenoh.Session, base: str, joint_names: list[str], key: str | None = None,
                 attachment=None, block: bool = False):
        """``key``: one key for every track (a ROS 2 topic) instead of ``<base>/skeleton/<track>``;
        ``attachment``: a function of the key giving each put's attachment bytes; ``block``: a put waits while
        this session's Zenoh queue is full (as ``edge-replay`` does) instead of Zenoh's default, dropping it
        unseen by anyone: for a test that counts every message sent."""
        self.session, self.base, self.joint_names = session, base, joint_names
        self.key, self.attachment = key, attachment
        self._congestion = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        self.sent: list[tuple[str, bytes, float]] = []  # (key, payload, wall time sent)
        self._pubs = {}

    def put(self, track: str, payload: bytes) -> None:
        key = self.key or f"{self.base}/skeleton/{track}"
        pub = self._pubs.get(key) or self._pubs.setdefault(
            key, self.session.declare_publisher(key, congestion_control=self._congestion))
        pub.put(payload, attachment=self.attachment(key) if self.attachment else None)
        self.sent.append((key, payload, time.time()))

    def frame(self, track: str, t: float, pos: np.ndarray, valid=None) -> bytes:
        return messages.encode(messages.skeleton_frame(t, track, self.joint_names, pos, valid),
                               messages.SKELETON_FRAME)

    def stream(self, tracks: dict[str, np.ndarray], seconds: float, rate: float = 120.0, clip_rate: float = 50.0,
               valid_fn=None, between=None, until=None) -> None:
        """``tracks``: track -> clip [T, J, 3] at ``clip_rate``; interpolated to ``rate`` and sent in real time,
        forwards then backwards past the clip's end; for ``seconds``, or until ``until()`` is true."""
        start = time.time()
        n = int(seconds * rate)
        for i in range(n):
            if until is not None and until():
                break
            due = start + i / rate
            delay = due - time.time()
            if delay > 0:
                time.sleep(delay)
            t = due  # the capture time: a mocap clock ticks evenly even when this sender is late
            for track, clip in tracks.items():
                # past the clip's end it plays backwards (and so on): a person never teleports
                x = (i / rate) * clip_rate % (2 * (len(clip) - 1))
                x = x if x <= len(clip) - 1 else 2 * (len(clip) - 1) - x
                a = min(int(x), len(clip) - 2)
                w = x - a
                pos = (1 - w) * clip[a] + w * clip[a + 1]
                valid = valid_fn(track, i) if valid_fn else None
                self.put(track, self.frame(track, t, pos, valid))
            if between:
                between(i)

    def close(self) -> None:
        for p in self._pubs.values():
            p.undeclare()


def start_cell(cell: str, predictor: dict, recording: dict, skeleton: dict | None = None):
    """A running ``EdgeApp`` with a Zenoh source on a free loopback port, and a client session connected to
    it: (app, client). ``predictor``, ``recording`` (and ``skeleton``) are those sections of the cell YAML (the
    predictor must name its checkpoint). Tracks do not expire for 30 s: a loaded machine can leave the
    ingest seconds behind during a flood."""
    from edge.runtime.app import EdgeApp
    from edge.config import CellConfig
    from edge.typedconfig import from_dict

    port = free_port()
    cfg = from_dict(CellConfig, {
        "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"], "cell": cell},
        "source": {"kind": "zenoh"},
        "filter": {"track_timeout_s": 30.0},
        "predictor": predictor,
        "recording": recording,
        "log": {"status_line": False},
    } | ({"skeleton": skeleton} if skeleton else {}), "test")
    app = EdgeApp(cfg).start()
    client = open_client(port)
    wait_connected(client, f"hrc/{cell}/alive/predictor")
    return app, client
