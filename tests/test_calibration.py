"""The envelope a planner can trust: split-conformal calibration, its online adaptation, the continuation
of the observed motion and the person's bones, and `trainer calibrate` / `trainer eval` on a real model."""

import json
import logging

import numpy as np
import pytest
import torch

from edge.pipeline.envelope import Envelope
from edge.model.calibration import (JOINT_SPEED, SPEED_WEIGHT, Calibration, conformal_quantile, motion_term,
                                     person_weights, scores, spread)
from edge.model.checkpoint import load_checkpoint, save_checkpoint
from edge.model.motion import Skeleton, anchor_start, keep_bone_lengths
from tests.conftest import SAMPLE
from trainer.cli import main

PARENTS = (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 9, 8, 11, 12, 8, 14, 15)


def synthetic(rng, windows, frames=6, joints=4, k=20, sigma=None):
    """Hypotheses and truths from one distribution: per frame a different, growing spread."""
    sigma = np.linspace(0.05, 0.3, frames)[None, None, :, None, None] if sigma is None else sigma
    centre = rng.normal(0, 1, (windows, 1, frames, joints, 3))
    hyps = centre + sigma * rng.normal(0, 1, (windows, k, frames, joints, 3))
    truth = centre[:, 0] + sigma[:, 0] * rng.normal(0, 1, (windows, frames, joints, 3))
    return hyps.astype(np.float32), truth.astype(np.float32)


def fit(hyps, truth, coverage=0.9, floor=0.02):
    mean, s = spread(hyps)
    model = scores(mean, s, truth, floor)
    zero = scores(np.zeros_like(truth), np.zeros(truth.shape[:-1], np.float32), truth, floor)
    return Calibration.fit(model, zero, coverage, floor, {"data": "synthetic"})


def test_conformal_quantile_is_the_finite_sample_one():
    values = np.arange(1, 11, dtype=float)[:, None]  # n = 10 scores 1..10
    assert conformal_quantile(values, 0.9, 10)[0] == 10  # ceil(11 * 0.9) / 10 = 1.0: the largest
    assert conformal_quantile(values, 0.8, 10)[0] == 9  # ceil(8.8) = 9 -> the 9th smallest
    assert conformal_quantile(values, 0.5, 10)[0] == 6


@pytest.mark.parametrize("mode", ["joint", "body"])
def test_a_fitted_envelope_holds_the_truth_with_the_stated_probability(mode):
    rng = np.random.default_rng(0)
    cal = fit(*synthetic(rng, 2000))
    hyps, truth = synthetic(rng, 4000)
    mean, s = spread(hyps)
    inside = np.linalg.norm(truth - mean, axis=-1) <= cal.radius(s, mode)  # [W, F, J]
    covered = inside.all(-1) if mode == "body" else inside
    per_frame = covered.reshape(len(covered), covered.shape[1], -1).mean((0, 2))
    assert np.all(per_frame >= 0.88) and np.all(per_frame <= 0.93), per_frame
    raw = (np.linalg.norm(truth - mean, axis=-1) <= s).mean()  # the hypotheses' own 90% radius ...
    assert raw < 0.85  # ... does not hold the truth 90% of the time (the truth is one more draw, plus the mean's error)
    if mode == "joint":  # the model's radius beats a ball around a wrong guess (zero) calibrated the same way
        assert cal.radius(s, mode).mean() < cal.zero_velocity_radius(mode).mean()


def test_a_calibration_round_trips_and_a_broken_one_is_refused():
    cal = fit(*synthetic(np.random.default_rng(1), 200))
    back = Calibration.from_dict(json.loads(json.dumps(cal.to_dict())), frames=6)
    assert back == cal
    bad = cal.to_dict() | {"joint": [1.0] * 5}
    with pytest.raises(ValueError, match="joint must be 6 positive"):
        Calibration.from_dict(bad, frames=6)
    with pytest.raises(ValueError, match="missing or malformed"):
        Calibration.from_dict({"coverage": 0.9}, frames=6)


def moving(rng, windows, speeds, frames=6, joints=4, k=20, observed=6):
    """People moving at ``speeds`` (metres per frame, drawn per window) whose future departs from the
    hypotheses' mean by more the faster they move, while the hypotheses' spread does not say so (a model
    over-confident on fast motion). Returns (observed, hypotheses, truth)."""
    v = rng.uniform(*speeds, windows)[:, None, None, None]
    direction = rng.normal(0, 1, (windows, 1, joints, 3))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    seen = v * direction * np.arange(observed)[None, :, None, None]  # [W, H, J, 3], the same speed throughout
    centre = rng.normal(0, 1, (windows, 1, frames, joints, 3))
    hyps = centre + 1e-4 * rng.normal(0, 1, (windows, k, frames, joints, 3))  # sure of itself
    sd = 0.5 * v * np.arange(1, frames + 1)[None, :, None, None]  # [W, F, 1, 1]
    truth = centre[:, 0] + sd * rng.normal(0, 1, (windows, frames, joints, 3))
    return seen.astype(np.float32), hyps.astype(np.float32), truth.astype(np.float32)


def test_the_motion_term_carries_the_guarantee_from_slow_people_to_fast_ones():
    rng = np.random.default_rng(3)
    seen, hyps, truth = moving(rng, 2000, (0.01, 0.02))  # calibrated on slow people
    mean, s = spread(hyps)
    motion = motion_term(seen, 6, 0.5)
    assert motion.shape == (2000, 6) and np.allclose(motion[:, 2] / motion[:, 0], 3.0)  # grows with the frames ahead
    zero = np.zeros(truth.shape[:-1], np.float32)
    floor = 1e-4
    plain = Calibration.fit(scores(mean, s, truth, floor), scores(mean, zero, truth, floor), 0.9, floor, {})
    moved = Calibration.fit(scores(mean, s, truth, floor, motion), scores(mean, zero, truth, floor, motion), 0.9,
                            floor, {}, speed_weight=0.5)
    seen, hyps, truth = moving(rng, 2000, (0.04, 0.08))  # judged on people four times as fast
    mean, s = spread(hyps)
    dist = np.linalg.norm(truth - mean, axis=-1)
    plain_cover = (dist <= plain.radius(s, observed=seen)).mean((0, 2))
    moved_cover = (dist <= moved.radius(s, observed=seen)).mean((0, 2))
    assert plain_cover.max() < 0.6, plain_cover  # the spread alone does not know the person got faster
    assert np.all(moved_cover >= 0.85) and np.all(moved_cover <= 0.95), moved_cover
    assert moved.radius(s).shape == s.shape  # without the observed window: no motion term (as before it existed)
    env = Envelope(moved, frames=6)  # the edge's envelope passes the observed windows on
    assert np.allclose(env(hyps[:50], seen[:50])[1], moved.radius(s[:50], observed=seen[:50]))
    assert np.all(env(hyps[:50], seen[:50])[1] > env(hyps[:50])[1])
    back = Calibration.from_dict(json.loads(json.dumps(moved.to_dict())), frames=6)
    assert back == moved and back.speed_weight == 0.5
    legacy = {k: v for k, v in moved.to_dict().items() if k not in ("speed_weight", "speed_frames")}
    assert Calibration.from_dict(legacy, frames=6).speed_weight == 0.0  # calibrated before the term: none
    with pytest.raises(ValueError, match="speed_weight"):
        Calibration.from_dict(moved.to_dict() | {"speed_weight": float("nan")}, frames=6)


def test_a_joints_own_speed_widens_its_own_ball_where_the_mean_speed_would_not():
    """One joint (a hand) moves and errs with its speed, the others stand: the mean joint speed spreads
    the hand's motion over every joint (the hand under-covered, the feet over-covered); its own speed
    (``joint_speed`` 1) covers each joint alike, and the zero-velocity ball follows the same rule."""
    rng = np.random.default_rng(4)

    def people(n):
        v = rng.uniform(0.01, 0.08, n)[:, None, None]
        seen = np.zeros((n, 6, 4, 3), np.float32)
        seen[:, :, 0, 0] = v[:, :, 0] * np.arange(6)  # joint 0 moves along x, the others stand
        hyps = 1e-4 * rng.normal(0, 1, (n, 20, 6, 4, 3)).astype(np.float32)
        sd = np.zeros((n, 6, 4, 1), np.float32)
        sd[:, :, 0, 0] = 0.5 * v[:, :, 0] * np.arange(1, 7)
        return seen, hyps, (sd * rng.normal(0, 1, (n, 6, 4, 3)) + 0.005 * rng.normal(0, 1, (n, 6, 4, 3)))

    floor = 0.01
    seen, hyps, truth = people(3000)
    mean, s = spread(hyps)
    zero = np.zeros(truth.shape[:-1], np.float32)
    cals = {}
    for share in (0.0, 1.0):
        motion = motion_term(seen, 6, 1.0, joint_speed=share)
        assert motion.shape == ((3000, 6) if share == 0 else (3000, 6, 4))
        cals[share] = Calibration.fit(scores(mean, s, truth, floor, motion), scores(mean, zero, truth, floor, motion),
                                      0.9, floor, {}, speed_weight=1.0, joint_speed=share)
    seen, hyps, truth = people(3000)
    mean, s = spread(hyps)
    dist = np.linalg.norm(truth - mean, axis=-1)
    cover = {share: (dist <= cal.radius(s, observed=seen)).mean((0, 1)) for share, cal in cals.items()}  # per joint
    assert cover[0.0][0] < 0.8 and cover[0.0][1:].min() > 0.95, cover[0.0]  # the hand short, the feet more than enough
    assert np.all(np.abs(cover[1.0] - 0.9) < 0.04), cover[1.0]
    still = cals[1.0].zero_velocity_radius("joint", seen)
    assert still.shape == (3000, 6, 4) and np.all(still[..., 0] > still[..., 1])  # the moving joint's ball is wider
    back = Calibration.from_dict(json.loads(json.dumps(cals[1.0].to_dict())), frames=6)
    assert back == cals[1.0] and back.joint_speed == 1.0
    assert Calibration.from_dict({k: v for k, v in cals[0.0].to_dict().items() if k != "joint_speed"},
                                 frames=6).joint_speed == 0.0  # calibrated before the option: the mean speed
    with pytest.raises(ValueError, match="joint_speed"):
        Calibration.from_dict(cals[1.0].to_dict() | {"joint_speed": 1.5}, frames=6)


@pytest.mark.parametrize("start", [0.5, 2.0])
def test_online_recalibration_brings_coverage_to_the_target_from_a_wrong_start(start):
    rng = np.random.default_rng(2)
    cal = fit(*synthetic(rng, 2000))
    # the cell is not the calibration data: everything moves 1.5 times as much
    sigma = 1.5 * np.linspace(0.05, 0.3, 6)[None, None, :, None, None]
    env = Envelope(cal, frames=6, rate=0.03, initial_scale=start)
    covered = []
    for _ in range(3000):
        hyps, truth = synthetic(rng, 1, sigma=sigma)
        mean, radius = env(hyps)
        inside = env.inside(mean[0], radius[0], truth[0])
        env.update(env.miss(inside))
        covered.append(inside.mean())
    assert abs(np.mean(covered[-1500:]) - 0.9) < 0.02, np.mean(covered[-1500:])
    fixed = Envelope(cal, frames=6, online=False, initial_scale=start)
    hyps, truth = synthetic(rng, 500, sigma=sigma)
    mean, radius = fixed(hyps)
    assert abs((np.linalg.norm(truth - mean, axis=-1) <= radius).mean() - 0.9) > 0.05  # without it: off target


def test_an_uncalibrated_envelope_is_the_hypotheses_spread_and_says_so():
    env = Envelope(None, frames=6)
    hyps, _ = synthetic(np.random.default_rng(3), 2)
    mean, radius = env(hyps)
    np.testing.assert_allclose(radius, spread(hyps)[1])
    assert env.guarantee.startswith("hypotheses") and not env.online
    env.update(np.ones(6))  # no adaptation without a calibration
    assert np.all(env.multiplier() == 1.0)


def _joint_major(x: np.ndarray) -> torch.Tensor:
    """``[..., J, 3]`` -> ``[J, 3, ...]`` (a copy), the layout the predictor's continuation and bones work in."""
    return torch.from_numpy(np.moveaxis(x, (-2, -1), (0, 1)).copy())


def _joints_last(x: torch.Tensor) -> np.ndarray:
    return np.moveaxis(x.numpy(), (0, 1), (-2, -1))


def test_hypotheses_continue_from_the_current_pose_and_velocity():
    rng = np.random.default_rng(4)
    observed = np.cumsum(rng.normal(0, 0.01, (2, 25, 17, 3)), axis=1).astype(np.float32)
    hyps = rng.normal(0, 0.3, (2, 5, 100, 17, 3)).astype(np.float32)
    out = _joints_last(anchor_start(_joint_major(hyps), torch.from_numpy(observed), frames=20))
    np.testing.assert_allclose(out[:, :, 0], np.broadcast_to(2 * observed[:, None, -1] - observed[:, None, -2],
                                                             out[:, :, 0].shape), atol=1e-6)
    np.testing.assert_array_equal(out[:, :, 20:], hyps[:, :, 20:])  # the correction has faded out
    weight = 1 - np.arange(20, dtype=np.float32) / 20  # ... linearly, from all of the first frame's offset
    offset = (2 * observed[:, -1] - observed[:, -2])[:, None] - hyps[:, :, 0]
    np.testing.assert_allclose(out[:, :, :20], hyps[:, :, :20] + offset[:, :, None] * weight[:, None, None],
                               atol=1e-6)
    unchanged = _joint_major(hyps)
    assert anchor_start(unchanged, torch.from_numpy(observed), frames=0) is unchanged
    np.testing.assert_array_equal(_joints_last(unchanged), hyps)


def test_hypotheses_keep_the_persons_bones():
    sk = Skeleton(tuple(f"j{i}" for i in range(17)), PARENTS)
    rng = np.random.default_rng(5)
    pose = rng.normal(0, 0.3, (17, 3)).astype(np.float32)
    lengths = sk.bone_lengths(pose)
    stretched = pose * rng.uniform(0.8, 1.2, (3, 4, 1, 1)).astype(np.float32)  # [3, 4, J, 3] limbs too long/short
    out = _joints_last(keep_bone_lengths(_joint_major(stretched), torch.from_numpy(lengths)[:, None, None], PARENTS))
    np.testing.assert_allclose(sk.bone_lengths(out), np.broadcast_to(lengths, (3, 4, 16)), rtol=1e-4)
    np.testing.assert_array_equal(out[..., 0, :], stretched[..., 0, :])  # the root stays
    child, parent = np.arange(1, 17), np.asarray(PARENTS[1:])
    before = stretched[..., child, :] - stretched[..., parent, :]
    after = out[..., child, :] - out[..., parent, :]
    cos = (before * after).sum(-1) / np.linalg.norm(before, axis=-1) / np.linalg.norm(after, axis=-1)
    assert cos.min() > 0.9999  # every bone points where it pointed


def test_trainer_calibrate_stores_the_envelope_and_eval_reports_its_coverage(tiny_checkpoint, tmp_path):
    out = tmp_path / "calibrated.safetensors"
    assert main(["calibrate", "--checkpoint", str(tiny_checkpoint), "--data", str(SAMPLE), "--subjects", "S01",
                 "--samples", "8", "--stride", "25", "--out", str(out)]) == 0
    ckpt = load_checkpoint(out)
    cal = ckpt.info["calibration"]
    assert cal["fitted_on"]["subjects"] == ["S01"] and cal["fitted_on"]["windows"] > 10
    assert cal["speed_weight"] == SPEED_WEIGHT == 1.0  # the motion term is on by default
    assert len(cal["joint"]) == ckpt.model.horizon and cal["coverage"] == 0.9
    assert "calibration" not in load_checkpoint(tiny_checkpoint).info  # --out leaves the original alone
    result = tmp_path / "eval.json"
    assert main(["eval", "--checkpoint", str(out), "--data", str(SAMPLE), "--samples", "8", "--ddim-steps", "3",
                 "--no-progress", "--json", str(result), "--plots", str(tmp_path / "plots")]) == 0
    r = json.loads(result.read_text())
    assert (tmp_path / "plots" / "envelope_vs_horizon.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    i = int(round(1.0 * ckpt.rate)) - 1  # the curves at 1 s are the table's figures at 1 s
    assert r["curves"]["coverage_joint_model"][i] == pytest.approx(r["model"]["coverage@1s"])
    assert r["curves"]["radius_body_zero_velocity"][i] == pytest.approx(r["baseline"]["radius-body@1s"])
    for part in ("model", "baseline"):
        for s in ("0.5s", "1s", "1.5s", "2s"):
            assert 0.0 <= r[part][f"coverage@{s}"] <= 1.0 and r[part][f"radius@{s}"] > 0
            assert 0.0 <= r[part][f"coverage-body@{s}"] <= 1.0 and r[part][f"radius-body@{s}"] > 0
    assert r["config"]["calibrated"] is True
    assert main(["calibrate", "--checkpoint", str(out), "--data", str(SAMPLE), "--subjects", "validation"]) == 2
    # each joint's own speed: stored, and eval's zero-velocity ball is then one per joint
    own = tmp_path / "own-speed.safetensors"
    assert main(["calibrate", "--checkpoint", str(tiny_checkpoint), "--data", str(SAMPLE), "--subjects", "S01",
                 "--samples", "8", "--stride", "25", "--joint-speed", "1", "--out", str(own)]) == 0
    assert load_checkpoint(own).info["calibration"]["joint_speed"] == 1.0 and cal["joint_speed"] == JOINT_SPEED
    assert main(["eval", "--checkpoint", str(own), "--data", str(SAMPLE), "--samples", "8", "--ddim-steps", "3",
                 "--no-progress", "--max-windows", "8", "--json", str(result)]) == 0
    assert 0.0 <= json.loads(result.read_text())["baseline"]["coverage@1s"] <= 1.0
    assert main(["calibrate", "--checkpoint", str(tiny_checkpoint), "--data", str(SAMPLE), "--subjects", "S01",
                 "--joint-speed", "2", "--out", str(own)]) == 2


def test_weighing_every_person_alike_is_the_quantile_of_the_people_mixed_evenly():
    rng = np.random.default_rng(3)
    many, few = rng.uniform(0, 1, 4000), rng.uniform(2, 3, 400)  # one person of many windows, one of few
    values = np.concatenate([many, few])[:, None]
    people = np.array(["A"] * len(many) + ["B"] * len(few))
    w, n = person_weights(people)
    assert w[:len(many)].sum() == pytest.approx(w[len(many):].sum())  # each person weighs alike
    assert len(few) < n < len(values)  # the effective number of windows is between the two
    q = conformal_quantile(values, 0.9, n, w)[0]
    # half the mass is A's uniform [0, 1], half B's uniform [2, 3]: the 90% point is 80% into B's range
    assert 2.75 < q < 2.85
    assert conformal_quantile(values, 0.9, len(values))[0] < 1.0  # every window alike: the big person's range
    same = conformal_quantile(values, 0.9, len(values), np.ones(len(values)))  # equal weights: the plain quantile
    np.testing.assert_array_equal(same, conformal_quantile(values, 0.9, len(values)))


def test_each_level_can_weigh_the_windows_its_own_way():
    rng = np.random.default_rng(4)
    people = np.array(["A"] * 3000 + ["B"] * 300 + ["C"] * 300)
    spread_of = {"A": 1.0, "B": 2.0, "C": 3.0}  # the people of few windows have the larger scores
    model = rng.gamma(2.0, 1.0, (len(people), 4, 3)) * np.array([spread_of[q] for q in people])[:, None, None]
    zero = 2 * model
    levels = (0.9, 0.99, 0.999)
    window = Calibration.fit(model, zero, levels, 0.02, {})
    person = Calibration.fit(model, zero, levels, 0.02, {}, people=people)  # every person alike, as before
    mixed = Calibration.fit(model, zero, levels, 0.02, {}, people=people, balance=("window", "person", "person"))
    assert mixed.joint == window.joint and mixed.body == window.body and mixed.levels == person.levels
    assert all(p.joint[0] > w.joint[0] for p, w in zip(person.levels, window.levels))  # the small people's tail
    assert Calibration.fit(model, zero, levels, 0.02, {}, people=people, balance="window") == window
    with pytest.raises(ValueError, match="one per coverage level"):
        Calibration.fit(model, zero, levels, 0.02, {}, people=people, balance=("window", "person"))
    with pytest.raises(ValueError, match="needs each window's person"):
        Calibration.fit(model, zero, levels, 0.02, {}, balance="person")


@pytest.fixture(scope="module")
def two_folds(tmp_path_factory):
    """Two tiny real models of one recipe, each holding out a different person of the shipped sample."""
    from edge.typedconfig import from_dict
    from trainer.config import TrainConfig
    from trainer.train import train

    out = {}
    # and two final models of the recipe, trained on everyone (seeds 0 and 1)
    for held, seed in (("S07", 0), ("S01", 0), ("all", 0), ("all-1", 1)):
        data = {"validation_fraction": 0.0} if held.startswith("all") else {"validation_subjects": [held]}
        cfg = from_dict(TrainConfig, {
            "data": {"path": str(SAMPLE), **data},
            "model": {"width": 32, "heads": 4, "depth": 2, "ff_width": 64, "dropout": 0.0, "prediction": "x0",
                      "coordinates": "global", "normalise": "dct"},
            "optim": {"batch_size": 8, "iterations": 30},
            "sampling": {"ddim_steps": 3},
            "run": {"out": str(tmp_path_factory.mktemp(f"fold-{held}")), "log_every": 10, "checkpoint_every": 1000,
                    "seed": seed},
        })
        out[held] = train(cfg)
    return out


@pytest.mark.e2e
def test_trainer_calibrate_cross_fits_on_every_folds_held_out_people(two_folds, tmp_path):
    a, b = two_folds["S07"], two_folds["S01"]
    alone, both, even = (tmp_path / f"{n}.safetensors" for n in ("alone", "both", "even"))
    common = ["--data", str(SAMPLE), "--samples", "8", "--stride", "10"]
    assert main(["calibrate", "--checkpoint", str(a), *common, "--out", str(alone)]) == 0
    assert main(["calibrate", "--checkpoint", str(a), "--cross-fit", str(b), *common, "--out", str(both)]) == 0
    assert main(["calibrate", "--checkpoint", str(a), "--cross-fit", str(b), *common, "--balance", "person",
                 "--out", str(even)]) == 0
    one = load_checkpoint(alone).info["calibration"]
    two = load_checkpoint(both).info["calibration"]
    assert set(one["fitted_on"]["people"]) == {"S07"} and "cross_fit" not in one["fitted_on"]
    people = two["fitted_on"]["people"]
    assert set(people) == {"S07", "S01"} and people["S01"] > people["S07"] > 0  # S01 scored by the fold holding it out
    assert two["fitted_on"]["windows"] == sum(people.values())
    sources = two["fitted_on"]["cross_fit"]
    assert [s["checkpoint"] for s in sources] == [str(a), str(b)] and sources[1]["people"] == ["S01"]
    assert two["joint"] != one["joint"]  # the other fold's people changed the scale
    third = load_checkpoint(even).info["calibration"]
    assert third["fitted_on"]["balance"] == "person" and third["joint"] != two["joint"]
    # each level weighed its own way: 0.9 as every window alike, the higher levels as every person alike
    mixed = tmp_path / "mixed.safetensors"
    assert main(["calibrate", "--checkpoint", str(a), "--cross-fit", str(b), *common, "--balance", "window", "person",
                 "person", "--out", str(mixed)]) == 0
    fourth = load_checkpoint(mixed).info["calibration"]
    assert fourth["fitted_on"]["balance"] == {"0.9": "window", "0.99": "person", "0.999": "person"}
    assert fourth["coverage"] == 0.9 and fourth["joint"] == two["joint"] and fourth["body"] == two["body"]
    assert fourth["levels"] == third["levels"] != two["levels"]
    assert main(["calibrate", "--checkpoint", str(a), *common, "--balance", "window", "person",
                 "--out", str(tmp_path / "two-of-three.safetensors")]) == 2  # one per level, or one for all
    assert not (tmp_path / "two-of-three.safetensors").exists()
    # each person is scored by one model only: a fold holding out the same person is refused, nothing written
    assert main(["calibrate", "--checkpoint", str(a), "--cross-fit", str(a), *common,
                 "--out", str(tmp_path / "twice.safetensors")]) == 2
    assert not (tmp_path / "twice.safetensors").exists()


@pytest.mark.e2e
def test_a_final_model_that_held_nobody_out_is_calibrated_by_its_folds_alone(two_folds, tmp_path, caplog):
    final, other = two_folds["all"], two_folds["all-1"]
    assert not load_checkpoint(final).info["validation_clips"]
    common = ["--data", str(SAMPLE), "--samples", "8", "--stride", "10",
              "--cross-fit", str(two_folds["S07"]), str(two_folds["S01"])]
    assert main(["calibrate", "--checkpoint", str(final), *common, "--out", str(tmp_path / "final.safetensors")]) == 0
    assert main(["calibrate", "--checkpoint", str(other), *common, "--out", str(tmp_path / "other.safetensors")]) == 0
    one = load_checkpoint(tmp_path / "final.safetensors").info["calibration"]
    two = load_checkpoint(tmp_path / "other.safetensors").info["calibration"]
    assert set(one["fitted_on"]["people"]) == {"S07", "S01"} and one["fitted_on"]["clips"] == []
    assert [s["checkpoint"] for s in one["fitted_on"]["cross_fit"]] == [str(two_folds["S07"]), str(two_folds["S01"])]
    # the final model's own hypotheses play no part: another final model gets the same envelope
    assert one["joint"] == two["joint"] and one["body"] == two["body"]
    assert one["fitted_on"]["sampling"] == two["fitted_on"]["sampling"]
    # without folds there is nothing to calibrate it on: refused, saying why, nothing written
    with caplog.at_level(logging.ERROR):
        assert main(["calibrate", "--checkpoint", str(final), "--data", str(SAMPLE), "--samples", "8",
                     "--out", str(tmp_path / "none.safetensors")]) == 2
    assert "held no clips out" in caplog.text and not (tmp_path / "none.safetensors").exists()


@pytest.mark.e2e
def test_cross_fit_models_are_sampled_as_the_checkpoint_they_stand_in_for(two_folds, tmp_path, caplog):
    """A fold's model recording another temperature (a student distilled before the checkpoint's temperature was
    chosen) is scored at the checkpoint's: the envelope is the same as with a fold recording the checkpoint's."""
    a, b = two_folds["S07"], two_folds["S01"]
    hot = tmp_path / "hot.safetensors"
    fold = load_checkpoint(b)
    fold.info = dict(fold.info) | {"sampling": dict(fold.info["sampling"]) | {"temperature": 1.7}}
    save_checkpoint(hot, fold)
    common = ["--data", str(SAMPLE), "--samples", "8", "--stride", "10"]
    assert main(["calibrate", "--checkpoint", str(a), "--cross-fit", str(b), *common,
                 "--out", str(tmp_path / "same.safetensors")]) == 0
    with caplog.at_level(logging.INFO, logger="trainer.calibrate"):
        assert main(["calibrate", "--checkpoint", str(a), "--cross-fit", str(hot), *common,
                     "--out", str(tmp_path / "hot-fold.safetensors")]) == 0
    same = load_checkpoint(tmp_path / "same.safetensors").info["calibration"]
    other = load_checkpoint(tmp_path / "hot-fold.safetensors").info["calibration"]
    assert other["joint"] == same["joint"] and other["body"] == same["body"]
    assert "temperature 1.0 (it records temperature 1.7)" in caplog.text
