import numpy as np
import pytest

from edge.pipeline.window import MotionHistory


@pytest.mark.parametrize("input_rate", [30.0, 120.0, 240.0])
def test_window_resamples_jittered_input_to_model_rate(input_rate):
    rng = np.random.default_rng(0)
    n = int(2 * input_rate)
    times = 100.0 + np.arange(n) / input_rate + rng.normal(0, 0.1 / input_rate, n)
    times.sort()
    signal = lambda t: np.stack([np.sin(t), np.cos(2 * t), t], -1)
    frames = np.repeat(signal(times)[:, None, :], 2, axis=1).astype(np.float32)  # 2 joints
    h = MotionHistory(joints=2, observed=25, rate=50.0)
    assert not h.ready()
    for t, f in zip(times, frames):
        h.push(t, f)
    end, w = h.window()
    assert end == times[-1]
    assert w.shape == (25, 2, 3)
    expect = signal(end - (24 - np.arange(25)) / 50.0)
    tolerance = 2e-3 if input_rate >= 120 else 1e-2  # linear interpolation between samples
    np.testing.assert_allclose(w[:, 0], expect, atol=tolerance)


def test_history_compacts_and_keeps_what_a_window_needs():
    h = MotionHistory(joints=1, observed=25, rate=50.0, capacity=64)
    for i in range(1000):
        h.push(i / 120, np.full((1, 3), i, np.float32))
    assert len(h.times) <= 256  # bounded: it grows only until a window (with margin) fits, then compacts
    end, w = h.window()
    assert w[-1, 0, 0] == 999
    assert w[0, 0, 0] == pytest.approx(999 - 24 / 50 * 120, abs=1e-3)


def test_not_ready_until_the_window_is_covered():
    h = MotionHistory(joints=1, observed=25, rate=50.0)
    for i in range(57):  # 0.466 s at 120 Hz < 0.48 s
        h.push(i / 120, np.zeros((1, 3), np.float32))
    assert not h.ready()
    h.push(58 / 120, np.zeros((1, 3), np.float32))
    assert h.ready()
    h.clear()
    assert not h.ready()


def test_resample_at_interpolates_stamped_frames_linearly():
    from edge.model.motion import resample_at

    times = np.array([0.0, 0.1, 0.25, 0.4])
    frames = np.stack([np.full((2, 3), v, np.float32) for v in (0.0, 1.0, 4.0, 1.0)])
    query = np.array([-1.0, 0.0, 0.05, 0.175, 0.4, 9.0])
    out = resample_at(times, frames, query)
    assert out.shape == (6, 2, 3) and out.dtype == np.float32
    np.testing.assert_allclose(out[:, 0, 0], np.interp(query, times, frames[:, 0, 0]), atol=1e-6)
    np.testing.assert_allclose(out[:, 1, 2], [0.0, 0.0, 0.5, 2.5, 1.0, 1.0], atol=1e-6)  # ends: the end frames
