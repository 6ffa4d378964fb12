"""The model's calls with another load on the cores: one process with torch's thread count fixed vs adapted
(``predictor.adapt_threads``, edge.runtime.threads.ThreadTuner), and one process of one thread per core sharing each
call (``predictor.workers``, edge.runtime.pool.ModelPool, the default).

    .venv/bin/python -m bench.contention [--seconds 8] [--tracks 1 4] [--hypotheses 50] [--json out.json]

For each batch (tracks x hypotheses of the shipped model), in one run and alternating: the model called back
to back in its processes, quiet and with a busy loop in another process (the cell PC's other software): one
process with ``predictor.threads`` = the cores this process may use, fixed; the same, adapted; and the pool of
one single-thread process per core (``edge.runtime.pool.ModelPool``). Prints per row the call's p50/p99, the share
of calls made at one thread (a process's ThreadTuner) or by one process (the pool's, the same rule), and the p50
as a ratio of the quiet fixed row's: a ratio, because a machine's speed moves between runs.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import time
from pathlib import Path

import numpy as np

from bench.cells import save

ROOT = Path(__file__).resolve().parents[1]


def _busy(stop) -> None:
    while not stop.is_set():
        pass


def reduced(pool, model) -> bool:
    """The call was made at one thread (a process's ThreadTuner) or by one process (a pool's)."""
    return getattr(model, "processes_in_use", 0) == 1 or (pool.workers == 1 and pool.threads_in_use == 1)


def measure(pool, model, window, hypotheses, seconds):
    times, single = [], 0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        t0 = time.perf_counter()
        model(window, hypotheses)
        times.append(time.perf_counter() - t0)
        single += reduced(pool, model)
    ms = np.array(times) * 1e3
    return np.percentile(ms, 50), np.percentile(ms, 99), single / len(times), len(times)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=8.0, help="measured seconds per row")
    ap.add_argument("--tracks", type=int, nargs="+", default=[1, 4])
    ap.add_argument("--hypotheses", type=int, default=50)
    ap.add_argument("--checkpoint", default=str(ROOT / "edge/assets/transfusion-cmu.safetensors"))
    ap.add_argument("--json", help="write the table's numbers here")
    args = ap.parse_args(argv)

    from edge.model.checkpoint import load_checkpoint
    from edge.model.predictor import SamplingConfig
    from edge.runtime.model_spec import ModelSpec
    from edge.runtime.pool import ModelPool

    cores = len(os.sched_getaffinity(0))
    ckpt = load_checkpoint(args.checkpoint)
    spec = ModelSpec(ckpt, SamplingConfig.for_checkpoint(ckpt), seed=0)
    hosts = {f"fixed {cores}": ModelPool(1, cores, adapt_threads=False),
             "adapted": ModelPool(1, cores, adapt_threads=True),
             f"{cores} processes x 1": ModelPool(cores, 1)}
    models = {name: host.load(spec) for name, host in hosts.items()}
    ctx = multiprocessing.get_context("spawn")
    print(f"{cores} cores; {Path(args.checkpoint).name}, {args.hypotheses} hypotheses, {args.seconds:g} s per row")
    print("| tracks | load beside | model | call p50 / p99 ms | calls at 1 thread or by 1 process | p50 vs quiet fixed |")
    print("|---|---|---|---|---|---|")
    rows = []
    try:
        for tracks in args.tracks:
            window = np.random.default_rng(0).normal(0, 0.3, (tracks, ckpt.model.observed, ckpt.skeleton.joints, 3))
            window = window.astype(np.float32)
            for name in hosts:  # warm each at this batch
                measure(hosts[name], models[name], window, args.hypotheses, 1.0)
            base = None
            for busy in (False, True):
                stop = ctx.Event()
                hog = ctx.Process(target=_busy, args=(stop,), daemon=True) if busy else None
                if hog:
                    hog.start()
                    time.sleep(1.0)
                try:
                    for name in hosts:
                        p50, p99, single, n = measure(hosts[name], models[name], window, args.hypotheses,
                                                      args.seconds)
                        base = p50 if base is None else base
                        rows.append({"tracks": tracks, "load_beside": "busy loop" if busy else "none", "model": name,
                                     "p50_ms": p50, "p99_ms": p99, "reduced_share": single, "calls": n,
                                     "p50_vs_quiet_fixed": p50 / base})
                        print(f"| {tracks} | {'a busy loop' if busy else 'none'} | {name} | {p50:.1f} / {p99:.1f} | "
                              f"{single:.0%} of {n} | {p50 / base:.2f}x |", flush=True)
                finally:
                    if hog:
                        stop.set()
                        hog.join(5)
                if busy:  # the adapted ones back at their configured counts before the next batch
                    for name in list(hosts)[1:]:
                        measure(hosts[name], models[name], window, args.hypotheses, 6.0)
    finally:
        for host in hosts.values():
            host.close()
    save(args.json, {"cores": cores, "checkpoint": args.checkpoint, "hypotheses": args.hypotheses,
                     "seconds_per_row": args.seconds, "rows": rows}, "bench.contention", argv)


if __name__ == "__main__":
    main()
