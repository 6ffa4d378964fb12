"""Several people and not enough compute for all of them: every track at the same reduced rate, latency
bounded, and the status saying so. Real Zenoh on loopback, the shipped model, an independent publisher."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from edge import messages
from edge.io.publisher import status_message
from tests.conftest import SAMPLE, SHIPPED_CHECKPOINT
from tests.zenoh_util import Collector, Streamer, start_cell

BASE = "hrc/crowd"


def run_cell(tmp_path, people: int, hypotheses: int, rate_hz: float, seconds: float, max_batch: int = 8):
    from trainer.data.dataset import load_dataset

    app, client = start_cell("crowd", {"checkpoint": str(SHIPPED_CHECKPOINT), "hypotheses": hypotheses,
                                       "rate_hz": rate_hz, "seed": 0, "max_batch_tracks": max_batch},
                             {"enabled": False})
    preds = Collector(client, f"{BASE}/prediction/*")
    data = load_dataset(SAMPLE)
    clip = data.clips["S35"]["35_02"]
    s = Streamer(client, BASE, list(data.skeleton.joint_names))
    asked = int((seconds - 1.0) * 120)  # the health is asked for while every person is still streaming
    replies = []

    def ask(i):
        if i == asked:
            replies.extend(r.ok.payload.to_string() for r in client.get(f"{BASE}/predictor/health", timeout=5)
                           if r.ok)

    try:
        s.stream({f"p{k}": clip + np.float32([1.5 * k, 0, 0]) for k in range(people)}, seconds=seconds, between=ask)
        ended = time.time()
        time.sleep(0.5)
        health = json.loads(replies[0])
        snapshot = app.status.snapshot()
        snapshot["parallel"] = app.models.stage.parallel  # tracks a call holds side by side while keeping up
        faults = dict(app.status.faults)
    finally:
        app.stop()
        s.close()
        client.close()
    snapshot["compute_p99_ms_all"] = app.status.snapshot()["compute_p99_ms"]  # every call, the last rounds' too
    times: dict[str, list[float]] = {}
    lat = []
    for key, payload, _, t in preds.samples:
        m = messages.decode(payload, messages.PREDICTION)
        times.setdefault(key.rsplit("/", 1)[-1], []).append(t)
        if t <= ended:  # after the input stops, a last round's newest frame is as old as the wait for that round
            lat.append(t - messages.seconds(m.header.stamp))
    return health, snapshot, faults, times, np.array(lat), len(s.sent)


@pytest.mark.e2e
def test_not_enough_compute_for_everyone_degrades_fairly_and_says_so(tmp_path):
    # 4 people x 10/s x 300 hypotheses: several times what two cores compute with the shipped model (at 100
    # hypotheses a fast two-core machine may keep up)
    health, snap, faults, times, lat, sent = run_cell(tmp_path, people=4, hypotheses=300, rate_hz=10, seconds=8.0)
    assert snap["frames_accepted"] == sent and not faults  # no valid frame lost while the model is saturated
    assert health["keeping_up"] is False, health
    rates = health["track_rate_hz"]
    assert set(rates) == {f"p{k}" for k in range(4)}, rates  # none starves
    assert max(rates.values()) < 9.0  # reduced ...
    assert health["achieved_rate_hz"] == min(rates.values())
    # ... alike for every track: from the moment all four are tracked, each has as many predictions as the
    # others, give or take a round in progress at either end of the count, which can split there (a rate over
    # a few predictions, as on a busy machine, is too coarse to compare)
    start = max(t[0] for t in times.values())
    counts = [sum(1 for x in t if x > start + 0.5) for t in times.values()]
    assert min(counts) >= 3 and max(counts) - min(counts) <= max(2, 0.1 * max(counts)), counts
    # each prediction waits for one call, whatever the backlog would be by now (the calls of the whole run: the
    # health was asked a second before the end, and a slow last round would be measured against calls before it)
    assert np.percentile(lat, 99) < snap["compute_p99_ms_all"] / 1e3 + 0.3, (lat, snap["compute_p99_ms_all"])


@pytest.mark.e2e
def test_while_the_model_keeps_up_each_call_holds_one_track_per_model_process(tmp_path):
    # 3 x 5 predictions a second of 8 hypotheses: a fraction of two cores. A stall of the machine itself
    # (a shared one can run calls at several times their time) is rightly reported as not keeping up, so
    # the run is tried up to three times; a predictor that never keeps up, or batches beyond one track per
    # model process, fails. With two processes (the default on two cores) the three tracks are paired (the
    # scheduler's tests say how); with one, a call holds one track.
    for attempt in range(3):
        health, snap, faults, times, lat, sent = run_cell(tmp_path, people=3, hypotheses=8, rate_hz=5, seconds=5.0)
        if health["keeping_up"] and health["batch_tracks_mean"] <= snap["parallel"]:  # kept up, did not batch
            break
    assert snap["frames_accepted"] == sent and not faults
    assert health["keeping_up"] is True, health
    if snap["parallel"] == 1:
        assert health["batch_tracks_mean"] == 1.0
    else:
        assert 1.0 < health["batch_tracks_mean"] <= snap["parallel"], (health["batch_tracks_mean"], snap["parallel"])
    assert all(4.0 < r < 6.0 for r in health["track_rate_hz"].values()), health["track_rate_hz"]
    st = messages.decode(messages.encode(status_message(snap, time.time(), "cell"), messages.PREDICTOR_STATUS),
                         messages.PREDICTOR_STATUS)
    assert sorted(st.rate_tracks) == ["p0", "p1", "p2"] and len(st.track_rate_hz) == 3


def test_the_predictor_threads_have_os_names():
    import threading
    from pathlib import Path

    from edge.runtime.threads import start_thread

    release = threading.Event()
    thread = start_thread("probe", release.wait)
    time.sleep(0.1)
    names = {(t / "comm").read_text().strip() for t in Path("/proc/self/task").iterdir()}
    release.set()
    thread.join()
    assert "edge-probe" in names and thread.name == "probe"
