import dataclasses
import threading
import time

import numpy as np
import pytest

from edge import messages
from edge.config import FilterSection
from edge.io.axes import up_rotation
from edge.io.decode import FrameDecoder
from edge.io.inbox import Inbox
from edge.types import RawMessage
from edge.pipeline.tracks import TrackTable

JOINTS = ["Hip", "RHip", "LHip", "Spine"]
BASE = "hrc/cell1"


def decoder(**kw):
    return FrameDecoder(BASE, JOINTS, kw.pop("input_joints", JOINTS), **kw)


def raw(payload: bytes, track="p1", received=1000.0):
    return RawMessage(f"{BASE}/skeleton/{track}", payload, None, received)


def frame_bytes(t=1000.0, track="p1", names=JOINTS, pos=None, valid=None, variance=None):
    pos = np.zeros((len(names), 3), np.float32) if pos is None else pos
    return messages.encode(messages.skeleton_frame(t, track, names, pos, valid, variance), messages.SKELETON_FRAME)


def test_valid_frame():
    pos = np.arange(12, dtype=np.float32).reshape(4, 3) * 0.1
    f, faults = decoder().decode(raw(frame_bytes(pos=pos)))
    assert not faults and f.track_id == "p1" and f.stamp == pytest.approx(1000.0)
    np.testing.assert_allclose(f.positions, pos)
    assert f.valid.all()


def test_reordered_and_mapped_input_joints():
    d = FrameDecoder(BASE, JOINTS, ["spine_01", "pelvis", "l_hip", "r_hip"],
                     {"spine_01": "Spine", "pelvis": "Hip", "l_hip": "LHip", "r_hip": "RHip"})
    pos = np.array([[3, 3, 3], [0, 0, 0], [2, 2, 2], [1, 1, 1]], np.float32)
    f, _ = d.decode(raw(frame_bytes(names=["spine_01", "pelvis", "l_hip", "r_hip"], pos=pos)))
    np.testing.assert_allclose(f.positions[:, 0], [0, 1, 2, 3])


@pytest.mark.parametrize("payload, kind", [
    (b"\x00\x01\x00\x00\x07", "malformed"),
    (b"", "malformed"),
    (frame_bytes(names=JOINTS[:3], pos=np.zeros((3, 3))), "joint_count"),
    (frame_bytes(names=["Hip", "RHip", "LHip", "Neck"]), "joint_names"),
    (frame_bytes(track="p2"), "unknown_track"),
])
def test_refused_frames(payload, kind):
    f, faults = decoder().decode(raw(payload))
    assert f is None and [x.kind for x in faults] == [kind] and faults[0].refused
    assert faults[0].detail


def test_wrong_coordinate_count_is_refused():
    msg = messages.skeleton_frame(1000.0, "p1", JOINTS, np.zeros((4, 3)))
    msg.positions = np.zeros(11, np.float32)
    f, faults = decoder().decode(raw(messages.encode(msg, messages.SKELETON_FRAME)))
    assert f is None and faults[0].kind == "joint_count"


def test_nan_and_absurd_joints_are_masked_not_the_frame():
    pos = np.zeros((4, 3), np.float32)
    pos[1, 0] = np.nan
    pos[2, 2] = 1e6
    f, faults = decoder().decode(raw(frame_bytes(pos=pos)))
    assert f is not None and f.valid.tolist() == [True, False, False, True]
    assert sorted(x.kind for x in faults) == ["absurd", "nan"] and not any(x.refused for x in faults)
    assert np.isfinite(f.positions).all()


def test_up_axis_rotation_is_proper():
    for a in "xyz":
        for b in "xyz":
            R = up_rotation(a, b)
            if a == b:
                assert R is None
                continue
            assert np.linalg.det(R) == pytest.approx(1.0)
            assert (R @ np.eye(3)["xyz".index(a)]).tolist() == np.eye(3)["xyz".index(b)].tolist()


def test_the_cell_rotation_is_the_matrix_product_in_the_inputs_dtype():
    from edge.io.axes import CellRotation

    x = np.random.default_rng(0).normal(size=(2, 5, 4, 3)).astype(np.float32)
    before = x.copy()
    for a in "xyz":
        for b in "xyz":
            r = CellRotation(a, b)
            if a == b:
                assert r.to_cell(x) is x and r.to_model(x) is x
                continue
            cell, model = r.to_cell(x), r.to_model(x)
            assert cell.dtype == model.dtype == np.float32 and cell.shape == x.shape
            np.testing.assert_array_equal(cell, (x @ r.matrix).astype(np.float32))
            np.testing.assert_array_equal(model, (x @ r.matrix.T).astype(np.float32))
            np.testing.assert_array_equal(r.to_cell(model), x)  # there and back: exactly
    np.testing.assert_array_equal(x, before)  # the input is never written


def test_inbox_counts_a_flood():
    box = Inbox(capacity=3)
    assert all(box.put(raw(b"x")) is None for _ in range(3))
    extra = raw(b"y")
    assert box.put(extra) is extra and sum(box.drops.values()) == 1
    assert len(box.drain()) == 3


def test_inbox_serves_known_tracks_first_and_bounds_everyone_else():
    box = Inbox(capacity=100_000, per_key=50, untrusted=1000, quantum=8, untrusted_quantum=4, untrusted_per_key=20)
    box.trust(f"{BASE}/skeleton/good")
    for i in range(5000):  # a flood on 100 other keys, most of it refused at the door
        box.put(raw(b"f", track=f"flood{i % 100}"))
    assert sum(box.drops.values()) == 4000
    box.put(raw(b"g1", track="good"))
    box.put(raw(b"g2", track="good"))
    batch = box.get_batch(0)
    assert [m.payload for m in batch[:2]] == [b"g1", b"g2"]  # the known track is not behind the flood
    assert len({m.key for m in batch[2:]}) == 4  # the others share a bounded part of each round, a key each
    for i in range(60):
        box.put(raw(bytes([i]), track="good"))
    assert sum(box.drops.values()) == 4010  # a known key floods only its own queue
    assert box.drops["track_queue_full"] == 10  # counted by why
    box.distrust(f"{BASE}/skeleton/good")
    rest = box.drain()
    good = [m.payload for m in rest if m.key.endswith("/good")]
    assert len(rest) == 50 + 996 and good == [bytes([i]) for i in range(50)]  # nothing lost on distrust, in order


def test_a_person_who_appears_during_a_flood_still_gets_in():
    box = Inbox(untrusted=100, untrusted_quantum=4, untrusted_per_key=1000)
    for i in range(1000):
        box.put(raw(b"f", track=f"flood{i % 3}"))  # the shared lane is full of three flooding keys
        if i == 10:
            box.get_batch(0)  # each has been served once ...
            box.get_batch(0)  # ... and that round handled (refused, say)
    for i in range(60):  # a newcomer is never the one to make room before its first message is looked at,
        assert "/flood" in box.put(raw(b"new", track="newcomer")).key  # even with a longer queue than theirs
    assert box.get_batch(0)[0].payload == b"new"  # and its first message goes before the flood's


def test_a_newcomer_keeps_its_frames_while_its_first_one_is_being_decided():
    box = Inbox(untrusted=100, untrusted_quantum=10, untrusted_per_key=1000)
    for i in range(100):  # ten flooding keys fill the lane ...
        box.put(raw(b"f", track=f"flood{i % 10}"))
    box.get_batch(0)
    box.get_batch(0)  # ... and have been served and refused
    while len(box) < 100:
        box.put(raw(b"f", track=f"flood{len(box) % 10}"))
    for i in range(3):
        box.put(raw(bytes([i]), track="newcomer"))
    batch = box.get_batch(0)
    assert batch[0].payload == b"\x00"  # a new key first
    while len(box) < 100:  # the flood goes on: the lane is full again
        box.put(raw(b"f", track=f"flood{len(box) % 10}"))
    # while that round is handled, a person's frames come at its rate, faster than a flooder's share: its
    # queue becomes the longest, and still it is a flooder's message that makes room
    for i in range(3, 40):
        dropped = box.put(raw(bytes([i]), track="newcomer"))
        assert dropped is not None and "/flood" in dropped.key, i
    box.trust(f"{BASE}/skeleton/newcomer")  # its first frame was accepted: nothing of it was lost
    mine = [m.payload for m in box.get_batch(0) if m.key.endswith("/newcomer")]
    assert mine == [bytes([i]) for i in range(1, 40)]
    # a key refused once its round was handled makes room like any other when its queue is the longest
    box.distrust(f"{BASE}/skeleton/newcomer")
    for i in range(30):
        box.put(raw(b"n", track="other"))
    box.get_batch(0)
    box.get_batch(0)
    while len(box) < 100:
        box.put(raw(b"f", track=f"flood{len(box) % 10}"))
    before = box.drops["own_queue_longest"]
    for i in range(40):
        box.put(raw(b"n", track="other"))
    assert box.drops["own_queue_longest"] > before


def test_a_person_who_appears_after_a_flood_of_new_keys_keeps_its_frames_until_it_is_looked_at():
    box = Inbox(untrusted=100, untrusted_quantum=4, untrusted_per_key=1000)
    for i in range(100):  # ten new keys fill the lane before any is looked at
        box.put(raw(b"f", track=f"flood{i % 10}"))
    for i in range(60):  # a person appears: 120 Hz, faster than the flood's share, while the flood goes on
        dropped = box.put(raw(bytes([i]), track="person"))
        assert dropped is not None and "/flood" in dropped.key, i
        dropped = box.put(raw(b"f", track=f"flood{i % 10}"))
        assert dropped is None or "/flood" in dropped.key, i
    mine = [m.payload for m in box.drain() if m.key.endswith("/person")]
    assert mine == [bytes([i]) for i in range(60)]


def test_new_keys_are_looked_at_before_the_flood_that_came_first():
    box = Inbox(untrusted=4000, untrusted_quantum=8, untrusted_per_key=1000)
    for i in range(2000):  # 200 flooding keys, ten messages each, already served once
        box.put(raw(b"f", track=f"flood{i % 200}"))
    while len({m.key for m in box.get_batch(0)}) == 8 and len(box) > 1000:
        pass
    box.put(raw(b"a", track="person"))
    box.put(raw(b"b", track="person"))
    first = box.get_batch(0)
    assert first[0].payload == b"a"  # one message of the newcomer first: is it a track?
    assert b"b" not in [m.payload for m in first]  # then it waits its turn like every other unknown key
    box.put(raw(b"c", track="other"))
    assert box.get_batch(0)[0].payload == b"c"


def _frame(t, track="p1", pos=None, now=None):
    f, _ = decoder().decode(raw(frame_bytes(t=t, track=track, pos=pos), track=track, received=t))
    return f


def test_track_timing_rules():
    cfg = FilterSection(max_gap_s=0.5, future_tolerance_s=1.0, max_age_s=10.0, max_tracks=2, track_timeout_s=3.0)
    table = TrackTable(4, observed=5, rate=50.0, cfg=cfg)
    events = []
    table.listen(lambda event, track_id: events.append((event, track_id)))
    now = 1000.0
    out, faults = table.accept(_frame(now), now)
    assert out is not None and not faults
    kinds = lambda r: [f.kind for f in r[1]]
    assert kinds(table.accept(_frame(now), now)) == ["duplicate"]
    assert kinds(table.accept(_frame(now - 0.01), now)) == ["out_of_order"]
    assert kinds(table.accept(_frame(now + 5), now)) == ["future_timestamp"]
    assert kinds(table.accept(_frame(now - 50), now)) == ["stale_timestamp"]
    assert kinds(table.accept(_frame(now + 0.0001), now)) == ["flood"]
    assert table.accept(_frame(now + 0.01), now)[0] is not None
    assert table.accept(_frame(now + 0.9), now)[0] is not None  # 0.89 s gap: the track is reset
    assert events.count(("reset", "p1")) == 1 and table.tracks["p1"].history.n == 1
    for k in range(1, 6):  # both tracks fill a window (5 frames at 50 Hz)
        table.accept(_frame(now + 0.9 + 0.02 * k), now)
        table.accept(_frame(now + 0.02 * (k - 1), track="p2"), now)
    assert kinds(table.accept(_frame(now, track="p3"), now)) == ["too_many_tracks"]
    assert table.expire(now + 2.0) == []
    assert sorted(table.expire(now + 3.5)) == ["p1", "p2"]


def test_ids_that_sent_a_frame_or_two_cannot_keep_a_person_out():
    cfg = FilterSection(max_tracks=3, track_timeout_s=3.0, evict_silent_s=0.5, max_age_s=10.0)
    table = TrackTable(4, observed=5, rate=50.0, cfg=cfg)
    events = []
    table.listen(lambda event, track: events.append((event, track)))
    now = 1000.0
    for k in range(5):  # a real person with a full window ...
        table.accept(_frame(now + 0.02 * k, track="person"), now + 0.02 * k)
    for j in range(10):  # ... and an attacker's burst of ids, one frame each: two get in
        table.accept(_frame(now + 0.1, track=f"forged{j}"), now + 0.1)
    assert sorted(table.tracks) == ["forged0", "forged1", "person"]
    refused = table.accept(_frame(now + 0.3, track="newcomer"), now + 0.3)  # they are not silent yet
    assert [f.kind for f in refused[1]] == ["too_many_tracks"]
    out, faults = table.accept(_frame(now + 0.7, track="newcomer"), now + 0.7)  # 0.6 s silent: one makes room
    assert out is not None and not faults and "newcomer" in table.tracks and "forged0" not in table.tracks
    assert ("expired", "forged0") in events  # the other stages forget it as if it had expired
    later = now + 2.0
    assert table.accept(_frame(later, track="other"), later)[0] is not None  # forged1 made room
    assert sorted(table.tracks) == ["newcomer", "other", "person"]
    assert table.accept(_frame(later, track="fourth"), later)[0] is not None  # newcomer sent one frame only
    assert [f.kind for f in table.accept(_frame(later, track="fifth"), later)[1]] == ["too_many_tracks"]
    assert sorted(table.tracks) == ["fourth", "other", "person"]  # the person, silent 1.9 s, has a window


def test_silence_is_judged_at_the_newcomers_arrival_and_an_empty_frame_starts_no_track():
    cfg = FilterSection(max_tracks=2, track_timeout_s=30.0, evict_silent_s=0.2, max_age_s=10.0)
    table = TrackTable(4, observed=5, rate=50.0, cfg=cfg)
    now = 1000.0
    for k in range(3):  # two people who just appeared (no full window yet), streaming
        table.accept(_frame(now + 0.02 * k, track="a"), now + 0.02 * k)
        table.accept(_frame(now + 0.02 * k, track="b"), now + 0.02 * k)
    # a newcomer that arrived 0.05 s after their last frames, handled 2 s later by an ingest stage behind a
    # burst: they were not silent when it came, so neither gives way
    late = _frame(now + 0.09, track="c")
    assert [f.kind for f in table.accept(late, now + 2.0)[1]] == ["too_many_tracks"]
    assert sorted(table.tracks) == ["a", "b"]
    out, _ = table.accept(_frame(now + 0.3, track="c"), now + 2.0)  # arrived 0.26 s after their last frame
    assert out is not None and sorted(table.tracks) == ["b", "c"]  # the one silent longest made room
    empty = decoder().decode(raw(frame_bytes(t=now + 0.4, track="d", valid=np.zeros(4, np.uint8)), track="d",
                                 received=now + 0.4))[0]
    out, faults = table.accept(empty, now + 2.0)
    assert out is None and [f.kind for f in faults] == ["no_valid_joint"] and "d" not in table.tracks
    out, _ = table.accept(dataclasses.replace(empty, track_id="b"), now + 2.0)
    assert out is not None  # a known track goes on through a frame with every joint missing


def test_inbox_keeps_a_keys_order_when_it_becomes_trusted():
    box = Inbox(untrusted_quantum=1)
    for i in range(3):
        box.put(raw(bytes([i]), track="new"))
    first = box.get_batch(0)
    box.trust(f"{BASE}/skeleton/new")  # its first frame was accepted
    box.put(raw(b"\x03", track="new"))
    assert [m.payload for m in first + box.get_batch(0) + box.get_batch(0)] == [b"\x00", b"\x01", b"\x02", b"\x03"]


def test_a_newcomer_gets_in_when_the_lane_is_full_of_keys_never_looked_at():
    box = Inbox(untrusted=100, untrusted_quantum=4, untrusted_per_key=1000)
    for i in range(100):  # a flood on ten new keys fills the lane before any of them is served
        box.put(raw(bytes([i]), track=f"flood{i % 10}"))
    for i in range(5):
        dropped = box.put(raw(b"new", track="newcomer"))
        assert dropped is not None and "/flood" in dropped.key  # a flooder's newest message makes room ...
    first: dict[str, bytes] = {}
    for _ in range(3):  # every new key's first message, in the order they came, four a round
        for m in box.get_batch(0):
            first.setdefault(m.key, m.payload)
    assert first[f"{BASE}/skeleton/newcomer"] == b"new"
    for k in range(10):  # ... never its first one (which decides whether the key is a track)
        assert first[f"{BASE}/skeleton/flood{k}"] == bytes([k])


def test_a_round_waits_for_its_tracks_next_frame_only_when_it_is_due_soon():
    cfg = FilterSection(max_age_s=10.0)
    table = TrackTable(4, observed=5, rate=50.0, cfg=cfg)
    start = time.time()
    for k in range(3):  # 5 Hz (slow, so that a loaded machine's scheduling stays well inside the margins)
        table.accept(_frame(start - 0.4 + 0.2 * k), time.time())
    newest = table.ready()["p1"]  # the next frame is expected 0.25 s (1.25 spacings) after this one arrived
    pusher = threading.Timer(0.05, lambda: table.accept(_frame(newest + 0.2), time.time()))
    pusher.start()
    waited = table.wait_for_frame({"p1": newest}, 0.3)
    pusher.join()
    assert 0.02 < waited < 0.2 and table.ready()["p1"] > newest  # back when the frame came, not at 0.25 s
    assert table.wait_for_frame({"p1": newest}, 0.3) == 0.0  # a newer frame is already there
    newest = table.ready()["p1"]
    waited = table.wait_for_frame({"p1": newest}, 0.3)  # no frame comes: back at its expected arrival
    assert 0.15 < waited < 0.5
    assert table.wait_for_frame({"p1": newest}, 0.3) < 0.05  # overdue now: no waiting for it any longer
    table.accept(_frame(newest + 0.2), time.time())
    assert table.wait_for_frame({"p1": newest + 0.2}, 0.05) == 0.0  # expected in 0.25 s: more than asked
    assert table.wait_for_frame({"gone": 1.0}, 0.3) == 0.0  # an unknown track: nothing to wait for
