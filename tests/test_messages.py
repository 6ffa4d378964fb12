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
