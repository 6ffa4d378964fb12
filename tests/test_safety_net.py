"""The envelope's safety net alone, with plain arrays: where the model's mean has been further from the truth
than the last observed pose, the published centre moves toward that pose."""

from pathlib import Path

import numpy as np
import pytest

from edge.config import ConfigError, load_config
from edge.model.motion import pose_features
from edge.pipeline.envelope import SHARES, Envelope, median_errors, toward
from edge.pipeline.predict_stage import PredictionResult
from edge.pipeline.self_score import SelfScorer
from tests.test_calibration import fit, synthetic

F, J, K, STEP = 10, 4, 8, 0.1


def stream(rng, n, model_gain):
    """``n`` windows whose true move from the last pose grows with the frame; the model's mean moves
    ``model_gain[f]`` times as far in the same direction, plus a little noise."""
    last = rng.normal(0, 1, (n, J, 3))
    direction = rng.normal(0, 0.1, (n, 1, J, 3))  # moves of a few radii at the end of the horizon
    ramp = np.linspace(0.1, 1.0, F)[None, :, None, None]
    truth = last[:, None] + ramp * direction + 0.02 * rng.normal(0, 1, (n, F, J, 3))
    mean = last[:, None] + np.asarray(model_gain)[None, :, None, None] * ramp * direction
    return mean.astype(np.float32), last.astype(np.float32), truth.astype(np.float32)


RADIUS = np.full((F, J), 0.06, np.float32)


def learn(env, mean, last, truth, radius=RADIUS):
    for m, lst, t in zip(mean, last, truth):
        env.learn_centre(m, lst, t, radius)


def test_the_share_is_the_centre_that_held_the_truth_most_often():
    rng = np.random.default_rng(0)
    gain = np.linspace(1.0, 4.0, F)  # right at first, four times too far at the end of the horizon
    env = Envelope(None, F, memory=200, min_scored=20)
    assert np.all(env.share() == 1.0)
    mean, last, truth = stream(rng, 400, gain)
    learn(env, mean, last, truth)
    share = env.share()
    assert share[0] == 1.0 and np.all(np.diff(share) <= 0)  # the model's mean where it is right, less further on
    # the centre nearest the truth holds it most often; where the centres hold it about as often (small moves
    # early in the horizon), the model's share is kept
    np.testing.assert_allclose(share[3:], 1.0 / gain[3:], atol=0.1)
    assert np.all(share >= 1.0 / gain - 0.1) and np.all(share <= 1.0 / gain + 0.2)
    assert env.centre_updates == 400
    # the published centre is that share of the mean, the rest the last pose
    centre, _ = env.of_spread(mean[:2], np.ones((2, F, J), np.float32), last=last[:2])
    w = share[None, :, None, None]
    np.testing.assert_allclose(centre, w * mean[:2] + (1 - w) * last[:2, None], atol=1e-6)
    held = lambda c: (np.linalg.norm(c - truth[-100:], axis=-1) <= RADIUS).mean()  # noqa: E731
    assert held(w * mean[-100:] + (1 - w) * last[-100:, None]) > held(mean[-100:]) + 0.2


@pytest.mark.parametrize("gain, expected", [(-1.0, 0.0), (2.0, 0.5), (1.0, 1.0)])
def test_a_model_worse_than_standing_still_hands_the_centre_to_the_last_pose(gain, expected):
    rng = np.random.default_rng(1)
    env = Envelope(None, F)
    learn(env, *stream(rng, 300, np.full(F, gain)))
    share = env.share()
    assert abs(share[-1] - expected) <= 0.1, share  # where the moves are large enough to tell the centres apart


def test_the_share_waits_for_enough_scored_predictions_and_forgets_old_ones():
    rng = np.random.default_rng(2)
    env = Envelope(None, F, memory=50, min_scored=20)
    learn(env, *stream(rng, 19, np.full(F, -1.0)))
    assert np.all(env.share() == 1.0)  # 19 scored: not yet
    learn(env, *stream(rng, 100, np.full(F, -1.0)))
    assert env.share()[-1] == 0.0
    learn(env, *stream(rng, 400, np.ones(F)))  # the cell changed: the model is right again
    assert env.share().min() == 1.0


def test_without_the_safety_net_the_centre_is_the_mean():
    rng = np.random.default_rng(3)
    env = Envelope(None, F, safety_net=False)
    mean, last, truth = stream(rng, 100, np.full(F, -1.0))
    learn(env, mean, last, truth)
    assert np.all(env.share() == 1.0) and env.centre_updates == 0
    centre, _ = env.of_spread(mean[:3], np.ones((3, F, J), np.float32), last=last[:3])
    assert np.array_equal(centre, mean[:3])
    state = env.state(STEP)
    assert state["safety_net"] is False and state["model_share"]["0.5s"] == 1.0


def test_the_scorer_judges_the_centre_it_published_and_compares_with_standing_still():
    """The scorer scores the centre that was published (the share at the time), teaches the envelope, and
    reports the coverage of a ball of the same radii around the last pose, over the horizon and at 0.5 s."""
    rng = np.random.default_rng(4)
    cal = fit(*synthetic(rng, 500, frames=F, joints=J, k=K))
    env = Envelope(cal, F, min_scored=1)
    scorer = SelfScorer(F, STEP, env)
    assert "coverage_0.5s" in scorer.fields and "still_coverage_0.5s" in scorer.fields
    assert "coverage_2s" not in scorer.fields  # beyond this model's horizon of 1 s
    mean, last, truth = stream(rng, 1, np.full(F, -1.0))
    hyps = mean + 0.01 * rng.normal(0, 1, (1, K, F, J, 3)).astype(np.float32)
    radius = np.full((F, J), 0.3, np.float32)
    share = np.full(F, 0.25, np.float32)
    scorer.submit([PredictionResult("a", 1.0, hyps[0], hyps[0], mean[0], radius, 0.01, last[0], share)])
    assert scorer.score(lambda track, times: truth[0], {"a": 3.0}, wall=10.0) == 1
    published = 0.25 * hyps[0].mean(0) + 0.75 * last[0]
    row = scorer.snapshot(10.0)["last_window"]
    close = lambda x: pytest.approx(float(x), abs=3e-3)  # noqa: E731  (pending hypotheses are kept in float16)
    assert row["coverage"] == close((np.linalg.norm(truth[0] - published, axis=-1) <= radius).mean())
    still = np.linalg.norm(truth[0] - last[0], axis=-1)
    assert row["still_coverage"] == close((still <= radius).mean())
    assert row["still_coverage_0.5s"] == close((still[4] <= radius[4]).mean())
    assert row["centre_error"] == close(np.linalg.norm(truth[0] - published, axis=-1).mean())
    assert row["still_error"] == close(still.mean())
    assert env.centre_updates == 1 and env.share()[-1] < 0.5  # it learned from the model's own mean


def test_the_cell_config_checks_the_safety_net_memory(tmp_path):
    cfg = tmp_path / "cell.yaml"
    cfg.write_text("predictor: {safety_net_memory: 3}\n")
    with pytest.raises(ConfigError, match="safety_net_memory") as err:
        load_config(cfg)
    assert str(cfg) in str(err.value) or cfg.name in str(err.value)


def test_the_published_hypotheses_are_moved_by_their_own_share_and_scored_as_published():
    """With the safety net's hypotheses on, each published hypothesis is ``share * h + (1 - share) * last`` with
    the hypotheses' share; the scorer's ADE-M is the published set's, while both shares are learned from the
    model's own hypotheses."""
    rng = np.random.default_rng(5)
    env = Envelope(None, F, min_scored=1)
    assert env.moves_hypotheses and not Envelope(None, F, hypotheses=False).moves_hypotheses
    assert not Envelope(None, F, safety_net=False).moves_hypotheses
    mean, last, truth = stream(rng, 1, np.full(F, -1.0))
    hyps = mean + 0.05 * rng.normal(0, 1, (1, K, F, J, 3)).astype(np.float32)
    share = np.linspace(1.0, 0.0, F).astype(np.float32)
    moved = toward(hyps[0], last[0][None, None], share)
    np.testing.assert_allclose(moved[:, -1], np.broadcast_to(last[0], moved[:, -1].shape), atol=1e-6)
    np.testing.assert_array_equal(moved[:, 0], hyps[0][:, 0])
    np.testing.assert_allclose(moved.mean(0), toward(hyps[0].mean(0), last[0][None], share), atol=1e-5)

    radius = np.full((F, J), 0.3, np.float32)
    scorer = SelfScorer(F, STEP, env)
    scorer.submit([PredictionResult("a", 1.0, moved, hyps[0], hyps[0].mean(0), radius, 0.01, last[0],
                                    np.ones(F, np.float32), share)])
    assert scorer.score(lambda track, times: truth[0], {"a": 3.0}, wall=10.0) == 1
    ade = np.linalg.norm(pose_features(moved) - pose_features(truth[0])[None], axis=-1).mean(1)
    row = scorer.snapshot(10.0)["last_window"]
    assert row["ade_median"] == pytest.approx(float(np.sort(ade)[(K - 1) // 2]), abs=3e-3)
    raw = np.linalg.norm(pose_features(hyps[0]) - pose_features(truth[0])[None], axis=-1).mean(1)
    assert abs(np.sort(raw)[(K - 1) // 2] - row["ade_median"]) > 1e-2  # not the model's own set
    again = Envelope(None, F, min_scored=1)  # the shares learned from the model's own hypotheses
    again.learn_centre(hyps[0].mean(0), last[0], truth[0], radius, hyps[0])
    np.testing.assert_array_equal(env.share(), again.share())
    np.testing.assert_array_equal(env.hypotheses_share(), again.hypotheses_share())
    assert env.hypotheses_share()[-1] < 0.5  # the model's hypotheses went the wrong way
    state = env.state(STEP)
    assert state["hypotheses_model_share"]["0.5s"] == float(env.hypotheses_share()[4])


def test_the_cell_config_can_keep_the_models_hypotheses(tmp_path):
    cfg = tmp_path / "cell.yaml"
    model = Path(__file__).parents[1] / "edge" / "assets" / "transfusion-cmu.safetensors"
    cfg.write_text(f"predictor: {{checkpoint: {model}, safety_net_hypotheses: false}}\n")
    assert load_config(cfg).predictor.safety_net_hypotheses is False
    cfg.write_text(f"predictor: {{checkpoint: {model}}}\n")
    assert load_config(cfg).predictor.safety_net_hypotheses is True


def test_the_median_hypothesis_error_of_every_share_matches_brute_force():
    rng = np.random.default_rng(6)
    hyps = rng.normal(0, 0.3, (K, F, J, 3)).astype(np.float32)
    last, truth = rng.normal(0, 0.3, (J, 3)).astype(np.float32), rng.normal(0, 0.3, (F, J, 3)).astype(np.float32)
    got = median_errors(hyps, last, truth)
    for i, s in enumerate(SHARES):
        moved = s * hyps + (1 - s) * last
        err = np.linalg.norm(pose_features(moved) - pose_features(truth)[None], axis=-1)  # [K, F]
        np.testing.assert_allclose(got[i], np.sort(err, axis=0)[(K - 1) // 2], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("spread_m, gain, at_most", [(0.01, 1.0, None), (0.4, 1.0, 0.99), (0.01, -2.0, 0.99)])
def test_a_typical_hypothesis_is_kept_no_worse_than_standing_still(spread_m, gain, at_most):
    """Hypotheses scattered far wider than the motion (or a mean that goes the wrong way): the share falls until
    the median hypothesis is no further from the truth than the last pose; tight, right hypotheses keep it at 1."""
    rng = np.random.default_rng(7)
    env = Envelope(None, F, memory=200, min_scored=20)
    mean, last, truth = stream(rng, 300, np.full(F, gain))
    hyps = mean[:, None] + spread_m * rng.normal(0, 1, (300, K, F, J, 3)).astype(np.float32)
    for h, lst, t in zip(hyps[:250], last[:250], truth[:250]):
        env.learn_centre(h.mean(0), lst, t, np.full((F, J), 1e3, np.float32), h)  # every centre covers: error rules
    share = env.hypotheses_share()
    if at_most is None:  # where the motion stands out of the truth's noise, the model's own hypotheses
        assert np.all(share[-5:] == 1.0)
        return
    assert share[-1] <= at_most
    moved = toward(hyps[250:], last[250:, None, None], share)
    typical = np.median(np.linalg.norm(pose_features(moved) - pose_features(truth[250:])[:, None], axis=-1), axis=1)
    still = np.linalg.norm(pose_features(last[250:])[:, None] - pose_features(truth[250:]), axis=-1)  # [N, F]
    assert typical[:, -3:].mean() <= still[:, -3:].mean() * 1.02  # on predictions it did not learn from
