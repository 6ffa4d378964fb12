"""The model in a process of its own (``predictor.process``, on by default): :class:`ModelHost` and the
callable :class:`HostedModel` of each model loaded into it (as :mod:`edge.runtime.model_spec` describes).

Why a process: in ``edge-predict`` the ingest thread decodes, filters and records every input frame in
Python, ~500 a second with four people at 120 Hz, while the predict thread samples. Both need Python's
GIL, so in one process each waits for the other and the model call takes longer than alone (``bench/pipeline.py``).
A :class:`ModelHost` is one child process (``multiprocessing``, spawn) with a GIL of its own, started once
(importing torch there takes a few seconds of CPU, which a running cell must not pay at every swap). Models
are loaded into it (the loaded checkpoint is handed over, not its file, so it serves what the parent
checked), called, and unloaded; a swap loads the new model beside the serving one. A host whose process
died is started again, with its models, at the next request (a call in flight when it died fails: the
predict loop counts an ``internal`` fault and goes on). The hypotheses come back through shared memory
(:mod:`edge.runtime.shm`), the rest through the pipe.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import logging
import multiprocessing
import os
import signal
import threading
import time

import numpy as np
import torch

from edge.runtime.model_spec import InProcessModel, ModelSpec
from edge.runtime.shm import InBuffer, SharedIn, SharedOut
from edge.runtime.threads import ThreadTuner, release_memory

log = logging.getLogger(__name__)

START_TIMEOUT_S = 120.0  # importing torch on a loaded machine
CALL_TIMEOUT_S = 120.0  # one call of the largest batch, or a load (an ONNX export), with margin
TRIM_PERIOD_S = 60.0  # freed heap handed back to the OS at most this often (between two requests)
BUFFER_BYTES = 64 << 20  # the hypotheses' way back (~64 people's 50 x 100 frames): space is reserved as used


class ModelProcessError(RuntimeError):
    """The model's process could not start or stopped answering (the message says how)."""


class _Answered(Exception):
    """An error the child process answered with (its process is sound: the request itself failed)."""

    def __init__(self, error: Exception):
        super().__init__(str(error))
        self.error = error


class ModelHost:
    """A child process that holds models and answers calls to them, one request at a time."""

    def __init__(self, threads: int, buffer_bytes: int = BUFFER_BYTES, adapt_threads: bool = True, wait: bool = True):
        """``threads``: torch's in the child (``adapt_threads``: one while that is faster, ThreadTuner);
        ``buffer_bytes``: the shared memory for the hypotheses' way back (0: none, everything through the
        pipe; a call whose hypotheses do not fit uses the pipe too); ``wait`` false: the process is spawned
        and its start is waited for by the first request (meanwhile its caller can do other work)."""
        self.threads, self.buffer_bytes, self.adapt_threads = threads, buffer_bytes, adapt_threads
        self.shared_replies = 0  # calls whose hypotheses came back through shared memory
        self.threads_in_use = threads  # torch's in the child now (edge.runtime.threads.ThreadTuner)
        self._threads_seen = {threads}
        self.backend_in_use: str | None = None  # where the child's network ran its last call (backend: auto)
        self.backend_note = ""  # the child's measurement behind it
        self._lock = threading.Lock()
        self._ctx = multiprocessing.get_context("spawn")  # no fork of a process that holds threads and locks
        self._process = self._conn = None
        self._buffer: SharedIn | None = None
        self._launched: tuple[float, str | None] = (0.0, None)  # when the process was spawned, its buffer's file
        self._specs: dict[int, ModelSpec] = {}  # what is loaded, to load again into a restarted process
        self._keys = itertools.count(1)
        self._closed = False
        self.restarts = 0
        self._awaiting = False  # spawned, its first answer not read yet (the next request reads it first)
        self._launch()
        if wait:
            self.await_start()

    @property
    def pid(self) -> int | None:
        return None if self._process is None else self._process.pid

    def load(self, spec: ModelSpec) -> HostedModel:
        """Build ``spec``'s model in the host; a setting the model cannot take raises as in this process
        (ValueError; ImportError for a backend that is not installed). With ``backend: auto``, a model loaded
        into a process whose network already ran (a swap) starts on the backend that process measured faster,
        so that the swap adds no comparison to the serving calls (it is measured again in its next probe)."""
        key = next(self._keys)
        if spec.sampling.backend == "auto" and spec.start_backend is None and self.backend_in_use is not None:
            spec = dataclasses.replace(spec, start_backend=self.backend_in_use)
        with self._lock:
            self._request(("load", key, spec))
            self._specs[key] = spec
        return HostedModel(self, key)

    def call(self, key: int, observed: np.ndarray, hypotheses: int, previous, shift, envelope: bool = True):
        with self._lock:
            hyps, *rest = self._request(("call", key, np.ascontiguousarray(observed, np.float32), hypotheses,
                                         previous, shift, envelope))
            if isinstance(hyps, InBuffer):  # copied out before the next call writes over it
                hyps = self._buffer.read(hyps)
                self.shared_replies += 1
            return (hyps, *rest)

    def unload(self, key: int) -> None:
        with self._lock:
            if self._specs.pop(key, None) is not None and self._alive():  # a dead process holds nothing
                self._request(("unload", key))

    def close(self) -> None:
        """End the process; the host refuses every request from now on (it is never started again)."""
        with self._lock:
            self._closed = True
            self._specs.clear()
            self._end()

    def await_start(self) -> None:
        """Wait for the spawned process's first answer (a host made with ``wait`` false; a pool waits for its
        processes side by side)."""
        t0, self._awaiting = self._launched[0], False
        try:
            if not self._receive(START_TIMEOUT_S, "start")[1]:  # the child could not map it
                self._close_buffer()
        except BaseException:
            self._end()
            raise
        finally:
            self._unlink_launched()  # both processes have it mapped (or the start failed): no name left behind
        log.info("model process %d started in %.1f s (hypotheses back through %s)", self._process.pid,
                 time.monotonic() - t0, "shared memory" if self._buffer is not None else "the pipe")

    def _alive(self) -> bool:
        return self._process is not None and self._process.is_alive()

    def _launch(self) -> None:
        """Spawn the process (it imports torch, seconds of CPU); :meth:`await_start` waits for it to answer,
        so that a pool's processes start side by side."""
        parent, child = self._ctx.Pipe()
        self._buffer = SharedIn.create(self.buffer_bytes) if self.buffer_bytes > 0 else None
        path = None if self._buffer is None else self._buffer.path
        process = self._ctx.Process(target=_serve, name="edge-model", daemon=True,
                                    args=(child, self.threads, path, self.buffer_bytes, self.adapt_threads))
        self._launched = (time.monotonic(), path)
        try:
            process.start()
            child.close()
            self._process, self._conn, self._awaiting = process, parent, True
        except BaseException:
            self._end()  # and the file's name
            raise

    def _request(self, request):
        """Send one request and return its answer. A process found dead is started again first, with every
        model loaded so far. Whatever goes wrong but an error the child answered (a pipe, a timeout, a failed
        reload, an interrupt) ends the process, so the next request starts a fresh one rather than read a
        stale answer."""
        if self._closed:
            raise ModelProcessError("the model process was closed")
        try:
            if self._awaiting:
                self.await_start()
            if not self._alive():
                self._restart()
            return self._exchange(request)
        except _Answered as answered:
            raise answered.error from None
        except BaseException as exc:
            self._end()
            if isinstance(exc, Exception):
                raise ModelProcessError(f"the model's process failed: {type(exc).__name__}: {exc}") from None
            raise

    def _restart(self) -> None:
        """A fresh process with every model loaded so far (each with a new seed: the restart does not replay
        the random stream)."""
        code = None if self._process is None else self._process.exitcode
        self._end()
        self.restarts += 1
        log.warning("model process ended (exit code %s): starting it again with its %d models", code,
                    len(self._specs))
        self._launch()
        self.await_start()
        # a new process has measured nothing: no backend is inherited (backend auto compares afresh)
        self.backend_in_use, self.backend_note = None, ""
        for key, spec in self._specs.items():
            self._exchange(("load", key, dataclasses.replace(spec, seed=spec.seed + self.restarts,
                                                             start_backend=None)), reload=True)

    def _exchange(self, request, reload: bool = False):
        self._conn.send(request)
        reply = self._receive(CALL_TIMEOUT_S, request[0])
        if reply[0] == "ok":
            self._note(reply[2], reply[3])
            return reply[1]
        kind, detail = reply[1], reply[2]
        if reload:  # a model that loaded before and not now: the process is not sound
            raise ModelProcessError(f"reloading a model failed: {kind}: {detail}")
        if kind in ("ImportError", "ModuleNotFoundError"):
            raise _Answered(ImportError(detail))
        if kind == "ValueError":  # e.g. a sampling setting the checkpoint cannot take, as in this process
            raise _Answered(ValueError(detail))
        raise _Answered(RuntimeError(f"the model's process raised {kind}: {detail}"))

    def _note(self, threads: int, backend: tuple[str, str] | None) -> None:
        """What an answer says of the process: torch's thread count in it now, and where its network ran."""
        if threads != self.threads_in_use:  # each count's first time at INFO, later changes at DEBUG
            log.log(logging.DEBUG if threads in self._threads_seen else logging.INFO,
                    "the model process calls with %d of its %d torch threads from now (%s)", threads,
                    self.threads, "as configured" if threads == self.threads else
                    "its calls were faster so: another load shares the cores")
            self._threads_seen.add(threads)
            self.threads_in_use = threads
        if backend is not None and backend != (self.backend_in_use, self.backend_note):  # a choice, not a call
            log.info("the model process %d runs its network on %s (%s)", self.pid, *backend)
            self.backend_in_use, self.backend_note = backend

    def _receive(self, timeout: float, what: str):
        deadline = time.monotonic() + timeout
        while not self._conn.poll(0.5):
            if not self._process.is_alive():
                raise ModelProcessError(f"it exited (code {self._process.exitcode}) during a {what}")
            if time.monotonic() > deadline:
                raise ModelProcessError(f"it did not answer a {what} within {timeout:g} s")
        return self._conn.recv()

    def _unlink_launched(self) -> None:
        path, self._launched = self._launched[1], (self._launched[0], None)
        if path is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(path)

    def _end(self) -> None:
        self._unlink_launched()  # a process spawned but never waited for (a pool whose other process failed)
        process, conn, self._process, self._conn = self._process, self._conn, None, None
        self._close_buffer()
        if process is None:
            return
        try:
            conn.send(None)
        except (OSError, ValueError):
            pass
        process.join(5)
        if process.is_alive():
            process.kill()
            process.join(5)
        conn.close()

    def _close_buffer(self) -> None:
        buffer, self._buffer = self._buffer, None
        if buffer is not None:
            buffer.close()


class HostedModel:
    """One model loaded in a :class:`ModelHost`, as a callable; ``close`` unloads it."""

    def __init__(self, host: ModelHost, key: int):
        self.host, self.key = host, key

    def __call__(self, observed: np.ndarray, hypotheses: int, previous: np.ndarray | None = None, shift=0,
                 envelope: bool = True):
        return self.host.call(self.key, observed, hypotheses, previous, shift, envelope)

    def close(self) -> None:
        self.host.unload(self.key)


def _serve(conn, threads: int, path: str | None = None, size: int = 0, adapt: bool = True) -> None:  # the child
    # the parent decides when this process ends (it swaps on SIGHUP; a service manager's SIGTERM to the whole
    # group must not end it under the parent's last round: the parent ends it, or its pipe's EOF does)
    for sig in (signal.SIGINT, signal.SIGHUP, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    torch.set_num_threads(threads)
    tuner = ThreadTuner(threads, adapt)  # one thread while another load holds a core
    models: dict[int, InProcessModel] = {}
    buffer = None
    if path is not None:
        with contextlib.suppress(OSError):  # the parent is told, and reads everything from the pipe
            buffer = SharedOut(path, size)
    conn.send(("ok", buffer is not None))
    trimmed = time.monotonic()
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):  # the parent is gone
            return
        if request is None:
            return
        if time.monotonic() - trimmed > TRIM_PERIOD_S:  # as edge-predict's status loop does for its own heap
            trimmed = time.monotonic()
            release_memory()
        try:
            conn.send(_answer(request, models, tuner, buffer))
        except Exception as exc:  # one bad request is answered, not fatal
            conn.send(("error", type(exc).__name__, str(exc)))


def _answer(request, models: dict[int, InProcessModel], tuner: ThreadTuner, buffer: SharedOut | None) -> tuple:
    """The child's reply to one request: ``("ok", answer, torch's threads now, (backend, note) or None)``."""
    answer, backend = None, None
    if request[0] == "load":
        models[request[1]] = InProcessModel(request[2])
    elif request[0] == "unload":
        models.pop(request[1], None)
    else:
        shape = (len(request[2]), request[3])  # tracks, hypotheses
        threads_now = tuner.choose(shape)
        if threads_now != torch.get_num_threads():
            torch.set_num_threads(threads_now)
        t0 = time.perf_counter()
        hyps, *rest = models[request[1]](*request[2:])
        tuner.record(shape, threads_now, time.perf_counter() - t0)
        predictor = models[request[1]].predictor
        if predictor.backend_in_use is not None:
            backend = predictor.backend_in_use, getattr(predictor.net.net, "note", "as configured")
        answer = (buffer.put(hyps) if buffer is not None else hyps, *rest)  # else (too many, no space) the pipe
    return "ok", answer, tuner.current, backend
