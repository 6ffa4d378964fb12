import json

import numpy as np
import pytest

from edge.model.motion import pose_features
from tests.conftest import SAMPLE
from trainer.cli import main
from trainer.data.dataset import evaluation_windows, load_dataset
from trainer.metrics import METRICS


def run_eval(ckpt, out, *extra):
    assert main(["eval", "--checkpoint", str(ckpt), "--data", str(SAMPLE), "--samples", "6", "--ddim-steps", "3",
                 "--seed", "3", "--no-progress", "--json", str(out), *extra]) == 0
    return json.loads(out.read_text())


def test_eval_writes_every_metric_deterministically(tiny_checkpoint, tmp_path, capsys):
    a = run_eval(tiny_checkpoint, tmp_path / "a.json")
    table = capsys.readouterr().out
    assert "| ADE |" in table and "zero-velocity" in table
    for part in ("model", "baseline"):
        assert set(METRICS) <= set(a[part])
        for k in ("E@first", "E@0.5s", "E@1s", "E@1.5s", "E@2s", "bone-stretch", "jitter"):
            assert k in a[part]
    assert "coverage90" in a["model"]
    c = a["config"]
    assert c["samples"] == 6 and c["sampling"]["ddim_steps"] == 3 and c["seed"] == 3
    assert c["subjects"] == ["S02", "S35", "S39"]  # the sample's test split
    b = run_eval(tiny_checkpoint, tmp_path / "b.json")
    assert a["model"] == b["model"]  # deterministic under the seed
    other = run_eval(tiny_checkpoint, tmp_path / "c.json", "--seed", "4")
    assert other["model"]["ADE"] != a["model"]["ADE"]


def test_baseline_is_the_zero_velocity_prediction(tiny_checkpoint, tmp_path):
    a = run_eval(tiny_checkpoint, tmp_path / "a.json", "--subjects", "S35")
    data = load_dataset(SAMPLE)
    windows, _ = evaluation_windows(data, ["S35"], 25, 100)
    pose = pose_features(windows)
    err = np.linalg.norm(pose[:, 25:] - pose[:, 24:25], axis=-1)
    assert a["baseline"]["ADE"] == pytest.approx(err.mean(1).mean(), rel=1e-6)
    assert a["baseline"]["FDE"] == pytest.approx(err[:, -1].mean(), rel=1e-6)
    assert a["baseline"]["APD"] == 0.0 and a["config"]["windows"] == len(windows)


def test_constant_velocity_moves_the_last_pose_on_at_its_last_velocity(tiny_checkpoint, tmp_path, capsys):
    a = run_eval(tiny_checkpoint, tmp_path / "a.json", "--subjects", "S35")
    assert "constant velocity" in capsys.readouterr().out
    data = load_dataset(SAMPLE)
    windows, _ = evaluation_windows(data, ["S35"], 25, 100)
    pose = pose_features(windows)
    step = np.arange(1, 101)[None, :, None]
    const = pose[:, 24:25] + step * (pose[:, 24:25] - pose[:, 23:24])
    err = np.linalg.norm(pose[:, 25:] - const, axis=-1)
    cv = a["constant_velocity"]
    assert cv["ADE"] == pytest.approx(err.mean(1).mean(), rel=1e-6)
    assert cv["FDE"] == pytest.approx(err[:, -1].mean(), rel=1e-6)
    assert cv["E@1s"] == pytest.approx(err[:, 49].mean(), rel=1e-6)
    assert np.mean(a["curves"]["constant_velocity"]) == pytest.approx(cv["ADE"])
    assert cv["ADE"] != pytest.approx(a["baseline"]["ADE"])  # S35 walks: moving on is not standing still


def test_constant_velocity_is_exact_on_uniform_motion():
    from trainer.evaluate import constant_velocity

    rng = np.random.default_rng(0)
    start, velocity = rng.normal(size=12), rng.normal(size=12)
    track = start[None] + np.arange(30)[:, None] * velocity[None]  # [30, D]: uniform motion
    np.testing.assert_allclose(constant_velocity(track[9], track[8], 20), track[10:30], atol=1e-12)
    np.testing.assert_array_equal(constant_velocity(track[9], track[9], 5), np.repeat(track[9][None], 5, 0))


def test_eval_plots_the_curves_it_reports(tiny_checkpoint, tmp_path):
    """`--plots` writes the error figure and one window's skeletons; the curves behind them agree with the
    table (FDE is the best-of-K curve's last frame, zero velocity's ADE its curve's mean)."""
    from matplotlib.image import imread

    r = run_eval(tiny_checkpoint, tmp_path / "a.json", "--plots", str(tmp_path / "plots"), "--plot-hypotheses", "3")
    c = r["curves"]
    assert len(c["seconds"]) == r["config"]["horizon"] and c["seconds"][0] == pytest.approx(1 / r["config"]["rate"])
    assert c["model_best"][-1] == pytest.approx(r["model"]["FDE"])
    assert np.mean(c["zero_velocity"]) == pytest.approx(r["baseline"]["ADE"])
    best, median, worst = (np.array(c[k]) for k in ("model_best", "model_median", "model_worst"))
    assert (best <= median + 1e-12).all() and (median <= worst + 1e-12).all() and (worst > best).any()
    assert "example" not in r  # the example's arrays are for the figure, not the JSON
    for name in ("error_vs_horizon.png", "example_window.png"):
        image = imread(tmp_path / "plots" / name)
        assert image.shape[0] > 300 and image.shape[1] > 600
        assert image[..., :3].std() > 0.05  # something is drawn, not a blank canvas
    assert not (tmp_path / "plots" / "envelope_vs_horizon.png").exists()  # the tiny model is not calibrated
