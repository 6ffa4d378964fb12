"""bench.separation's capsule coverage: a true bone counts as inside its capsule exactly when every point of it
lies within the capsule's radius of the centres' segment (checked against points sampled along the bone)."""

import numpy as np

from bench.separation import capsule_coverage, segment_distance
from edge.pipeline.capsules import bone_capsules, bones

PARENTS = [-1, 0, 1, 1]  # a root, a spine, two branches: three bones


def test_a_bone_is_inside_when_both_its_true_joints_are_and_the_body_when_every_bone_is():
    mean = np.array([[0, 0, 0], [0, 0.5, 0], [0.4, 0.8, 0], [-0.4, 0.8, 0]], np.float64)[None].repeat(3, 0)
    radius = np.full((3, 4), 0.1)
    truth = mean.copy()
    truth[1, 2] += [0.0, 0.0, 0.15]  # frame 1: one branch's end beyond its ball: that bone out
    truth[2, 1] += [0.06, 0.0, 0.0]  # frame 2: the shared joint moved within its ball: all in
    bone, body, each = capsule_coverage(mean, radius, truth, PARENTS, [0, 1, 2])
    np.testing.assert_allclose(bone, [1.0, 2 / 3, 1.0])
    assert body.tolist() == [True, False, True]
    assert each.tolist() == [[True] * 3, [True, False, True], [True] * 3]  # bones by child joint: 1, 2, 3


def test_the_count_agrees_with_points_along_the_true_bones():
    rng = np.random.default_rng(0)
    p, c = bones(PARENTS)
    for _ in range(200):
        mean = rng.normal(0, 0.5, (2, 4, 3))
        radius = rng.uniform(0.02, 0.3, (2, 4))
        truth = mean + rng.normal(0, 0.12, mean.shape)
        bone, body, each = capsule_coverage(mean, radius, truth, PARENTS, [0, 1])
        a, b, r = bone_capsules(mean, radius, PARENTS, np.zeros(4, np.float32))
        s = np.linspace(0, 1, 101)[:, None, None, None]
        along = truth[None, :, p] + s * (truth[None, :, c] - truth[None, :, p])  # [S, F, B, 3]
        inside = (segment_distance(along, a[None], b[None]) <= r[None] + 1e-9).all(0)  # [F, B]
        assert each.tolist() == inside.tolist()
        np.testing.assert_allclose(bone, inside.mean(-1))
        assert body.tolist() == inside.all(-1).tolist()
