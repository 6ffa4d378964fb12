import hashlib
import json
import logging

import numpy as np
import torch

from edge.model.checkpoint import load_checkpoint
from edge.model.predictor import MotionPredictor
from tests.conftest import SAMPLE
from trainer.cli import main


def _config(tmp_path, teacher, out, steps=4, iterations=150):
    cfg = tmp_path / "distill.yaml"
    cfg.write_text(f"""
teacher: {teacher}
data: {SAMPLE}
teacher_sampling: {{ddim_steps: {steps}}}
windows: 48
noises_per_window: 4
batch_size: 32
iterations: {iterations}
lr: 1.0e-3
out: {out}
log_every: 15
validate_every: 75
threads: 1
""")
    return cfg


def _fingerprint(path):
    st = path.stat()
    return st.st_ino, st.st_mtime_ns, hashlib.sha256(path.read_bytes()).hexdigest()


def test_distill_makes_a_one_step_student_that_follows_its_teacher(tiny_checkpoint, tmp_path, monkeypatch, caplog):
    out = tmp_path / "student"
    cfg = _config(tmp_path, tiny_checkpoint, out)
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

    # a rerun with the same settings reuses the pairs: the file is untouched and the teacher never sampled
    pairs = out / "pairs.pt"
    made = _fingerprint(pairs)
    import trainer.distill

    def no_teacher(*args, **kwargs):
        raise AssertionError("the teacher was sampled again")

    monkeypatch.setattr(trainer.distill, "make_scheduler", no_teacher)
    caplog.set_level(logging.INFO, logger="trainer.distill")
    assert main(["distill", "--config", str(_config(tmp_path, tiny_checkpoint, out, iterations=1))]) == 0
    assert _fingerprint(pairs) == made and "reusing 192 teacher pairs" in caplog.text
    # other teacher settings make the pairs afresh
    monkeypatch.undo()
    assert main(["distill", "--config", str(_config(tmp_path, tiny_checkpoint, out, steps=3, iterations=1))]) == 0
    assert _fingerprint(pairs)[2] != made[2] and "making it afresh" in caplog.text


def test_distillation_never_trains_on_the_teachers_validation_clips(tiny_checkpoint, tmp_path, monkeypatch):
    import trainer.distill
    from edge.model.checkpoint import save_checkpoint
    from trainer.data.dataset import load_dataset

    teacher = load_checkpoint(tiny_checkpoint)
    data = load_dataset(SAMPLE)
    every = [f"{s}/{c}" for s, c, _ in data.sequences(data.subjects(teacher.info.get("train_subjects") or "train"))]
    held = every[::2]  # pretend training held out every other clip: its own, and its base's (a fine-tune's mix)
    teacher.info = dict(teacher.info) | {"validation_clips": held[:1], "mix_validation_clips": held[1:]}
    assert len(held) >= 2
    path = tmp_path / "teacher.safetensors"
    save_checkpoint(path, teacher)
    seen = []
    real = trainer.distill.WindowSampler

    def watching(dataset, subjects, frames):  # the real sampler; we only note which clips it draws from
        seen.extend(f"{s}/{c}" for s, c, _ in dataset.sequences(subjects))
        return real(dataset, subjects, frames)

    monkeypatch.setattr(trainer.distill, "WindowSampler", watching)
    assert main(["distill", "--config", str(_config(tmp_path, path, tmp_path / "student", iterations=1))]) == 0
    assert seen and not set(seen) & set(held) and set(seen) == set(every) - set(held)


def test_extra_data_adds_its_training_subjects_to_the_pairs(tiny_checkpoint, tmp_path, monkeypatch, caplog):
    import trainer.distill
    from trainer.data.dataset import load_dataset, load_meta, save_dataset

    sample = load_dataset(SAMPLE)
    meta = load_meta(SAMPLE.with_suffix(".meta.json"))
    cell = tmp_path / "cell.npz"  # "the cell's recordings": another dataset, its own subject names
    save_dataset(cell, {"cellA": sample.clips["S02"]}, dict(meta, split={"train": ["cellA"], "test": []}))
    seen = []
    real = trainer.distill.WindowSampler

    def watching(dataset, subjects, frames):
        seen.extend(f"{s}/{c}" for s, c, _ in dataset.sequences(subjects))
        return real(dataset, subjects, frames)

    monkeypatch.setattr(trainer.distill, "WindowSampler", watching)
    cfg = _config(tmp_path, tiny_checkpoint, tmp_path / "student", iterations=1)
    cfg.write_text(cfg.read_text() + f"extra_data: [{cell}]\n")
    assert main(["distill", "--config", str(cfg)]) == 0
    train = load_checkpoint(tiny_checkpoint).info["train_subjects"]
    assert {s.split("/")[0] for s in seen} == set(train) | {"cellA"}
    assert {c for c in seen if c.startswith("cellA/")} == {f"cellA/{c}" for c in sample.clips["S02"]}
    clash = tmp_path / "clash.npz"  # a subject of the same name in both is refused, naming the key
    save_dataset(clash, {"S01": sample.clips["S02"]}, dict(meta, split={"train": ["S01"], "test": []}))
    cfg.write_text(cfg.read_text().replace(str(cell), str(clash)))
    assert main(["distill", "--config", str(cfg)]) == 2
    assert "'extra_data[0]'" in caplog.text


def test_a_student_deeper_than_its_start_is_a_config_error(tiny_checkpoint, tmp_path, caplog):
    cfg = _config(tmp_path, tiny_checkpoint, tmp_path / "student", iterations=1)
    cfg.write_text(cfg.read_text() + "student_depth: 5\n")
    assert main(["distill", "--config", str(cfg)]) == 2
    assert "distill.yaml: key 'student_depth': student_depth 5 is deeper than the 3 blocks" in caplog.text
