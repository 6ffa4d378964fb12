"""The model call, in this process or in a process of its own (``predictor.process``, on by default).

Both are callables ``model(observed [B, H, J, 3], hypotheses, previous, shift) -> (hypotheses [B, K, F, J, 3],
mean [B, F, J, 3], spread [B, F, J])`` in the model's frame (``spread``: the radius holding 90% of the
hypotheses, which the envelope calibrates), so :class:`~edge.pipeline.predict_stage.PredictStage` cannot tell them apart
(``envelope=False``: mean and spread None, for a shard whose caller takes the envelope of the joined set).

The hypotheses (~1 MB per person) come back through a file in shared memory that both processes map (its
name is removed as soon as both have it open), the rest through the pipe; writing a megabyte into a pipe
took several context switches between the two processes per call.

Why a process: in ``edge-predict`` the ingest thread decodes, filters and records every input frame in
Python, ~500 a second with four people at 120 Hz, while the predict thread samples. Both need Python's
GIL, so each waited for the other (the model call took 1.3-1.7x its time alone, ``bench/pipeline.py``).
A :class:`ModelHost` is one child process (``multiprocessing``, spawn) with a GIL of its own, started once
(importing torch there takes a few seconds of CPU, which a running cell must not pay at every swap). Models
are loaded into it (the loaded checkpoint is handed over, not its file, so it serves what the parent
checked), called, and unloaded; a swap loads the new model beside the serving one. A host whose process
died is started again, with its models, at the next request (a call in flight when it died fails: the
predict loop counts an ``internal`` fault and goes on).
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import logging
import mmap
import multiprocessing
import os
import signal
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch

from edge.model.calibration import spread
from edge.model.checkpoint import Checkpoint
from edge.model.predictor import MotionPredictor, SamplingConfig
from edge.runtime.threads import ThreadTuner, release_memory

log = logging.getLogger(__name__)

START_TIMEOUT_S = 120.0  # importing torch on a loaded machine
CALL_TIMEOUT_S = 120.0  # one call of the largest batch, or a load (an ONNX export), with margin
TRIM_PERIOD_S = 60.0  # freed heap handed back to the OS at most this often (between two requests)
BUFFER_BYTES = 64 << 20  # the hypotheses' way back (~64 people's 50 x 100 frames): space is reserved as used
SHARED_DIR = "/dev/shm"


class ModelProcessError(RuntimeError):
    """The model's process could not start or stopped answering (the message says how)."""


class _Answered(Exception):
    """An error the child process answered with (its process is sound: the request itself failed)."""

    def __init__(self, error: Exception):
        super().__init__(str(error))
        self.error = error


@dataclass(frozen=True)
class ModelSpec:
    """What a model needs, in a form a child process can be handed (the checkpoint pickles with its tensors)."""

    checkpoint: Checkpoint
    sampling: SamplingConfig
    seed: int
    onnx: bytes | None = None  # the network exported (edge.model.backend.export) for the backends that run it
    # backend auto: the backend to serve on until measured (a swap: what the process chose for the model before)
    start_backend: str | None = None


class InProcessModel:
    """The model called in the calling thread (``predictor.process: false``)."""

    def __init__(self, spec: ModelSpec):
        self.predictor = MotionPredictor(spec.checkpoint, spec.sampling, spec.onnx, spec.start_backend)
        self.generator = torch.Generator()
        self.generator.manual_seed(spec.seed)

    def __call__(self, observed: np.ndarray, hypotheses: int, previous: np.ndarray | None = None, shift=0,
                 envelope: bool = True):
        hyps = self.predictor.predict(observed, hypotheses, self.generator, previous=previous, shift=shift)
        return (hyps, *spread(hyps)) if envelope else (hyps, None, None)

    def close(self) -> None:
        pass


EXPORT_NICENESS = 10  # an export beside a serving predictor takes only what the model processes leave


def export_beside(checkpoint: Checkpoint, timeout: float = CALL_TIMEOUT_S) -> bytes:
    """``checkpoint``'s network exported to ONNX (edge.model.backend.export) in a process of its own, at a
    lower priority: for a predictor that is serving (a swap), whose threads would otherwise wait for the
    export's Python at every hand-over of the GIL (a swap test saw a 0.45 s gap between predictions, at 5 Hz).
    Seconds of CPU, most of it the new process importing torch; a failure raises ModelProcessError (an
    ImportError where the exporter is not installed)."""
    ctx = multiprocessing.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    process = ctx.Process(target=_export_child, args=(checkpoint, child), name="edge-export", daemon=True)
    process.start()
    child.close()
    try:
        if not parent.poll(timeout):
            raise ModelProcessError(f"the ONNX export did not finish within {timeout:g} s")
        kind, payload = parent.recv()
    except (EOFError, OSError) as exc:
        raise ModelProcessError(f"the ONNX export's process failed (exit code {process.exitcode}): {exc}") from None
    finally:
        parent.close()
        process.join(5)
        if process.is_alive():
            process.kill()
    if kind == "ImportError":
        raise ImportError(payload)
    if kind != "ok":
        raise ModelProcessError(f"the ONNX export failed: {kind}: {payload}")
    return payload


def _export_child(checkpoint: Checkpoint, conn) -> None:
    for sig in (signal.SIGINT, signal.SIGHUP, signal.SIGTERM):  # the parent ends it, as a model process
        signal.signal(sig, signal.SIG_IGN)
    with contextlib.suppress(OSError):
        os.nice(EXPORT_NICENESS)
    torch.set_num_threads(1)
    try:
        from edge.model.backend import export

        conn.send(("ok", export(checkpoint.build())))
    except ImportError as exc:
        conn.send(("ImportError", str(exc)))
    except Exception as exc:
        conn.send((type(exc).__name__, str(exc)))
    finally:
        conn.close()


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
        self.thread_changes, self._threads_seen = 0, {threads}
        self.backend_in_use: str | None = None  # where the child's network ran its last call (backend: auto)
        self.backend_note = ""  # the child's measurement behind it
        self._lock = threading.Lock()
        self._ctx = multiprocessing.get_context("spawn")  # no fork of a process that holds threads and locks
        self._process = self._conn = self._buffer = None
        self._launched: tuple[float, str | None] = (0.0, None)  # when the process was spawned, its buffer's file
        self._specs: dict[int, ModelSpec] = {}  # what is loaded, to load again into a restarted process
        self._keys = itertools.count(1)
        self._closed = False
        self.restarts = 0
        self._awaiting = False  # spawned, its first answer not read yet (the next request reads it first)
        self._launch()
        if wait:
            self._await_start()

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
            if isinstance(hyps, _InBuffer):  # copied out before the next call writes over it
                hyps = np.frombuffer(self._buffer, hyps.dtype, int(np.prod(hyps.shape))).reshape(hyps.shape).copy()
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

    def _alive(self) -> bool:
        return self._process is not None and self._process.is_alive()

    def _start(self) -> None:
        self._launch()
        self._await_start()

    def _launch(self) -> None:
        """Spawn the process (it imports torch, seconds of CPU); :meth:`_await_start` waits for it to answer,
        so that a pool's processes start side by side."""
        parent, child = self._ctx.Pipe()
        path = _shared_file(self.buffer_bytes) if self.buffer_bytes > 0 else None
        if path is not None:
            try:
                with open(path, "r+b") as fh:
                    self._buffer = mmap.mmap(fh.fileno(), self.buffer_bytes)
            except OSError as exc:
                log.info("cannot map %s (%s): hypotheses come back through the pipe", path, exc)
                os.unlink(path)
                path = None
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

    def _await_start(self) -> None:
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

    def _request(self, request):
        """Send one request and return its answer. A process found dead is started again first, with every
        model loaded so far (each with a new seed: the restart does not replay the random stream). Whatever
        goes wrong but an error the child answered (a pipe, a timeout, a failed reload, an interrupt) ends
        the process, so the next request starts a fresh one rather than read a stale answer."""
        if self._closed:
            raise ModelProcessError("the model process was closed")
        try:
            if self._awaiting:
                self._await_start()
            if not self._alive():
                code = None if self._process is None else self._process.exitcode
                self._end()
                self.restarts += 1
                log.warning("model process ended (exit code %s): starting it again with its %d models", code,
                            len(self._specs))
                self._start()
                # a new process has measured nothing: no backend is inherited (backend auto compares afresh)
                self.backend_in_use, self.backend_note = None, ""
                for key, spec in self._specs.items():
                    self._exchange(("load", key, dataclasses.replace(spec, seed=spec.seed + self.restarts,
                                                                     start_backend=None)), reload=True)
            return self._exchange(request)
        except _Answered as answered:
            raise answered.error from None
        except BaseException as exc:
            self._end()
            if isinstance(exc, Exception):
                raise ModelProcessError(f"the model's process failed: {type(exc).__name__}: {exc}") from None
            raise

    def _exchange(self, request, reload: bool = False):
        self._conn.send(request)
        reply = self._receive(CALL_TIMEOUT_S, request[0])
        if reply[0] == "ok":
            if reply[2] != self.threads_in_use:  # each count's first time at INFO, later changes at DEBUG
                log.log(logging.DEBUG if reply[2] in self._threads_seen else logging.INFO,
                        "the model process calls with %d of its %d torch threads from now (%s)", reply[2],
                        self.threads, "as configured" if reply[2] == self.threads else
                        "its calls were faster so: another load shares the cores")
                self._threads_seen.add(reply[2])
                self.threads_in_use = reply[2]
                self.thread_changes += 1
            if reply[3] is not None and reply[3] != (self.backend_in_use, self.backend_note):  # a choice, not a call
                log.info("the model process %d runs its network on %s (%s)", self.pid, *reply[3])
                self.backend_in_use, self.backend_note = reply[3]
            return reply[1]
        kind, detail = reply[1], reply[2]
        if reload:  # a model that loaded before and not now: the process is not sound
            raise ModelProcessError(f"reloading a model failed: {kind}: {detail}")
        if kind in ("ImportError", "ModuleNotFoundError"):
            raise _Answered(ImportError(detail))
        if kind == "ValueError":  # e.g. a sampling setting the checkpoint cannot take, as in this process
            raise _Answered(ValueError(detail))
        raise _Answered(RuntimeError(f"the model's process raised {kind}: {detail}"))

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


class ModelPool:
    """``workers`` model processes (:class:`ModelHost`, ``threads`` torch threads each) that share every call.

    Why several: at this network's size (21 tokens, width 128) torch's threads gain little over one on some
    CPUs (an AVX2 EPYC: ``bench/predict.py``'s "edge default, 1 thread" row against the two-thread one), and
    two threads that meet at every op wait for each other whenever edge-predict's own threads (ingest, Zenoh,
    scoring) take a time slice; two processes of one thread do not. In the pipeline that made one person's p99
    latency lower in every comparison (``bench/pipeline.py``); called back to back with nothing beside it, or
    beside a loop that holds a core, one process is the faster (``bench/predict.py``, ``bench/contention.py``).
    A call is cut into one shard per process: by tracks when they divide evenly (each process returns its
    tracks' envelope), otherwise by hypotheses (every track's hypotheses drawn half here, half there; the
    envelope of the joined set is taken here). The hypotheses of one window are
    independent samples, so the cut changes which random numbers are drawn, not what is predicted. Each process
    seeds its models differently. One process is exactly a :class:`ModelHost`."""

    SEED_STRIDE = 0x9E3779B97F4A7C15  # each process's seed: the model's + i x this (mod 2**63)

    def __init__(self, workers: int, threads: int, buffer_bytes: int = BUFFER_BYTES, adapt_threads: bool = True,
                 wait: bool = True):
        """``wait`` false: the processes are spawned, and each one's start is waited for by its first request
        (a load), so that the caller can do its own start-up meanwhile (edge-predict: its ONNX export)."""
        if workers < 1:
            raise ValueError(f"workers must be at least 1, got {workers}")
        self.hosts: list[ModelHost] = []
        try:
            for _ in range(workers):  # spawned side by side (each imports torch, seconds), then waited for
                self.hosts.append(ModelHost(threads, buffer_bytes, adapt_threads, wait=False))
            for host in self.hosts if wait else ():
                host._await_start()
        except BaseException:
            self.close()
            raise
        # the calling thread runs the first shard; these wait on the others' pipes (no GIL held while they wait)
        self._shards = ThreadPoolExecutor(workers - 1, thread_name_prefix="edge-shard") if workers > 1 else None
        self.adapt = adapt_threads  # a model's calls made by its first process alone while that is faster

    @classmethod
    def for_config(cls, predictor, wait: bool = True) -> ModelPool:
        """The processes a ``predictor:`` section asks for (``workers`` x ``threads // workers``)."""
        return cls(predictor.model_workers, predictor.worker_threads, adapt_threads=predictor.adapt_threads,
                   wait=wait)

    @property
    def workers(self) -> int:
        return len(self.hosts)

    @property
    def pids(self) -> list[int | None]:
        return [h.pid for h in self.hosts]

    @property
    def threads_in_use(self) -> int:
        return sum(h.threads_in_use for h in self.hosts)

    def load(self, spec: ModelSpec) -> HostedModel | PooledModel:
        """Build ``spec``'s model in every process (as :meth:`ModelHost.load`); one that fails unloads the rest."""
        if len(self.hosts) == 1:
            return self.hosts[0].load(spec)
        models: list[HostedModel] = []
        try:
            for i, host in enumerate(self.hosts):
                seed = (spec.seed + i * self.SEED_STRIDE) % 2**63
                models.append(host.load(dataclasses.replace(spec, seed=seed)))
        except BaseException:
            for model in models:
                with contextlib.suppress(Exception):
                    model.close()
            raise
        return PooledModel(models, self._shards, self.adapt)

    def close(self) -> None:
        for host in self.hosts:
            host.close()
        if getattr(self, "_shards", None) is not None:
            self._shards.shutdown(wait=False)


class PooledModel:
    """One model loaded in every process of a :class:`ModelPool`, as the callable a :class:`HostedModel` is.

    A call waits for its slowest shard, so when another load holds one core for long (a busy neighbour, not
    edge-predict's own bursts) the cut costs more than it saves: as the model process does with its threads
    (:class:`~edge.runtime.threads.ThreadTuner`, the same rule, here counting processes), while a shape's cut calls are
    ``SLOWER`` than their best, the first process alone is tried, serves while it is faster, and the cut is
    tried again every ``PROBE_S``. ``bench/contention.py``."""

    def __init__(self, models: list[HostedModel], shards: ThreadPoolExecutor, adapt: bool = True):
        self.models, self._shards = models, shards
        self.tuner = ThreadTuner(len(models), adapt)
        self._seen = {len(models)}

    @property
    def processes_in_use(self) -> int:
        return self.tuner.current

    def __call__(self, observed: np.ndarray, hypotheses: int, previous: np.ndarray | None = None, shift=0,
                 envelope: bool = True):
        shape = (len(observed), hypotheses)
        n = self.tuner.choose(shape)
        t0 = time.perf_counter()
        out = self._cut(self.models[:n], observed, hypotheses, previous, shift, envelope)
        self.tuner.record(shape, n, time.perf_counter() - t0)
        if self.tuner.current not in self._seen:  # each count's first time at INFO
            self._seen.add(self.tuner.current)
            log.info("the model's calls are made by %d of its %d processes from now (%s)", self.tuner.current,
                     len(self.models), "as configured" if self.tuner.current == len(self.models) else
                     "they were faster so: another load shares the cores")
        return out

    def _cut(self, models: list[HostedModel], observed: np.ndarray, hypotheses: int, previous, shift,
             envelope: bool):
        b, n = len(observed), len(models)
        if n == 1:
            return models[0](observed, hypotheses, previous, shift, envelope)
        by_tracks = b % n == 0 or hypotheses < n
        cuts = _cuts(b if by_tracks else hypotheses, n)
        shifts = np.asarray(shift)
        jobs = []
        for lo, hi in cuts:
            if by_tracks:
                jobs.append((observed[lo:hi], hypotheses, None if previous is None else previous[lo:hi],
                             shift if shifts.ndim == 0 else shifts[lo:hi], envelope))
            else:  # the envelope is the joined set's, taken here: none per shard
                jobs.append((observed, hi - lo, None if previous is None else previous[:, lo:hi], shift, False))
        pending = [self._shards.submit(model, *job) for model, job in zip(models[1:len(jobs)], jobs[1:])]
        parts, errors = [], []
        try:
            parts.append(models[0](*jobs[0]))
        except Exception as exc:
            errors.append(exc)
        for future in pending:  # every shard is waited for: none is left writing into its process's buffer
            try:
                parts.append(future.result())
            except Exception as exc:
                errors.append(exc)
        if errors:
            raise errors[0]
        hyps = np.concatenate([part[0] for part in parts], axis=0 if by_tracks else 1)
        if not envelope:
            return hyps, None, None
        if by_tracks:  # each shard's own tracks' envelope
            return hyps, np.concatenate([part[1] for part in parts]), np.concatenate([part[2] for part in parts])
        return (hyps, *spread(hyps))

    def close(self) -> None:
        for model in self.models:
            with contextlib.suppress(Exception):
                model.close()


def _cuts(total: int, parts: int) -> list[tuple[int, int]]:
    """``total`` items in at most ``parts`` contiguous ranges whose sizes differ by at most one (none empty)."""
    parts = max(1, min(parts, total))
    bounds = [round(i * total / parts) for i in range(parts + 1)]
    return list(zip(bounds[:-1], bounds[1:]))


class HostedModel:
    """One model loaded in a :class:`ModelHost`, as a callable; ``close`` unloads it."""

    def __init__(self, host: ModelHost, key: int):
        self.host, self.key = host, key

    def __call__(self, observed: np.ndarray, hypotheses: int, previous: np.ndarray | None = None, shift=0,
                 envelope: bool = True):
        return self.host.call(self.key, observed, hypotheses, previous, shift, envelope)

    def close(self) -> None:
        self.host.unload(self.key)


@dataclass(frozen=True)
class _InBuffer:
    """A reply's hypotheses lie in the shared buffer (``shape``, ``dtype``), not in the message."""

    shape: tuple
    dtype: str


def _shared_file(size: int) -> str | None:
    """A new file of ``size`` bytes in shared memory for the hypotheses' way back, or None (then the pipe)."""
    path = None
    try:
        fd, path = tempfile.mkstemp(prefix="edge-model-", dir=SHARED_DIR)
        try:
            os.ftruncate(fd, size)  # sparse: the child reserves space as it needs it (_SharedOut.fits)
        finally:
            os.close(fd)
        return path
    except OSError as exc:
        log.info("no shared memory for the model process (%s): hypotheses come back through the pipe", exc)
        if path is not None:
            os.unlink(path)
        return None


class _SharedOut:
    """The child's side of the shared buffer. Space is reserved (``posix_fallocate``) before a write needs it:
    on a full ``/dev/shm`` (a container's is 64 MB by default) a write into unreserved pages of the mapping
    would kill the process with SIGBUS; a reservation that fails sends those hypotheses through the pipe."""

    def __init__(self, path: str, size: int):
        self.size, self.reserved = size, 0
        self.fd = os.open(path, os.O_RDWR)
        try:
            self.map = mmap.mmap(self.fd, size)
        except BaseException:
            os.close(self.fd)
            raise

    def fits(self, nbytes: int) -> bool:
        if nbytes > self.size:
            return False
        if nbytes > self.reserved:
            try:
                os.posix_fallocate(self.fd, 0, nbytes)
            except OSError:
                return False
            self.reserved = nbytes
        return True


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
        try:
            buffer = _SharedOut(path, size)
        except OSError:  # the parent is told, and reads everything from the pipe
            buffer = None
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
                if buffer is not None and buffer.fits(hyps.nbytes):  # else (too many, no space) the pipe
                    np.copyto(np.frombuffer(buffer.map, hyps.dtype, hyps.size).reshape(hyps.shape), hyps)
                    hyps = _InBuffer(hyps.shape, hyps.dtype.str)
                answer = (hyps, *rest)
            conn.send(("ok", answer, tuner.current, backend))
        except Exception as exc:  # one bad request is answered, not fatal
            conn.send(("error", type(exc).__name__, str(exc)))
