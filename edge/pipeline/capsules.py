"""The occupied space of a prediction: one capsule per bone of the model's skeleton at every future frame.

The bone from joint ``j`` to its parent ``p`` is, at future frame ``f``, the segment between the envelope's centres
``mean[f, p]`` and ``mean[f, j]``, thickened by ``max(radius[f, p], radius[f, j]) + limb[j]``: whenever both true
joints lie in their balls, the true bone lies within ``max(radius)`` of that segment (every point of a segment is
the same mix of its two ends), and the body around it within the limb's radius more. What that promises per bone
and for the whole body, for each kind of envelope: docs/planning.md. The envelope's radius is an argument, so a
coverage level other than the published one changes only which radius array is passed.

The limb radius (``limb[j]``, 0 for the root) is the reference body's (:data:`LIMB_RADIUS_M`, overridden by
``capsules.limb_radius``) times the person's size: the summed lengths of their bones in the newest observed pose
over the reference body's (:data:`REFERENCE_LENGTH_M`), clipped to ``[min_scale, max_scale]``.

Numpy only: the robot-side client (:mod:`edge.client`) rebuilds the capsules with :func:`bone_capsules`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from edge.config import CellConfig
    from edge.model.motion import Skeleton

# Each bone (named by its child joint, the model's Human3.6M layout) -> the limb's radius in metres, from the
# means of the 2012 U.S. Army anthropometric survey, ANSUR II (Gordon et al., NATICK/TR-15/007, 2014), the men's
# and women's averaged and rounded to 5 mm: a limb's circumference / 2 pi (the radius of a circle as long
# around), and for the pelvis and the shoulders half the depth of the trunk there. docs/planning.md has the table.
LIMB_RADIUS_M = {
    "RHip": 0.125, "LHip": 0.125,  # pelvis: half the buttock depth
    "RKnee": 0.10, "LKnee": 0.10,  # thigh: thigh circumference
    "RAnkle": 0.06, "LAnkle": 0.06,  # shank: calf circumference
    "Spine": 0.145,  # abdomen: waist circumference
    "Thorax": 0.16,  # chest: chest circumference
    "Neck": 0.06,  # neck circumference
    "Head": 0.09,  # head circumference
    "LShoulder": 0.12, "RShoulder": 0.12,  # shoulder girdle: half the chest depth
    "LElbow": 0.05, "RElbow": 0.05,  # upper arm: biceps circumference (flexed)
    "LWrist": 0.045, "RWrist": 0.045,  # forearm: forearm circumference (flexed)
}
# The reference body's bone lengths (m): the median bones of the shipped models' training people (CMU motion
# capture, the `proportions.bone_lengths` of edge/assets/transfusion-cmu.safetensors, rounded to 5 mm), taken to
# be the body of the survey's mean circumferences.
REFERENCE_LENGTH_M = {
    "RHip": 0.135, "LHip": 0.135, "RKnee": 0.40, "LKnee": 0.40, "RAnkle": 0.435, "LAnkle": 0.435,
    "Spine": 0.25, "Thorax": 0.125, "Neck": 0.18, "Head": 0.10, "LShoulder": 0.19, "RShoulder": 0.19,
    "LElbow": 0.29, "RElbow": 0.29, "LWrist": 0.28, "RWrist": 0.28,
}


def bones(parents) -> tuple[np.ndarray, np.ndarray]:
    """(parent ``[B]``, child ``[B]``) joint indices of every bone, one per joint that has a parent, in joint
    order; a skeleton of one joint has one bone of no length, the root to itself."""
    parents = np.asarray(parents, np.intp)
    child = np.flatnonzero(parents >= 0)
    if not len(child):
        return np.zeros(1, np.intp), np.zeros(1, np.intp)
    return parents[child], child


def bone_capsules(mean: np.ndarray, radius: np.ndarray, parents, limb_radius: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``mean`` ``[..., J, 3]``, ``radius`` ``[..., J]`` (an envelope's, at any frames), ``limb_radius`` ``[J]``
    -> each bone's capsule: (parent end ``[..., B, 3]``, child end ``[..., B, 3]``, radius ``[..., B]``)."""
    p, c = bones(parents)
    radius = np.asarray(radius)
    r = np.maximum(radius[..., p], radius[..., c]) + np.asarray(limb_radius, radius.dtype)[c]
    return mean[..., p, :], mean[..., c, :], r


def capsule_poses(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Capsules' ends ``a``, ``b`` ``[B, 3]`` -> (centre ``[B, 3]``, length ``[B]``, the rotation of +z onto the
    bone ``[B, 4]`` as a unit quaternion x, y, z, w): how viewers place a cylinder (its axis is z)."""
    d = b - a
    length = np.linalg.norm(d, axis=-1)
    u = d / np.maximum(length, 1e-9)[..., None]
    q = np.stack([-u[:, 1], u[:, 0], np.zeros(len(u)), 1.0 + u[:, 2]], axis=-1)  # half-way between +z and u
    q[q[:, 3] < 1e-6] = (1.0, 0.0, 0.0, 0.0)  # u = -z: half a turn about x
    return a + d / 2, length, q / np.linalg.norm(q, axis=-1, keepdims=True)


@dataclass(frozen=True, eq=False)
class LimbModel:
    """The limb radii of one skeleton: the reference body's, and how a person's bones scale them."""

    parents: tuple[int, ...]
    radius: np.ndarray  # [J] the reference body's limb radius of the bone to each joint's parent (root: 0)
    reference: np.ndarray  # [J] the reference body's bone lengths (NaN: not known; root: NaN)
    scale: bool = True
    min_scale: float = 0.7
    max_scale: float = 1.4

    @classmethod
    def from_config(cls, cfg: CellConfig, skeleton: Skeleton) -> LimbModel:
        """The cell's ``capsules`` section over the shipped tables for ``skeleton``; a bone the skeleton does not
        have is a configuration error naming the key and the file."""
        from edge.typedconfig import ConfigError

        c, names = cfg.capsules, list(skeleton.joint_names)
        boned = {n for n, p in zip(names, skeleton.parents) if p >= 0}
        for key, given in (("limb_radius", c.limb_radius), ("reference_length", c.reference_length)):
            for bone in given:
                if bone not in boned:
                    raise ConfigError(cfg.source_file, f"capsules.{key}.{bone}", "not a bone of the model's skeleton "
                                      f"(bones are named by their child joint: {', '.join(sorted(boned))})")
        radius = {**LIMB_RADIUS_M, **c.limb_radius}
        length = {**REFERENCE_LENGTH_M, **c.reference_length}
        return cls(tuple(int(p) for p in skeleton.parents),
                   np.array([radius.get(n, c.default_radius) if n in boned else 0.0 for n in names], np.float32),
                   np.array([length.get(n, np.nan) if n in boned else np.nan for n in names], np.float64),
                   c.scale, c.min_scale, c.max_scale)

    def scale_of(self, pose: np.ndarray | None) -> float:
        """The person's size over the reference body's from one pose ``[J, 3]``: their bones' summed length over the
        reference's, for the bones whose reference length is known (1 without a pose, any such bone, or
        ``scale``), clipped to ``[min_scale, max_scale]``."""
        if not self.scale or pose is None:
            return 1.0
        p, c = bones(self.parents)
        known = np.isfinite(self.reference[c])
        lengths = np.linalg.norm(np.asarray(pose, np.float64)[c] - np.asarray(pose, np.float64)[p], axis=-1)[known]
        if not known.any() or not np.isfinite(lengths).all():
            return 1.0
        return float(np.clip(lengths.sum() / self.reference[c][known].sum(), self.min_scale, self.max_scale))

    def limb_radius(self, pose: np.ndarray | None = None) -> np.ndarray:
        """``[J]`` float32: each bone's limb radius for the person of ``pose`` (the reference body's without)."""
        return (self.radius * np.float32(self.scale_of(pose))).astype(np.float32)
