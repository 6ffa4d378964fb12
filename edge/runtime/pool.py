"""Several model processes that share every call (``predictor.workers``): :class:`ModelPool` of
:class:`~edge.runtime.host.ModelHost`, and the callable :class:`PooledModel` of a model loaded into each."""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from edge.model.calibration import spread
from edge.runtime.host import BUFFER_BYTES, HostedModel, ModelHost
from edge.runtime.model_spec import ModelSpec
from edge.runtime.threads import ThreadTuner

log = logging.getLogger(__name__)


class ModelPool:
    """``workers`` model processes (:class:`ModelHost`, ``threads`` torch threads each) that share every call.

    Why several: at this network's size (21 tokens, width 128) torch's threads gain little over one on some
    CPUs (``bench/model_call.py``'s "edge default, 1 thread" row against the two-thread one), and two threads
    that meet at every op wait for each other whenever edge-predict's own threads (ingest, Zenoh, scoring) take
    a time slice; two processes of one thread do not. In the pipeline that lowers one person's p99 latency
    (``bench/pipeline.py``); called back to back with nothing beside it, or
    beside a loop that holds a core, one process is the faster (``bench/model_call.py``, ``bench/contention.py``).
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
                host.await_start()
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
