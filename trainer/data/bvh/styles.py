"""The 17 output joints (Human3.6M order), the name tables that map a BVH skeleton style onto them, and the
repairs of the zero-length bones of the ASF->BVH conversions."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .parse import Bvh, BvhError

JOINT_NAMES = ("Hip", "RHip", "RKnee", "RAnkle", "LHip", "LKnee", "LAnkle", "Spine", "Thorax", "Neck", "Head",
               "LShoulder", "LElbow", "LWrist", "RShoulder", "RElbow", "RWrist")
PARENTS = (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 9, 8, 11, 12, 8, 14, 15)
H36M_EQUIVALENT_NAMES = ("Hip", "RHip", "RKnee", "RFoot", "LHip", "LKnee", "LFoot", "Spine", "Thorax", "Neck/Nose",
                         "Head", "LShoulder", "LElbow", "LWrist", "RShoulder", "RElbow", "RWrist")


@dataclass(frozen=True)
class Repair:
    """One zero-length-bone repair.

    ``zero_children``: every child of ``joint`` whose OFFSET is zero gets ``factor`` x ``joint``'s OFFSET.
    ``extend``: ``joint``'s OFFSET is scaled by ``factor`` if its child ``child`` has a zero OFFSET.
    """
    kind: str
    joint: str
    factor: float
    child: str = ""


def thorax_and_wrists(upper_back: str, left_forearm: str, right_forearm: str) -> tuple[Repair, ...]:
    """The thorax (1.0 x the upper-back OFFSET) and wrist (0.5 x the lower-forearm OFFSET) repairs."""
    return (Repair("zero_children", upper_back, 1.0), Repair("zero_children", left_forearm, 0.5),
            Repair("zero_children", right_forearm, 0.5))


@dataclass(frozen=True)
class SkeletonStyle:
    name: str
    joints: dict  # 17-joint name -> BVH joint name (End Sites: "<parent>_End")
    floor: tuple  # BVH joints whose lowest point per frame is the foot contact
    repairs: tuple = ()
    note: str = ""

    def required(self) -> set[str]:
        return set(self.joints.values()) | set(self.floor) | {r.joint for r in self.repairs}

    @classmethod
    def of(cls, name: str, joints: str, floor: str, repairs: tuple = (), note: str = "") -> SkeletonStyle:
        """From the BVH names (space-separated) of the 17 joints, in :data:`JOINT_NAMES` order, and of the floor
        joints."""
        bvh = joints.split()
        if len(bvh) != len(JOINT_NAMES):
            raise ValueError(f"style {name}: {len(bvh)} joint names, expected {len(JOINT_NAMES)}")
        return cls(name, dict(zip(JOINT_NAMES, bvh)), tuple(floor.split()), repairs, note)


#: Name tables, found by matching the converted BVH files against ``clips.npz`` (bone lengths and
#: root-relative positions agree within float precision for ``mb``; see tests/test_bvh.py).
STYLES = (
    SkeletonStyle.of("mb", "Hips RightUpLeg RightLeg RightFoot LeftUpLeg LeftLeg LeftFoot Spine1 Neck Head Head_End "
                     "LeftArm LeftForeArm LeftFingerBase RightArm RightForeArm RightFingerBase",
                     "LeftToeBase RightToeBase LeftToeBase_End RightToeBase_End",
                     thorax_and_wrists("Spine1", "LeftHand", "RightHand"),
                     "cgspeed 'MotionBuilder-friendly' conversion of CMU ASF/AMC (the subject's own skeleton)"),
    SkeletonStyle.of(
        "max",
        "Hips RightHip RightKnee RightAnkle LeftHip LeftKnee LeftAnkle Chest2 lowerneck Head Head_End "
        "LeftShoulder LeftElbow LeftWrist RightShoulder RightElbow RightWrist",
        "LeftToe RightToe LeftToe_End RightToe_End",
        (Repair("extend", "LeftWrist", 1.5, "lhand"), Repair("extend", "RightWrist", 1.5, "rhand"),
         Repair("zero_children", "Chest2", 1.0)),
        "cgspeed '3dsMax-friendly' conversion of CMU ASF/AMC (the subject's own skeleton)",
    ),
    # from meta.json's 'daz' source (asfbvh); same bone layout as mb, not tested on a file here
    SkeletonStyle.of("asfbvh", "hip rfemur rtibia rfoot lfemur ltibia lfoot thorax lowerneck head head_End "
                     "lhumerus lradius lhand rhumerus rradius rhand",
                     "ltoes rtoes ltoes_End rtoes_End", thorax_and_wrists("thorax", "lwrist", "rwrist"),
                     "BVH with CMU ASF bone names (the subject's own skeleton)"),
)


def detect_style(names, path: str | Path = "") -> SkeletonStyle:
    """The first style in :data:`STYLES` whose joints are all present in ``names``."""
    present = set(names)
    for style in STYLES:
        if style.required() <= present:
            return style
    best = max(STYLES, key=lambda s: len(s.required() & present))
    missing = sorted(best.required() - present)
    raise BvhError(f"{path}: unknown BVH skeleton: no style of {[s.name for s in STYLES]} fits its joints "
                   f"(closest '{best.name}' lacks {missing}); joints: {list(names)}")


def repair_offsets(bvh: Bvh, style: SkeletonStyle) -> tuple[np.ndarray, list[str]]:
    """Offsets with the style's zero-length bones restored, and the repaired joints (meta's notation)."""
    off = bvh.offsets.copy()
    done: list[str] = []
    zero = np.linalg.norm(bvh.offsets, axis=1) < 1e-9
    for r in style.repairs:
        k = bvh.index(r.joint)
        if r.kind == "zero_children":
            for c, p in enumerate(bvh.parents):
                if p == k and zero[c] and not bvh.end_site[c]:
                    off[c] = r.factor * bvh.offsets[k]
                    done.append(bvh.names[c])
        elif r.kind == "extend":
            child = bvh.names.index(r.child) if r.child in bvh.names else -1
            if child >= 0 and bvh.parents[child] == k and zero[child]:
                off[k] = r.factor * bvh.offsets[k]
                done.append(f"{r.joint}*{r.factor:.2f}")
        else:  # pragma: no cover - table error
            raise ValueError(f"unknown repair kind {r.kind!r}")
    return off, done
