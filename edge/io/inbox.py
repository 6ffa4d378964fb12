"""The queue between the Zenoh callback and the ingest thread (:class:`Inbox`, fair to every key) and the
callback itself (:func:`sample_queuer`): it only bounds and queues ``(key, payload, attachment, receive
time)``; decoding and every check happen on the ingest thread (:mod:`edge.io.decode`), never in the callback."""

from __future__ import annotations

import collections
import threading
import time

from edge.types import RawMessage, escape

KEPT_PAYLOAD_BYTES = 4096  # of a refused oversized payload, this much is kept for the record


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
                    self.drops["track_queue_full"] += 1
                    return item
                dropped = None
            else:
                q = self._untrusted.get(item.key)
                mine = len(q) if q is not None else 0
                dropped = None
                if mine >= self.untrusted_per_key:
                    self.drops["key_cap"] += 1
                    return item
                if self._untrusted_size >= self.untrusted_capacity or self._size >= self.capacity:
                    victim = self._untrusted.get(self._longest) if self._longest in self._served else None
                    # a key already served gives way only to a shorter queue; one not yet looked at (a person
                    # who just appeared, perhaps) takes room from the longest served queue whatever its length
                    if victim is None and item.key not in self._served:  # nothing served yet: a new key takes
                        dropped = self._from_fresh(item.key)  # the newest message of the longest new queue
                        if dropped is None:
                            self.drops["no_room_for_new_key"] += 1
                            return item
                    elif victim is None or (len(victim) <= mine + 1 and item.key in self._served):
                        self.drops["no_room_for_new_key" if victim is None else "own_queue_longest"] += 1
                        return item
                    else:
                        dropped = victim.popleft()
                    self._untrusted_size -= 1
                    self._size -= 1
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
