import json
import os
import subprocess
import sys

import numpy as np
import pytest

from tests.conftest import ROOT, SAMPLE
from trainer.cli import main
from trainer.data.dataset import augment, window_frames


def tiny_config(tmp_path, out, iterations=30, extra=""):
    p = tmp_path / "tiny.yaml"
    p.write_text(f"""
data: {{path: {SAMPLE}, validation_fraction: 0.2}}
model: {{width: 32, heads: 4, depth: 3, ff_width: 64, dropout: 0.0, coordinates: global, normalise: features}}
optim: {{batch_size: 8, iterations: {iterations}, lr_schedule: cosine}}
run: {{out: {out}, log_every: 10, validate_every: 10, checkpoint_every: 10, threads: 1}}
{extra}""")
    return p


def log_lines(out):
    return [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]


@pytest.mark.e2e
def test_train_logs_validates_saves_and_resumes(tmp_path):
    out = tmp_path / "run"
    cfg = tiny_config(tmp_path, out, 20)
    assert main(["train", "--config", str(cfg)]) == 0
    lines = log_lines(out)
    assert [x["iteration"] for x in lines if "loss" in x] == [10, 20]
    assert all("lr" in x and "val_loss" in x for x in lines if "loss" in x)
    assert (out / "model.safetensors").is_file() and not list(out.glob("*.tmp"))
    assert main(["train", "--config", str(cfg), "--iterations", "30"]) == 0
    lines = log_lines(out)
    assert [x["iteration"] for x in lines if "loss" in x] == [10, 20, 30]  # resumed at 20, not from 0
    from edge.model.checkpoint import load_checkpoint

    ckpt = load_checkpoint(out / "model.safetensors")
    assert ckpt.info["iterations"] == 30 and ckpt.coordinates == "global"


def test_bad_training_config_names_file_and_key(tmp_path, caplog):
    p = tmp_path / "bad.yaml"
    p.write_text("optim: {batch_size: -3}\n")
    assert main(["train", "--config", str(p)]) == 2
    assert "bad.yaml" in caplog.text and "'optim.batch_size'" in caplog.text


def test_augmentation_rotates_about_up_and_mirrors(sample_dataset):
    rng = np.random.default_rng(0)
    w = sample_dataset.clips["S35"]["35_02"][None, :50]
    sk = sample_dataset.skeleton
    many = np.repeat(w, 16, 0)
    out = augment(many, sk, rng, rotate=True, mirror=False)
    np.testing.assert_allclose(out[..., 1], many[..., 1], atol=1e-6)  # y (up) untouched
    np.testing.assert_allclose(sk.bone_lengths(out), sk.bone_lengths(many), atol=1e-5)
    radius = lambda x: np.linalg.norm(x[..., [0, 2]], axis=-1)
    np.testing.assert_allclose(radius(out), radius(many), atol=1e-5)  # a rotation about the vertical
    assert np.abs(out - many).max() > 0.1
    mirrored = augment(w, sk, np.random.default_rng(1), rotate=False, mirror=True)
    flip = augment(np.repeat(w, 64, 0), sk, np.random.default_rng(2), rotate=False)
    perm = sk.mirror_permutation()
    changed = [not np.allclose(f, w[0]) for f in flip]
    assert 10 < sum(changed) < 54  # about half are mirrored
    f = flip[changed.index(True)]
    np.testing.assert_allclose(f[:, perm, 0], -w[0, :, :, 0], atol=1e-6)  # x negated, left<->right swapped
    assert mirrored.shape == w.shape


def test_augmentation_scales_bodies_and_changes_speed(sample_dataset):
    sk = sample_dataset.skeleton
    clip = sample_dataset.clips["S35"]["35_02"]
    frames, speed = 50, 0.3
    long = window_frames(frames, speed)
    many = np.repeat(clip[None, :long], 32, 0)
    # scale only: every bone and every step in proportion, the first frame's root fixed
    scaled = augment(many[:, :frames], sk, np.random.default_rng(0), rotate=False, mirror=False, scale=0.2)
    ratio = sk.bone_lengths(scaled) / sk.bone_lengths(many[:, :frames])
    per_window = ratio.reshape(32, -1)
    np.testing.assert_allclose(per_window, np.broadcast_to(per_window[:, :1], per_window.shape), rtol=1e-4)
    assert 0.8 <= per_window.min() and per_window.max() <= 1.2 and np.ptp(per_window[:, 0]) > 0.1
    np.testing.assert_allclose(scaled[:, 0, 0], many[:, 0, 0], atol=1e-6)
    # speed only: the same path, walked faster or slower; cut to ``frames``; bones untouched
    fast = augment(many, sk, np.random.default_rng(1), rotate=False, mirror=False, speed=speed, frames=frames)
    assert fast.shape == (32, frames, 17, 3)
    np.testing.assert_allclose(fast[:, 0], many[:, 0], atol=1e-6)  # starts where it did
    travelled = lambda x: np.linalg.norm(np.diff(x[:, :, 0], axis=1), axis=-1).sum(1)  # root path length
    rel = travelled(fast) / travelled(many[:, :frames])
    assert rel.min() < 0.9 and rel.max() > 1.1 and 0.6 < rel.min() and rel.max() < 1.45
    # none asked for: the window as it was (the random stream untouched, as before these options)
    same = augment(many[:, :frames], sk, np.random.default_rng(2), rotate=False, mirror=False)
    np.testing.assert_array_equal(same, many[:, :frames])


@pytest.mark.e2e
def test_leave_subjects_out_validation(tmp_path):
    out = tmp_path / "run"
    cfg = tiny_config(tmp_path, out, 10).read_text().replace("validation_fraction: 0.2",
                                                              "validation_subjects: [S07]")
    p = tmp_path / "lso.yaml"
    p.write_text(cfg.replace("optim: {batch_size: 8,", "optim: {scale: 0.1, speed: 0.2, batch_size: 8,"))
    assert main(["train", "--config", str(p)]) == 0
    from edge.model.checkpoint import load_checkpoint

    info = load_checkpoint(out / "model.safetensors").info
    assert info["validation_clips"] == ["S07/07_01"]  # the whole subject, none of the others
    assert info["augment"] == {"rotate": True, "mirror": True, "scale": 0.1, "speed": 0.2}
    bad = tmp_path / "bad.yaml"
    bad.write_text(cfg.replace("validation_subjects: [S07]", "validation_subjects: [S02]"))  # a test subject
    assert main(["train", "--config", str(bad)]) == 2


@pytest.mark.e2e
@pytest.mark.timeout(300)
def test_ddp_two_cpu_ranks_stay_in_step(tmp_path):
    out = tmp_path / "ddp"
    cfg = tiny_config(tmp_path, out, 20)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                        "--master_port", str(29500 + os.getpid() % 1000), "-m", "trainer.cli", "train",
                        "--config", str(cfg)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=280)
    assert r.returncode == 0, r.stderr[-3000:]
    saves = [x for x in log_lines(out) if x.get("event") == "checkpoint"]
    assert len(saves) >= 2 and all("rank_checksum_spread" in x for x in saves)
    assert all(x["rank_checksum_spread"] == 0.0 for x in saves), saves


def test_weight_decay_spares_norms_biases_and_the_positional_embedding():
    import torch

    from edge.model.network import ModelConfig, TransFusion
    from trainer.optim import parameter_groups

    net = TransFusion(ModelConfig(observed=5, horizon=10, dct_rows=8, features=12, width=32, heads=4, depth=3,
                                  ff_width=64, condition_rows=True))
    groups = parameter_groups(net, 0.5)
    assert [g["weight_decay"] for g in groups] == [0.5, 0.0]
    decayed = {id(p) for p in groups[0]["params"]}
    names = {n for n, p in net.named_parameters() if id(p) in decayed}
    linear = {f"{m}.weight" for m, mod in net.named_modules() if isinstance(mod, torch.nn.Linear)}
    assert names == linear  # every linear layer's weight matrix, nothing else
    assert not any("norm" in n or n.endswith(".bias") or "pos_embedding" in n for n in names)
    assert sum(len(g["params"]) for g in groups) == len(list(net.parameters()))  # each parameter exactly once
    # with zero gradients an AdamW step changes a parameter only by its decay
    before = {n: p.detach().clone() for n, p in net.named_parameters()}
    for p in net.parameters():
        p.grad = torch.zeros_like(p)
    torch.optim.AdamW(groups, lr=0.1).step()
    for n, p in net.named_parameters():
        expect = before[n] * (1 - 0.1 * 0.5) if n in names else before[n]
        torch.testing.assert_close(p.detach(), expect, msg=n)


def test_learning_rate_schedules_and_ema():
    import torch

    from trainer.optim import EMA, learning_rate

    assert learning_rate(1.0, 0, 100, "cosine") == 1.0
    assert learning_rate(1.0, 50, 100, "cosine") == pytest.approx(0.5)
    assert learning_rate(1.0, 100, 100, "cosine") == pytest.approx(0.0)
    assert learning_rate(1.0, 4, 100, "cosine", warmup=10) == pytest.approx(0.5 * (1 + np.cos(np.pi * 0.04)) / 2)
    assert learning_rate(1.0, 25, 100, "step", decay=0.5, decay_every=10) == 0.25
    assert learning_rate(2.0, 99, 100, "constant") == 2.0
    net = torch.nn.Linear(2, 2)
    ema = EMA(net)
    assert not any(p.requires_grad for p in ema.model.parameters())
    with torch.no_grad():
        net.weight.add_(1.0)
    start = ema.model.weight.detach().clone()
    ema.update(net, 0.75)
    torch.testing.assert_close(ema.model.weight, start + 0.25 * (net.weight.detach() - start))


def test_device_option():
    import torch

    from edge.typedconfig import ConfigError
    from trainer.optim import pick_device

    assert pick_device("cpu") == torch.device("cpu")
    assert pick_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="t.yaml: key 'run.device': is 'cuda' but torch sees no CUDA device"):
            pick_device("cuda", "t.yaml", "run.device")


@pytest.mark.parametrize("fraction", [0.0, 0.5])
def test_training_never_samples_a_test_subject_with_or_without_validation_clips(fraction):
    """Nothing held out (``validation_fraction: 0``) still means the training subjects only."""
    from trainer.data.dataset import load_dataset
    from trainer.train import split_validation

    dataset = load_dataset(SAMPLE)
    train = dataset.subjects("train")
    assert set(dataset.clips) - set(train), "the sample must have test subjects for this test to mean anything"
    kept, held = split_validation(dataset, train, fraction, 125)
    assert set(kept.clips) <= set(train)
    assert held is None if fraction == 0 else set(held.clips) <= set(train)
    clips = lambda d: {(s, c) for s, v in d.clips.items() for c in v}  # noqa: E731
    assert clips(kept) | (clips(held) if held else set()) == {(s, c) for s in train for c in dataset.clips[s]}
