"""Torch's thread count in the model process (edge.runtime.threads.ThreadTuner): the configured count on a quiet
machine with no call tried at another, one thread while another load holds a core and that is faster, the
configured count again once the load is gone; and a real model process going to one thread under a real busy
loop."""

import multiprocessing
import time

import numpy as np
import pytest

from edge.runtime.threads import ThreadTuner

QUIET = {2: 0.025, 1: 0.040}  # seconds a call takes at 2 and 1 threads (about the shipped model's, 50 hypotheses)
BUSY = {2: 0.090, 1: 0.032}  # with a busy loop on one of the two cores


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def _serve(tuner, clock, costs, calls, key=(1, 50), period=0.1):
    used = []
    for _ in range(calls):
        n = tuner.choose(key)
        tuner.record(key, n, costs[n])
        used.append(n)
        clock.t += period
    return used


def test_a_quiet_machine_never_has_a_call_tried_at_another_count():
    clock = Clock()
    tuner = ThreadTuner(2, clock=clock)
    assert _serve(tuner, clock, QUIET, 500) == [2] * 500 and tuner.switches == 0


def test_a_busy_core_means_one_thread_and_its_end_the_configured_count_again():
    clock = Clock()
    tuner = ThreadTuner(2, clock=clock)
    _serve(tuner, clock, QUIET, 20)
    used = _serve(tuner, clock, BUSY, 100)  # 10 s of a busy loop beside
    # one thread within a few calls; two tried now and then (every PROBE_S, TRY_CALLS calls)
    assert 1 in used[:5] and used[5:].count(2) <= 2 * ThreadTuner.TRY_CALLS, used
    assert tuner.current == 1
    used = _serve(tuner, clock, QUIET, 100)  # the load ended
    assert used.index(2) <= ThreadTuner.PROBE_S / 0.1 + 1 and used[-50:] == [2] * 50, used
    assert tuner.current == 2 and tuner.switches == 2


def test_a_machine_slower_at_any_count_keeps_the_configured_one():
    clock = Clock()
    tuner = ThreadTuner(2, clock=clock)
    _serve(tuner, clock, QUIET, 20)
    slow = {n: 2 * s for n, s in QUIET.items()}  # the whole machine slower (another VM, a lower clock)
    used = _serve(tuner, clock, slow, 200)
    # tries at one thread after 1, 2, 4, 8 s ... (each one not faster doubles the wait): 4 in these 20 s
    assert tuner.current == 2 and 1 <= used.count(1) <= 5 * ThreadTuner.TRY_CALLS, used.count(1)


def test_calls_slower_than_their_best_but_faster_than_one_thread_was_are_not_tried_again_for_a_while():
    """edge-predict's own pipeline: the calls at two run ~1.4x their best, one thread is slower still. One try
    says so; the next waits ``LOST_S`` (before, one every one to two seconds, each three slow calls)."""
    clock = Clock()
    tuner = ThreadTuner(2, clock=clock)
    _serve(tuner, clock, QUIET, 20)
    pipeline = {2: 1.4 * QUIET[2], 1: 1.2 * QUIET[1]}
    used = _serve(tuner, clock, pipeline, int(ThreadTuner.LOST_S / 0.1) - 20)
    assert used.count(1) == ThreadTuner.TRY_CALLS and tuner.current == 2, used.count(1)
    used = _serve(tuner, clock, pipeline, 40)  # the try's figure is stale: one more try
    assert used.count(1) == ThreadTuner.TRY_CALLS and tuner.current == 2
    used = _serve(tuner, clock, BUSY, 60)  # then a busy core: two gets slower than one was: one is tried and serves
    assert tuner.current == 1 and used.index(1) < 45, used


def test_each_batch_shape_has_its_own_figures_and_a_fixed_tuner_never_moves():
    clock = Clock()
    tuner = ThreadTuner(2, clock=clock)
    _serve(tuner, clock, QUIET, 10, key=(1, 50))
    _serve(tuner, clock, {2: 0.080, 1: 0.150}, 10, key=(4, 50))  # bigger calls: not "slower" than 1 track's
    assert tuner.current == 2 and tuner.switches == 0
    fixed = ThreadTuner(2, adapt=False, clock=clock)
    _serve(fixed, clock, QUIET, 5)
    assert _serve(fixed, clock, BUSY, 100) == [2] * 100


def _busy(stop):
    while not stop.is_set():
        pass


@pytest.mark.e2e
def test_the_model_process_goes_to_one_thread_under_a_busy_loop():
    from edge.model.checkpoint import load_checkpoint
    from tests.conftest import SHIPPED_CHECKPOINT
    from edge.model.predictor import SamplingConfig
    from edge.runtime.host import ModelHost
    from edge.runtime.model_spec import ModelSpec
    import os

    cores = len(os.sched_getaffinity(0))
    if cores != 2:  # the effect measured here is one busy loop on two cores
        pytest.skip(f"needs exactly 2 usable cores, this process may use {cores}: the load measured is one busy "
                    "loop beside the model on two cores (a machine with any other count never runs this)")
    ckpt = load_checkpoint(SHIPPED_CHECKPOINT)  # the real model: the tiny one hardly uses a second thread
    host = ModelHost(2)
    try:
        model = host.load(ModelSpec(ckpt, SamplingConfig.for_checkpoint(ckpt), seed=0))
        window = np.random.default_rng(0).normal(0, 0.3, (1, ckpt.model.observed, ckpt.skeleton.joints, 3))

        def run(seconds):
            seen, end = [], time.monotonic() + seconds
            while time.monotonic() < end:
                model(window.astype(np.float32), 50)
                seen.append(host.threads_in_use)
            return seen

        run(2.0)  # warm, and this shape's figures at two threads
        stop = multiprocessing.get_context("spawn").Event()
        hog = multiprocessing.get_context("spawn").Process(target=_busy, args=(stop,), daemon=True)
        hog.start()
        try:
            busy = run(4.0)
        finally:
            stop.set()
            hog.join(5)
        assert 1 in busy, busy
        # the way back once the load ends is the fake clock's test above: here another load may outlast this
        # one (a shared machine), and one thread is then rightly kept
    finally:
        host.close()
