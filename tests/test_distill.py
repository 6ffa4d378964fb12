import json

import numpy as np
import torch

from edge.model.checkpoint import load_checkpoint
from edge.model.predictor import MotionPredictor
from tests.conftest import SAMPLE
from trainer.cli import main


def test_distill_makes_a_one_step_student_that_follows_its_teacher(tiny_checkpoint, tmp_path):
    out = tmp_path / "student"
    cfg = tmp_path / "distill.yaml"
    cfg.write_text(f"""
teacher: {tiny_checkpoint}
data: {SAMPLE}
teacher_sampling: {{ddim_steps: 4}}
windows: 48
noises_per_window: 4
batch_size: 32
iterations: 150
lr: 1.0e-3
out: {out}
log_every: 15
validate_every: 75
threads: 1
""")
    assert main(["distill", "--config", str(cfg)]) == 0
    lines = [json.loads(x) for x in (out / "distill_log.jsonl").read_text().splitlines()]
    val = [x["val_loss"] for x in lines if "val_loss" in x]
    assert val[-1] < 0.7 * val[0], val  # it learns the teacher's map from noise to future
    student = load_checkpoint(out / "model.safetensors")
    assert student.model.prediction == "x0" and student.info["sampling"]["ddim_steps"] == 1
    p = MotionPredictor(student)  # loads like any other checkpoint, with its own one-step sampling
    assert p.sampling.ddim_steps == 1
    obs = np.zeros((2, 25, 17, 3), np.float32) + np.linspace(0, 1, 17)[None, None, :, None]
    hyps = p.predict(obs, 5, torch.Generator().manual_seed(0))
    assert hyps.shape == (2, 5, 100, 17, 3) and np.isfinite(hyps).all()
    assert (out / "pairs.pt").exists()  # reused on a re-run
    assert main(["distill", "--config", str(cfg)]) == 0
