"""Threads that the operating system knows by name (``top -H``, ``/proc/<pid>/task/*/comm``,
``bench/pipeline.py``'s CPU per thread): ``edge-ingest``, ``edge-predict``, ... Torch's intra-op
workers are created by the first parallel region of the thread that runs the model and inherit its
name (``edge-predict``); Zenoh's runtime names its own (``rx-0``, ``tx-0``, ``app-0``, ``net-0``).
Also the one piece of process housekeeping both of edge-predict's processes do: :func:`release_memory`."""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import threading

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


def start_thread(name: str, target, *args) -> threading.Thread:
    """A started daemon thread called ``name`` in Python and ``edge-<name>`` for the OS."""

    def run():
        name_this_thread(f"edge-{name}")
        target(*args)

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
