"""The robot side's client (edge.client): its CDR reader against the real encoder, its queries against brute-force
geometry (dense sampling, explicit loops), times outside the future frames, stale and missing predictions, a
CellClient on a real Zenoh session, and an import that needs neither torch nor rosbags."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest

from edge import messages
from edge.client import CdrError, Limits, OccupiedSpace, PredictionStore, read_prediction
from edge.pipeline.capsules import bones
from tests.conftest import ROOT


def _tree(rng, j: int) -> np.ndarray:
    return np.array([-1] + [int(rng.integers(0, i)) for i in range(1, j)], np.int32)


def _message(rng, k=3, f=5, j=4, stamp=100.0, step=0.02, track="p1", envelope="joint 0.90 (conformal)", names=None,
             mean=None, radius=None):
    positions = rng.normal(0, 0.5, (k, f, j, 3)).astype(np.float32)
    mean = positions.mean(0) if mean is None and k else (rng.normal(0, 0.5, (f, j, 3)) if mean is None else mean)
    radius = rng.uniform(0.02, 0.3, (f, j)) if radius is None else radius
    return messages.msg_class(messages.PREDICTION)(
        header=messages.header(stamp, "cell"), track_id=track, joint_names=names or [f"j{i}" for i in range(j)],
        step=messages.duration(step), hypotheses=k, horizon=f, positions=positions.reshape(-1),
        mean=np.asarray(mean, np.float32).reshape(-1), radius90=np.asarray(radius, np.float32).reshape(-1),
        centre_share=rng.uniform(0, 1, f).astype(np.float32), hypotheses_share=rng.uniform(0, 1, f).astype(np.float32),
        model="m@0123", envelope=envelope, parents=_tree(rng, j), limb_radius=np.r_[0, rng.uniform(0, 0.1, j - 1)]
        .astype(np.float32))


def _payload(msg) -> bytes:
    return messages.encode(msg, messages.PREDICTION)


def _same(ours, msg) -> None:
    k, f, j = msg.hypotheses, msg.horizon, len(msg.joint_names)
    assert (ours.stamp_ns, ours.step_ns) == (messages.to_ns(messages.seconds(msg.header.stamp)),
                                             messages.to_ns(messages.seconds(msg.step)))
    assert (ours.frame_id, ours.track_id, ours.joint_names, ours.model, ours.envelope) == \
        (msg.header.frame_id, msg.track_id, tuple(msg.joint_names), msg.model, msg.envelope)
    assert (ours.hypotheses, ours.horizon) == (k, f)
    for name, shape in (("positions", (k, f, j, 3)), ("mean", (f, j, 3)), ("radius90", (f, j)), ("centre_share", (f,)),
                        ("hypotheses_share", (f,)), ("parents", (j,)), ("limb_radius", (j,))):
        np.testing.assert_array_equal(getattr(ours, name), np.asarray(getattr(msg, name)).reshape(shape), name)


def test_the_reader_reads_what_the_encoder_writes():
    rng = np.random.default_rng(0)
    for i in range(60):
        j = int(rng.integers(1, 20))
        names = [("jöint" if i % 3 == 0 else "j") * int(rng.integers(1, 3)) + str(n) for n in range(j)]
        msg = _message(rng, int(rng.integers(0, 6)), int(rng.integers(1, 12)), j, float(rng.uniform(0, 2e9)),
                       float(rng.choice([0.02, 0.2, 1.5])), "p" * int(rng.integers(1, 9)), names=names)
        _same(read_prediction(_payload(msg)), msg)


def test_the_reader_refuses_every_truncation_and_corruption_cleanly():
    """Whatever the bytes, the reader raises CdrError or returns what the typestore reads (it is at most
    stricter); it never reads past the payload or fails otherwise."""
    rng = np.random.default_rng(1)
    msg = _message(rng, 2, 3, 5)
    good = _payload(msg)
    for n in range(len(good)):
        with pytest.raises(CdrError):
            read_prediction(good[:n])
    with pytest.raises(CdrError, match="after the end"):
        read_prediction(good + b"\x00" * 4)
    accepted = 0
    for _ in range(3000):
        bad = bytearray(good)
        for i in rng.integers(4, len(bad), int(rng.integers(1, 4))):
            bad[i] = int(rng.integers(0, 256))
        try:
            ours = read_prediction(bytes(bad))
        except CdrError:
            continue
        accepted += 1
        _same(ours, messages.decode(bytes(bad), messages.PREDICTION))
    assert accepted > 100  # corrupted values (not sizes) are read as they are


def test_sizes_and_values_are_checked_before_anything_is_used():
    rng = np.random.default_rng(2)
    good = _payload(_message(rng, 2, 3, 5))
    with pytest.raises(CdrError, match="more than"):
        read_prediction(good, Limits(max_bytes=len(good) - 1))
    with pytest.raises(CdrError, match="joints"):
        read_prediction(good, Limits(max_joints=4))
    with pytest.raises(CdrError, match="hypotheses"):
        read_prediction(good, Limits(max_hypotheses=1))
    with pytest.raises(CdrError, match="little-endian"):
        read_prediction(b"\x00\x00\x00\x00" + good[4:])
    huge = _payload(_message(rng, 1000, 1000, 1))[:4000]  # counts that promise more than there is: no allocation
    with pytest.raises(CdrError, match="bytes needed"):
        read_prediction(huge)
    for change, why in (({"mean": np.full((3, 5, 3), np.nan)}, "not finite"),
                        ({"radius": np.full((3, 5), -0.1)}, "negative"), ({"step": 0.0}, "step")):
        with pytest.raises(CdrError, match=why):
            read_prediction(_payload(_message(rng, 2, 3, 5, **change)))
    loop = _message(rng, 2, 3, 5)
    loop.parents[2] = 3  # a parent after its child
    with pytest.raises(CdrError, match="parents"):
        read_prediction(_payload(loop))


def _capsules_at(p, t):
    """By explicit loops: each bone's (a, b, r) at time ``t``, interpolated between the future frames around it
    (the nearest end frame outside them)."""
    times = p.stamp + (np.arange(p.horizon) + 1) * p.step
    out = []
    for parent, child in zip(*bones(p.parents)):
        ends = []
        radius = [max(p.radius90[f, parent], p.radius90[f, child]) + p.limb_radius[child] for f in range(p.horizon)]
        for series in (p.mean[:, parent], p.mean[:, child], radius):
            series = np.asarray(series, np.float64)
            if t <= times[0]:
                ends.append(series[0])
            elif t >= times[-1]:
                ends.append(series[-1])
            else:
                i = int(np.searchsorted(times, t)) - 1
                w = (t - times[i]) / p.step
                ends.append(series[i] + w * (series[i + 1] - series[i]))
        out.append(ends)
    return out


def _sampled_distance(x, a, b, r, n=2001):
    s = np.linspace(0, 1, n)[:, None]
    return float(np.linalg.norm(a + s * (b - a) - x, axis=-1).min() - r)


def _people(rng, n=2, **kw):
    return [read_prediction(_payload(_message(rng, stamp=100.0 + 0.013 * i, track=f"p{i}", **kw))) for i in range(n)]


def test_min_distance_and_clearance_along_are_brute_force_geometry():
    rng = np.random.default_rng(3)
    people = _people(rng, 3, k=2, f=6, j=5)
    space = OccupiedSpace(people)
    points = rng.normal(0, 1, (7, 3))
    for t in (100.02, 100.031, 100.07, 100.115):
        got = space.min_distance(points, t)
        want = np.array([[min(_sampled_distance(x, *c) for c in _capsules_at(p, t)) for x in points] for p in people])
        np.testing.assert_allclose(got.distances, want.min(0), atol=2e-3)
        assert got.distance == pytest.approx(want.min(), abs=2e-3)
        assert got.track == people[int(np.argmin(want.min(1)))].track_id and got.index == int(np.argmin(want.min(0)))
    times = 100.0 + np.linspace(0.021, 0.12, 9)
    path = rng.normal(0, 1, (9, 3))
    radius = rng.uniform(0, 0.2, 9)
    got = space.clearance_along(times, path, radius)
    want = np.array([[min(_sampled_distance(x, *c) for c in _capsules_at(p, t)) - rr for t, x, rr in
                      zip(times, path, radius)] for p in people])  # [P, M]
    np.testing.assert_allclose(got.distances, want.min(0), atol=2e-3)
    m = int(np.argmin(want.min(0)))
    assert (got.index, got.time, got.track) == (m, times[m], people[int(np.argmin(want[:, m]))].track_id)
    p = people[int(np.argmin(want[:, m]))]
    bone = int(np.argmin([_sampled_distance(path[m], *c) for c in _capsules_at(p, times[m])]))
    assert got.bone == p.joint_names[bones(p.parents)[1][bone]]
    assert space.clearance_along(times, path, 0.0).distance == pytest.approx(
        space.clearance_along(times, path, 0.25).distance + 0.25, abs=1e-5)


def test_a_point_inside_a_capsule_has_a_negative_distance():
    rng = np.random.default_rng(4)
    p = _people(rng, 1, f=3, j=3)[0]
    t = p.stamp + p.step
    a, b, r = _capsules_at(p, t)[0]
    got = OccupiedSpace([p]).min_distance([(a + b) / 2], t)
    assert got.distance <= -r + 1e-5


def test_times_outside_the_future_frames_take_the_nearest_end_and_say_so():
    rng = np.random.default_rng(5)
    p = _people(rng, 1, f=4, j=4)[0]
    space, points = OccupiedSpace([p]), rng.normal(0, 1, (5, 3))
    first, last = p.stamp + p.step, p.stamp + p.horizon * p.step
    inside = space.min_distance(points, (first + last) / 2)
    assert not inside.outside_horizon
    for before in (p.stamp, p.stamp - 5.0):  # the past and the observed frame itself: the first future frame's
        got = space.min_distance(points, before)
        np.testing.assert_allclose(got.distances, space.min_distance(points, first).distances, atol=1e-6)
        assert got.outside_horizon
    after = space.min_distance(points, last + 3.0)
    np.testing.assert_allclose(after.distances, space.min_distance(points, last).distances, atol=1e-6)
    assert after.outside_horizon and not space.min_distance(points, last).outside_horizon


def test_swept_capsules_hold_the_space_between_their_times():
    rng = np.random.default_rng(6)
    people = _people(rng, 2, k=0, f=5, j=4, step=0.2)  # large moves between frames
    space = OccupiedSpace(people)
    t0, t1 = 100.25, 100.95
    swept = space.swept(t0, t1)
    assert not swept.outside_horizon and set(np.unique(swept.track)) == {0, 1}
    for i, p in enumerate(people):
        frames = p.stamp + (np.arange(p.horizon) + 1) * p.step
        assert set(np.round(swept.time[swept.track == i], 9)) == set(np.round(
            [t0, *frames[(frames > t0) & (frames < t1)], t1], 9))
    assert space.swept(t0, t0 + 1.0).outside_horizon and space.swept(t0 - 0.2, t1).outside_horizon
    worst, worst_unpadded = -np.inf, -np.inf
    for t in rng.uniform(t0, t1, 40):
        for i, p in enumerate(people):
            for bone, (a, b, r) in enumerate(_capsules_at(p, t)):  # points of the capsule interpolated at t
                s = rng.uniform(0, 1, (20, 1))
                u = rng.normal(size=(20, 3))
                x = a + s * (b - a) + u / np.linalg.norm(u, axis=-1, keepdims=True) * r * rng.uniform(0, 1, (20, 1))
                mine = (swept.track == i) & (swept.bone == bone)
                d = np.array([[_sampled_distance(q, sa, se, 0.0, 101) for sa, se in
                               zip(swept.start[mine], swept.end[mine])] for q in x])  # [20, C]
                worst = max(worst, float((d - swept.radius[mine]).min(axis=1).max()))
                plain = np.array([_capsules_at(p, tt)[bone][2] for tt in swept.time[mine]])  # at their times alone
                worst_unpadded = max(worst_unpadded, float((d - plain).min(axis=1).max()))
    assert worst <= 1e-3  # every point of an interpolated capsule lies in a swept one
    assert worst_unpadded > 0.01  # the capsules at the frames alone would not hold them


def test_swept_over_several_people_is_each_persons_own():
    rng = np.random.default_rng(11)
    people = [read_prediction(_payload(_message(rng, k=0, f=f, j=j, stamp=stamp, step=step, track=f"p{i}")))
              for i, (f, j, stamp, step) in enumerate([(5, 4, 100.0, 0.2), (3, 6, 100.13, 0.1), (7, 3, 99.9, 0.15)])]
    space = OccupiedSpace(people)  # padded: frames, bones, stamps and steps all differ
    for t0, t1 in ((100.25, 100.95), (100.0, 101.5), (100.3, 100.3), (98.0, 99.0), (100.5, 100.52)):
        got = space.swept(t0, t1)
        alone = [OccupiedSpace([p]).swept(t0, t1) for p in people]
        owners = np.concatenate([np.full(len(s.track), i) for i, s in enumerate(alone)])
        np.testing.assert_array_equal(got.track, owners)
        for name in ("start", "end", "radius", "time", "bone"):
            np.testing.assert_allclose(getattr(got, name), np.concatenate([getattr(s, name) for s in alone]),
                                       atol=1e-6, err_msg=name)
        assert got.outside_horizon == any(s.outside_horizon for s in alone)
        assert got.bone_names == tuple(s.bone_names[0] for s in alone)


def test_probability_within_counts_hypotheses_and_states_the_calibrated_bound():
    rng = np.random.default_rng(7)
    msgs = [_message(rng, 8, 4, 6, track="joint", envelope="joint 0.90 (conformal)"),
            _message(rng, 8, 4, 3, track="body", envelope="body 0.90 (conformal)"),
            _message(rng, 8, 4, 6, track="none", envelope="hypotheses 0.90 (uncalibrated)"),
            _message(rng, 0, 4, 6, track="compact", envelope="body 0.90 (conformal)")]
    people = [read_prediction(_payload(m)) for m in msgs]
    space = OccupiedSpace(people)
    points = np.concatenate([rng.normal(0, 0.6, (6, 3)), [[30.0, 0.0, 0.0]]])  # the last far from everyone
    t, d = 100.05, 0.3
    got = space.probability_within(points, d, t)
    assert got.tracks == ("joint", "body", "none", "compact")
    for i, p in enumerate(people):
        frames = p.stamp + (np.arange(p.horizon) + 1) * p.step
        f0 = int(np.searchsorted(frames, t)) - 1
        w = (t - frames[f0]) / p.step
        for n, x in enumerate(points):
            hits = []
            for h in p.positions:
                pose = h[f0] + w * (h[f0 + 1] - h[f0])
                hits.append(any(_sampled_distance(x, pose[a], pose[c], p.limb_radius[c]) <= d
                                for a, c in zip(*bones(p.parents))))
            share = np.mean(hits) if hits else np.nan
            assert got.share[i, n] == pytest.approx(share, nan_ok=True, abs=1e-9), (i, n)
            near = min(_sampled_distance(x, *c) for c in _capsules_at(p, t)) <= d
            # far from every capsule: body, 1 - 0.9; joint, the union bound over its 6 joints; uncalibrated: none
            expected = 1.0 if near else {"joint": 0.6, "body": 0.1, "none": 1.0, "compact": 0.1}[p.track_id]
            assert got.bound[i, n] == pytest.approx(expected), (p.track_id, n)
    assert got.bound[1, -1] == pytest.approx(0.1) and np.isnan(got.share[3]).all()
    assert got.bound[0, -1] == pytest.approx(0.6) and people[0].guarantee.body_miss(17) == 1.0  # 17 x 0.1: none


def test_probability_within_prunes_no_bone_that_reaches_a_point():
    rng = np.random.default_rng(12)
    people = _people(rng, 3, k=16, f=4, j=7)
    space, t, d = OccupiedSpace(people), 100.047, 0.25
    targets = []  # points about the reach from joints of single hypotheses: inside some bones' reach, outside most
    for _ in range(60):
        p = people[rng.integers(len(people))]
        joint = p.positions[rng.integers(p.hypotheses), 1, rng.integers(7)]
        u = rng.normal(size=3)
        targets.append(joint + u / np.linalg.norm(u) * rng.uniform(0.0, 0.6))
    points = np.array(targets)
    got = space.probability_within(points, d, t).share
    for i, p in enumerate(people):
        frames = p.stamp + (np.arange(p.horizon) + 1) * p.step
        f0 = int(np.searchsorted(frames, t)) - 1
        w = np.float32((t - frames[f0]) / p.step)
        pose = (p.positions[:, f0] + w * (p.positions[:, f0 + 1] - p.positions[:, f0])).astype(np.float64)  # [K, J, 3]
        pa, ch = bones(p.parents)
        a, e = pose[:, pa], pose[:, ch]  # [K, B, 3]
        x = points[:, None, None, :]
        s = np.clip(((x - a) * (e - a)).sum(-1) / ((e - a) ** 2).sum(-1), 0, 1)
        dist = np.linalg.norm(x - a - s[..., None] * (e - a), axis=-1) - p.limb_radius[ch]  # [N, K, B]
        margin = np.abs(dist - d).min(axis=2)
        want = (dist <= d).any(axis=2)
        clear = margin > 1e-5  # a float32 rounding away from the edge
        np.testing.assert_array_equal(got[i][clear.all(axis=1)], want[clear.all(axis=1)].mean(axis=1))
        assert 0 < want.mean() < 1 and clear.all(axis=1).mean() > 0.9


def test_the_store_keeps_each_persons_newest_and_leaves_stale_ones_out():
    rng = np.random.default_rng(8)
    now = [100.0]
    store = PredictionStore(max_age_s=0.5, clock=lambda: now[0], max_people=2)
    empty = store.min_distance(np.zeros((3, 3)))
    assert empty.distance == np.inf and empty.track is None and empty.distances.shape == (3,)
    assert store.clearance_along([100.1], [[0, 0, 0]]).distance == np.inf
    assert store.swept(100.0, 100.5).radius.shape == (0,)
    newer, older = (_payload(_message(rng, stamp=s, track="a")) for s in (100.0, 99.9))
    assert store.offer(newer) is not None and store.offer(older) is None  # an older one never replaces a newer
    assert store.predictions()["a"].stamp == pytest.approx(100.0)
    assert store.offer(_payload(_message(rng, stamp=99.8, track="b")), "hrc/cell1/prediction/b") is not None
    assert store.offer(_payload(_message(rng, stamp=99.8, track="b")), "hrc/cell1/prediction/c") is None
    assert store.offer(b"\x00\x01\x00\x00junk") is None and store.refused == {"key": 1, "malformed": 1}
    now[0] = 100.45  # b is 0.65 s old: stale
    got = store.min_distance(rng.normal(0, 1, (4, 3)), 100.05)
    assert got.stale == ("b",) and got.track == "a"
    space, stale = store.space()
    assert len(space) == 1 and stale == ("b",)
    assert store.probability_within(np.zeros((1, 3)), 0.1).stale == ("b",)
    store.offer(_payload(_message(rng, stamp=100.4, track="c")))  # a third person: the oldest (b) makes room
    assert set(store.predictions()) == {"a", "c"}
    now[0] = 101.0
    assert store.min_distance(np.zeros((1, 3))).distance == np.inf  # everyone stale: no one
    assert store.space()[1] == ("a", "c")


@pytest.mark.e2e
def test_a_cell_client_keeps_the_predictions_it_receives_over_zenoh(port):
    from edge.client import CellClient
    from edge.io.publisher import Publisher
    from edge.io.zenoh_session import loopback_peer, open_peer

    rng = np.random.default_rng(9)
    publishing = open_peer([], [f"tcp/127.0.0.1:{port}"])
    publisher = Publisher(publishing, "hrc/clientcell")
    client = CellClient(loopback_peer([f"tcp/127.0.0.1:{port}"]), "hrc/clientcell", max_age_s=5.0)
    try:
        stamp = time.time()
        end = time.time() + 10
        while len(client.predictions()) < 2 and time.time() < end:  # until the sessions have met
            for track in ("left", "right"):
                publisher.put_prediction(track, _payload(_message(rng, stamp=stamp, track=track)))
            publishing.put("hrc/clientcell/prediction/bad", b"not cdr")
            time.sleep(0.1)
        assert set(client.predictions()) == {"left", "right"}
        assert client.refused.get("malformed", 0) >= 1
        got = client.min_distance(np.zeros((2, 3)), stamp + 0.05)
        assert got.track in ("left", "right") and np.isfinite(got.distance) and got.stale == ()
    finally:
        client.close()
        publisher.close()
        publishing.close()


BLOCKED = ("torch", "rosbags", "yaml", "mcap", "foxglove", "filterpy", "safetensors", "onnxruntime")


@pytest.mark.e2e
def test_the_client_imports_with_numpy_and_zenoh_alone(tmp_path):
    payload = tmp_path / "prediction.cdr"
    payload.write_bytes(_payload(_message(np.random.default_rng(10))))
    code = f"""
import importlib.abc, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {BLOCKED!r} or name.startswith(("edge.model", "edge.messages", "edge.config",
                                                                   "edge.io", "edge.runtime", "edge.typedconfig")):
            raise ImportError("blocked: " + name)
sys.meta_path.insert(0, Block())
import numpy as np
from edge.client import CellClient, read_prediction, OccupiedSpace
p = read_prediction(open({str(payload)!r}, "rb").read())
print(OccupiedSpace([p]).min_distance(np.zeros((1, 3)), p.stamp).track)
print(sorted(m for m in sys.modules if m.split(".")[0] in {BLOCKED!r}))
"""
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60,
                          check=False)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split("\n")[:2] == ["p1", "[]"], done.stdout
