"""Threads that the operating system knows by name (``top -H``, ``/proc/<pid>/task/*/comm``,
``bench/pipeline.py``'s CPU per thread): ``edge-ingest``, ``edge-predict``, ... Torch's intra-op
workers are created by the first parallel region of the thread that runs the model and inherit its
name (``edge-predict``); Zenoh's runtime names its own (``rx-0``, ``tx-0``, ``app-0``, ``net-0``).
Also the one piece of process housekeeping both of edge-predict's processes do (:func:`release_memory`), and
the model process's choice of torch's thread count under a load beside it (:class:`ThreadTuner`)."""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import math
import threading
import time
from collections.abc import Callable

import numpy as np

log = logging.getLogger(__name__)

_libc = None


def name_this_thread(name: str) -> None:
    """Give the calling thread the OS name ``name`` (Linux keeps 15 bytes); elsewhere nothing."""
    global _libc
    try:
        if _libc is None:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
            libc.pthread_self.restype = ctypes.c_ulong  # pthread_t: not an int
            libc.pthread_setname_np.argtypes = [ctypes.c_ulong, ctypes.c_char_p]
            _libc = libc
        _libc.pthread_setname_np(_libc.pthread_self(), name.encode()[:15])
    except (OSError, AttributeError, TypeError) as exc:  # not glibc: names are a convenience
        log.debug("cannot name thread %s: %s", name, exc)


def start_thread(name: str, target: Callable[..., object], *args, **kwargs) -> threading.Thread:
    """A started daemon thread that calls ``target(*args, **kwargs)``, called ``name`` in Python and
    ``edge-<name>`` for the OS (15 bytes kept)."""

    def run():
        name_this_thread(f"edge-{name}")
        target(*args, **kwargs)

    thread = threading.Thread(target=run, name=name, daemon=True)
    thread.start()
    return thread


def release_memory() -> None:
    """glibc's ``malloc_trim(0)`` where there is one: a long session's resident memory follows what it uses,
    not the high-water mark of a burst (elsewhere: nothing)."""
    try:
        ctypes.CDLL(None).malloc_trim(0)
    except (OSError, AttributeError):
        pass


class ThreadTuner:
    """How many torch threads the model process calls with: the configured ``most`` while the cores are the
    model's, one while another load shares them.

    Torch's OpenMP threads meet at the end of every op; when another process holds a core, the thread on it
    waits for its time slice and the other spins meanwhile: on two cores with one busy loop beside it, a
    call of the shipped model at two threads takes a multiple of its quiet time, at one about its quiet time
    (``bench/contention.py`` measures both). So the calls are timed per batch shape (``key``): while a
    shape's calls at ``most`` threads are ``SLOWER`` times slower than its best there, ``TRY_CALLS`` calls are
    tried at one thread (after ``RETRY_S``, doubling after each try that was not faster, up to
    ``RETRY_MAX_S``), and the faster count (their median against the serving count's smoothed time, by
    ``MARGIN``) serves. At one thread, ``most`` is tried again every ``PROBE_S``, so the model has its cores
    back once the other load ends. While a shape's calls are as fast as they have been, nothing is tried: no
    call is made slower to find out; nor while they are still faster than one thread was at its last try
    (for ``LOST_S``): in edge-predict's own pipeline the calls at ``most`` run well above their best without
    any load beside (its own threads take time slices), and trying one thread there every few seconds would
    only make each try's calls slower."""

    SLOWER = 1.3
    MARGIN = 0.9  # the other count serves when its calls took at most this fraction of the serving count's
    TRY_CALLS = 3
    RETRY_S, RETRY_MAX_S = 1.0, 30.0
    PROBE_S = 5.0
    LOST_S = 60.0  # how long a try that was not faster says what the other count costs
    SMOOTHING = 0.3

    def __init__(self, most: int, adapt: bool = True, clock=time.monotonic):
        self.most, self.current, self.adapt, self._clock = most, most, adapt, clock
        self._seconds: dict[tuple, float] = {}  # (key, threads) -> smoothed call time
        self._best: dict = {}  # key -> the fastest smoothed call time at ``most`` threads
        self._tried: dict[tuple, float] = {}  # (key, threads) -> when a try of that count last ended
        self._measured: dict[tuple, float] = {}  # (key, threads) -> when its smoothed time was last updated
        self._trial: tuple | None = None  # (key, threads, call times so far, started): a try under way
        self._lost: dict[tuple, tuple[float, float]] = {}  # (key, threads) -> (median, when) of a try not faster
        self._retry_s = self.RETRY_S
        self.switches = 0

    def choose(self, key) -> int:
        """The thread count for the next call of shape ``key``."""
        now = self._clock()
        if self._trial is not None and now - self._trial[3] > self.PROBE_S:  # its shape stopped coming
            self._trial = None
        if self._trial is not None and self._trial[0] == key:
            return self._trial[1]
        if not self.adapt or self.most <= 1 or (key, self.current) not in self._seconds or self._trial:
            return self.current
        other = 1 if self.current == self.most else self.most
        since = now - self._tried.get((key, other), -math.inf)
        if self.current == self.most:
            if self._seconds[key, self.most] <= self.SLOWER * self._best[key]:
                self._retry_s = self.RETRY_S  # as fast as it has been: nothing to find out
                return self.most
            if since < self._retry_s:
                return self.most
            lost = self._lost.get((key, other))
            serving = self.MARGIN * self._seconds[key, self.most]
            if lost is not None and now - lost[1] < self.LOST_S and serving < lost[0]:
                return self.most  # still faster than the other count was when last tried
        elif since < self.PROBE_S:
            return self.current
        self._trial = (key, other, [], now)
        return other

    def record(self, key, threads: int, seconds: float) -> None:
        """A call of shape ``key`` at ``threads`` took ``seconds``."""
        if self._trial is not None and self._trial[:2] == (key, threads):
            times = self._trial[2]
            times.append(seconds)
            if len(times) < self.TRY_CALLS:
                return
            self._trial, self._tried[key, threads] = None, self._clock()
            tried = float(np.median(times))
            if tried <= self.MARGIN * self._seconds[key, self.current]:
                self.current, self._seconds[key, threads], self._measured[key, threads] = threads, tried, \
                    self._clock()
                self.switches += 1
                self._retry_s = self.RETRY_S
                self._lost.pop((key, threads), None)
            else:  # what it costs there, read while serving at ``most`` (a try of ``most`` from one thread is
                self._lost[key, threads] = (tried, self._clock())  # stored but not read: back as soon as faster)
                if threads == 1:
                    self._retry_s = min(2 * self._retry_s, self.RETRY_MAX_S)
            if threads == self.most:
                self._best[key] = min(self._best.get(key, math.inf), tried)
            return
        if threads != self.current:
            return
        k, now = (key, threads), self._clock()
        stale = now - self._measured.get(k, -math.inf) > self.PROBE_S  # another regime's figure, or none
        self._seconds[k] = seconds if stale else self._seconds[k] + self.SMOOTHING * (seconds - self._seconds[k])
        self._measured[k] = now
        if threads == self.most:
            self._best[key] = min(self._best.get(key, math.inf), self._seconds[k])
