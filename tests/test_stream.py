"""``trainer eval --stream``: the windows in order through the edge's envelope, learning from the model's own
hypotheses as the live scorer does, scoring what a cell publishes."""

import json
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import SAMPLE
from tests.test_calibration import fit, synthetic
from trainer.cli import main
from trainer.data.dataset import DatasetError
from trainer.evaluate import evaluate
from trainer.stream import StreamedCell

F, J, K, H = 10, 4, 8, 5
DEFAULT = Path(__file__).parents[1] / "edge" / "assets" / "transfusion-cmu.safetensors"


def test_a_streamed_cell_learns_from_the_models_hypotheses_and_publishes_them_moved():
    rng = np.random.default_rng(0)
    cell = StreamedCell(fit(*synthetic(rng, 300, frames=F, joints=J, k=K)), F, H)
    cell.envelope.min_scored = 5
    moves = []
    for w in range(60):  # one clip: the person stands still, the model's hypotheses wander off
        window = np.repeat(rng.normal(0, 1, (1, J, 3)), H + F, axis=0).astype(np.float32)
        hyps = (window[H - 1] + np.linspace(0.1, 1.0, F)[None, :, None, None]
                * rng.normal(0, 0.3, (K, 1, J, 3))).astype(np.float32)
        published, centre, radius = cell.publish(("S", "clip"), w * H, hyps, window)
        hyps[:] = window[H - 1]  # what the caller does with its array afterwards is not what the cell learns from
        moves.append(np.abs(published - window[H - 1]).mean())
        assert centre.shape == (F, J, 3) and radius.shape == (F, J)
    summary = cell.summary(rate=F)  # 10 frames a second: 0.5 s is frame 4
    assert summary["envelope"]["centre_updates"] > 40  # each window scored once its horizon had passed
    assert cell.envelope.hypotheses_share()[-1] == 0.0  # standing still was the better typical hypothesis
    assert np.mean(moves[-10:]) < 0.1 * np.mean(moves[:5])  # so what is published stands still
    assert summary["mean_hypotheses_model_share"]["0.5s"] < 1.0


@pytest.mark.e2e
def test_eval_stream_scores_what_the_cell_publishes(tmp_path):
    out = tmp_path / "s.json"
    args = ["eval", "--checkpoint", str(DEFAULT), "--data", str(SAMPLE), "--samples", "10", "--seed", "0",
            "--no-progress", "--max-windows", "40", "--json", str(out)]
    assert main(args + ["--stream"]) == 0
    streamed = json.loads(out.read_text())
    assert streamed["config"]["stream"] is True
    env = streamed["stream"]["envelope"]
    assert env["safety_net"] and env["safety_net_hypotheses"] and 0 < env["updates"] < 40
    assert main(args) == 0
    plain = json.loads(out.read_text())
    assert plain["config"]["stream"] is False and "stream" not in plain
    assert plain["baseline"]["ADE"] == streamed["baseline"]["ADE"]  # the same windows


def test_eval_stream_needs_a_calibrated_checkpoint():
    teacher = DEFAULT.with_name("transfusion-cmu-teacher.safetensors")  # shipped without an envelope
    with pytest.raises(DatasetError, match="calibrated"):
        evaluate(teacher, SAMPLE, samples=2, max_windows=2, progress=False, stream=True, ddim_steps=1)
