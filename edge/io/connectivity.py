"""The Zenoh session's connectivity, from Zenoh's own transport events: which routers, peers and clients are
connected now, and whether the cell is connected at all.

Connected means: a router is (client mode), or any Zenoh session is (peer and router modes). Zenoh reconnects
by itself (every ``zenoh.reconnect_s``) and re-declares the session's subscribers, publishers, queryables and
liveliness tokens to the router it finds; this module only tells. Losing the connection is logged once, with
the session that left, and its return once, with how long it was gone; other sessions coming and going are
logged at ``info``, at most :data:`LINES_PER_MINUTE` lines a minute (the rest counted in the next line).
"""

from __future__ import annotations

import logging
import threading
import time

import zenoh

log = logging.getLogger(__name__)

LINES_PER_MINUTE = 10  # lines about sessions joining or leaving (the connection's loss and return: always)


class Connectivity:
    """The sessions a Zenoh session is connected to, and the cell's connected state (``mode``: the session's)."""

    def __init__(self, session: zenoh.Session, mode: str):
        self.session, self.mode = session, mode
        self.started = time.time()
        self._remote: dict[str, tuple[str, str]] = {}  # zid -> (router, peer or client; its address)
        self._connected_since: float | None = None
        self._disconnected_since: float | None = self.started
        self.outages = 0
        self.last_outage_s: float | None = None
        self._lines: list[float] = []  # monotonic times of this minute's join/leave lines
        self._unlogged = 0
        self._lock = threading.Lock()
        self._listener = session.info.declare_transport_events_listener(self._on_event, history=True)

    def _connected(self) -> bool:
        return any(kind == "router" for kind, _ in self._remote.values()) if self.mode == "client" \
            else bool(self._remote)

    def _address(self, zid: str) -> str:
        """The remote end of the link to ``zid`` (as Zenoh reports it), or "" when it has none yet."""
        try:
            return next((str(link.dst) for link in self.session.info.links() if str(link.zid) == zid), "")
        except zenoh.ZError:
            return ""

    def _on_event(self, event: zenoh.TransportEvent) -> None:
        try:
            self._on_transport(event.kind == zenoh.SampleKind.PUT, event.transport)
        except Exception:  # never raise into Zenoh's thread
            log.exception("zenoh transport event")

    def _on_transport(self, opened: bool, transport: zenoh.Transport) -> None:
        zid, now = str(transport.zid), time.time()
        address = self._address(zid) if opened else ""
        with self._lock:
            was = self._connected()
            if opened:
                entry = self._remote[zid] = (str(transport.whatami).lower(), address)
            else:
                entry = self._remote.pop(zid, (str(transport.whatami).lower(), ""))
            kind, address = entry
            who = f"{kind} {zid}{f' at {address}' if address else ''}"  # Zenoh's hex id and socket address
            connected = self._connected()
            if was and not connected:
                line = self._lost(who, now)
            elif connected and not was:
                line = self._returned(who, now)
            else:
                line = self._session_line(opened, who)
        if line is not None:
            log.log(*line)

    def _lost(self, who: str, now: float) -> tuple[int, str]:
        self._disconnected_since, self._connected_since = now, None
        self.outages += 1
        left = "no router left" if self.mode == "client" else "no Zenoh session left"
        return logging.WARNING, (f"zenoh: disconnected: {who} left ({left}: predictions, status "
                                 "and health reach no one until one connects)")

    def _returned(self, who: str, now: float) -> tuple[int, str]:
        gone, first = now - self._disconnected_since, not self.outages
        self._connected_since, self._disconnected_since = now, None
        if first:
            return logging.INFO, f"zenoh: connected to {who}"
        self.last_outage_s = gone
        return logging.WARNING, f"zenoh: connected again to {who} after {gone:.1f} s disconnected"

    def _session_line(self, opened: bool, who: str) -> tuple[int, str] | None:
        """The line for a session that came or went without changing the connected state, if this minute has
        room for it (called under the lock)."""
        mono = time.monotonic()
        self._lines = [t for t in self._lines if mono - t < 60.0]
        if len(self._lines) >= LINES_PER_MINUTE:
            self._unlogged += 1
            return None
        self._lines.append(mono)
        more = f"; {self._unlogged} more came or went unlogged" if self._unlogged else ""
        self._unlogged = 0
        n = len(self._remote)
        return logging.INFO, f"zenoh: {who} {'joined' if opened else 'left'} ({n} connected{more})"

    def state(self) -> dict:
        """The health reply's ``zenoh``: ``state`` (connected or disconnected), ``since`` (when it became so),
        the routers, peers and clients connected now, the ``outages`` so far and the last one's seconds."""
        with self._lock:
            kinds = [kind for kind, _ in self._remote.values()]
            connected = self._connected_since is not None
            return {"mode": self.mode, "state": "connected" if connected else "disconnected",
                    "since": self._connected_since if connected else self._disconnected_since,
                    "routers": kinds.count("router"), "peers": kinds.count("peer"),
                    "clients": kinds.count("client"), "outages": self.outages, "last_outage_s": self.last_outage_s}

    def close(self) -> None:
        """The listener undeclared (a session closed with it still declared can hang the interpreter's exit)."""
        try:
            self._listener.undeclare()
        except zenoh.ZError as exc:
            log.debug("undeclare the transport events listener: %s", exc)
