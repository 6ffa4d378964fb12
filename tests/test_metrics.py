import numpy as np
import pytest

from trainer.metrics import METRICS, apd, coverage, multimodal_groups, window_metrics


def test_thirteen_metrics_by_hand():
    # K = 4 hypotheses of F = 2 frames, D = 1 coordinate; the truth is 0 everywhere.
    hyps = np.array([[[1.0], [2.0]], [[0.0], [1.0]], [[3.0], [3.0]], [[-1.0], [-4.0]]])
    future = np.zeros((2, 1))
    # per hypothesis: ADE = mean |x| over frames -> 1.5, 0.5, 3.0, 2.5; FDE = |x_last| -> 2, 1, 3, 4
    other = np.ones((2, 1))  # a second multimodal future at 1
    # against it: ADE -> (0+1)/2=0.5, (1+0)/2=0.5, (2+2)/2=2, (2+5)/2=3.5; FDE -> 1, 0, 2, 5
    m = window_metrics(hyps, future, np.stack([future, other]))
    assert set(m) == set(METRICS)
    assert m["ADE"] == pytest.approx(0.5)
    assert m["FDE"] == pytest.approx(1.0)
    assert m["ADE-M"] == pytest.approx(1.5)  # sorted 0.5 1.5 2.5 3.0: the lower middle
    assert m["FDE-M"] == pytest.approx(2.0)  # sorted 1 2 3 4
    assert m["ADE-W"] == pytest.approx(3.0)
    assert m["FDE-W"] == pytest.approx(4.0)
    assert m["MMADE"] == pytest.approx((0.5 + 0.5) / 2)
    assert m["MMFDE"] == pytest.approx((1.0 + 0.0) / 2)
    assert m["MMADE-M"] == pytest.approx((1.5 + 0.5) / 2)  # second: sorted 0.5 0.5 2 3.5 -> 0.5
    assert m["MMFDE-M"] == pytest.approx((2.0 + 1.0) / 2)  # second: sorted 0 1 2 5 -> 1
    assert m["MMADE-W"] == pytest.approx((3.0 + 3.5) / 2)
    assert m["MMFDE-W"] == pytest.approx((4.0 + 5.0) / 2)
    # APD: mean over the 6 pairs of the L2 distance of the flattened futures
    flat = hyps.reshape(4, -1)
    pairs = [np.linalg.norm(flat[i] - flat[j]) for i in range(4) for j in range(i + 1, 4)]
    assert m["APD"] == pytest.approx(np.mean(pairs))


def test_distances_are_over_flattened_pose_vectors():
    hyps = np.zeros((1, 1, 2))
    future = np.array([[3.0, 4.0]])
    m = window_metrics(hyps, future, future[None])
    assert m["ADE"] == pytest.approx(5.0)  # not the mean of per-coordinate errors


def test_odd_k_median_is_the_middle():
    hyps = np.array([[[1.0]], [[5.0]], [[3.0]]])
    m = window_metrics(hyps, np.zeros((1, 1)), np.zeros((1, 1, 1)))
    assert m["ADE-M"] == pytest.approx(3.0)


def test_apd_single_hypothesis_is_zero():
    assert apd(np.ones((1, 3, 2))) == 0.0


def test_shapes_are_checked():
    with pytest.raises(ValueError):
        window_metrics(np.zeros((2, 3, 4)), np.zeros((3, 5)), np.zeros((1, 3, 4)))


def test_multimodal_groups_threshold_and_self():
    last = np.array([[0.0, 0.0], [0.3, 0.0], [2.0, 0.0]])
    g = multimodal_groups(last, 0.5)
    assert [list(x) for x in g] == [[0, 1], [0, 1], [2]]


def test_coverage_counts_joint_frames_inside_the_90_ball():
    rng = np.random.default_rng(0)
    hyps = rng.normal(0, 1, (200, 4, 3, 3))
    inside = np.zeros((4, 3, 3))
    far = np.full((4, 3, 3), 10.0)
    assert coverage(hyps, inside) == 1.0
    assert coverage(hyps, far) == 0.0
