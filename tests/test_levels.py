"""Coverage levels: one calibration at 0.9, 0.99 and 0.999, ``predictor.coverage`` picking the one a cell publishes."""

import hashlib
import logging

import numpy as np
import pytest

from edge.config import CellConfig
from edge.model.calibration import LEVELS, SCALES, Calibration, checkpoint_calibration, scores, spread
from edge.model.checkpoint import load_checkpoint
from edge.pipeline.envelope import Envelope
from edge.pipeline.predict_stage import PredictStage
from edge.typedconfig import ConfigError, from_dict
from tests.conftest import SAMPLE, SHIPPED_CHECKPOINT
from tests.test_calibration import synthetic
from trainer.cli import main
from trainer.evaluate import evaluate

TEACHER = SHIPPED_CHECKPOINT.with_name("transfusion-cmu-teacher.safetensors")  # shipped without a calibration
# sha256 of the shipped default's 0.90 scales (joint, body and zero velocity's, float64): its radii at 0.90, which
# every envelope figure of docs/ was measured with (a new calibration reruns them: bench/results/refresh.sh)
SHIPPED_090 = "28f7a990b00cb28899f4cb68ac91048138975f8f19a84af044dda620601daa09"


def _scores(windows: int, seed: int = 0):
    hyps, truth = synthetic(np.random.default_rng(seed), windows, frames=5, joints=4, k=16)
    mean, s = spread(hyps)
    return (scores(mean, s, truth, 0.02),
            scores(np.zeros_like(truth), np.zeros(truth.shape[:-1], np.float32), truth, 0.02))


def _scales(cal) -> np.ndarray:
    return np.asarray([getattr(cal, k) for k in SCALES], np.float64)


def test_one_fit_holds_every_level_and_its_first_is_the_single_level_fit():
    model, zero = _scores(1500)
    one = Calibration.fit(model, zero, 0.9, 0.02, {})
    every = Calibration.fit(model, zero, LEVELS, 0.02, {})
    assert every.coverages == LEVELS == (0.9, 0.99, 0.999) and every.coverage == 0.9
    np.testing.assert_array_equal(_scales(every), _scales(one))  # the same scores, the same 0.90 quantile
    assert every.at(0.9) is every
    s90, s99, s999 = (_scales(every.at(c)) for c in LEVELS)
    assert (s90 < s99).all() and (s99 < s999).all()  # a higher level is a larger radius, every frame and mode
    assert all(every.at(c).supported for c in LEVELS)  # 1500 windows support 0.999 (999 needed)
    back = Calibration.from_dict(every.to_dict(), 5)
    assert back == every and back.at(0.999).coverage == 0.999
    np.testing.assert_array_equal(_scales(back.at(0.99)), s99)
    assert back.at(0.99).at(0.9) == every  # picking a level keeps the others
    with pytest.raises(ValueError, match="no level 0.95.*0.9, 0.99, 0.999"):
        every.at(0.95)
    assert "levels" not in one.to_dict()  # a one-level calibration is stored as it always was


def test_a_level_the_windows_cannot_support_is_the_largest_score_and_says_so():
    model, zero = _scores(500)  # ceil(501 * 0.999) = 501 > 500
    cal = Calibration.fit(model, zero, LEVELS, 0.02, {})
    top = cal.at(0.999)
    assert cal.at(0.99).supported and not top.supported
    pooled = model.transpose(0, 2, 1).reshape(-1, model.shape[1])
    np.testing.assert_allclose(top.joint, pooled.max(0), rtol=1e-6)  # the level clipped to 1: the largest score
    assert "fewer windows than it needs" in Envelope(top, 5).guarantee
    assert "fewer windows" not in Envelope(cal.at(0.99), 5).guarantee


def test_the_shipped_model_carries_its_cross_fitted_levels():
    ckpt = load_checkpoint(SHIPPED_CHECKPOINT)
    cal = checkpoint_calibration(ckpt)
    assert hashlib.sha256(_scales(cal).tobytes()).hexdigest() == SHIPPED_090 and cal.coverage == 0.9
    # fitted on every training person: its teacher's three held-out people and the two folds' (configs/crossfit)
    fitted = ckpt.info["calibration"]["fitted_on"]
    sources = fitted["cross_fit"]
    assert len(sources) == 3 and sum(s["windows"] for s in sources) == fitted["windows"] >= 14000
    people = [p for s in sources for p in s["people"]]
    assert len(people) == len(set(people)) == 17 and set(people) == set(ckpt.info["train_subjects"])
    assert fitted["sampling"]["temperature"] == ckpt.info["sampling"]["temperature"] == 0.8
    assert Calibration.from_dict(ckpt.info["calibration"], ckpt.model.horizon).to_dict() == ckpt.info["calibration"]
    assert cal.coverages == LEVELS and all(cal.at(c).supported for c in LEVELS)
    clip = np.load(SAMPLE, allow_pickle=True)["positions_3d"].item()["S01"]["01_01"]
    window = clip[None, 200:200 + ckpt.model.observed].astype(np.float32)  # a person in motion
    rng = np.random.default_rng(0)
    hyps = (window[:, -1:][:, None] + rng.normal(0, 0.05, (1, 8, ckpt.model.horizon, 17, 3))).astype(np.float32)
    radii = [Envelope(cal.at(c), ckpt.model.horizon, online=False)(hyps, window)[1] for c in LEVELS]
    assert (radii[0] < radii[1]).all() and (radii[1] < radii[2]).all()
    old_style = Calibration.from_dict({k: v for k, v in ckpt.info["calibration"].items()
                                       if k not in ("levels", "supported")}, ckpt.model.horizon)
    np.testing.assert_array_equal(radii[0], Envelope(old_style, ckpt.model.horizon, online=False)(hyps, window)[1])


def _config(tmp_path, **predictor) -> CellConfig:
    cfg = from_dict(CellConfig, {"predictor": {"hypotheses": 4, "process": False, "backend": "torch", **predictor},
                                 "source": {"kind": "zenoh"}}, str(tmp_path / "cell.yaml"))
    cfg.source_file = str(tmp_path / "cell.yaml")
    return cfg


@pytest.mark.parametrize("checkpoint, coverage", [(SHIPPED_CHECKPOINT, 0.95), (TEACHER, 0.99)])
def test_a_level_the_checkpoint_lacks_is_a_configuration_error(tmp_path, checkpoint, coverage):
    with pytest.raises(ConfigError) as info:
        PredictStage.from_config(_config(tmp_path, checkpoint=str(checkpoint), coverage=coverage))
    assert "'predictor.coverage'" in str(info.value) and "cell.yaml" in str(info.value)
    with pytest.raises(ConfigError, match="'predictor.coverage'"):
        _config(tmp_path, coverage=1.0)


def test_the_cell_publishes_the_configured_level_and_says_which(tmp_path):
    stage = PredictStage.from_config(_config(tmp_path, checkpoint=str(SHIPPED_CHECKPOINT), coverage=0.999))
    try:
        assert stage.envelope.coverage == 0.999
        assert stage.envelope.guarantee.startswith("joint 0.999 (conformal, adapted online: each true joint")
        np.testing.assert_array_equal(stage.envelope.calibration.joint,
                                      checkpoint_calibration(stage.checkpoint).at(0.999).joint)
    finally:
        stage.close()
    cal = checkpoint_calibration(load_checkpoint(SHIPPED_CHECKPOINT))
    assert Envelope(cal.at(0.99), 100).guarantee.startswith("joint 0.99 (conformal")
    assert Envelope(cal, 100, "body").guarantee.startswith("body 0.90 (conformal")


def test_above_090_the_online_multiplier_widens_but_never_narrows():
    model, zero = _scores(1500)
    cal = Calibration.fit(model, zero, LEVELS, 0.02, {})
    low, high = Envelope(cal, 5), Envelope(cal.at(0.999), 5)
    for _ in range(2000):  # a quiet spell: no misses at all
        low.update(np.zeros(5))
        high.update(np.zeros(5))
    assert (low.multiplier() < 0.5).all()  # 0.9 narrows toward the misses it sees, as it always has
    np.testing.assert_array_equal(high.multiplier(), np.ones(5))  # 0.999 keeps the calibrated radius
    high.update(np.ones(5))  # a miss of the whole body at every frame
    assert (high.multiplier() > 1.02).all()
    for _ in range(500):
        high.update(np.zeros(5))
    assert (high.multiplier() > 1.0).all() and (high.multiplier() < np.exp(0.03)).all()  # back at rate * 0.001


def test_calibrate_fits_the_levels_and_eval_reports_each(tmp_path, caplog):
    out = tmp_path / "levels.safetensors"
    with caplog.at_level(logging.WARNING, logger="trainer.calibrate"):
        assert main(["calibrate", "--checkpoint", str(SHIPPED_CHECKPOINT), "--data", str(SAMPLE), "--subjects",
                     "S01", "--samples", "8", "--stride", "25", "--out", str(out)]) == 0
    cal = checkpoint_calibration(load_checkpoint(out))
    n = cal.fitted_on["windows"]
    assert cal.coverages == LEVELS and n < 999 and not cal.at(0.999).supported
    assert any("do not support coverage 0.999" in r.message for r in caplog.records)
    assert main(["calibrate", "--checkpoint", str(SHIPPED_CHECKPOINT), "--data", str(SAMPLE), "--subjects", "S01",
                 "--coverage", "0.9", "1.5", "--out", str(out)]) == 2
    for stream in (False, True):
        r = evaluate(out, SAMPLE, samples=8, max_windows=6, progress=False, stream=stream)
        m = r["model"]
        for s in ("0.5s", "1s", "2s"):
            assert 0 <= m[f"coverage@{s}@0.99"] <= 1 and 0 <= m[f"coverage@{s}@0.999"] <= 1
            assert m[f"radius@{s}"] < m[f"radius@{s}@0.99"] <= m[f"radius@{s}@0.999"]  # 109 windows: both the largest
            assert r["baseline"][f"radius@{s}"] < r["baseline"][f"radius@{s}@0.999"]
    assert r["stream"]["levels"]["0.999"]["coverage_target"] == 0.999
