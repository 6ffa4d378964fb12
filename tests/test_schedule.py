"""The prediction scheduler alone, on a simulated clock: who is predicted when, with several people."""

from types import SimpleNamespace

import numpy as np
import pytest

from edge.pipeline.scheduler import PredictionScheduler


def simulate(tracks: int, seconds: float, cost_per_track: float, max_batch: int = 8, rate: float = 10.0,
             input_rate: float = 120.0, per_call: int = 1, stagger: float = 0.0, warm_up: float = 0.0):
    """Run the predict loop's use of the scheduler: frames arrive at ``input_rate`` for every track, a model
    call costs ``cost_per_track`` per track in it, shared by ``per_call`` model processes. Returns per-track
    prediction times, calls' batch sizes, and each prediction's latency (call end minus the capture time of
    the newest frame it used). Track ``k`` appears ``k x stagger`` seconds after the first; the first call
    takes ``warm_up`` seconds more (a model's first call of a shape)."""
    s = PredictionScheduler(rate, max_batch, model_rate=50.0)
    ids = [f"person{k}" for k in range(tracks)]
    appears = {k: 0.5 + i * stagger for i, k in enumerate(ids)}
    now, times, batches, latency, behind = 0.5, {k: [] for k in ids}, [], [], []
    seen = []
    while now < seconds:
        for k in ids:
            if k not in seen and appears[k] <= now:
                s.on_track_event("appeared", k)
                seen.append(k)
        newest = np.floor(now * input_rate) / input_rate
        due = s.due(now, {k: newest for k in seen}, per_call)
        if not due:
            now += 0.002
            continue
        jobs = s.jobs({k: (newest, None) for k in due})
        cost = cost_per_track * len(jobs) / per_call + (warm_up if not batches else 0.0)
        now += cost
        s.finished([SimpleNamespace(track_id=j.track_id, stamp=j.stamp, model_frame=None, compute_s=cost)
                    for j in jobs], now)
        batches.append(len(jobs))
        for j in jobs:
            times[j.track_id].append(now)
            latency.append(now - j.stamp)
        behind.append(not s.keeping_up)
    return times, batches, np.array(latency), behind


def rates(times: dict, skip: float = 2.0) -> np.ndarray:
    return np.array([(len(t) - 1) / (t[-1] - t[0]) for t in ({k: [x for x in v if x > skip] for k, v in
                                                             times.items()}).values()])


def test_tracks_that_appear_together_are_predicted_one_call_each_at_their_rate():
    times, batches, latency, behind = simulate(4, 12.0, cost_per_track=0.015)
    r = rates(times)
    assert np.all(np.abs(r - 10.0) < 0.3), r
    assert batches[4:] and set(batches[4:]) == {1}  # after the first round, one track per call
    assert latency.max() < 0.015 + 1 / 120 + 0.003  # one call's time and at most a frame's age
    assert not any(behind[10:])


@pytest.mark.parametrize("tracks, cost", [(3, 0.026), (4, 0.026), (6, 0.02)])
def test_with_two_model_processes_a_call_holds_two_tracks_that_stay_together_at_their_rate(tracks, cost):
    """Tracks that appear at different moments: the due one is joined by the one due soonest (within half a
    period); every track keeps its rate on its own schedule, and the latency is one call of a pair."""
    times, batches, latency, behind = simulate(tracks, 12.0, cost_per_track=cost, per_call=2, stagger=0.037)
    r = rates(times)
    assert np.all(np.abs(r - 10.0) < 0.3), r
    assert set(batches[10:]) <= {1, 2} and sum(b == 2 for b in batches[10:]) >= 0.95 * len(batches[10:])
    assert latency.max() < cost + 1 / 120 + 0.003  # a pair's call (each process one track) and a frame's age
    assert not any(behind[10:])


def test_with_as_many_processes_as_tracks_each_call_holds_one_track_cut_across_them():
    times, batches, latency, behind = simulate(2, 12.0, cost_per_track=0.026, per_call=2)
    assert set(batches[4:]) == {1} and np.all(np.abs(rates(times) - 10.0) < 0.3)
    assert latency.max() < 0.013 + 1 / 120 + 0.003


def test_overloaded_every_track_gets_the_same_reduced_rate_and_latency_stays_bounded():
    # 8 tracks at 10/s would need 8 x 10 x 0.02 = 1.6 s of model per second: not possible
    times, batches, latency, behind = simulate(8, 20.0, cost_per_track=0.02, max_batch=1)
    r = rates(times)
    assert r.max() < 9.0  # reduced ...
    assert r.min() >= 0.9 * r.max(), r  # ... the same for all (within 10%), none starves
    assert r.sum() == pytest.approx(1 / 0.02, rel=0.05)  # and the model is never idle
    assert latency.max() < 0.02 + 1 / 120 + 0.003  # the newest window each time: latency does not grow
    assert all(behind[120:])  # and the status says it is behind (from each track's last 11 predictions)


def test_overloaded_with_batching_is_fair_too():
    times, batches, latency, behind = simulate(8, 20.0, cost_per_track=0.02, max_batch=8)
    r = rates(times)
    assert r.min() >= 0.9 * r.max(), r
    assert latency.max() < 8 * 0.02 + 1 / 120 + 0.003  # at most one call of every track


def test_a_stalled_track_is_not_predicted_again_from_the_same_frames():
    s = PredictionScheduler(10.0, 8, model_rate=50.0)
    s.on_track_event("appeared", "a")
    assert s.due(1.0, {"a": 0.9}) == ["a"]
    s.finished([SimpleNamespace(track_id="a", stamp=0.9, model_frame=None, compute_s=0.01)], 1.01)
    assert s.due(5.0, {"a": 0.9}) == []  # due long ago, but no new frame
    assert s.due(5.0, {"a": 4.99}) == ["a"]
    s.on_track_event("expired", "a")
    assert s.due(6.0, {"a": 5.99}) == []  # forgotten


def test_slack_is_the_time_until_someone_else_is_due():
    s = PredictionScheduler(10.0, 8, model_rate=50.0)
    for k in ("a", "b"):
        s.on_track_event("appeared", k)
    assert s.slack(1.0, ["a"]) == 0.0  # b was never predicted: due now
    assert s.slack(1.0, ["a", "b"]) == float("inf")  # nobody else
    s.finished([SimpleNamespace(track_id="b", stamp=0.99, model_frame=None, compute_s=0.02)], 1.0)
    assert s.last_call_s == 0.02
    assert s.slack(1.03, ["a"]) == pytest.approx(0.07)  # b is next due at 1.1
    assert s.slack(1.2, ["a"]) == 0.0  # overdue


def test_a_partner_is_live_and_fresh_and_pairs_respect_max_batch():
    def done(sched, ids, stamp, at):
        sched.finished([SimpleNamespace(track_id=k, stamp=stamp, model_frame=None, compute_s=0.02) for k in ids], at)

    s = PredictionScheduler(10.0, 8, model_rate=50.0)
    for k in "abcd":
        s.on_track_event("appeared", k)
    done(s, "acd", 0.95, 1.0)  # next due at 1.1
    done(s, "b", 0.99, 1.03)  # next due at 1.13: within half a period of 1.1
    # c and d are due but have no frame newer than their last prediction's; b is due soon
    assert s.due(1.1, {"a": 1.09, "b": 0.99, "c": 0.95, "d": 0.95}, per_call=2) == ["a"]  # b: no fresh frame
    assert s.due(1.1, {"a": 1.09, "b": 1.09, "c": 0.95, "d": 0.95}, per_call=2) == ["a", "b"]
    # at 1.7 c and d have had no frame for 0.7 s: stalled, so two people are live, as many as processes
    assert s.due(1.7, {"a": 1.69, "b": 1.69, "c": 0.95, "d": 0.95}, per_call=2) == ["a"]
    one = PredictionScheduler(10.0, 1, model_rate=50.0)  # max_batch_tracks: 1 never batches, pairs neither
    for k in "abc":
        one.on_track_event("appeared", k)
    assert one.due(1.0, {"a": 0.99, "b": 0.99, "c": 0.99}, per_call=2) == ["a"]



@pytest.mark.parametrize("cost, stagger", [(0.2, 0.01), (0.3, 0.0), (0.5, 0.0)])
def test_once_behind_it_stays_behind_while_the_new_tracks_have_too_few_predictions_to_say(cost, stagger):
    """Four people appear together and two model processes cannot keep them at their rate. Right after a
    round that served all of them nobody waits, and a track with fewer than four predictions says nothing of
    its rate: read as keeping up, the next round was a pair, two tracks a prediction ahead of the other two
    (a fresh-clone run of test_several_people: 9, 9, 7, 7 predictions). The verdict changes on evidence."""
    times, batches, latency, behind = simulate(4, 4.0, cost_per_track=cost, per_call=2, max_batch=8, stagger=stagger)
    first = behind.index(True)
    assert all(behind[first:]), "".join("B" if b else "." for b in behind)
    assert set(batches[batches.index(4):]) == {4}, batches  # once a round served all four, never a pair again
    start = max(v[0] for v in times.values())
    for t in sorted(x for v in times.values() for x in v if x >= start):
        counts = [sum(start <= x <= t for x in v) for v in times.values()]
        assert max(counts) - min(counts) <= 1, (t, counts)
