"""Import CMU BVH files into the benchmark layout (``positions_3d`` npz + ``meta.json``).

The conversion reproduces what ``shared/data/cmu/meta.json`` describes for its BVH sources:

1. **Parse** the BVH (any channel order, position channels on any joint, End Sites, free-form
   whitespace) into a joint table; End Sites become channel-less joints named ``<parent>_End``.
2. **Map** the BVH joints to the 17 Human3.6M-order joints with a name table per skeleton style
   (:data:`STYLES`), chosen from the joint names present in the file.
3. **Repair** the zero-length bones of the ASF->BVH conversions (``skeleton_repairs``): the thorax
   (children of the upper-back joint with a zero OFFSET get 1.0 x the upper-back OFFSET) and the
   wrist (zero OFFSETs below the lower-forearm joint get 0.5 x the forearm OFFSET; in 3ds-Max style
   files, where the wrist rotation sits at the end of the forearm, the forearm OFFSET is scaled by 1.5).
4. **Scale** to metres: the unit is detected from the rest-pose leg length (see :func:`detect_scale`).
5. **Clean** at the source rate: a frame step where any of the 17 joints moves faster than
   ``max_speed`` (12 m/s) removes both frames of the step; the take is split there and pieces shorter
   than ``min_seconds`` (1.0 s, measured as the time span ``(frames - 1) / fps``) are dropped.
6. **Resample** each piece from the source rate to ``rate`` by slerping every joint's local rotation
   (quaternions) and linearly interpolating translations, then forward kinematics: bones stay rigid.
7. **Place** each piece: y-up (the BVH's own frame), its first-frame root at x = z = 0, and y = 0 the
   floor, estimated per take as the 2nd percentile (linear) over all its source frames of the lowest
   foot point (toe joints and their End Sites). This reproduces ``floor_shift_m`` of ``clips.npz``
   exactly (02_03: -0.0003, 131_01: 0.0186); the pieces of a split take share one floor.

``import_bvh_folder`` writes the npz (atomically) and a ``meta.json`` beside it.
"""

from __future__ import annotations

import json
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edge.files import atomic_write

from .dataset import DatasetError

log = logging.getLogger(__name__)

JOINT_NAMES = ("Hip", "RHip", "RKnee", "RAnkle", "LHip", "LKnee", "LAnkle", "Spine", "Thorax", "Neck", "Head",
               "LShoulder", "LElbow", "LWrist", "RShoulder", "RElbow", "RWrist")
PARENTS = (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 9, 8, 11, 12, 8, 14, 15)
H36M_EQUIVALENT_NAMES = ("Hip", "RHip", "RKnee", "RFoot", "LHip", "LKnee", "LFoot", "Spine", "Thorax", "Neck/Nose",
                         "Head", "LShoulder", "LElbow", "LWrist", "RShoulder", "RElbow", "RWrist")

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

DEFAULT_RATE = 50.0
MAX_SPEED_M_S = 12.0
MIN_SECONDS = 1.0
FLOOR_PERCENTILE = 2.0


class BvhError(DatasetError):
    """A BVH file that cannot be read or converted; the message names the file.

    A :class:`DatasetError` (hence ``ValueError``), so ``trainer import-bvh`` reports it without a traceback.
    """


# --------------------------------------------------------------------------------------------------
# Skeleton styles
# --------------------------------------------------------------------------------------------------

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
#: root-relative positions agree within float precision for ``mb``; see tests/test_bvh.py). The rows share
#: their shape because they are one table (``duplicates`` lists them as a pair: deliberate).
STYLES = (
    SkeletonStyle.of(
        "mb",
        "Hips RightUpLeg RightLeg RightFoot LeftUpLeg LeftLeg LeftFoot Spine1 Neck Head Head_End "
        "LeftArm LeftForeArm LeftFingerBase RightArm RightForeArm RightFingerBase",
        "LeftToeBase RightToeBase LeftToeBase_End RightToeBase_End",
        (Repair("zero_children", "Spine1", 1.0), Repair("zero_children", "LeftHand", 0.5),
         Repair("zero_children", "RightHand", 0.5)),
        "cgspeed 'MotionBuilder-friendly' conversion of CMU ASF/AMC (the subject's own skeleton)",
    ),
    SkeletonStyle.of(
        "max",
        "Hips RightHip RightKnee RightAnkle LeftHip LeftKnee LeftAnkle Chest2 lowerneck Head Head_End "
        "LeftShoulder LeftElbow LeftWrist RightShoulder RightElbow RightWrist",
        "LeftToe RightToe LeftToe_End RightToe_End",
        (Repair("extend", "LeftWrist", 1.5, "lhand"), Repair("extend", "RightWrist", 1.5, "rhand"),
         Repair("zero_children", "Chest2", 1.0)),
        "cgspeed '3dsMax-friendly' conversion of CMU ASF/AMC (the subject's own skeleton)",
    ),
    SkeletonStyle.of(  # from meta.json's 'daz' source (asfbvh); same bone layout as mb, not tested on a file here
        "asfbvh",
        "hip rfemur rtibia rfoot lfemur ltibia lfoot thorax lowerneck head head_End "
        "lhumerus lradius lhand rhumerus rradius rhand",
        "ltoes rtoes ltoes_End rtoes_End",
        (Repair("zero_children", "thorax", 1.0), Repair("zero_children", "lwrist", 0.5),
         Repair("zero_children", "rwrist", 0.5)),
        "BVH with CMU ASF bone names (the subject's own skeleton)",
    ),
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


# --------------------------------------------------------------------------------------------------
# Parsing
# --------------------------------------------------------------------------------------------------

_CHANNELS = {f"{a}{k}": (k, i) for i, a in enumerate("xyz") for k in ("position", "rotation")}


@dataclass
class Bvh:
    path: Path
    names: list[str]
    parents: list[int]
    offsets: np.ndarray  # [J, 3] float64, file units
    channels: list[tuple[str, ...]]  # per joint, lower-case ("zrotation", ...); () for End Sites
    end_site: list[bool]
    frame_time: float
    motion: np.ndarray  # [F, C] float64, channels in file order
    channel_start: list[int] = field(default_factory=list)  # first motion column of each joint

    @property
    def frames(self) -> int:
        return self.motion.shape[0]

    @property
    def fps(self) -> float:
        """``1 / Frame Time``, snapped to the nearest integer rate when within 0.1 % (".0083333" -> 120)."""
        fps = 1.0 / self.frame_time
        return float(round(fps)) if abs(fps - round(fps)) < 1e-3 * fps else fps

    def index(self, name: str) -> int:
        return self.names.index(name)


def _tokens(lines: list[str], stop: int):
    for lineno in range(stop):
        for tok in lines[lineno].replace("{", " { ").replace("}", " } ").split():
            yield tok, lineno + 1


def parse_bvh(path: str | Path) -> Bvh:
    """Read a BVH file; raises :class:`BvhError` naming the file (and line) on malformed input."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig", errors="replace")
    except OSError as exc:
        raise BvhError(f"{path}: cannot read: {exc.strerror}") from None
    lines = text.splitlines()
    motion_line = next((i for i, ln in enumerate(lines) if ln.split()[:1] in (["MOTION"], ["motion"])), None)
    if motion_line is None:
        raise BvhError(f"{path}: not a BVH file: no MOTION section")
    toks = list(_tokens(lines, motion_line))
    pos = 0

    def fail(msg: str, at: int | None = None):
        line = toks[min(at if at is not None else pos, len(toks) - 1)][1] if toks else 1
        raise BvhError(f"{path}: line {line}: {msg}")

    def take(expected: str | None = None, what: str | None = None) -> str:
        nonlocal pos
        if pos >= len(toks):
            fail(f"unexpected end of the HIERARCHY section (expected {what or repr(expected or 'more')})")
        tok = toks[pos][0]
        if expected is not None and tok.upper() != expected.upper():
            fail(f"expected '{expected}', found '{tok}'")
        pos += 1
        return tok

    def number() -> float:
        tok = take()
        try:
            v = float(tok)
        except ValueError:
            fail(f"expected a number, found '{tok}'", pos - 1)
        if not np.isfinite(v):
            fail(f"non-finite number '{tok}'", pos - 1)
        return v

    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[tuple[str, ...]] = []
    end_site: list[bool] = []

    take("HIERARCHY")
    take("ROOT")
    # iterative descent: stack of open joint indices
    stack: list[int] = []

    def open_joint(name: str, parent: int, is_end: bool) -> None:
        take("{")
        take("OFFSET")
        off = [number(), number(), number()]
        chans: tuple[str, ...] = ()
        if not is_end and pos < len(toks) and toks[pos][0].upper() == "CHANNELS":
            take("CHANNELS")
            n_tok = take()
            if not n_tok.isdigit():
                fail(f"expected a channel count, found '{n_tok}'", pos - 1)
            chans = tuple(take().lower() for _ in range(int(n_tok)))
            bad = [c for c in chans if c not in _CHANNELS]
            if bad:
                fail(f"joint '{name}': unknown channel(s) {bad}")
            if len(set(chans)) != len(chans):
                fail(f"joint '{name}': repeated channel in {list(chans)}")
        if name in names:
            fail(f"duplicate joint name '{name}'")
        names.append(name)
        parents.append(parent)
        offsets.append(off)
        channels.append(chans)
        end_site.append(is_end)
        stack.append(len(names) - 1)

    root_name = take()
    open_joint(root_name, -1, False)
    while stack:
        tok = take(what="'JOINT', 'End Site' or '}'")
        up = tok.upper()
        if up == "}":
            stack.pop()
        elif up == "JOINT":
            if end_site[stack[-1]]:
                fail("an End Site cannot have children")
            open_joint(take(), stack[-1], False)
        elif up == "END":
            take("Site")
            parent = stack[-1]
            if end_site[parent]:
                fail("an End Site cannot have children")
            base = f"{names[parent]}_End"
            name, k = base, 2
            while name in names:
                name, k = f"{base}{k}", k + 1
            open_joint(name, parent, True)
        else:
            fail(f"expected 'JOINT', 'End Site' or '}}', found '{tok}'", pos - 1)
    if pos < len(toks):
        if toks[pos][0].upper() == "ROOT":
            fail("several ROOT joints are not supported")
        fail(f"unexpected '{toks[pos][0]}' after the hierarchy")

    # MOTION: "Frames: N", "Frame Time: t", then N lines of numbers
    header = []
    i = motion_line + 1
    while len(header) < 2 and i < len(lines):
        if lines[i].strip():
            header.append((i, lines[i].strip()))
        i += 1
    m_frames = re.fullmatch(r"frames\s*:?\s*(\d+)", header[0][1], re.IGNORECASE) if header else None
    m_time = re.fullmatch(r"frame\s+time\s*:?\s*(\S+)", header[1][1], re.IGNORECASE) if len(header) > 1 else None
    if not m_frames:
        raise BvhError(f"{path}: line {header[0][0] + 1 if header else motion_line + 2}: expected 'Frames: N'")
    if not m_time:
        raise BvhError(f"{path}: line {header[1][0] + 1 if len(header) > 1 else motion_line + 3}: "
                       "expected 'Frame Time: seconds'")
    n_frames = int(m_frames.group(1))
    try:
        frame_time = float(m_time.group(1))
    except ValueError:
        frame_time = float("nan")
    if not (np.isfinite(frame_time) and frame_time > 0):
        raise BvhError(f"{path}: line {header[1][0] + 1}: bad frame time '{m_time.group(1)}'")
    n_channels = sum(len(c) for c in channels)
    if n_frames < 1:
        raise BvhError(f"{path}: the file holds no frames ('Frames: {n_frames}')")
    if n_channels == 0:
        raise BvhError(f"{path}: the hierarchy declares no channels")
    data_lines = lines[i:]
    try:
        values = np.array(" ".join(data_lines).split(), dtype=np.float64)
    except ValueError:
        for k, ln in enumerate(data_lines):
            for tok in ln.split():
                try:
                    float(tok)
                except ValueError:
                    raise BvhError(f"{path}: line {i + k + 1}: '{tok}' is not a number") from None
        raise
    if values.size != n_frames * n_channels:
        rows = [(i + k + 1, len(ln.split())) for k, ln in enumerate(data_lines) if ln.strip()]
        bad = next((r for r in rows if r[1] != n_channels), None)
        detail = f"; line {bad[0]} has {bad[1]} values" if bad else f"; found {len(rows)} frame lines"
        raise BvhError(f"{path}: MOTION holds {values.size} values, expected {n_frames} frames x {n_channels} "
                       f"channels = {n_frames * n_channels}{detail}")
    if not np.isfinite(values).all():
        raise BvhError(f"{path}: MOTION holds NaN or infinite values")
    starts = np.concatenate([[0], np.cumsum([len(c) for c in channels])[:-1]]).astype(int).tolist()
    return Bvh(path, names, parents, np.asarray(offsets, np.float64), channels, end_site, frame_time,
               values.reshape(n_frames, n_channels), starts)


# --------------------------------------------------------------------------------------------------
# Rotations and forward kinematics (numpy, vectorised over frames)
# --------------------------------------------------------------------------------------------------

def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of ``[..., 4]`` quaternions (w, x, y, z)."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """``[..., 4]`` unit quaternions -> ``[..., 3, 3]`` rotation matrices."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def slerp(q0: np.ndarray, q1: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Shortest-path spherical interpolation of ``[..., 4]`` unit quaternions; ``w`` broadcasts to ``[...]``."""
    dot = np.sum(q0 * q1, axis=-1)
    q1 = np.where((dot < 0)[..., None], -q1, q1)
    dot = np.clip(np.abs(dot), 0.0, 1.0)
    theta = np.arccos(dot)
    s = np.sin(theta)
    small = s < 1e-8
    s_safe = np.where(small, 1.0, s)
    w = np.broadcast_to(w, dot.shape)
    w0 = np.where(small, 1.0 - w, np.sin((1.0 - w) * theta) / s_safe)
    w1 = np.where(small, w, np.sin(w * theta) / s_safe)
    q = w0[..., None] * q0 + w1[..., None] * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def local_motion(bvh: Bvh) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame local rotations ``[F, J, 4]`` (quaternions) and position-channel values ``[F, J, 3]``.

    Rotation channels compose in the order listed (``Zrotation Yrotation Xrotation`` -> Rz Ry Rx, the
    BVH convention), angles in degrees. Joints without channels get the identity and zero translation.
    """
    f, j = bvh.frames, len(bvh.names)
    quats = np.zeros((f, j, 4))
    quats[..., 0] = 1.0
    trans = np.zeros((f, j, 3))
    for k, chans in enumerate(bvh.channels):
        q = None
        for c, chan in enumerate(chans):
            kind, axis = _CHANNELS[chan]
            col = bvh.motion[:, bvh.channel_start[k] + c]
            if kind == "position":
                trans[:, k, axis] = col
                continue
            half = np.radians(col) / 2
            qa = np.zeros((f, 4))
            qa[:, 0] = np.cos(half)
            qa[:, 1 + axis] = np.sin(half)
            q = qa if q is None else quat_mul(q, qa)
        if q is not None:
            quats[:, k] = q
    return quats, trans


def forward_kinematics(rot: np.ndarray, trans: np.ndarray, parents) -> np.ndarray:
    """Global positions ``[F, J, 3]`` from local rotation matrices ``[F, J, 3, 3]`` and translations ``[F, J, 3]``.

    Parents must precede children (BVH order does). ``x_parent = R_local @ x_local + t_local``.
    """
    f, j = trans.shape[:2]
    g_rot = np.empty((f, j, 3, 3))
    g_pos = np.empty((f, j, 3))
    for k, p in enumerate(parents):
        if p < 0:
            g_rot[:, k] = rot[:, k]
            g_pos[:, k] = trans[:, k]
        else:
            g_rot[:, k] = g_rot[:, p] @ rot[:, k]
            g_pos[:, k] = g_pos[:, p] + np.einsum("fab,fb->fa", g_rot[:, p], trans[:, k])
    return g_pos


# --------------------------------------------------------------------------------------------------
# Skeleton repairs and units
# --------------------------------------------------------------------------------------------------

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


def rest_positions(offsets: np.ndarray, parents) -> np.ndarray:
    """Global joint positions of the rest pose (all rotations zero), ``[J, 3]``."""
    pos = np.zeros_like(offsets)
    for k, p in enumerate(parents):
        pos[k] = offsets[k] + (pos[p] if p >= 0 else 0.0)
    return pos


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


# --------------------------------------------------------------------------------------------------
# Conversion of one file
# --------------------------------------------------------------------------------------------------

@dataclass
class Piece:
    name: str
    positions: np.ndarray  # [T, 17, 3] float32 metres
    kept: tuple[int, int]  # source frames [start, stop)
    floor_shift_m: float  # added to y (metres) to put the estimated floor at y = 0


@dataclass
class Conversion:
    path: Path
    style: str
    source_fps: float
    source_frames: int
    scale_to_m: float
    unit: str
    repaired_offsets: list[str]
    dropped_fast_frames: int
    pieces: list[Piece]


def fast_frames(positions: np.ndarray, fps: float, max_speed: float) -> np.ndarray:
    """Frames ``[F]`` bool: both ends of every step where some joint moves faster than ``max_speed``."""
    bad = np.zeros(len(positions), bool)
    if len(positions) > 1:
        speed = np.linalg.norm(np.diff(positions, axis=0), axis=-1).max(axis=1) * fps
        step = speed > max_speed
        bad[:-1] |= step
        bad[1:] |= step
    return bad


def good_runs(bad: np.ndarray, fps: float, min_seconds: float) -> list[tuple[int, int]]:
    """``[start, stop)`` runs of good frames whose span ``(n - 1) / fps`` is at least ``min_seconds``."""
    runs, start = [], None
    for k, b in enumerate(np.append(bad, True)):
        if not b and start is None:
            start = k
        elif b and start is not None:
            if (k - 1 - start) / fps >= min_seconds - 1e-9:
                runs.append((start, k))
            start = None
    return runs


def resample_motion(quats: np.ndarray, trans: np.ndarray, src_rate: float, dst_rate: float):
    """Slerp rotations ``[F, J, 4]`` and lerp translations ``[F, J, 3]`` onto ``t = 0, 1/dst, ...``."""
    f = len(quats)
    duration = (f - 1) / src_rate
    n = int(np.floor(duration * dst_rate + 1e-9)) + 1
    s = np.arange(n) * (src_rate / dst_rate)
    i0 = np.clip(np.floor(s + 1e-9).astype(int), 0, f - 1)
    i1 = np.minimum(i0 + 1, f - 1)
    w = np.clip(s - i0, 0.0, 1.0)
    q = slerp(quats[i0], quats[i1], w[:, None])
    t = (1 - w)[:, None, None] * trans[i0] + w[:, None, None] * trans[i1]
    return q, t


def convert_bvh(path: str | Path, rate: float = DEFAULT_RATE, max_speed: float = MAX_SPEED_M_S,
                min_seconds: float = MIN_SECONDS, scale: float | None = None,
                clip_name: str | None = None) -> Conversion:
    """One BVH file -> cleaned, resampled, placed 17-joint pieces (metres, y-up)."""
    bvh = parse_bvh(path)
    if not rate > 0:
        raise BvhError(f"{bvh.path}: the output rate must be positive, got {rate}")
    style = detect_style(bvh.names, bvh.path)
    offsets, repaired = repair_offsets(bvh, style)
    unit = "given"
    if scale is None:
        scale, unit = detect_scale(offsets, bvh, style)
    fps = bvh.fps
    quats, chan_trans = local_motion(bvh)
    trans = (offsets[None] + chan_trans) * scale  # local translations in metres
    out_idx = [bvh.index(style.joints[n]) for n in JOINT_NAMES]
    floor_idx = [bvh.index(n) for n in style.floor]

    # at the source rate: the floor (over all the take's frames) and the cleaning (17 joints)
    src = forward_kinematics(quat_to_matrix(quats), trans, bvh.parents)
    floor = float(np.percentile(src[:, floor_idx, 1].min(axis=1), FLOOR_PERCENTILE))
    bad = fast_frames(src[:, out_idx], fps, max_speed)
    runs = good_runs(bad, fps, min_seconds)
    name = clip_name or bvh.path.stem
    pieces = []
    for k, (a, b) in enumerate(runs):
        q, t = resample_motion(quats[a:b], trans[a:b], fps, rate)
        pos = forward_kinematics(quat_to_matrix(q), t, bvh.parents)
        shift = np.array([pos[0, out_idx[0], 0], floor, pos[0, out_idx[0], 2]])
        clip = (pos[:, out_idx] - shift).astype(np.float32)
        pieces.append(Piece(f"{name}_p{k + 1}" if len(runs) > 1 else name, clip, (a, b), -floor))
    if not runs:
        log.warning("%s: no piece of at least %.2f s survives cleaning (%d fast frames of %d)", bvh.path,
                    min_seconds, int(bad.sum()), bvh.frames)
    return Conversion(bvh.path, style.name, fps, bvh.frames, scale, unit, repaired, int(bad.sum()), pieces)


# --------------------------------------------------------------------------------------------------
# Folder import
# --------------------------------------------------------------------------------------------------

def subject_of(stem: str, path: Path) -> str:
    """CMU take ``02_01`` -> subject ``S02`` (``131_01`` -> ``S131``)."""
    m = re.fullmatch(r"(\d+)_\w+", stem)
    if not m:
        raise BvhError(f"{path}: cannot tell the subject from the file name '{stem}' (CMU names look like "
                       "'02_01.bvh'); pass --subject")
    return f"S{m.group(1)}"


def import_bvh_folder(folder: str | Path, out: str | Path, rate: float = DEFAULT_RATE, subject: str | None = None,
                      *, max_speed: float = MAX_SPEED_M_S, min_seconds: float = MIN_SECONDS,
                      scale: float | None = None) -> dict:
    """Convert every ``*.bvh`` under ``folder`` (recursively; or one file) into ``out`` + ``meta.json`` beside it.

    An existing ``<stem>.meta.json`` beside ``out`` (which ``load_dataset`` would read first) is rewritten
    too. Returns the metadata written. Any malformed file aborts the import with a :class:`BvhError` naming it.
    """
    folder, out = Path(folder), Path(out)
    if folder.is_file():
        files, base = [folder], folder.parent
    elif folder.is_dir():
        files, base = sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() == ".bvh"), folder
    else:
        raise BvhError(f"{folder}: no such file or folder")
    if not files:
        raise BvhError(f"{folder}: no .bvh files found")
    positions: dict[str, dict[str, np.ndarray]] = {}
    clips_meta: dict[str, dict[str, dict]] = {}
    skipped = []
    for path in files:
        subj = subject or subject_of(path.stem, path)
        if path.stem in clips_meta.get(subj, {}) or any(
                c.get("cmu_trial") == path.stem for c in clips_meta.get(subj, {}).values()):
            raise BvhError(f"{path}: a second take named '{path.stem}' for subject {subj}")
        conv = convert_bvh(path, rate, max_speed, min_seconds, scale)
        if not conv.pieces:
            skipped.append(str(path.relative_to(base)))
            continue
        for piece in conv.pieces:
            positions.setdefault(subj, {})[piece.name] = piece.positions
            clips_meta.setdefault(subj, {})[piece.name] = {
                "cmu_trial": path.stem,
                "source": "bvh",
                "source_path": str(path.relative_to(base)),
                "source_file": str(path.resolve()),
                "frames": len(piece.positions),
                "seconds": round(len(piece.positions) / rate, 4),
                "source_fps": conv.source_fps,
                "source_frames": conv.source_frames,
                "kept_source_frames": [list(p.kept) for p in conv.pieces],
                "piece_source_frames": list(piece.kept),
                "dropped_fast_frames": conv.dropped_fast_frames,
                "scale_to_m": conv.scale_to_m,
                "unit": conv.unit,
                "floor_shift_m": round(piece.floor_shift_m, 4),
                "skeleton": conv.style,
                "repaired_offsets": conv.repaired_offsets,
            }
        log.info("%s: %s skeleton, %s units, %d frames @ %g Hz -> %s", path.name, conv.style, conv.unit,
                 conv.source_frames, conv.source_fps,
                 ", ".join(f"{p.name} [{len(p.positions)}]" for p in conv.pieces))
    if not positions:
        raise BvhError(f"{folder}: no clip survived cleaning (all of {len(files)} files too short or too fast)")
    subjects = sorted(positions)
    style_joint_maps = {s.name: dict(s.joints, _floor=list(s.floor)) for s in STYLES}
    meta = {
        "dataset": f"BVH import of {folder}",
        "format": "npz: key 'positions_3d' = dict subject -> dict clip -> float32 [T, 17, 3] (VideoPose3D layout)",
        "fps": float(rate),
        "units": "meters",
        "up_axis": "y",
        "joint_names": list(JOINT_NAMES),
        "h36m_equivalent_names": list(H36M_EQUIVALENT_NAMES),
        "parents": list(PARENTS),
        "root": "joint 0 (Hip, pelvis)",
        "head_top": "joint 10 'Head': the End Site of the BVH head joint",
        "coordinates": "right-handed, y-up world frame of the source BVH; each clip shifted so that its first-frame "
                       "root has x=z=0 and so that y=0 is the floor, estimated per take as the "
                       f"{FLOOR_PERCENTILE:g}nd percentile over its source frames of the lowest foot joint "
                       "(toe joint / its End Site); per clip: 'floor_shift_m' (added to y)",
        "resampling": "per-joint local rotations slerped, root translation linearly interpolated, then forward "
                      "kinematics: bones stay rigid",
        "cleaning": f"frames where any of the 17 joints moves faster than {max_speed:g} m/s (both frames of such a "
                    "step) are cut; clips are split at such frames (named <take>_p1, _p2, ...) and pieces shorter "
                    f"than {min_seconds:g} s dropped",
        "skeleton_repairs": "zero-length thorax OFFSETs restored as 1.0 x the upper-back OFFSET, zero-length wrist "
                            "OFFSETs as 0.5 x the lower-forearm OFFSET (3ds-Max style: the forearm OFFSET scaled by 1.5); "
                            "per clip: 'repaired_offsets'",
        "scale_rule": "metres per file unit from the rest-pose leg length (femur + tibia): the unit of "
                      f"{UNITS} that brings it closest to {NOMINAL_LEG_M} m",
        "joint_maps": style_joint_maps,
        "subjects": subjects,
        "n_clips": sum(len(v) for v in positions.values()),
        "n_frames": int(sum(len(c) for v in positions.values() for c in v.values())),
        "split": {"train": subjects, "test": [],
                  "note": "every imported subject is in 'train'; choose a test split by hand"},
        "skipped": skipped,
        "clips": clips_meta,
    }
    payload = np.empty((), dtype=object)
    payload[()] = positions
    atomic_write(out, lambda fh: np.savez(fh, positions_3d=payload))
    text = (json.dumps(meta, indent=1) + "\n").encode()
    meta_path = out.with_name("meta.json")
    atomic_write(meta_path, text)
    # load_dataset prefers '<stem>.meta.json' when it exists: never leave a stale one shadowing ours
    own = out.with_name(out.stem + ".meta.json")
    if own.exists():
        atomic_write(own, text)
        log.info("also updated %s, which load_dataset would read before %s", own, meta_path.name)
    log.info("wrote %s (%d clips, %d frames) and %s", out, meta["n_clips"], meta["n_frames"], meta_path)
    return meta
