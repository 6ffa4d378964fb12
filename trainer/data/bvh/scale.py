"""The length unit of a BVH file, detected from the rest-pose leg length."""

from __future__ import annotations

import numpy as np

from .kinematics import rest_positions
from .parse import Bvh, BvhError
from .styles import SkeletonStyle

#: Metres per CMU ASF length unit: the ASF files say ``length 0.45`` (units per inch), so 1 unit is
#: 1/0.45 in = 0.0254 / 0.45 = 0.0564444 m. ``meta.json`` prints it rounded as 0.05644, but ``clips.npz``
#: was made with the exact value (with 0.05644 root trajectories drift by 8e-5 x distance travelled).
CMU_UNIT_M = 0.0254 / 0.45
#: Length units a BVH file may use, metres per unit, tried by :func:`detect_scale`.
UNITS = {"m": 1.0, "cmu": CMU_UNIT_M, "cm": 0.01, "mm": 0.001}
#: Nominal adult leg length (hip -> knee -> ankle) in metres that the unit detection aims at.
NOMINAL_LEG_M = 0.85
#: Plausible leg lengths after scaling; outside it the unit is reported as undetectable.
LEG_RANGE_M = (0.45, 1.6)


def leg_length(offsets: np.ndarray, bvh: Bvh, style: SkeletonStyle) -> float:
    """Mean of the two rest-pose hip->knee->ankle chain lengths, in file units."""
    rest = rest_positions(offsets, bvh.parents)
    total = 0.0
    for side in "RL":
        a, b, c = (rest[bvh.index(style.joints[f"{side}{n}"])] for n in ("Hip", "Knee", "Ankle"))
        total += np.linalg.norm(b - a) + np.linalg.norm(c - b)
    return total / 2


def detect_scale(offsets: np.ndarray, bvh: Bvh, style: SkeletonStyle) -> tuple[float, str]:
    """Metres per file unit, from the skeleton's size.

    Rule: of the units in :data:`UNITS` (metres, CMU ASF units of 1/0.45 in = 0.05644 m, centimetres,
    millimetres), take the one that brings the rest-pose leg length (hip -> knee -> ankle, femur + tibia)
    closest, in ratio, to :data:`NOMINAL_LEG_M` (0.85 m). The units are at least 5.6x apart, so any leg
    between 0.36 and 2.0 m is classified correctly; a result outside :data:`LEG_RANGE_M` is an error
    (pass ``scale`` explicitly then). CMU subject skeletons have legs of 14-16 units (0.8-0.9 m).
    """
    leg = leg_length(offsets, bvh, style)
    if not leg > 0:
        raise BvhError(f"{bvh.path}: cannot detect the length unit: the legs have zero length")
    unit, scale = min(UNITS.items(), key=lambda kv: abs(np.log(leg * kv[1] / NOMINAL_LEG_M)))
    if not LEG_RANGE_M[0] <= leg * scale <= LEG_RANGE_M[1]:
        raise BvhError(f"{bvh.path}: cannot detect the length unit: leg length {leg:.4g} file units is no "
                       f"plausible human leg in any of {sorted(UNITS)}; pass scale= explicitly")
    return scale, unit
