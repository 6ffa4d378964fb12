from edge import messages


def test_time_conversions_round_trip():
    assert messages.to_ns(1.5) == 1_500_000_000 and messages.to_ns(2.0000000004) == 2_000_000_000
    assert messages.from_ns(1_500_000_000) == 1.5
    t = 1_700_000_000.123456789
    s = messages.stamp(t)
    assert (s.sec, s.nanosec) == (1_700_000_000, 123456768)  # what a float holds of it
    assert messages.seconds(s) == messages.from_ns(messages.to_ns(t))
    d = messages.duration(0.02)
    assert (d.sec, d.nanosec) == (0, 20_000_000) and messages.seconds(d) == 0.02


import numpy as np  # noqa: E402
import pytest  # noqa: E402

from edge.messages import skeleton_cdr  # noqa: E402


def _frames(rng, n=60):
    """SkeletonFrames of every shape the wire allows: joint counts, names (unicode too), empty variance."""
    for i in range(n):
        j = int(rng.integers(0, 30))
        names = [("jöint" if i % 3 == 0 else "j") * int(rng.integers(1, 4)) + str(k) for k in range(j)]
        variance = rng.random(j) if i % 2 else None
        yield messages.skeleton_frame(float(rng.uniform(-5, 2e9)), "p" * int(rng.integers(1, 9)), names,
                                      rng.normal(0, 1, (j, 3)), rng.integers(0, 2, j), variance,
                                      "cell" * int(rng.integers(0, 3)))


def _same(fields: skeleton_cdr.SkeletonFields, msg, expected_names=None) -> None:
    assert (fields.sec, fields.nanosec, fields.frame_id, fields.track_id) == \
        (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id, msg.track_id)
    names = list(expected_names) if fields.joint_names is None else fields.joint_names
    assert names == list(msg.joint_names)
    for name in ("positions", "valid", "variance"):
        ours, theirs = getattr(fields, name), getattr(msg, name)
        assert ours.dtype == theirs.dtype and np.array_equal(ours, theirs, equal_nan=True), name


def test_hand_written_skeleton_cdr_is_the_typestore_bytes_both_ways():
    store, rng = messages.typestore(), np.random.default_rng(0)
    for msg in _frames(rng):
        theirs = bytes(store.serialize_cdr(msg, messages.SKELETON_FRAME))
        block = skeleton_cdr.names_block(msg.joint_names)
        ours = skeleton_cdr.write(msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id, msg.track_id,
                                  block, msg.positions, msg.valid, msg.variance)
        assert ours == theirs
        fast = skeleton_cdr.SkeletonReader(msg.joint_names).read(theirs)  # the configured names: fast path
        assert fast.joint_names is None
        _same(fast, msg, msg.joint_names)
        other = skeleton_cdr.SkeletonReader(["not", "these"]).read(theirs)  # names read one by one
        _same(other, msg)
        big = bytes(store.serialize_cdr(msg, messages.SKELETON_FRAME, little_endian=False))
        _same(skeleton_cdr.SkeletonReader(msg.joint_names).read(big), msg)  # the other byte order is read too


def test_hand_written_skeleton_cdr_refuses_every_truncation_and_corruption_cleanly():
    """Whatever the bytes, the reader raises CdrError or returns what the typestore reads (it is at most
    stricter: a string must end in NUL and be UTF-8); it never reads past the payload or fails otherwise."""
    store, rng = messages.typestore(), np.random.default_rng(1)
    names = [f"joint{k}" for k in range(17)]
    msg = messages.skeleton_frame(3.0, "p1", names, rng.normal(0, 1, (17, 3)), variance=rng.random(17))
    good = bytes(store.serialize_cdr(msg, messages.SKELETON_FRAME))
    for reader in (skeleton_cdr.SkeletonReader(names), skeleton_cdr.SkeletonReader([])):
        for n in range(len(good)):
            with pytest.raises(skeleton_cdr.CdrError):
                reader.read(good[:n])
        with pytest.raises(skeleton_cdr.CdrError, match="after the end"):
            reader.read(good + b"\x00" * 4)
        accepted = 0
        for _ in range(2000):
            bad = bytearray(good)
            for i in rng.integers(0, len(bad), int(rng.integers(1, 4))):
                bad[i] = int(rng.integers(0, 256))
            try:
                ours = reader.read(bytes(bad))
            except skeleton_cdr.CdrError:
                continue
            _same(ours, store.deserialize_cdr(bytes(bad), messages.SKELETON_FRAME), names)
            accepted += 1
        assert 0 < accepted < 2000  # corruptions inside the numbers still decode; the rest are refused
    huge = bytearray(good)
    count_at = 4 + 8 + 4 + 8 + 4 + 4  # CDR header, stamp, frame_id "cell" (+ pad), track_id "p1" (+ pad)
    huge[count_at:count_at + 4] = (2**32 - 1).to_bytes(4, "little")
    with pytest.raises(skeleton_cdr.CdrError, match="joint_names: 4294967295 items cannot fit"):
        skeleton_cdr.SkeletonReader(names).read(bytes(huge))
    with pytest.raises(skeleton_cdr.CdrError, match="encapsulation"):
        skeleton_cdr.SkeletonReader(names).read(b"\x01\x01\x00\x00" + good[4:])
