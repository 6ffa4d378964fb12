"""``model.proportions: canonical``: every window the model sees retargeted to the training data's median bones,
the hypotheses given the person's own bones after sampling."""

import dataclasses
import json

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from edge.model.checkpoint import Checkpoint, CheckpointError, load_checkpoint, save_checkpoint
from edge.model.motion import Normalisation, Skeleton, retarget
from edge.model.network import ModelConfig, TransFusion
from edge.model.predictor import MotionPredictor, SamplingConfig
from tests.conftest import SAMPLE, SHIPPED_CHECKPOINT
from trainer.cli import main

SKELETON = Skeleton(("Hip", "RHip", "LHip", "Spine", "Neck"), (-1, 0, 0, 0, 3))
CANONICAL = np.array([0.12, 0.12, 0.35, 0.2], np.float32)
PERSON = np.array([0.1, 0.1, 0.3, 0.15], np.float32)
OTHER = np.array([0.06, 0.06, 0.33, 0.08], np.float32)  # narrower hips, shorter neck


def directions(positions: np.ndarray) -> np.ndarray:
    bones = positions[..., 1:, :] - positions[..., list(SKELETON.parents[1:]), :]
    return bones / np.linalg.norm(bones, axis=-1, keepdims=True)


def motion(frames: int, lengths=PERSON, seed: int = 0) -> np.ndarray:
    """``[2, frames, J, 3]``: two people walking and swaying, every frame with bones ``lengths``."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames, dtype=np.float32)[None, :, None, None] / 50.0
    base = rng.normal(0, 0.3, (2, 1, SKELETON.joints, 3)).astype(np.float32)
    sway = 0.05 * np.sin(2 * np.pi * rng.uniform(0.5, 2.0, (2, 1, SKELETON.joints, 3)) * t)
    walk = np.zeros_like(base)
    walk[..., 0] = 0.8
    x = (base + sway + walk * t).astype(np.float32)
    return retarget(torch.from_numpy(x), torch.from_numpy(lengths), SKELETON.parents).numpy()


def checkpoint(lengths=CANONICAL, heading: str = "canonical") -> Checkpoint:
    cfg = ModelConfig(observed=5, horizon=10, dct_rows=8, features=15, width=32, heads=4, depth=3, ff_width=64,
                      dropout=0.0)
    torch.manual_seed(0)
    net = TransFusion(cfg)
    net.motion_out.weight.data.normal_(std=0.1)  # not the zero output a new network gives
    return Checkpoint(cfg, SKELETON, 50.0, "global", Normalisation.identity(15), net.state_dict(), {}, heading,
                      bone_lengths=lengths)


def test_retarget_keeps_the_root_and_every_bones_direction():
    x = torch.randn(3, 7, SKELETON.joints, 3)
    y = retarget(x, torch.from_numpy(OTHER), SKELETON.parents)
    assert y.shape == x.shape and torch.equal(y[..., 0, :], x[..., 0, :])
    np.testing.assert_allclose(SKELETON.bone_lengths(y.numpy()), np.broadcast_to(OTHER, (3, 7, 4)), atol=1e-6)
    np.testing.assert_allclose(directions(y.numpy()), directions(x.numpy()), atol=1e-5)
    per_window = retarget(x, torch.from_numpy(np.stack([PERSON, OTHER, CANONICAL]))[:, None], SKELETON.parents)
    np.testing.assert_allclose(SKELETON.bone_lengths(per_window[1].numpy()), np.broadcast_to(OTHER, (7, 4)), atol=1e-6)


def test_the_training_windows_of_two_people_become_one_in_canonical_proportions():
    from trainer.train import BatchMaker

    cfg = checkpoint().model
    a, b = motion(15), motion(15, OTHER)
    maker = lambda lengths: BatchMaker(cfg, "global", Normalisation.identity(15), "canonical", SKELETON,
                                       lengths=lengths)
    np.testing.assert_allclose(maker(CANONICAL).features(a), maker(CANONICAL).features(b), atol=1e-5)
    assert not np.allclose(maker(None).features(a), maker(None).features(b), atol=1e-2)


def test_hypotheses_keep_the_persons_bones_and_continue_their_last_pose():
    obs = motion(5)
    for keep_bones in (True, False):  # canonical proportions give the person's bones either way
        p = MotionPredictor(checkpoint(), SamplingConfig(ddim_steps=3, anchor_frames=4, keep_bones=keep_bones))
        hyps = p.predict(obs, 3, torch.Generator().manual_seed(1))  # [B, K, F, J, 3]
        np.testing.assert_allclose(SKELETON.bone_lengths(hyps[:, :, 4:]), np.broadcast_to(PERSON, (2, 3, 6, 4)),
                                   atol=1e-5)  # after the start's fade
        start = 2 * obs[:, -1] - obs[:, -2]  # the constant-velocity step from the last observed pose
        np.testing.assert_allclose(hyps[:, :, 0], np.broadcast_to(start[:, None], hyps[:, :, 0].shape), atol=1e-5)
        free = MotionPredictor(checkpoint(), SamplingConfig(ddim_steps=3, anchor_frames=0, keep_bones=keep_bones))
        free = free.predict(obs, 3, torch.Generator().manual_seed(1))
        fade = (1 - np.arange(4) / 4)[:, None, None]
        free[:, :, :4] += (start[:, None] - free[:, :, 0])[:, :, None] * fade  # what the start's fade adds
        np.testing.assert_allclose(hyps, free, atol=1e-5)
    own = MotionPredictor(checkpoint(None), SamplingConfig(ddim_steps=3, anchor_frames=4, keep_bones=False))
    hyps = own.predict(obs, 3, torch.Generator().manual_seed(1))
    assert not np.allclose(SKELETON.bone_lengths(hyps[:, :, 4:]), PERSON, atol=1e-2)  # the network's bones


@pytest.mark.parametrize("heading", ["none", "canonical"])
def test_hypotheses_depend_on_the_persons_proportions_only_through_their_bones(heading):
    """The same motion with other bones: the same hypotheses, retargeted to those bones (also when warm started
    from each person's previous hypotheses)."""
    sampling = SamplingConfig(ddim_steps=3, anchor_frames=0, warm_start_step=400)
    a, b = motion(6), motion(6, OTHER)
    for lengths in (CANONICAL, None):
        p = MotionPredictor(checkpoint(lengths, heading), sampling)
        ha, hb = (p.predict(x[:, :5], 3, torch.Generator().manual_seed(1)) for x in (a, b))
        wa, wb = (p.predict(x[:, 1:], 3, torch.Generator().manual_seed(2), previous=h, shift=1)
                  for x, h in ((a, ha), (b, hb)))
        for x, y in ((ha, hb), (wa, wb)):
            same = np.allclose(retarget(torch.from_numpy(x), torch.from_numpy(OTHER), SKELETON.parents).numpy(), y,
                               atol=1e-4)
            assert same == (lengths is not None)
        cold = p.predict(a[:, 1:], 3, torch.Generator().manual_seed(2))
        assert not np.allclose(cold, wa, atol=1e-3)  # the warm start is in play


def test_canonical_checkpoint_round_trip_and_an_existing_checkpoint_loads_as_own(tmp_path):
    path = tmp_path / "c.safetensors"
    save_checkpoint(path, checkpoint())
    back = load_checkpoint(path)
    assert back.proportions == "canonical" and np.array_equal(back.bone_lengths, CANONICAL)
    save_checkpoint(path, checkpoint(None))
    assert load_checkpoint(path).proportions == "own" and load_checkpoint(path).bone_lengths is None
    older = SHIPPED_CHECKPOINT.with_name("transfusion-cmu-1block.safetensors")  # trained with its own proportions
    with safe_open(str(older), framework="pt") as f:
        assert "proportions" not in f.metadata()  # written before the option: loads as own
    old = load_checkpoint(older)
    assert old.proportions == "own" and old.bone_lengths is None
    shipped = load_checkpoint(SHIPPED_CHECKPOINT)  # the edge default retargets to the training data's bones
    assert shipped.proportions == "canonical" and shipped.bone_lengths.shape == (16,)


@pytest.mark.parametrize("change, message", [
    (lambda t, m: m.update(proportions="mine"), "proportions 'mine' not one of"),
    (lambda t, m: t.pop("proportions.bone_lengths"), "no tensor proportions.bone_lengths"),
    (lambda t, m: t.update({"proportions.bone_lengths": torch.ones(3)}), "must be 4 finite lengths"),
    (lambda t, m: t.update({"proportions.bone_lengths": torch.tensor([0.1, np.nan, 0.1, 0.1])}), "finite lengths"),
])
def test_bad_proportions_in_a_checkpoint_fail_clearly(tmp_path, change, message):
    path = tmp_path / "c.safetensors"
    save_checkpoint(path, checkpoint())
    tensors = load_file(str(path))
    with safe_open(str(path), framework="pt") as f:
        meta = dict(f.metadata())
    change(tensors, meta)
    save_file(tensors, str(path), metadata=meta)
    with pytest.raises(CheckpointError, match=message) as exc:
        load_checkpoint(path)
    assert str(path) in str(exc.value)


def test_an_unknown_proportions_setting_names_the_file_and_key(tmp_path, caplog):
    p = tmp_path / "bad.yaml"
    p.write_text("model: {proportions: mine}\n")
    assert main(["train", "--config", str(p)]) == 2
    assert "bad.yaml" in caplog.text and "'model.proportions'" in caplog.text and "'canonical'" in caplog.text


def _config(tmp_path, name: str, proportions: str, init_from=None) -> str:
    p = tmp_path / f"{name}.yaml"
    p.write_text(f"""
data: {{path: {SAMPLE}, validation_subjects: [S07]}}
model: {{width: 32, heads: 4, depth: 3, ff_width: 64, dropout: 0.0, prediction: x0, coordinates: global,
         normalise: dct, heading: canonical, proportions: {proportions}}}
optim: {{batch_size: 8, iterations: 6, scale: 0.1}}
sampling: {{ddim_steps: 3}}
run: {{out: {tmp_path / name}, init_from: {init_from or 'null'}, log_every: 3, checkpoint_every: 1000, threads: 1}}
""")
    return str(p)


@pytest.fixture(scope="module")
def canonical_checkpoint(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("canonical")
    assert main(["train", "--config", _config(tmp, "run", "canonical")]) == 0
    return tmp, tmp / "run" / "model.safetensors"


@pytest.mark.e2e
def test_a_canonical_checkpoint_stores_the_training_datas_median_bones(canonical_checkpoint):
    from trainer.data.dataset import load_dataset

    ckpt = load_checkpoint(canonical_checkpoint[1])
    data = load_dataset(SAMPLE)
    frames = ckpt.model.frames
    training = [s for s in data.subjects("train") if s != "S07"]  # S07 validates
    clips = [c for s in training for c in data.clips[s].values() if len(c) >= frames]
    assert 0 < len(clips) < sum(len(data.clips[s]) for s in training)  # a clip too short is not drawn
    medians = np.median(data.skeleton.bone_lengths(np.concatenate(clips)), axis=0)
    assert ckpt.proportions == "canonical"
    np.testing.assert_allclose(ckpt.bone_lengths, medians, rtol=1e-6)
    assert ckpt.info["config_values"]["model"]["proportions"] == "canonical"


@pytest.mark.e2e
def test_eval_the_runtime_and_a_fine_tune_take_a_canonical_checkpoint(canonical_checkpoint, caplog):
    from edge.runtime.host import ModelHost
    from edge.runtime.model_spec import InProcessModel, ModelSpec

    tmp, path = canonical_checkpoint
    assert main(["eval", "--checkpoint", str(path), "--data", str(SAMPLE), "--samples", "3", "--ddim-steps", "2",
                 "--no-progress", "--json", str(tmp / "eval.json")]) == 0
    assert np.isfinite(json.loads((tmp / "eval.json").read_text())["model"]["ADE"])
    ckpt = load_checkpoint(path)
    spec = ModelSpec(ckpt, SamplingConfig.for_checkpoint(ckpt, ddim_steps=2), seed=7)
    window = np.load(SAMPLE, allow_pickle=True)["positions_3d"].item()["S35"]["35_02"][None, :ckpt.model.observed]
    host = ModelHost(1)
    try:
        hosted, local = host.load(spec), InProcessModel(spec)
        a, b = hosted(window, 4), local(window, 4)
    finally:
        host.close()
    np.testing.assert_allclose(a[0], b[0], atol=1e-5)
    own = InProcessModel(ModelSpec(dataclasses.replace(ckpt, bone_lengths=None), spec.sampling, 7))
    assert not np.allclose(own(window, 4)[0], b[0], atol=1e-4)  # the canonical bones were in play in the process
    assert main(["train", "--config", _config(tmp, "tune", "own", init_from=path)]) == 2
    assert "'run.init_from'" in caplog.text and "proportions 'canonical', not 'own'" in caplog.text
