"""The live self-scorer alone, with plain arrays: each prediction against the truth that arrives later."""

import numpy as np
import pytest

from edge.pipeline.envelope import Envelope
from edge.model.motion import pose_features
from edge.pipeline.predict_stage import PredictionResult
from edge.pipeline.self_score import SelfScorer
from tests.test_calibration import fit, synthetic

F, J, K, STEP = 6, 4, 10, 0.1


def result(track, stamp, hyps, radius, last):
    return PredictionResult(track, stamp, hyps, hyps, hyps.mean(0), radius, 0.01, last)


def test_each_prediction_is_scored_once_its_horizon_has_passed():
    rng = np.random.default_rng(0)
    env = Envelope(fit(*synthetic(rng, 500, frames=F, joints=J, k=K)), frames=F, rate=0.05)
    scorer = SelfScorer(F, STEP, env, window_s=60.0)
    hyps, truth = synthetic(rng, 3, frames=F, joints=J, k=K)
    last = rng.normal(0, 1, (3, J, 3)).astype(np.float32)
    _, radius = env(hyps)
    scorer.submit([result("a", 10.0, hyps[0], radius[0], last[0]), result("a", 10.1, hyps[1], radius[1], last[1]),
                   result("b", 10.0, hyps[2], radius[2], last[2])])
    asked = []

    def truth_of(track, times):
        asked.append((track, times.copy()))
        return truth[{("a", 10.0): 0, ("a", 10.1): 1, ("b", 10.0): 2}[track, round(times[0] - STEP, 6)]]

    assert scorer.score(truth_of, {"a": 10.55, "b": 10.55}, wall=100.0) == 0  # horizon 0.6 s not passed yet
    assert scorer.score(truth_of, {"a": 10.61, "b": 10.5}, wall=100.0) == 1  # a's first only
    np.testing.assert_allclose(asked[0][1], 10.0 + STEP * np.arange(1, F + 1))
    assert env.updates == 1  # each scored prediction feeds the recalibration
    assert scorer.score(truth_of, {"a": 10.8, "b": 10.7}, wall=101.0) == 2
    snap = scorer.snapshot(101.0)
    assert snap["last_window"]["scored"] == 3 and set(snap["tracks"]) == {"a", "b"}
    # the figures are trainer eval's, on the root-relative pose
    hp, tp = pose_features(hyps[2]), pose_features(truth[2])
    ade_k = np.linalg.norm(hp - tp, axis=-1).mean(1)
    close = lambda x: pytest.approx(float(x), abs=2e-3)  # noqa: E731  (pending hypotheses are kept in float16)
    assert snap["tracks"]["b"]["ade"] == close(ade_k.min())
    assert snap["tracks"]["b"]["ade_median"] == close(np.sort(ade_k)[(K - 1) // 2])
    zero = np.linalg.norm(pose_features(last[2]) - tp, axis=-1)
    assert snap["tracks"]["b"]["zero_velocity_ade"] == close(zero.mean())
    inside = np.linalg.norm(truth[2] - hyps[2].mean(0), axis=-1) <= radius[2]
    assert snap["tracks"]["b"]["coverage"] == close(inside.mean())
    assert scorer.snapshot(200.0)["last_window"]["scored"] == 0  # a minute later: out of the window
    assert scorer.snapshot(200.0)["session"]["scored"] == 3  # still in the session's


def test_a_track_that_resets_or_loses_its_truth_leaves_its_predictions_unscored():
    rng = np.random.default_rng(1)
    scorer = SelfScorer(F, STEP, Envelope(None, F))
    hyps, _ = synthetic(rng, 2, frames=F, joints=J, k=K)
    radius = np.ones((F, J), np.float32)
    last = np.zeros((J, 3), np.float32)
    scorer.submit([result("a", 1.0, hyps[0], radius, last), result("b", 1.0, hyps[1], radius, last)])
    scorer.on_track_event("reset", "a")
    assert scorer.score(lambda track, times: None, {"a": 5.0, "b": 5.0}, wall=0.0) == 0  # b: history gone
    snap = scorer.snapshot(0.0)
    assert snap["unscored"] == 2 and snap["pending"] == 0 and snap["last_window"]["ade"] is None
