import numpy as np
import pytest

from edge.typedconfig import ConfigError
from tests.conftest import ROOT
from trainer.config import OptimConfig, load_train_config
from trainer.data.dataset import NOISE_FRAMES, augment, load_dataset

DEMO = ROOT / "edge" / "assets" / "demo_clips.npz"
OBSERVED, FRAMES = 25, 50
OFF = {"rotate": False, "mirror": False}


@pytest.fixture(scope="module")
def demo():
    data = load_dataset(DEMO)
    clip = data.clips["S02"]["02_06"]
    starts = np.arange(0, len(clip) - FRAMES, 7)
    return data.skeleton, clip[starts[:, None] + np.arange(FRAMES)]  # [B, FRAMES, 17, 3]


def unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def bone_vectors(skeleton, x):
    return x[..., 1:, :] - x[..., list(skeleton.parents[1:]), :]


def test_bones_scaled_by_their_own_factor_twins_alike_root_kept(demo):
    sk, w = demo
    out = augment(w, sk, np.random.default_rng(0), bones=0.3, **OFF)
    ratio = sk.bone_lengths(out) / sk.bone_lengths(w)  # [B, N, J - 1]
    np.testing.assert_allclose(ratio, np.broadcast_to(ratio[:, :1], ratio.shape), rtol=1e-4)  # per window
    factor = ratio[:, 0]
    assert 0.7 - 1e-4 <= factor.min() and factor.max() <= 1.3 + 1e-4
    assert np.ptp(factor, axis=1).min() > 0.05 and np.ptp(factor, axis=0).min() > 0.05  # per bone, per window
    twin = sk.mirror_permutation()[1:] - 1  # bone i's twin bone
    assert (twin != np.arange(len(twin))).sum() == 12
    np.testing.assert_allclose(factor, factor[:, twin], rtol=1e-4)
    np.testing.assert_array_equal(out[:, :, 0], w[:, :, 0])  # the root trajectory as it was
    np.testing.assert_allclose(unit(bone_vectors(sk, out)), unit(bone_vectors(sk, w)), atol=1e-4)  # directions


def rotation_of(a, b):
    """The rotation ``R`` with ``b ~ a @ R.T`` (Kabsch), points ``[P, 3]`` about the origin."""
    u, _, vt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(u @ vt))
    return (u @ np.diag([1, 1, d]) @ vt).T


def test_tilt_is_a_rotation_about_a_horizontal_axis_through_the_first_root(demo):
    sk, w = demo
    out = augment(w, sk, np.random.default_rng(1), tilt=20.0, **OFF)
    np.testing.assert_allclose(sk.bone_lengths(out), sk.bone_lengths(w), atol=1e-5)
    np.testing.assert_allclose(out[:, 0, 0], w[:, 0, 0], atol=1e-6)
    up = sk.up_index
    angles = []
    for a, b in zip(w, out):
        root = a[0, 0]
        R = rotation_of((a - root).reshape(-1, 3), (b - root).reshape(-1, 3))
        np.testing.assert_allclose((a - root) @ R.T + root, b, atol=1e-5)  # rigid about the first root
        axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
        assert abs(unit(axis)[up]) < 1e-3  # a horizontal axis
        angles.append(np.degrees(np.arccos(np.clip(R[up, up], -1, 1))))  # how far the up axis moved
    angles = np.array(angles)
    assert angles.max() <= 20.0 + 1e-3 and angles.max() > 12.0 and np.median(angles) > 4.0
    assert np.abs(out[..., up] - w[..., up]).max() > 0.1  # the up coordinates change


def test_observation_noise_only_on_observed_frames_smoothed_with_its_sigma(demo):
    sk, w = demo
    many = np.repeat(w, 4, 0)
    out = augment(many, sk, np.random.default_rng(2), observation_noise=0.02, observed=OBSERVED, **OFF)
    np.testing.assert_array_equal(out[:, OBSERVED:], many[:, OBSERVED:])  # the future stays clean
    e = (out - many)[:, :OBSERVED].astype(np.float64)
    per_frame = e.std(axis=(0, 2, 3))
    np.testing.assert_allclose(per_frame, 0.02, rtol=0.08)  # that sigma at every observed frame
    lag1 = (e[:, 1:] * e[:, :-1]).mean() / e.var()
    assert abs(lag1 - np.exp(-1 / NOISE_FRAMES)) < 0.03  # smoothed in time, not white
    assert abs(e.mean()) < 1e-3


def test_dropped_joint_coasts_at_its_last_velocity(demo):
    sk, w = demo
    out = augment(w, sk, np.random.default_rng(3), drop_joints=0.99, observed=OBSERVED, **OFF)
    np.testing.assert_array_equal(out[:, OBSERVED:], w[:, OBSERVED:])
    changed = (out != w).any(axis=-1)  # [B, N, J]
    assert changed.any(axis=(1, 2)).mean() > 0.9
    ns = []
    for i in np.flatnonzero(changed.any(axis=(1, 2))):
        frames, joints = np.nonzero(changed[i])
        assert len(set(joints)) == 1 and joints[0] != 0  # one non-root joint
        j, first = joints[0], frames.min()
        n = OBSERVED - first
        assert 1 <= n <= OBSERVED // 2
        np.testing.assert_array_equal(frames, np.arange(first, OBSERVED))  # its last n observed frames
        last, velocity = w[i, first - 1, j], w[i, first - 1, j] - w[i, first - 2, j]
        k = np.arange(1, n + 1)[:, None]
        np.testing.assert_allclose(out[i, first:OBSERVED, j], last + k * velocity, atol=1e-6)
        ns.append(n)
    assert len(set(ns)) > 5
    some = augment(np.repeat(w, 4, 0), sk, np.random.default_rng(4), drop_joints=0.3, observed=OBSERVED, **OFF)
    share = (some != np.repeat(w, 4, 0)).any(axis=(1, 2, 3)).mean()
    assert 0.2 < share < 0.4


def test_the_other_lab_augmentations_off_change_nothing_and_draw_after_the_basic_ones(demo):
    sk, w = demo
    basic = {"scale": 0.1, "speed": 0.2, "frames": 40}
    rng_a, rng_b = np.random.default_rng(5), np.random.default_rng(5)
    a = augment(w, sk, rng_a, **basic)
    b = augment(w, sk, rng_b, **basic, bones=0.0, tilt=0.0, observation_noise=0.0, drop_joints=0.0, observed=20)
    np.testing.assert_array_equal(a, b)
    assert rng_a.random() == rng_b.random()  # the random stream where it was
    # switched on, the basic augmentations still draw first: the same speeds, sizes, mirrors and rotations
    bones = augment(w, sk, np.random.default_rng(5), **basic, bones=0.2)
    np.testing.assert_array_equal(bones[:, :, 0], a[:, :, 0])
    tilted = augment(w, sk, np.random.default_rng(5), **basic, tilt=10.0)
    np.testing.assert_allclose(tilted[:, 0, 0], a[:, 0, 0], atol=1e-6)
    noisy = augment(w, sk, np.random.default_rng(5), **basic, observation_noise=0.01, drop_joints=0.5, observed=20)
    np.testing.assert_array_equal(noisy[:, 20:], a[:, 20:])
    with pytest.raises(ValueError, match="observed"):
        augment(w, sk, np.random.default_rng(5), drop_joints=0.5)


def test_checkpoint_record_lists_the_keys_switched_on():
    assert OptimConfig().augmentation() == {"rotate": True, "mirror": True, "scale": 0.0, "speed": 0.0}
    on = OptimConfig(bones=0.2, tilt=5.0, observation_noise=0.01, drop_joints=0.1).augmentation()
    assert on == {"rotate": True, "mirror": True, "scale": 0.0, "speed": 0.0, "bones": 0.2, "tilt": 5.0,
                  "observation_noise": 0.01, "drop_joints": 0.1}


@pytest.mark.parametrize("key,value", [("bones", 0.5), ("bones", -0.1), ("tilt", 31), ("tilt", -1),
                                       ("observation_noise", 0.06), ("drop_joints", 1.0), ("drop_joints", -0.2)])
def test_bad_augmentation_names_key_and_file(tmp_path, key, value):
    p = tmp_path / "aug.yaml"
    p.write_text(f"optim: {{{key}: {value}}}\n")
    with pytest.raises(ConfigError) as err:
        load_train_config(p)
    assert f"optim.{key}" in str(err.value) and "aug.yaml" in str(err.value)


@pytest.mark.e2e
def test_training_with_every_augmentation_records_them(tmp_path):
    from edge.model.checkpoint import load_checkpoint
    from edge.typedconfig import from_dict
    from trainer.config import TrainConfig
    from trainer.train import train

    augmentations = {"bones": 0.3, "tilt": 10.0, "observation_noise": 0.02, "drop_joints": 0.5}
    cfg = from_dict(TrainConfig, {
        "data": {"path": str(DEMO), "train_subjects": ["S02"], "validation_fraction": 0.0},
        "model": {"width": 32, "heads": 4, "depth": 3, "ff_width": 64, "dropout": 0.0, "normalise": "features"},
        "optim": {"batch_size": 8, "iterations": 10, "speed": 0.1} | augmentations,
        "run": {"out": str(tmp_path / "run"), "log_every": 10, "checkpoint_every": 1000, "threads": 1},
    })
    info = load_checkpoint(train(cfg)).info
    assert info["augment"] == {"rotate": True, "mirror": True, "scale": 0.0, "speed": 0.1} | augmentations
