"""The occupied space on the edge's side: a capsule per bone holds the true bone whenever both its joints lie in
their balls, limb radii from the shipped tables scaled by the person's bones, the cell's overrides (errors name the
key and the file), and the Prediction carrying what rebuilds the capsules."""

from __future__ import annotations

import time

import numpy as np
import pytest

from edge import messages
from edge.config import CellConfig, load_config
from edge.io.publisher import prediction_message
from edge.model.checkpoint import load_checkpoint
from edge.model.motion import Skeleton
from edge.pipeline.capsules import LIMB_RADIUS_M, REFERENCE_LENGTH_M, LimbModel, bone_capsules, bones
from edge.pipeline.predict_stage import PredictionResult
from edge.typedconfig import ConfigError, from_dict
from tests.conftest import SHIPPED_CHECKPOINT


@pytest.fixture(scope="module")
def skeleton() -> Skeleton:
    return load_checkpoint(SHIPPED_CHECKPOINT).skeleton


def _reference_pose(skeleton: Skeleton, scale: float = 1.0) -> np.ndarray:
    """A pose whose every bone has the reference body's length times ``scale`` (directions at random)."""
    rng = np.random.default_rng(3)
    pose = np.zeros((skeleton.joints, 3))
    for j, p in enumerate(skeleton.parents):
        if p >= 0:
            u = rng.normal(size=3)
            pose[j] = pose[p] + scale * REFERENCE_LENGTH_M[skeleton.joint_names[j]] * u / np.linalg.norm(u)
    return pose


def _in_ball(rng, centre, radius, n):
    u = rng.normal(size=(n, 3))
    return centre + u / np.linalg.norm(u, axis=-1, keepdims=True) * radius * rng.uniform(0, 1, (n, 1)) ** (1 / 3)


def test_the_true_bone_lies_in_its_capsule_when_both_joints_lie_in_their_balls():
    rng = np.random.default_rng(0)
    parents = (-1, 0, 1, 1, 3)
    worst_inside, worst_outside = -np.inf, -np.inf
    for _ in range(300):
        mean = rng.normal(0, 0.5, (5, 3))
        radius = rng.uniform(0.0, 0.3, 5)
        limb = np.r_[0.0, rng.uniform(0.0, 0.1, 4)]
        a, b, r = bone_capsules(mean, radius, parents, limb)
        truth = np.stack([_in_ball(rng, m, q, 1)[0] for m, q in zip(mean, radius)])  # every joint in its ball
        far = mean + (radius + 0.05)[:, None] * np.eye(3)[0]  # every joint just outside
        for joints, worst in ((truth, "inside"), (far, "outside")):
            for i, (p, c) in enumerate(zip(*bones(parents))):
                s = rng.uniform(0, 1, (200, 1))  # points of the true limb: its bone and up to its radius around
                on = joints[p] + s * (joints[c] - joints[p]) + _in_ball(rng, 0.0, limb[c], 200)
                ab = b[i] - a[i]
                k = np.clip(((on - a[i]) @ ab) / max(ab @ ab, 1e-12), 0, 1)[:, None]
                gap = (np.linalg.norm(on - (a[i] + k * ab), axis=-1) - r[i]).max()
                if worst == "inside":
                    worst_inside = max(worst_inside, gap)
                else:
                    worst_outside = max(worst_outside, gap)
    assert worst_inside <= 1e-9  # the promise carries over from the joints to the bone
    assert worst_outside > 0.01  # (and without it, the bone can leave its capsule)


def test_the_capsule_radius_is_the_larger_joint_radius_plus_the_limbs():
    mean = np.zeros((2, 3, 3))
    radius = np.array([[0.1, 0.3, 0.2], [0.5, 0.1, 0.1]])
    a, b, r = bone_capsules(mean, radius, (-1, 0, 0), np.array([0.0, 0.05, 0.07]))
    np.testing.assert_allclose(r, [[0.35, 0.27], [0.55, 0.57]])
    assert a.shape == b.shape == (2, 2, 3)
    _, _, alone = bone_capsules(np.zeros((1, 3)), np.array([0.2]), (-1,), np.zeros(1))  # one joint: one sphere
    np.testing.assert_allclose(alone, [0.2])


def test_limb_radii_are_the_tables_scaled_by_the_persons_bones(skeleton):
    limbs = LimbModel.from_config(CellConfig(), skeleton)
    table = np.array([0.0] + [LIMB_RADIUS_M[n] for n in skeleton.joint_names[1:]], np.float32)
    np.testing.assert_allclose(limbs.limb_radius(None), table)
    np.testing.assert_allclose(limbs.limb_radius(_reference_pose(skeleton)), table, rtol=1e-5)
    np.testing.assert_allclose(limbs.limb_radius(_reference_pose(skeleton, 1.2)), 1.2 * table, rtol=1e-5)
    np.testing.assert_allclose(limbs.limb_radius(_reference_pose(skeleton, 3.0)), 1.4 * table, rtol=1e-5)  # clipped
    np.testing.assert_allclose(limbs.limb_radius(_reference_pose(skeleton, 0.1)), 0.7 * table, rtol=1e-5)
    assert limbs.limb_radius(_reference_pose(skeleton))[0] == 0.0  # the root has no bone
    nan_pose = _reference_pose(skeleton)
    nan_pose[3] = np.nan
    np.testing.assert_allclose(limbs.limb_radius(nan_pose), table)  # a pose it cannot measure: the reference's


def test_the_cell_overrides_the_tables_and_names_a_wrong_bone(tmp_path, skeleton):
    cfg = from_dict(CellConfig, {"capsules": {"limb_radius": {"LWrist": 0.2}, "reference_length": {"LWrist": 0.14},
                                              "scale": False}}, "cell.yaml")
    limbs = LimbModel.from_config(cfg, skeleton)
    wrist = skeleton.joint_names.index("LWrist")
    assert limbs.limb_radius(_reference_pose(skeleton, 2.0))[wrist] == pytest.approx(0.2)  # not scaled
    assert limbs.reference[wrist] == pytest.approx(0.14)
    other = Skeleton(("root", "arm"), (-1, 0))
    assert LimbModel.from_config(CellConfig(), other).limb_radius()[1] == pytest.approx(0.05)  # default_radius
    for body, key in (("limb_radius: {Tail: 0.1}", "capsules.limb_radius.Tail"),
                      ("limb_radius: {Hip: 0.1}", "capsules.limb_radius.Hip"),  # the root has no bone
                      ("reference_length: {Wing: 0.3}", "capsules.reference_length.Wing")):
        path = tmp_path / "cell.yaml"
        path.write_text(f"predictor: {{checkpoint: {SHIPPED_CHECKPOINT}}}\ncapsules: {{{body}}}\n")
        with pytest.raises(ConfigError, match=f"cell.yaml: key '{key}'"):
            LimbModel.from_config(load_config(path), skeleton)
    for body, key in (("limb_radius: {LWrist: -0.1}", "capsules.limb_radius.LWrist"),
                      ("reference_length: {LWrist: 0}", "capsules.reference_length.LWrist"),
                      ("min_scale: 1.5", "capsules.min_scale")):
        path = tmp_path / "bad.yaml"
        path.write_text(f"predictor: {{checkpoint: {SHIPPED_CHECKPOINT}}}\ncapsules: {{{body}}}\n")
        with pytest.raises(ConfigError, match=f"bad.yaml: key '{key}'"):
            load_config(path)


def test_a_prediction_carries_the_parents_and_this_persons_limb_radii(skeleton):
    rng = np.random.default_rng(1)
    f, j = 100, skeleton.joints
    pose = _reference_pose(skeleton, 1.1).astype(np.float32)
    hyps = (pose + rng.normal(0, 0.05, (4, f, j, 3))).astype(np.float32)
    result = PredictionResult("p1", time.time(), hyps, hyps, hyps.mean(0), np.full((f, j), 0.1, np.float32), 0.01,
                              pose)
    limbs = LimbModel.from_config(CellConfig(), skeleton)
    msg = prediction_message(result, list(skeleton.joint_names), 0.02, "cell", "m", "joint 0.90", limbs)
    back = messages.decode(messages.encode(msg, messages.PREDICTION), messages.PREDICTION)
    np.testing.assert_array_equal(back.parents, skeleton.parents)
    np.testing.assert_allclose(back.limb_radius, limbs.limb_radius(pose))
    assert back.limb_radius[1] == pytest.approx(1.1 * LIMB_RADIUS_M["RHip"], rel=1e-4)
    assert "int32[] parents" in messages.schema_text(messages.PREDICTION)


def test_the_live_view_draws_each_capsule_along_its_bone(skeleton):
    from edge.io.view import SceneState, capsules_at, end_effectors, scene_update

    rng = np.random.default_rng(2)
    f, j = 100, skeleton.joints
    mean = rng.normal(0, 0.4, (f, j, 3)).astype(np.float32)
    limbs = LimbModel.from_config(CellConfig(), skeleton).limb_radius()
    state = SceneState("p1", 1.0, mean[0], mean=mean, radius=np.full((f, j), 0.1, np.float32), limb_radius=limbs)
    a, d, r, q = capsules_at(state, skeleton.parents, 50.0)
    pa, ch = bones(skeleton.parents)
    i = 24  # 0.5 s at 50 Hz
    np.testing.assert_allclose(a, mean[i, pa])
    np.testing.assert_allclose(d, mean[i, ch] - mean[i, pa], atol=1e-6)
    np.testing.assert_allclose(r, 0.1 + limbs[ch], rtol=1e-6)
    x, y, z, w = q.T  # each rotation takes +z onto its bone
    turned = np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], axis=-1)
    np.testing.assert_allclose(turned, d / np.linalg.norm(d, axis=-1, keepdims=True), atol=1e-5)
    entity = _decoded(scene_update(state, skeleton.parents, "cell", 50.0)).entities[0]
    ends = len(end_effectors(skeleton.parents))  # the envelope's balls at 0.5 and 1 s, then the capsules' caps
    assert len(entity.cylinders) == len(ch) and len(entity.spheres) == 2 * ends + 2 * len(ch)
    np.testing.assert_allclose([c.size.x for c in entity.cylinders], 2 * r, rtol=1e-6)
    np.testing.assert_allclose([c.size.z for c in entity.cylinders], np.linalg.norm(d, axis=-1), rtol=1e-5)
    assert capsules_at(SceneState("p1", 1.0, mean[0], mean=mean, radius=state.radius), skeleton.parents, 50.0) is None


def _decoded(update):
    return read_scene(update.encode())


def read_scene(payload: bytes):
    """A foxglove.SceneUpdate's bytes read back with protobuf from the schema the SDK declares."""
    from foxglove.messages import SceneUpdate
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    schema, pool = SceneUpdate.get_schema(), descriptor_pool.DescriptorPool()
    for file in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name)).FromString(payload)
