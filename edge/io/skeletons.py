"""The input skeleton -> the model's joints, and the sensor's frame -> the cell's: one linear map each.

A preset (``edge/assets/skeletons/<name>.yaml``, :func:`load_preset`) names a sensor's joints in its order, its
usual units, up axis and handedness, and how each of the model's joints is got from its joints: ``mapping`` (an
input joint taken as it is, input name -> model name) or ``derived`` (a weighted mean of joints, plus a fraction
of the bone between two joints). The cell's ``skeleton`` section goes over the preset: its ``joint_names``,
``mapping`` and ``derived`` entries replace the preset's for the model joints they name. A model joint that
neither names takes the input joint of its own name.

In a derived joint a name is an input joint's when the input has it, else a model joint's (its final value), so
``Spine: {mean: {Hip: 0.35, Thorax: 0.65}}`` may build on other derived joints; a joint that depends on itself
is refused. Everything stays linear: the model's joints are one matrix times the input joints, and a model
joint is valid in a frame only when every input joint it uses is. Input joints no model joint uses are ignored.
Positions go to the cell frame as ``p_cell = R (T (s p)) + t``: ``s`` the units' metres, ``T`` the handedness
(a left-handed frame has its first axis other than its up axis negated) and the turn of ``sensor_up_axis`` onto
the cell's ``up_axis``, ``R`` and ``t`` the rigid ``sensor_to_cell`` transform.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal, NamedTuple

import numpy as np

from edge.config import DerivedJoint, SignedAxis, SkeletonSection
from edge.files import asset
from edge.typedconfig import ConfigError, load_yaml

if TYPE_CHECKING:
    from edge.config import CellConfig

# the shipped models' joints (Human3.6M's order, converted from the CMU database); a checkpoint names its own
MODEL_JOINTS = ("Hip", "RHip", "RKnee", "RAnkle", "LHip", "LKnee", "LAnkle", "Spine", "Thorax", "Neck", "Head",
                "LShoulder", "LElbow", "LWrist", "RShoulder", "RElbow", "RWrist")
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}  # metres per unit
PRESET_NAME = re.compile(r"[a-z0-9_]+")  # with fullmatch


class Preset(NamedTuple):
    """One preset file, as read and checked (:func:`load_preset`)."""

    name: str
    path: str
    sensor: str  # the sensor and its software, in words
    source: tuple[str, str]  # (title, url) of the vendor document the preset was written from
    joints: list[str]  # the input's joints, in the sensor's order
    units: str  # the sensor's usual units, up axis and handedness (the cell's skeleton section may override them)
    up_axis: str
    handedness: str
    mapping: dict[str, str]  # input joint -> model joint
    derived: dict[str, DerivedJoint]  # model joint -> how it is computed
    notes: dict[str, str]  # model joint (or "general") -> where the preset approximates


def is_file(path: Path) -> bool:
    """``path.is_file()``, False where the name cannot be a file at all (too long: ENAMETOOLONG)."""
    try:
        return path.is_file()
    except (OSError, ValueError):
        return False


def presets() -> list[str]:
    """The shipped presets' names."""
    return sorted(p.stem for p in asset("skeletons").glob("*.yaml"))


def load_preset(name: str) -> Preset:
    """A shipped preset by name (``azure_kinect32``) or a preset file by path; errors name the file and the key
    (ValueError for a shipped name that is not one)."""
    if PRESET_NAME.fullmatch(name):
        path = asset("skeletons") / f"{name}.yaml"
        if not is_file(path):
            raise ValueError(f"no shipped skeleton preset {name!r} (shipped: {', '.join(presets())})")
    else:
        path = Path(name)
    spec = load_yaml(path, _PresetFile)
    where = str(path)
    for key in ("sensor", "joints", "units", "up_axis", "handedness"):
        if not getattr(spec, key):
            raise ConfigError(where, key, "must be given")
    if not (spec.source.title and spec.source.url):
        raise ConfigError(where, "source", "must give the title and url of the document it was written from")
    if len(set(spec.joints)) != len(spec.joints):
        raise ConfigError(where, "joints", f"repeats {sorted({j for j in spec.joints if spec.joints.count(j) > 1})}")
    for joint in spec.notes:
        if joint not in MODEL_JOINTS and joint != "general":
            raise ConfigError(where, f"notes.{joint}", "must name a model joint, or be general")
    return Preset(path.stem, where, spec.sensor, (spec.source.title, spec.source.url), list(spec.joints), spec.units,
                  spec.up_axis, spec.handedness, dict(spec.mapping), dict(spec.derived), dict(spec.notes))


@dataclass
class _Source:
    title: str = ""
    url: str = ""


@dataclass
class _PresetFile:
    """A preset file's keys (edge/assets/skeletons/*.yaml)."""

    sensor: str = ""
    source: _Source = field(default_factory=_Source)
    joints: list[str] = field(default_factory=list)
    units: Literal["m", "cm", "mm"] | None = None
    up_axis: SignedAxis | None = None
    handedness: Literal["right", "left"] | None = None
    mapping: dict[str, str] = field(default_factory=dict)
    derived: dict[str, DerivedJoint] = field(default_factory=dict)
    notes: dict[str, str] = field(default_factory=dict)


class _Spec(NamedTuple):
    """How one model joint is got: an input joint (``joint``) or a derivation, and where that was said."""

    joint: str | None
    derived: DerivedJoint | None
    file: str
    key: str


class SkeletonMap:
    """Input frames (the sensor's joints, units and axes) -> the model's joints in the cell frame, in metres.

    ``matrix [M, J]``: model joint m = sum_j matrix[m, j] x input joint j (each row sums to 1); ``used [J]``: the
    input joints some model joint uses. ``linear [3, 3]`` and ``offset [3]``: ``to_cell(p) = p @ linear.T + offset``.
    """

    def __init__(self, input_joints: list[str], model_joints: list[str], matrix: np.ndarray, uses: np.ndarray,
                 linear: np.ndarray, offset: np.ndarray, scale: float = 1.0, preset: Preset | None = None):
        self.input_joints, self.model_joints = list(input_joints), list(model_joints)
        self.matrix, self._uses = matrix, uses
        self._counts = uses.T.astype(np.float64)  # [J, M]: invalid input joints -> how many each model joint uses
        self._squared = matrix**2  # for the variances
        self.used = uses.any(axis=0)
        selection = (matrix.max(axis=1) == 1.0) & (uses.sum(axis=1) == 1)  # each model joint one input joint
        self.take = matrix.argmax(axis=1) if selection.all() else None  # then a gather, exact and cheaper
        self.linear, self.offset, self.scale, self.preset = linear, offset, scale, preset
        self._inverse = np.linalg.inv(linear)
        self.identity_frame = bool((linear == np.eye(3)).all() and not offset.any())

    @classmethod
    def from_config(cls, cfg: CellConfig, model_joints=MODEL_JOINTS) -> SkeletonMap:
        """For the cell's skeleton section; a problem is a ConfigError naming the key and the file (the cell's,
        or the preset's for what the preset says)."""
        sk, src = cfg.skeleton, cfg.source_file or "<config>"
        preset = None
        if sk.preset:
            where = sk.preset if PRESET_NAME.fullmatch(sk.preset) else str(cfg.resolve(sk.preset, "skeleton.preset"))
            try:
                preset = load_preset(where)
            except ConfigError as exc:
                if exc.key or is_file(Path(where)):
                    raise
                raise ConfigError(src, "skeleton.preset", f"no preset file {where}") from None
            except ValueError as exc:
                raise ConfigError(src, "skeleton.preset", str(exc)) from None
        inverse = {v: k for k, v in sk.mapping.items()}
        default = preset.joints if preset else [inverse.get(n, n) for n in model_joints]
        input_joints = list(sk.joint_names or default)
        if len(set(input_joints)) != len(input_joints):
            raise ConfigError(src, "skeleton.joint_names", "each joint must be named once")
        specs = _specs(sk, preset, input_joints, list(model_joints), src)
        matrix, uses = _Resolver(input_joints, list(model_joints), specs).solve()
        units = sk.units or (preset.units if preset else "m")
        sensor_up = sk.sensor_up_axis or (preset.up_axis if preset else sk.up_axis)
        handedness = sk.handedness or (preset.handedness if preset else "right")
        linear, offset = frame_transform(units, sensor_up, handedness, sk.up_axis, sk.sensor_to_cell.rotation,
                                         sk.sensor_to_cell.translation)
        return cls(input_joints, model_joints, matrix, uses, linear, offset, UNITS[units], preset)

    @classmethod
    def renaming(cls, input_joints: list[str], model_joints: list[str], mapping: dict[str, str]) -> SkeletonMap:
        """Input joints renamed onto the model's (``mapping``: input -> model name; the first of a name counts), in
        metres and the cell frame already; ValueError naming the model joints the input lacks."""
        mapped = [mapping.get(n, n) for n in input_joints]
        missing = [n for n in model_joints if n not in mapped]
        if missing:
            raise ValueError(f"input joints do not provide the model's joints {missing}")
        matrix = np.zeros((len(model_joints), len(input_joints)))
        matrix[np.arange(len(model_joints)), [mapped.index(n) for n in model_joints]] = 1.0
        return cls(input_joints, model_joints, matrix, matrix != 0, np.eye(3), np.zeros(3))

    def uses(self, model_joint: str) -> list[str]:
        """The input joints ``model_joint`` is computed from."""
        row = self._uses[self.model_joints.index(model_joint)]
        return [self.input_joints[j] for j in np.flatnonzero(row)]

    def describe(self, model_joint: str) -> str:
        """``model_joint`` in words: ``0.5 LEFT_EAR + 0.5 RIGHT_EAR``, or the one input joint it is."""
        row = self.matrix[self.model_joints.index(model_joint)]
        terms = [(row[j], self.input_joints[j]) for j in np.flatnonzero(row)]
        if len(terms) == 1 and terms[0][0] == 1.0:
            return terms[0][1]
        return " ".join(f"{'-' if w < 0 else '+'} {abs(w):.4g} {n}" for w, n in terms).removeprefix("+ ")

    def map_joints(self, pos: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``pos [..., J, 3]`` and ``valid [..., J]`` -> the model's ``[..., M, 3]`` and ``[..., M]``, in the same
        units and axes. A model joint is valid when every input joint it uses is valid and finite; the others'
        positions are 0 or what the valid joints alone give (use them as missing)."""
        pos, valid = np.asarray(pos), np.asarray(valid, bool)
        dtype = pos.dtype if np.issubdtype(pos.dtype, np.floating) else np.float64
        if self.take is not None:
            out, ok = pos[..., self.take, :], valid[..., self.take]
            ok = ok & np.isfinite(out).all(axis=-1)
            return np.where(ok[..., None], out, 0.0).astype(dtype, copy=False), ok
        ok = valid & np.isfinite(pos).all(axis=-1)
        out = np.matmul(self.matrix, np.where(ok[..., None], pos, 0.0))
        missing = np.matmul((~ok).astype(np.float64), self._counts)
        return out.astype(dtype, copy=False), missing == 0

    def map_variance(self, variance: np.ndarray) -> np.ndarray:
        """Per-joint variances ``[..., J]`` in the input's units squared -> the model joints' ``[..., M]`` in m²
        (independent input joints: the squared weights' sum). Non-finite ones of unused joints count as 0."""
        if self.take is not None:
            out = variance[..., self.take] * self.scale**2
        else:
            out = np.matmul(np.where(self.used, variance, 0.0), self._squared.T) * self.scale**2
        return out.astype(np.result_type(variance.dtype, np.float32), copy=False)

    def to_cell(self, pos: np.ndarray) -> np.ndarray:
        """Positions ``[..., 3]`` in the input's units and axes -> the cell frame, metres (``pos`` itself when the
        transform is the identity)."""
        if self.identity_frame:
            return pos
        with np.errstate(invalid="ignore", over="ignore"):  # an infinite or huge coordinate: refused by the caller
            return pos @ self.linear.T + self.offset

    def from_cell(self, pos: np.ndarray) -> np.ndarray:
        """The inverse of :meth:`to_cell`: cell-frame metres -> the input's units and axes."""
        if self.identity_frame:
            return pos
        return (pos - self.offset) @ self._inverse.T


def _specs(sk: SkeletonSection, preset: Preset | None, inputs: list[str], model: list[str],
           src: str) -> dict[str, _Spec]:
    """Model joint -> how it is got: the preset's entries, the cell's over them, then the same-named input joint."""
    specs: dict[str, _Spec] = {}
    layers = [(preset.mapping, preset.derived, preset.path, "")] if preset else []
    for mapping, derived, file, prefix in layers + [(sk.mapping, sk.derived, src, "skeleton.")]:
        layer: dict[str, _Spec] = {}
        for joint, target in mapping.items():
            key = f"{prefix}mapping.{joint}"
            if target not in model:
                raise ConfigError(file, key, f"{target!r} is not one of the model's joints ({', '.join(model)})")
            if target in layer:
                raise ConfigError(file, key, f"{target} is already mapped from {layer[target].joint!r}")
            layer[target] = _Spec(joint, None, file, key)
        for target, how in derived.items():
            key = f"{prefix}derived.{target}"
            if target not in model:
                raise ConfigError(file, key, f"{target!r} is not one of the model's joints ({', '.join(model)})")
            if target in layer:
                raise ConfigError(file, key, f"{target} is also mapped by {prefix}mapping")
            layer[target] = _Spec(None, how, file, key)
        specs |= layer
    for joint in model:
        if joint not in specs and joint in inputs:
            specs[joint] = _Spec(joint, None, src, "skeleton.joint_names")
    missing = [j for j in model if j not in specs]
    if missing:
        raise ConfigError(src, "skeleton", f"input joints do not provide the model's joints {missing} (map them "
                          "with skeleton.mapping or skeleton.derived, or choose a skeleton.preset)")
    return specs


class _Resolver:
    """Each model joint's row of the matrix (its weights over the input joints) and the input joints it uses."""

    def __init__(self, inputs: list[str], model: list[str], specs: dict[str, _Spec]):
        self.inputs, self.model, self.specs = inputs, model, specs
        self.index = {n: i for i, n in enumerate(inputs)}
        self.rows: dict[str, tuple[np.ndarray, set[int]]] = {}

    def solve(self) -> tuple[np.ndarray, np.ndarray]:
        matrix = np.zeros((len(self.model), len(self.inputs)))
        uses = np.zeros(matrix.shape, bool)
        for m, joint in enumerate(self.model):
            row, used = self.row(joint, [])
            matrix[m], uses[m, sorted(used)] = row, True
        return matrix, uses

    def row(self, joint: str, stack: list[str]) -> tuple[np.ndarray, set[int]]:
        if joint in self.rows:
            return self.rows[joint]
        spec, stack = self.specs[joint], stack + [joint]
        if spec.joint is not None:
            if spec.joint not in self.index:
                raise ConfigError(spec.file, spec.key, f"{spec.joint!r} is not one of the input joints "
                                  f"({', '.join(self.inputs[:8])}{', ...' if len(self.inputs) > 8 else ''})")
            out = self.unit(self.index[spec.joint])
        else:
            out = self.derived(spec, stack)
        self.rows[joint] = out
        return out

    def derived(self, spec: _Spec, stack: list[str]) -> tuple[np.ndarray, set[int]]:
        how, row, used = spec.derived, np.zeros(len(self.inputs)), set()
        if not how.mean:
            raise ConfigError(spec.file, f"{spec.key}.mean", "must name at least one joint and its weight")
        terms = [(name, weight, f"{spec.key}.mean") for name, weight in how.mean.items()]
        if how.extend is not None:
            e = how.extend
            if set(e) != {"from", "to", "fraction"} or not isinstance(e["fraction"], float) or \
                    not all(isinstance(e[k], str) for k in ("from", "to")):
                raise ConfigError(spec.file, f"{spec.key}.extend", "must be {from: JOINT, to: JOINT, fraction: "
                                  f"NUMBER}}, got {e!r}")
            terms += [(e["to"], e["fraction"], f"{spec.key}.extend.to"),
                      (e["from"], -e["fraction"], f"{spec.key}.extend.from")]
        for name, weight, key in terms:
            r, u = self.term(name, spec.file, key, stack)
            row, used = row + weight * r, used | u
        return row, used

    def term(self, name: str, file: str, key: str, stack: list[str]) -> tuple[np.ndarray, set[int]]:
        """An input joint's unit row, or a model joint's row (resolved first)."""
        if name in self.index:
            return self.unit(self.index[name])
        if name in self.specs:
            if name in stack:
                raise ConfigError(file, key, f"a joint depends on itself: {' -> '.join(stack + [name])}")
            return self.row(name, stack)
        raise ConfigError(file, key, f"unknown joint {name!r}: neither an input joint "
                          f"({', '.join(self.inputs[:8])}{', ...' if len(self.inputs) > 8 else ''}) nor a model joint")

    def unit(self, i: int) -> tuple[np.ndarray, set[int]]:
        row = np.zeros(len(self.inputs))
        row[i] = 1.0
        return row, {i}


def axis_turn(sensor_up: str, cell_up: str) -> np.ndarray:
    """The proper rotation (a signed permutation) taking the signed axis ``sensor_up`` (``-y``) onto ``cell_up``:
    90 degrees about their common normal, 180 degrees about the next axis for opposite senses, else none."""
    u = np.zeros(3)
    u["xyz".index(sensor_up[-1])] = -1.0 if sensor_up.startswith("-") else 1.0
    v = np.zeros(3)
    v["xyz".index(cell_up[-1])] = -1.0 if cell_up.startswith("-") else 1.0
    if (u == v).all():
        return np.eye(3)
    if (u == -v).all():
        w = np.roll(np.abs(u), 1)  # the next axis: 180 degrees about it
        return 2.0 * np.outer(w, w) - np.eye(3)
    w = np.cross(u, v)  # 90 degrees about w: R = [w]x + w w^T takes u to w x u = v
    cross = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    return cross + np.outer(w, w)


def quaternion_matrix(q) -> np.ndarray:
    """The rotation matrix of the quaternion ``[qx, qy, qz, qw]``, normalised first."""
    x, y, z, w = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def frame_transform(units: str, sensor_up: str, handedness: str, cell_up: str, rotation=(0.0, 0.0, 0.0, 1.0),
                    translation=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """``(linear [3, 3], offset [3])`` with ``p_cell = linear @ p + offset`` (see the module's docstring)."""
    hand = np.eye(3)
    if handedness == "left":
        k = next(i for i in range(3) if "xyz"[i] != sensor_up[-1])
        hand[k, k] = -1.0
    linear = quaternion_matrix(rotation) @ axis_turn(sensor_up, cell_up) @ hand * UNITS[units]
    linear[np.abs(linear) < 1e-15] = 0.0  # exact zeros: an identity stays the identity
    return linear, np.asarray(translation, float)
