"""The checkpoint shipped for the edge demo: small, loadable without pickles, and better than standing still."""

from __future__ import annotations

import pytest

from tests.conftest import SAMPLE, SHIPPED_CHECKPOINT


def test_shipped_checkpoint_is_small_and_self_describing():
    from edge.model.checkpoint import load_checkpoint

    assert SHIPPED_CHECKPOINT.stat().st_size < 20 * 2**20
    ckpt = load_checkpoint(SHIPPED_CHECKPOINT)
    assert ckpt.model.observed == 25 and ckpt.model.horizon == 100 and ckpt.rate == 50.0
    assert ckpt.skeleton.joints == 17
    assert ckpt.info.get("sampling", {}).get("ddim_steps", 100) <= 2  # the edge default is a few-step sampler


@pytest.mark.e2e
def test_shipped_model_beats_zero_velocity_on_the_shipped_test_clips():
    # the sample's test subjects (S02, S35, S39) were never seen in training; K = 50, the checkpoint's sampling
    from trainer.evaluate import evaluate

    r = evaluate(SHIPPED_CHECKPOINT, SAMPLE, samples=50, seed=0, batch_windows=8, progress=False)
    model, zero = r["model"], r["baseline"]
    assert r["config"]["windows"] >= 10
    assert model["ADE"] < 0.9 * zero["ADE"]
    assert model["FDE"] < 0.8 * zero["FDE"]
    assert model["ADE-M"] < zero["ADE-M"]  # a typical hypothesis, not only the best one
    assert model["APD"] > 0.5  # and the hypotheses are not one future repeated
