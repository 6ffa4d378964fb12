"""Fine-tuning as a recipe: from a teacher (a distilled student is refused), the cell's data mixed with the
original dataset by weight, the result recording where it came from; a resumed run gets its own time."""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np
import pytest

from edge.model.checkpoint import load_checkpoint, save_checkpoint
from edge.typedconfig import ConfigError, load_yaml
from tests.conftest import SAMPLE
from trainer.cli import main
from trainer.config import TrainConfig
from trainer.data.dataset import WindowSampler, load_dataset
from trainer.train import MixedSampler, train

MODEL = "model: {width: 32, heads: 4, depth: 3, ff_width: 64, dropout: 0.0, prediction: x0, coordinates: global, " \
        "normalise: dct}"


def _config(tmp_path, base, data: str, extra: str = "", out="ft"):
    p = tmp_path / f"{out}.yaml"
    p.write_text(f"""
data: {data}
{MODEL}
optim: {{batch_size: 8, iterations: 20, lr: 1.0e-4, lr_schedule: constant}}
run: {{out: {tmp_path / out}, init_from: {base}, log_every: 10, validate_every: 10, checkpoint_every: 100,
       threads: 1}}
{extra}""")
    return p


def test_fine_tuning_mixes_datasets_and_records_its_provenance(tmp_path, tiny_checkpoint):
    cell = tmp_path / "cell.npz"  # "the cell's data": one subject of the sample, as its own dataset
    from trainer.data.dataset import subset_dataset

    subset_dataset(SAMPLE, cell, ["S01"])
    cfg = _config(tmp_path, tiny_checkpoint, f"{{path: {cell}, train_subjects: [S01], validation_fraction: 0.0, "
                                             f"mix: [{{path: {SAMPLE}, weight: 0.5}}]}}")
    assert main(["train", "--config", str(cfg)]) == 0
    info = load_checkpoint(tmp_path / "ft" / "model.safetensors").info
    src = info["fine_tuned_from"]
    assert src["checkpoint"] == str(tiny_checkpoint)
    assert src["sha256"] == hashlib.sha256(tiny_checkpoint.read_bytes()).hexdigest()
    assert src["trained_by"] == "trainer train"
    assert info["mix"] == [{"path": str(SAMPLE), "weight": 0.5, "meta": None, "train_subjects": None}]
    assert info["dataset"] == str(cell) and info["train_subjects"] == ["S01"]
    assert info["metrics"]["iteration"] == 20 and np.isfinite(info["metrics"]["loss"])
    assert info["config_values"]["optim"]["lr"] == 1.0e-4


def test_the_base_models_validation_clips_stay_out_of_the_mix(tmp_path, tiny_checkpoint, caplog):
    base = tmp_path / "base.safetensors"  # a base that held out one clip of its training subjects
    ckpt = load_checkpoint(tiny_checkpoint)
    save_checkpoint(base, dataclasses.replace(ckpt, info=ckpt.info | {"validation_clips": ["S07/07_01"]}))
    cell = tmp_path / "cell.npz"
    from trainer.data.dataset import subset_dataset

    subset_dataset(SAMPLE, cell, ["S01"])
    cfg = _config(tmp_path, base, f"{{path: {cell}, train_subjects: [S01], validation_fraction: 0.0, "
                                  f"mix: [{{path: {SAMPLE}, weight: 0.5}}]}}")
    with caplog.at_level("INFO", logger="trainer"):
        assert main(["train", "--config", str(cfg)]) == 0
    assert "1 validation clips of the base left out" in caplog.text
    info = load_checkpoint(tmp_path / "ft" / "model.safetensors").info
    assert info["mix_validation_clips"] == ["S07/07_01"]  # its distillation leaves them out too (test_distill)


def test_a_distilled_student_is_refused_as_a_base(tmp_path, tiny_checkpoint):
    student = tmp_path / "student.safetensors"
    ckpt = load_checkpoint(tiny_checkpoint)
    save_checkpoint(student, dataclasses.replace(ckpt, info=ckpt.info | {"distilled_by": "trainer distill",
                                                                         "teacher": "runs/cmu/model.safetensors"}))
    cfg = load_yaml(_config(tmp_path, student, f"{{path: {SAMPLE}, validation_fraction: 0.0}}"), TrainConfig)
    with pytest.raises(ConfigError, match=r"key 'run.init_from': .*distilled one-step student.*fine-tune its teacher"):
        train(cfg)


def test_mix_weights_are_checked_and_honoured(tmp_path):
    with pytest.raises(ConfigError, match=r"key 'data.mix\[0\].weight'"):
        load_yaml(_config(tmp_path, "x", f"{{path: {SAMPLE}, mix: [{{path: {SAMPLE}, weight: 1.5}}]}}"), TrainConfig)
    with pytest.raises(ConfigError, match=r"key 'data.mix'.*sum below 1"):
        load_yaml(_config(tmp_path, "x", f"{{path: {SAMPLE}, mix: [{{path: {SAMPLE}, weight: 0.6}}, "
                                         f"{{path: {SAMPLE}, weight: 0.5}}]}}"), TrainConfig)
    data = load_dataset(SAMPLE)
    a = WindowSampler(data, ["S01"], 10)
    b = WindowSampler(data, ["S35"], 10)
    b.frames_all = b.frames_all + 1000.0  # marks b's windows
    mixed = MixedSampler([a, b], [0.75, 0.25])
    windows = mixed.sample(4000, np.random.default_rng(0))
    share_b = (windows[:, 0, 0, 0] > 500).mean()
    assert windows.shape == (4000, 10, 17, 3) and abs(share_b - 0.25) < 0.03


def test_a_resumed_run_gets_its_own_time_budget(tmp_path, tiny_checkpoint, caplog):
    cfg = _config(tmp_path, tiny_checkpoint, f"{{path: {SAMPLE}, validation_fraction: 0.0}}",
                  "", out="budget")
    text = cfg.read_text().replace("iterations: 20", "iterations: 100000")
    cfg.write_text(text)
    assert main(["train", "--config", str(cfg), "--minutes", "0.03"]) == 0
    first = load_checkpoint(tmp_path / "budget" / "model.safetensors").info["iterations"]
    assert main(["train", "--config", str(cfg), "--minutes", "0.03"]) == 0  # resumes; a budget of its own
    second = load_checkpoint(tmp_path / "budget" / "model.safetensors").info["iterations"]
    assert 0 < first < second
    assert "time budget of 0.0 min reached" in caplog.text


def test_the_shipped_recipe_fits_the_shipped_teacher():
    """configs/finetune-cell.yaml's model section is the teacher's (else init_from is refused at start)."""
    from edge.model.motion import feature_count
    from edge.model.network import ModelConfig
    from tests.conftest import ROOT

    cfg = load_yaml(ROOT / "configs" / "finetune-cell.yaml", TrainConfig)
    teacher = load_checkpoint(cfg.resolve(cfg.run.init_from))
    assert not teacher.info.get("distilled_by")
    mine = ModelConfig.of(cfg.model, feature_count(len(teacher.skeleton.joint_names), cfg.model.coordinates))
    assert {k: v for k, v in mine.to_dict().items() if k != "dropout"} == \
        {k: v for k, v in teacher.model.to_dict().items() if k != "dropout"}
    assert (cfg.model.target, cfg.model.heading, cfg.model.coordinates, cfg.model.proportions) == \
        (teacher.target, teacher.heading, teacher.coordinates, teacher.proportions)
    assert [m.weight for m in cfg.data.mix] == [0.5]  # the recipe bench/adaptation.py chose on validation data
