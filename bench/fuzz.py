"""Fuzzing, with Hypothesis, of every parser that untrusted (network) or user (files) bytes reach.

    .venv/bin/python -m bench.fuzz [--minutes 10] [--targets skeleton_cdr ...] [--json bench/results/fuzzing.json]

Each target draws valid inputs from a structure-aware strategy (a SkeletonFrame, a Zenoh key, a cell YAML, a real
recording, a real checkpoint), then mutates them (bit flips, interesting 32-bit counts, truncation, insertion,
splices; records of an MCAP, entries of a safetensors header, lines of a YAML), so that the inputs get past the
first check and reach the deep code. The properties, for every input:

- no exception but the documented one (``CdrError``, ``ConfigError``, ``DatasetError``, ``CheckpointError``, or a
  named fault), whose message is one line; nothing slower than :data:`HANG_S`;
- for a valid input, decode(encode(x)) == x (and the hand-written CDR reader agrees with the typestore).

``tests/test_fuzz.py`` runs each target for a few seconds (derandomized); this runs each for ``--minutes`` with fresh
seeds, counting the examples and the distinct failures (by exception type and the line that raised it).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import re
import shutil
import signal
import struct
import tempfile
import time
import traceback
import typing
from collections.abc import Callable
from dataclasses import dataclass, fields, is_dataclass
from pathlib import Path
from typing import Any, Literal, Union

import numpy as np
import yaml
from hypothesis import HealthCheck, Phase, given, seed, settings
from hypothesis import strategies as st

from bench.cells import ROOT, save
from edge import messages
from edge.messages import skeleton_cdr
from edge.types import TRACK_ID, RawMessage

HANG_S = 20.0  # an example slower than this is a hang
MODEL_JOINTS = ["Hip", "RHip", "RKnee", "RAnkle", "LHip", "LKnee", "LAnkle", "Spine", "Thorax", "Neck", "Head",
                "LShoulder", "LElbow", "LWrist", "RShoulder", "RElbow", "RWrist"]
PARENTS = [-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 9, 8, 11, 12, 8, 14, 15]
BASE = "hrc/cell1"


class Hang(BaseException):
    """An example ran past its time (a BaseException: a parser's own ``except Exception`` cannot hide it)."""


@contextlib.contextmanager
def time_limit(seconds: float):
    """Raises :class:`Hang` in this (the main) thread after ``seconds``; the timer it replaces (pytest-timeout's)
    is put back with what was left of it."""
    def expired(*_):
        raise Hang()

    start = time.monotonic()
    old_handler = signal.signal(signal.SIGALRM, expired)
    old_left, _ = signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    except Hang:
        raise AssertionError(f"hang: over {seconds:g} s") from None
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old_handler)
        if old_left:
            signal.setitimer(signal.ITIMER_REAL, max(old_left - (time.monotonic() - start), 1e-3))


def refused(errors: tuple[type[BaseException], ...], fn: Callable, *args, **kwargs):
    """``fn(*args)``'s result, or None when it raised one of ``errors`` with a one-line, non-empty message; any
    other exception goes through (the fuzzer's failure)."""
    try:
        return fn(*args, **kwargs)
    except errors as exc:
        one_line(str(exc), type(exc).__name__)
        return None


def one_line(text: str, what: str) -> None:
    assert text and "\n" not in text and "\r" not in text, f"{what} is not one line: {text[:300]!r}"


# -- mutations of bytes ---------------------------------------------------------------------------------------

INTERESTING_U32 = (0, 1, 2, 3, 4, 5, 16, 17, 51, 0x7F, 0x80, 0xFF, 0x100, 0xFFFF, 0x10000, 0x7FFFFFFF, 0x80000000,
                   0xFFFFFFFE, 0xFFFFFFFF)
_AT = st.integers(0, 1 << 24)  # an offset, taken modulo the length (so that it shrinks towards the start)
BYTE_OPS = st.one_of(
    st.tuples(st.just("flip"), _AT, st.integers(0, 7)),
    st.tuples(st.just("byte"), _AT, st.sampled_from([0, 1, 0x7F, 0x80, 0xFF, 0x0A, 0x2F]) | st.integers(0, 255)),
    st.tuples(st.just("word"), _AT, st.sampled_from(INTERESTING_U32) | st.integers(0, 0xFFFFFFFF), st.booleans()),
    st.tuples(st.just("truncate"), _AT),
    st.tuples(st.just("delete"), _AT, st.integers(1, 64)),
    st.tuples(st.just("insert"), _AT, st.binary(min_size=1, max_size=16)),
    st.tuples(st.just("splice"), _AT, _AT, st.integers(1, 512)),  # a copy of [a, a + n) inserted at b
)


def named(value, name: str):
    """``value`` (bytes or str) shown as ``<name: N bytes>`` in a failing example, not written out."""
    class Named(type(value)):
        def __repr__(self) -> str:
            return f"<{name}: {len(self)} {'bytes' if isinstance(self, bytes) else 'characters'}>"

    return Named(value)


def mutate(data: bytes, ops) -> bytes:
    """``data`` with each of ``ops`` (drawn from :data:`BYTE_OPS`) applied in turn."""
    b = bytearray(data)
    for op in ops:
        kind, at = op[0], op[1] % (len(b) + 1)
        if kind == "insert":
            b[at:at] = op[2]
        elif kind == "truncate":
            del b[at:]
        elif not b:
            continue
        elif kind == "flip":
            b[at % len(b)] ^= 1 << op[2]
        elif kind == "byte":
            b[at % len(b)] = op[2]
        elif kind == "word":
            i = (at - at % 4) % len(b)
            b[i:i + 4] = struct.pack("<I" if op[3] else ">I", op[2])[:len(b) - i]
        elif kind == "delete":
            del b[at:at + op[2]]
        else:  # splice
            b[op[2] % len(b):op[2] % len(b)] = b[at:at + op[3]]
    return bytes(b)


def mutated(valid: st.SearchStrategy, max_ops: int = 4) -> st.SearchStrategy:
    """Valid bytes, then one to ``max_ops`` mutations of them."""
    return st.builds(mutate, valid, st.lists(BYTE_OPS, min_size=1, max_size=max_ops))


# -- SkeletonFrame CDR ----------------------------------------------------------------------------------------

F32 = st.floats(width=32, allow_nan=True, allow_infinity=True) | st.sampled_from([0.0, -0.0, 1e-40, 3e38, -1e5, 49.9])
TRACKS = st.from_regex(TRACK_ID, fullmatch=True)
TEXT = st.text(max_size=12) | st.sampled_from(["cell", "", "p1\n", "x\x00y", "\u2028", "é" * 40, "a" * 300])


@dataclass(frozen=True)
class DrawnFrame:
    """A SkeletonFrame's fields, as a strategy draws them."""

    sec: int
    nanosec: int
    frame_id: str
    track_id: str
    joint_names: tuple[str, ...]
    positions: np.ndarray
    valid: np.ndarray
    variance: np.ndarray

    def message(self):
        return messages.msg_class(messages.SKELETON_FRAME)(
            header=messages.msg_class("std_msgs/msg/Header")(
                stamp=messages.msg_class("builtin_interfaces/msg/Time")(sec=self.sec, nanosec=self.nanosec),
                frame_id=self.frame_id),
            track_id=self.track_id, joint_names=list(self.joint_names), positions=self.positions, valid=self.valid,
            variance=self.variance)

    def written(self) -> bytes:
        return skeleton_cdr.write(self.sec, self.nanosec, self.frame_id, self.track_id,
                                  skeleton_cdr.names_block(list(self.joint_names)), self.positions, self.valid,
                                  self.variance)


@st.composite
def skeletons(draw, names: list[str] | None = None, consistent: bool | None = None) -> DrawnFrame:
    """A SkeletonFrame: ``names`` (or drawn names), arrays of matching sizes unless ``consistent`` is False."""
    joint_names = names if names is not None else draw(st.lists(TEXT, max_size=20))
    j = len(joint_names)
    sizes = (3 * j, j, draw(st.sampled_from([0, j])))
    if consistent is False or (consistent is None and draw(st.integers(0, 4)) == 0):
        sizes = tuple(draw(st.integers(0, 3 * j + 3)) for _ in sizes)
    positions = draw(st.lists(F32, min_size=sizes[0], max_size=sizes[0]))
    valid = draw(st.lists(st.sampled_from([0, 1, 1, 1, 2, 255]), min_size=sizes[1], max_size=sizes[1]))
    variance = draw(st.lists(F32, min_size=sizes[2], max_size=sizes[2]))
    return DrawnFrame(draw(st.integers(-2**31, 2**31 - 1)), draw(st.integers(0, 2**32 - 1)), draw(TEXT),
                    draw(TRACKS | TEXT), tuple(joint_names), np.array(positions, np.float32),
                    np.array(valid, np.uint8), np.array(variance, np.float32))


def _same_array(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.astype(a.dtype.newbyteorder("=")).tobytes() == b.astype(
        b.dtype.newbyteorder("=")).tobytes()


def _fields_match(ours: skeleton_cdr.SkeletonFields, msg, expected_names) -> None:
    names = list(expected_names) if ours.joint_names is None else ours.joint_names
    assert (ours.sec, ours.nanosec, ours.frame_id, ours.track_id, names) == (
        msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id, msg.track_id, list(msg.joint_names))
    for ours_a, theirs in ((ours.positions, msg.positions), (ours.valid, msg.valid), (ours.variance, msg.variance)):
        assert _same_array(ours_a, theirs), (ours_a, theirs)


def cdr_strategy(ctx) -> st.SearchStrategy:
    """(reader's names, payload, the frame it encodes or None when mutated)."""
    def encoded(x: DrawnFrame, how: str):
        store = messages.typestore()
        if how == "ours":
            return x.written()
        return bytes(store.serialize_cdr(x.message(), messages.SKELETON_FRAME, little_endian=how == "le"))

    names = st.sampled_from([MODEL_JOINTS, [], ["a"]])
    frame = st.one_of(skeletons(MODEL_JOINTS), skeletons())
    valid = st.tuples(names, frame, st.sampled_from(["ours", "le", "be"])).map(
        lambda t: (t[0], encoded(t[1], t[2]), t[1]))
    broken = st.tuples(names, mutated(st.tuples(frame, st.sampled_from(["ours", "be"])).map(
        lambda t: encoded(*t)), 6)).map(lambda t: (t[0], t[1], None))
    return st.one_of(valid, broken, st.tuples(names, st.binary(max_size=64), st.none()))


def cdr_check(ctx, example) -> None:
    names, payload, frame = example
    ours = refused((skeleton_cdr.CdrError,), skeleton_cdr.SkeletonReader(names).read, payload)
    if frame is not None:  # valid: read back as written, and our bytes are the typestore's
        assert ours is not None, "a valid SkeletonFrame was refused"
        _fields_match(ours, frame.message(), names)
        assert frame.written() == bytes(messages.typestore().serialize_cdr(frame.message(), messages.SKELETON_FRAME))
    elif ours is not None:  # accepted: the typestore reads the same (the reader is at most stricter)
        _fields_match(ours, messages.decode(payload, messages.SKELETON_FRAME), names)


# -- the frame decoder, the attachment, the ROS 2 topic -------------------------------------------------------

FAULT_KINDS = {"unknown_key", "type_hash", "oversized", "malformed", "unknown_track", "joint_count", "joint_names",
               "nan", "absurd"}


@dataclass
class Decoders:
    """The decoders a cell builds: the model's joints in metres, a preset (derived joints, mm, z up), ROS 2 on."""

    plain: Any
    preset: Any
    ros: Any

    @classmethod
    def build(cls) -> Decoders:
        from edge.config import CellConfig
        from edge.io.axes import CellRotation
        from edge.io.decode import FrameDecoder
        from edge.typedconfig import from_dict

        def decoder(doc: dict):
            cfg = from_dict(CellConfig, doc, "fuzz")
            if cfg.ros2.enabled:
                cfg.ros2.fill(cfg.zenoh)  # the topics left null, as load_config names them
            return FrameDecoder.from_config(cfg, MODEL_JOINTS, CellRotation(cfg.skeleton.up_axis, "y"))

        return cls(decoder({}), decoder({"skeleton": {"preset": "azure_kinect32", "sensor_up_axis": "z"}}),
                   decoder({"ros2": {"enabled": True}, "skeleton": {"up_axis": "z"}}))


def _keys(decoder, track: str) -> st.SearchStrategy:
    ros = decoder.ros_key or f"0/{BASE}/skeletons/transfusion_msgs::msg::dds_::SkeletonFrame_/RIHS01_00"
    head = ros.rsplit("/", 1)[0]
    return st.one_of(
        st.just(f"{BASE}/skeleton/{track}"), st.just(ros), TRACKS.map(lambda t: f"{BASE}/skeleton/{t}"),
        st.text(max_size=8).map(lambda t: f"{BASE}/skeleton/{track}{t}"),
        st.from_regex(r"RIHS01_[0-9a-f]{64}|[A-Za-z0-9_]{0,70}", fullmatch=True).map(lambda h: f"{head}/{h}"),
        st.text(max_size=40), st.just(f"{BASE}/skeleton/" + "a" * 300), st.just(f"{BASE}/skeleton/{track}\n"))


ATTACHMENTS = st.one_of(
    st.none(), st.builds(lambda s, t, g: messages.Attachment(s, t, g).encode(), st.integers(-2**63, 2**63 - 1),
                         st.integers(-2**63, 2**63 - 1), st.binary(min_size=16, max_size=16)),
    st.binary(max_size=80), mutated(st.just(messages.Attachment(1, 1, bytes(16)).encode()), 2))


@st.composite
def raw_messages(draw, ctx) -> tuple[str, RawMessage, bool]:
    """(which decoder, the sample as the ingest thread gets it, whether it is a valid frame on its own key)."""
    which = draw(st.sampled_from(["plain", "preset", "ros"]))
    decoder = getattr(ctx.decoders, which)
    frame = draw(skeletons(decoder.input_joints, consistent=draw(st.integers(0, 5)) > 0))
    payload = frame.written()
    key = draw(_keys(decoder, frame.track_id))
    if draw(st.integers(0, 2)) == 0:
        payload = mutate(payload, draw(st.lists(BYTE_OPS, min_size=1, max_size=4)))
    size = len(payload) + draw(st.sampled_from([0, 0, 0, 1, 1 << 20]))
    clean = (payload == frame.written() and size == len(payload) and len(frame.valid) == len(decoder.input_joints)
             and len(frame.positions) == 3 * len(frame.valid) and TRACK_ID.fullmatch(frame.track_id) is not None
             and key in (f"{BASE}/skeleton/{frame.track_id}", decoder.ros_key))
    return which, RawMessage(key, payload, draw(ATTACHMENTS), 0.0, size), clean


def decode_check(ctx, example) -> None:
    from edge.io.decode import parse_attachment

    which, raw, clean = example
    decoder = getattr(ctx.decoders, which)
    frame, faults = decoder.decode(raw)
    for fault in faults:
        assert fault.kind in FAULT_KINDS, fault.kind
        assert fault.detail.isprintable(), f"fault detail not escaped: {fault.detail!r}"
    assert (frame is None) == any(f.refused for f in faults), (frame, faults)
    if frame is not None:
        assert TRACK_ID.fullmatch(frame.track_id) and frame.positions.shape == (len(MODEL_JOINTS), 3)
        assert np.isfinite(frame.positions).all() and np.abs(frame.positions).max(initial=0) <= 50.0 + 1e-3
        assert not frame.positions[~frame.valid].any()
        assert frame.variance is None or (frame.variance.shape == (len(MODEL_JOINTS),)
                                          and np.isfinite(frame.variance).all())
    if clean:
        assert frame is not None, faults
        msg = messages.decode(raw.payload, messages.SKELETON_FRAME)
        assert frame.track_id == msg.track_id
        if which == "plain":  # the identity map: decode(encode(x)) == x, bad joints zeroed
            pos = np.asarray(msg.positions, np.float32).reshape(-1, 3)
            keep = (np.asarray(msg.valid) != 0) & np.isfinite(pos).all(1) & (np.abs(pos) <= 50.0).all(1)
            np.testing.assert_array_equal(frame.valid, keep)
            np.testing.assert_array_equal(frame.positions, np.where(keep[:, None], pos, 0.0))
    att, fault = parse_attachment(raw)
    assert att is None or (att.sequence_number >= 0 and att.source_timestamp > 0 and att.encode() == raw.attachment)
    assert fault is None or (att is None and fault.kind == "attachment" and fault.detail.isprintable())


def ros_check(ctx, example) -> None:
    """A SkeletonFrame on the ROS 2 topic: the message names the track (checked whole), another type hash is
    refused as one; any other key is not the topic."""
    key, raw_payload, track = example
    decoder = ctx.decoders.ros
    frame, faults = decoder.decode(RawMessage(key, raw_payload, None, 0.0))
    kinds = {f.kind for f in faults}
    head = decoder.ros_key.rsplit("/", 1)[0]
    if key == decoder.ros_key and TRACK_ID.fullmatch(track):
        assert frame is not None and frame.track_id == track, faults
    elif key == decoder.ros_key:
        assert frame is None and kinds == {"unknown_track"}, faults
    elif key.rsplit("/", 1)[0] == head:
        assert frame is None and kinds == {"type_hash"}, faults
    elif not key.startswith(f"{BASE}/skeleton/"):
        assert frame is None and kinds == {"unknown_key"}, faults
    for fault in faults:
        assert fault.detail.isprintable(), fault.detail


def ros_strategy(ctx) -> st.SearchStrategy:
    decoder = ctx.decoders.ros

    def build(frame: DrawnFrame, key: str):
        return key, frame.written(), frame.track_id

    frames = skeletons(decoder.input_joints, consistent=True)
    return frames.flatmap(lambda f: st.tuples(st.just(f), _keys(decoder, f.track_id) | st.just(
        decoder.ros_key))).map(lambda t: build(*t))


def attachment_strategy(ctx) -> st.SearchStrategy:
    att = st.builds(messages.Attachment, st.integers(-2**63, 2**63 - 1), st.integers(-2**63, 2**63 - 1),
                    st.binary(min_size=16, max_size=16))
    return st.one_of(att, ATTACHMENTS.filter(lambda b: b is not None), st.binary(min_size=33, max_size=33))


def attachment_check(ctx, example) -> None:
    if isinstance(example, messages.Attachment):
        assert messages.Attachment.decode(example.encode()) == example
        return
    for data in (example, bytearray(example), memoryview(example)):
        att = messages.Attachment.decode(data)
        assert att is None or att.encode() == bytes(example)  # it reads exactly the encodings


# -- the cell YAML --------------------------------------------------------------------------------------------

LAUGHS = "[" + ", ".join(f"&l{i} [" + ", ".join([f"*l{i - 1}" if i else "x"] * 9) + "]" for i in range(9)) + "]"
YAML_TOKENS = ["null", "~", "true", "no", "-1", "0", "1e309", ".nan", "-.inf", "[]", "{}", "''", "'\\x00'",
               "!!binary AAAA", "2101-12-14", "0o17", "0x1F", "1_000", "&a x", "*a", "*nope", "? [a]", "[1, [2]]",
               "{a: {b: {c: d}}}", "!!python/object/apply:os.getcwd []", "!!set {a, b}", "|\n  text",
               "'" + "y" * 500 + "'", "1" * 400, "1" * 5000, "-" + "9" * 40, "shipped:nope", "shipped:transfusion-cmu",
               "azure_kinect32", "tcp/127.0.0.1:7447", "/a/b", "\t", ": :", "- - -", "\"\\ud800\"", LAUGHS]
LINE_OPS = st.one_of(
    st.tuples(st.just("delete"), _AT), st.tuples(st.just("duplicate"), _AT), st.tuples(st.just("swap"), _AT, _AT),
    st.tuples(st.just("indent"), _AT, st.integers(-4, 4)),
    st.tuples(st.just("value"), _AT, st.sampled_from(YAML_TOKENS)),
    st.tuples(st.just("insert"), _AT, st.sampled_from(YAML_TOKENS).map(lambda t: f"x: {t}")))


def mutate_lines(text: str, ops) -> str:
    lines = text.split("\n")
    for op in ops:
        i = op[1] % len(lines)
        if op[0] == "delete" and len(lines) > 1:
            del lines[i]
        elif op[0] == "duplicate":
            lines.insert(i, lines[i])
        elif op[0] == "swap":
            j = op[2] % len(lines)
            lines[i], lines[j] = lines[j], lines[i]
        elif op[0] == "indent":
            lines[i] = " " * max(0, op[2]) + lines[i][max(0, -op[2]):]
        elif op[0] == "value":
            head, sep, _ = lines[i].partition(": ")
            lines[i] = f"{head}{sep or ': '}{op[2]}"
        elif op[0] == "insert":
            lines.insert(i, lines[i][:len(lines[i]) - len(lines[i].lstrip())] + op[2])
    return "\n".join(lines)


ANY_YAML = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
                        lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner,
                                                                                    max_size=3), max_leaves=8)


def _yaml_value(tp, names, key: bool = False) -> st.SearchStrategy:
    """A value for a key of type ``tp`` (mostly of that type), or any YAML value (a scalar for a mapping's key)."""
    anything = st.none() | st.integers() | st.text(max_size=8) if key else ANY_YAML
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if is_dataclass(tp):
        typed = _section(tp, names)
    elif origin is Literal:
        typed = st.sampled_from(args)
    elif origin in (Union, __import__("types").UnionType):
        typed = st.one_of([st.none() if a is type(None) else _yaml_value(a, names) for a in args])
    elif origin in (list, tuple):
        typed = st.lists(_yaml_value(args[0] if args else Any, names), max_size=5)
    elif origin is dict:
        typed = st.dictionaries(_yaml_value(args[0], names, key=True), _yaml_value(args[1], names), max_size=4)
    elif tp is bool:
        typed = st.booleans()
    elif tp is int:
        typed = st.integers(-3, 100) | st.sampled_from([0, 1, 2**31, 2**63, 10**400, -10**400])
    elif tp is float:
        typed = st.floats() | st.integers(-3, 100) | st.sampled_from([1e-6, 0.5, 1e308, 10**400])
    elif tp is str:
        typed = st.sampled_from(names) | st.text(max_size=12)
    else:
        typed = anything
    return st.integers(0, 3).flatmap(lambda i: typed if i else anything)  # mostly typed (and a short repr)


def _section(cls, names) -> st.SearchStrategy:
    hints = typing.get_type_hints(cls)
    keys = {f.name: _yaml_value(hints[f.name], names) for f in fields(cls) if f.init and f.name != "source_file"}
    return st.fixed_dictionaries({}, optional=keys)


def yaml_strategy(ctx) -> st.SearchStrategy:
    """(the cell file's bytes, a preset file's bytes or None): a document drawn from the sections' types, or a
    mutated real one (configs/cell.yaml, the starter file, a preset)."""
    from edge.config import CellConfig
    from edge.config_reference import starter_yaml
    from edge.io.skeletons import presets

    own = ("skeleton:\n  preset: preset.yaml\n  units: mm\n  derived:\n    Hip: {mean: {LHip: 0.5, RHip: 0.5}}\n"
           "  sensor_to_cell: {translation: [1, 0, 0], rotation: [0, 0, 0.7071068, 0.7071068]}\n"
           "ros2: {enabled: true, domain_id: 3}\nsource: {kind: zenoh}\n")  # a preset file, derived joints, ROS 2
    seeds = [named((ROOT / "configs" / "cell.yaml").read_text(), "configs/cell.yaml"),
             named(starter_yaml(), "the starter file"), named(own, "a cell with a preset file")]
    preset_text = named((ROOT / "edge" / "assets" / "skeletons" / "azure_kinect32.yaml").read_text(), "azure_kinect32")
    names = MODEL_JOINTS + presets() + ["preset.yaml", "shipped:transfusion-cmu", "shipped:demo-clips", "mm", "/a/b_c",
                                        "tcp/127.0.0.1:7447", "HIP_LEFT", "../recordings"]
    typed = _section(CellConfig, names).map(lambda d: yaml.safe_dump(d, allow_unicode=True))
    text = st.one_of(typed, st.builds(mutate_lines, st.sampled_from(seeds), st.lists(LINE_OPS, min_size=1,
                                                                                     max_size=4)))
    data = st.one_of(text.map(str.encode), mutated(text.map(str.encode), 3))
    preset = st.one_of(st.none(), st.builds(lambda t, ops: mutate_lines(t, ops).encode(), st.just(preset_text),
                                            st.lists(LINE_OPS, max_size=3)))
    return st.tuples(data, preset)


def yaml_check(ctx, example) -> None:
    """load_config, then the decoder the cell builds from it: a ConfigError naming the file, or a configuration."""
    from edge.config import load_config
    from edge.io.axes import CellRotation
    from edge.io.decode import FrameDecoder
    from edge.typedconfig import ConfigError

    data, preset = example
    path = ctx.folder / "yaml" / "cell.yaml"
    path.parent.mkdir(exist_ok=True)
    path.write_bytes(data)
    (path.parent / "preset.yaml").unlink(missing_ok=True)
    if preset is not None:
        (path.parent / "preset.yaml").write_bytes(preset)
    try:
        cfg = load_config(path)
        FrameDecoder.from_config(cfg, MODEL_JOINTS, CellRotation(cfg.skeleton.up_axis, "y"))
    except ConfigError as exc:
        one_line(str(exc), "ConfigError")
        named_file = exc.source
        assert str(exc).startswith(f"{named_file}: ") and (named_file == str(path) or Path(named_file).is_file()), exc


# -- recordings: trainer import-recordings, edge-recover ------------------------------------------------------

def make_recording(folder: Path) -> Path:
    """A real small recording as edge-predict writes it: two people for 3 s at 50 Hz through the decoder, the
    track table and the recording tap (input, filtered and rejected frames), in several chunks."""
    from edge.config import CellConfig
    from edge.io.axes import CellRotation
    from edge.io.decode import FrameDecoder
    from edge.pipeline.tracks import TrackTable
    from edge.recording.recorder import Recorder
    from edge.recording.tap import RecordTap
    from edge.typedconfig import from_dict

    cfg = from_dict(CellConfig, {"recording": {"flush_s": 0.05, "scene": False}}, "fuzz")
    meta = {"version": "fuzz", "model": "fuzz", "config": "{}", "model_joints": json.dumps(MODEL_JOINTS),
            "model_rate": "50.0", "model_parents": json.dumps(PARENTS), "up_axis": "y"}
    recorder = Recorder(folder, cfg.recording, "edge-20260101-000000-1", meta).start()
    turn = CellRotation("y", "y")
    decoder = FrameDecoder.from_config(cfg, MODEL_JOINTS, turn)
    table = TrackTable(17, 25, 50.0, cfg.filter)
    tap = RecordTap(recorder, cfg.recording, BASE, "cell", MODEL_JOINTS, PARENTS, turn)
    rng = np.random.default_rng(0)
    base = rng.normal(0, 0.3, (2, 17, 3)) + [[[0, 1, 0]], [[2, 1, 0]]]
    start = time.time() - 5.0
    for k in range(150):
        t = start + k / 50.0
        for p, track in enumerate(("p1", "p2")):
            pos = (base[p] + 0.1 * np.sin(2 * np.pi * 0.5 * t + np.arange(17)[:, None])).astype(np.float32)
            if k % 40 == 7:
                pos[3] = np.nan  # a joint used as missing: the frame is used, with a fault
            key = f"{BASE}/skeleton/{track}" if k % 50 != 11 else f"{BASE}/skeleton/{track}!"
            raw = RawMessage(key, messages.encode(messages.skeleton_frame(t, track, MODEL_JOINTS, pos),
                                                  messages.SKELETON_FRAME), None, t + 0.005)
            frame, faults = decoder.decode(raw)
            out, more = table.accept(frame, raw.received) if frame is not None else (None, [])
            if out is not None:
                tap.frame(raw, None)
                tap.filtered(frame.track_id, out.stamp, out.positions, out.variance, raw.received)
            for fault in faults + more:
                tap.rejected(fault, raw.received)
        if k % 30 == 29:
            time.sleep(0.15)  # the recorder ends a chunk
    recorder.close()
    return recorder.files[0]


def mcap_records(data: bytes) -> list[tuple[int, int]]:
    """(offset, size) of each record between the magics of an MCAP file."""
    out, at = [], 8
    while at + 9 <= len(data) - 8:
        (length,) = struct.unpack_from("<Q", data, at + 1)
        out.append((at, 9 + length))
        at += 9 + length
    return out


RECORD_OPS = st.one_of(
    st.tuples(st.just("drop"), _AT), st.tuples(st.just("duplicate"), _AT, _AT), st.tuples(st.just("swap"), _AT, _AT),
    st.tuples(st.just("cut"), _AT, st.floats(0, 1)), st.tuples(st.just("damage"), _AT, st.lists(BYTE_OPS, min_size=1,
                                                                                                max_size=3)))


def mutate_mcap(data: bytes, record_ops, byte_ops) -> bytes:
    """The file's records dropped, duplicated, swapped, one cut short or damaged inside; then bytes mutated."""
    spans = mcap_records(data)
    parts = [data[a:a + n] for a, n in spans]
    cut = None
    for op in record_ops:
        if not parts:
            break
        i = op[1] % len(parts)
        if op[0] == "drop":
            del parts[i]
        elif op[0] == "duplicate":
            parts.insert(op[2] % (len(parts) + 1), parts[i])
        elif op[0] == "swap":
            j = op[2] % len(parts)
            parts[i], parts[j] = parts[j], parts[i]
        elif op[0] == "cut":
            cut = sum(map(len, parts[:i])) + int(op[2] * len(parts[i]))
        else:
            parts[i] = parts[i][:9] + mutate(parts[i][9:], op[2])  # inside the record, its opcode and length kept
    out = data[:8] + b"".join(parts) + data[-8:]
    if cut is not None:
        out = out[:8 + cut]
    return mutate(out, byte_ops)


def cut(data: bytes, n: int) -> bytes:
    return data[:n]


META_KEYS = ("model_joints", "model_parents", "model_rate", "up_axis")
META_VALUES = st.one_of(
    st.sampled_from(["0", "-50", "nan", "inf", "1e-300", "1e300", "", "[]", "{}", "[1]", "null", '"y"', "q", "z",
                     "[-1, 0, 0]", '["a", "a"]']), st.text(max_size=6),
    st.lists(st.sampled_from(MODEL_JOINTS + ["x", ""]), max_size=18).map(json.dumps),
    st.lists(st.integers(-2, 17) | st.sampled_from([1.5, "a", None]), max_size=18).map(lambda p: json.dumps([-1] + p)))


def rewrite_metadata(data: bytes, key: int, value: str) -> bytes:
    """The recording written again (as a valid MCAP, in chunks of 16 kB) with one skeleton metadata value changed."""
    import io

    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    out = io.BytesIO()
    reader, writer = make_reader(io.BytesIO(data)), Writer(out, chunk_size=16384, compression=CompressionType.ZSTD)
    writer.start(profile="ros2", library="bench.fuzz")
    for record in reader.iter_metadata():
        writer.add_metadata(record.name, dict(record.metadata) | {META_KEYS[key % len(META_KEYS)]: value})
    schemas, channels = {}, {}
    for schema, channel, message in reader.iter_messages():
        if schema.id not in schemas:
            schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
        if channel.id not in channels:
            channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding, schemas[schema.id])
        writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time)
    writer.finish()
    return named(out.getvalue(), f"the recording with {META_KEYS[key % len(META_KEYS)]} {value!r}")


def mcap_strategy(ctx) -> st.SearchStrategy:
    """(the real recording, cut short or damaged; with --config or not)."""
    data = named(ctx.recording_bytes, "the recording")
    source = st.one_of(st.just(data), st.builds(rewrite_metadata, st.just(data), _AT, META_VALUES))
    damaged = st.builds(mutate_mcap, source, st.lists(RECORD_OPS, max_size=3), st.lists(BYTE_OPS, max_size=2))
    return st.tuples(st.one_of(st.just(data), st.builds(cut, st.just(data), st.integers(0, len(data))), damaged),
                     st.booleans())


def _messages(path: Path) -> list[tuple]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [(c.topic, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages()]


def recover_check(ctx, example) -> None:
    """edge-recover: never fails, writes a valid file (its summary found) with the messages it counts; of a
    truncated recording, a prefix of the messages, byte for byte, in order."""
    from mcap.reader import make_reader

    from edge.recording.recover import recover

    data, _ = example
    truncation = data == ctx.recording_bytes[:len(data)]
    src, dst = ctx.folder / "recover" / "damaged.mcap", ctx.folder / "recover" / "out.mcap"
    src.parent.mkdir(exist_ok=True)
    src.write_bytes(data)
    result = recover(src, dst)
    assert result["stopped"] is None or "\n" not in result["stopped"], result["stopped"]
    with open(dst, "rb") as f:
        assert make_reader(f).get_summary() is not None
    got = _messages(dst)
    assert len(got) == result["messages"], (len(got), result)
    if truncation:
        assert got == ctx.recording_messages[:len(got)]
        if data == ctx.recording_bytes:
            assert result["stopped"] is None and got == ctx.recording_messages


def import_check(ctx, example) -> None:
    """trainer import-recordings (its function, as the CLI calls it; with --config or not): a report (the file
    imported, or skipped with the reason) or a DatasetError; the real recording imports both tracks."""
    from trainer.data.dataset import DatasetError, load_dataset
    from trainer.data.recordings import import_recordings

    data, with_config = example
    folder = ctx.folder / "import"
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir()
    (folder / "edge-20260101-000000-1-000.mcap").write_bytes(data)
    config = ctx.folder / "import-cell.yaml" if with_config else None
    report = refused((DatasetError,), import_recordings, [str(folder)], folder / "out.npz", min_seconds=1.0,
                     config=config)
    if data == ctx.recording_bytes:
        assert report is not None and report["splits"]["train"]["tracks"] == 2 and not report["skipped_files"]
    if report is not None:  # a dataset the trainer reads, its clips of the skeleton it names
        for line in report["skipped_files"]:
            one_line(line, "a skipped file's reason")
        dataset = load_dataset(folder / "out.npz")
        assert all(c.shape[1] == dataset.skeleton.joints for s in dataset.clips.values() for c in s.values())


# -- checkpoints ----------------------------------------------------------------------------------------------

def make_checkpoint(path: Path) -> Path:
    """A tiny real checkpoint (two blocks of width 8, 17 joints, canonical proportions) saved as edge does."""
    import torch

    from edge.model.checkpoint import Checkpoint, save_checkpoint
    from edge.model.motion import Normalisation, Skeleton
    from edge.model.network import ModelConfig, TransFusion

    torch.manual_seed(0)
    model = ModelConfig(observed=5, horizon=5, dct_rows=4, width=8, heads=2, depth=2, ff_width=8, dropout=0.0,
                        diffusion_steps=10, features=3 * 17)
    state = {k: v + 0.01 * torch.randn_like(v) for k, v in TransFusion(model).state_dict().items()}
    norm = Normalisation(np.zeros(51, np.float32), np.ones(51, np.float32))
    ckpt = Checkpoint(model, Skeleton(tuple(MODEL_JOINTS), tuple(PARENTS)), 50.0, "global", norm, state,
                      {"made_by": "bench.fuzz"}, bone_lengths=np.full(16, 0.2, np.float32))
    save_checkpoint(path, ckpt)
    return path


def _json_leaves(value, path=()):
    if isinstance(value, dict):
        return [p for k, v in value.items() for p in _json_leaves(v, path + (k,))] or [path]
    if isinstance(value, list):
        return [p for i, v in enumerate(value) for p in _json_leaves(v, path + (i,))] or [path]
    return [path]


def _json_replace(value, path, new):
    if not path:
        return new
    out = dict(value) if isinstance(value, dict) else list(value)
    out[path[0]] = _json_replace(value[path[0]], path[1:], new)
    return out


DTYPE_BYTES = {"F64": 8, "F32": 4, "F16": 2, "BF16": 2, "I64": 8, "I32": 4, "I16": 2, "I8": 1, "U8": 1, "BOOL": 1}
JSON_VALUES = st.one_of(st.integers(-2**63, 2**64), st.sampled_from([0, -1, 1, 3, 2**31, 10**6, 10**12, 10**400]),
                        st.floats(), st.text(max_size=8), st.none(), st.booleans(), st.lists(st.integers(-2, 20),
                                                                                              max_size=3), st.just({}))
HEADER_OPS = st.one_of(
    st.tuples(st.just("leaf"), _AT, JSON_VALUES),  # a leaf of the header (a dtype, a shape's entry, an offset)
    st.tuples(st.just("meta"), _AT, _AT, JSON_VALUES),  # a leaf of a JSON metadata value (model, skeleton, info)
    st.tuples(st.just("meta_text"), _AT, st.text(max_size=10) | st.sampled_from(["nan", "-1", "0", "inf", "{}"])),
    st.tuples(st.just("drop"), _AT), st.tuples(st.just("rename"), _AT, st.text(max_size=12)),
    st.tuples(st.just("retype"), _AT, st.sampled_from(list(DTYPE_BYTES))))  # another dtype, the same bytes


def mutate_safetensors(data: bytes, header_ops, byte_ops) -> bytes:
    """A safetensors file with its JSON header's entries changed (and written back with the right length),
    then bytes mutated."""
    (n,) = struct.unpack_from("<Q", data)
    header, blob = json.loads(data[8:8 + n]), data[8 + n:]
    for op in header_ops:
        names = sorted(header)
        name = names[op[1] % len(names)] if names else None
        if op[0] == "leaf" and name:
            leaves = _json_leaves(header)
            header = _json_replace(header, leaves[op[1] % len(leaves)], op[2])
        elif op[0] in ("meta", "meta_text") and isinstance(header.get("__metadata__"), dict) and header["__metadata__"]:
            meta = dict(header["__metadata__"])
            key = sorted(meta)[op[1] % len(meta)]
            if op[0] == "meta_text":
                meta[key] = op[2]
            else:
                with contextlib.suppress(ValueError, TypeError):  # (a value a leaf op made no JSON text)
                    value = json.loads(meta[key])
                    leaves = _json_leaves(value)
                    meta[key] = json.dumps(_json_replace(value, leaves[op[2] % len(leaves)], op[3]))
            header["__metadata__"] = meta
        elif op[0] == "retype" and isinstance(header.get(name), dict) and name != "__metadata__":
            entry = header[name]
            with contextlib.suppress(KeyError, TypeError, IndexError, ZeroDivisionError):
                size = entry["shape"][0] * DTYPE_BYTES[entry["dtype"]]
                if size % DTYPE_BYTES[op[2]] == 0:
                    entry["dtype"], entry["shape"][0] = op[2], size // DTYPE_BYTES[op[2]]
        elif op[0] == "drop" and name:
            del header[name]
        elif op[0] == "rename" and name:
            header[op[2]] = header.pop(name)
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    return mutate(struct.pack("<Q", len(text)) + text + blob, byte_ops)


def checkpoint_strategy(ctx) -> st.SearchStrategy:
    data = named(ctx.checkpoint_bytes, "the tiny checkpoint")
    return st.one_of(st.just(data), st.builds(cut, st.just(data), st.integers(0, len(data))), mutated(st.just(data), 4),
                     st.builds(mutate_safetensors, st.just(data), st.lists(HEADER_OPS, min_size=1, max_size=3),
                               st.lists(BYTE_OPS, max_size=1)))


def checkpoint_check(ctx, data: bytes) -> None:
    """load_checkpoint: a CheckpointError, or a checkpoint whose network builds from its weights, at a finite
    positive rate; the real one loads as saved."""
    from edge.model.checkpoint import CheckpointError, load_checkpoint

    path = ctx.folder / "ckpt" / "damaged.safetensors"
    path.parent.mkdir(exist_ok=True)
    path.write_bytes(data)
    ckpt = refused((CheckpointError,), load_checkpoint, path)
    if ckpt is not None:
        ckpt.build()
        assert math.isfinite(ckpt.rate) and ckpt.rate > 0, ckpt.rate
    if data == ctx.checkpoint_bytes:
        assert ckpt is not None and ckpt.info == {"made_by": "bench.fuzz"} and ckpt.proportions == "canonical"


# -- the robot's Prediction reader (edge.client) --------------------------------------------------------------

@st.composite
def predictions(draw):
    """A Prediction the predictor could publish: K hypotheses of F frames of J joints."""
    k, f, j = draw(st.integers(0, 3)), draw(st.integers(1, 4)), draw(st.integers(1, 5))
    floats = st.floats(-100, 100, width=32)

    def arr(n, elements=floats):
        return np.array(draw(st.lists(elements, min_size=n, max_size=n)), np.float32)

    parents = [-1] + [draw(st.integers(0, i - 1)) for i in range(1, j)]
    return messages.msg_class(messages.PREDICTION)(
        header=messages.msg_class("std_msgs/msg/Header")(
            stamp=messages.msg_class("builtin_interfaces/msg/Time")(sec=draw(st.integers(-2**31, 2**31 - 1)),
                                                                    nanosec=draw(st.integers(0, 10**9 - 1))),
            frame_id=draw(TEXT)), track_id=draw(TRACKS), joint_names=[draw(TEXT) for _ in range(j)],
        step=messages.duration(draw(st.sampled_from([0.02, 0.2, 1.0]))), hypotheses=k, horizon=f,
        positions=arr(k * f * j * 3), mean=arr(f * j * 3), radius90=arr(f * j, st.floats(0, 10, width=32)),
        centre_share=arr(f), hypotheses_share=arr(f), model=draw(TEXT), envelope=draw(st.sampled_from(
            ["joint 0.90", "body 0.99", "none", ""]) | TEXT), parents=np.array(parents, np.int32),
        limb_radius=arr(j, st.floats(0, 1, width=32)))


def client_strategy(ctx) -> st.SearchStrategy:
    encoded = predictions().map(lambda m: (m, messages.encode(m, messages.PREDICTION)))
    return st.one_of(encoded, mutated(encoded.map(lambda t: t[1]), 4).map(lambda b: (None, b)))


def client_check(ctx, example) -> None:
    from edge.client.cdr import CdrError, read_prediction

    msg, payload = example
    got = refused((CdrError,), read_prediction, payload)
    if msg is not None:
        assert got is not None, "a valid Prediction was refused"
    if got is not None:  # what it read is what the typestore reads
        theirs = msg if msg is not None else messages.decode(payload, messages.PREDICTION)
        assert (got.track_id, list(got.joint_names), got.model, got.envelope) == (
            theirs.track_id, list(theirs.joint_names), theirs.model, theirs.envelope)
        assert _same_array(got.positions.reshape(-1), theirs.positions)
        assert _same_array(got.radius90.reshape(-1), theirs.radius90)
        got.guarantee.body_miss(len(got.joint_names))
        got.frame_times()


# -- the targets and their runs -------------------------------------------------------------------------------

class Context:
    """What the targets fuzz, made once in ``folder``: a real recording, a tiny checkpoint, the decoders."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self._made: dict[str, Any] = {}

    def _once(self, name: str, make: Callable):
        if name not in self._made:
            self._made[name] = make()
        return self._made[name]

    @property
    def decoders(self) -> Decoders:
        return self._once("decoders", Decoders.build)

    @property
    def recording_bytes(self) -> bytes:
        def make():
            (self.folder / "import-cell.yaml").write_text("zenoh: {cell: cell1}\nsource: {kind: zenoh}\n")
            return make_recording(self.folder / "recording").read_bytes()

        return self._once("recording", make)

    @property
    def recording_messages(self) -> list[tuple]:
        def make():
            self.recording_bytes  # noqa: B018  (made first)
            return _messages(next((self.folder / "recording").glob("*.mcap")))

        return self._once("recording_messages", make)

    @property
    def checkpoint_bytes(self) -> bytes:
        return self._once("checkpoint", lambda: make_checkpoint(self.folder / "tiny.safetensors").read_bytes())


@dataclass(frozen=True)
class Target:
    name: str
    what: str  # the parser, in words
    strategy: Callable[[Context], st.SearchStrategy]
    check: Callable[[Context, Any], None]
    deadline_ms: int  # Hypothesis' deadline per example in the test suite (generous: the machine is shared)


TARGETS = {t.name: t for t in (
    Target("skeleton_cdr", "SkeletonReader.read (edge/messages/skeleton_cdr.py) against the typestore",
           cdr_strategy, cdr_check, 2000),
    Target("frame_decoder", "FrameDecoder.decode and parse_attachment (edge/io/decode.py): key, attachment, "
           "payload, three cells' decoders", lambda ctx: raw_messages(ctx), decode_check, 2000),
    Target("attachment", "messages.Attachment.decode (rmw_zenoh's 33 bytes)", attachment_strategy,
           attachment_check, 1000),
    Target("ros2_topic", "a SkeletonFrame on the ROS 2 skeletons topic (edge/io/ros2_keys.py keys, decode's "
           "type-hash and track checks)", ros_strategy, ros_check, 2000),
    Target("cell_yaml", "load_config (edge/config.py, edge/typedconfig.py) and the decoder built from it "
           "(skeleton presets, edge/io/skeletons.py)", yaml_strategy, yaml_check, 5000),
    Target("edge_recover", "edge-recover (edge/recording/recover.py) on damaged recordings", mcap_strategy,
           recover_check, 10000),
    Target("import_recordings", "trainer import-recordings (trainer/data/recordings.py) on damaged recordings",
           mcap_strategy, import_check, 20000),
    Target("checkpoint", "load_checkpoint (edge/model/checkpoint.py) on damaged safetensors", checkpoint_strategy,
           checkpoint_check, 10000),
    Target("client_prediction", "read_prediction (edge/client/cdr.py), the robot's reader", client_strategy,
           client_check, 2000),
)}


def failure_id(exc: BaseException) -> str:
    """A failure's identity: its type and the innermost line of the project that raised it."""
    frames = [f for f in traceback.extract_tb(exc.__traceback__) if "site-packages" not in f.filename]
    where = f"{Path(frames[-1].filename).name}:{frames[-1].lineno}" if frames else "?"
    first = str(exc).split("\n", 1)[0]
    if isinstance(exc, AssertionError):
        first = re.sub(r"\d+", "N", first)[:80]  # one property, whatever the numbers
    return f"{type(exc).__name__} at {where}: {first[:120]}"


def run(target: Target, ctx: Context, examples: int, seed_value: int | None = None, deadline_ms: int | None = None,
        phases=tuple(Phase)) -> int:
    """``examples`` of ``target`` (derandomized when ``seed_value`` is None); returns the examples run. Raises the
    failures as Hypothesis reports them (an ExceptionGroup when several)."""
    ran = [0]
    strategy = target.strategy(ctx)

    @settings(max_examples=examples, deadline=deadline_ms, database=None, derandomize=seed_value is None,
              suppress_health_check=list(HealthCheck), report_multiple_bugs=True, phases=phases,
              print_blob=False)
    @given(strategy)
    def fuzz(example):
        ran[0] += 1
        with time_limit(HANG_S):
            target.check(ctx, example)

    if seed_value is not None:
        fuzz = seed(seed_value)(fuzz)
    fuzz()
    return ran[0]


def _leaves(exc: BaseException) -> list[BaseException]:
    """The failures in what Hypothesis raised (an exception group when there were several)."""
    subs = getattr(exc, "exceptions", None)
    return [e for sub in subs for e in _leaves(sub)] if isinstance(subs, (list, tuple)) else [exc]


def soak(target: Target, ctx: Context, minutes: float, batch: int = 200) -> dict:
    """``target`` for ``minutes``: batches of fresh seeds, every distinct failure kept with its smallest example."""
    end = time.monotonic() + 60.0 * minutes
    examples, batches, failures = 0, 0, {}
    while time.monotonic() < end:
        try:
            examples += run(target, ctx, batch, seed_value=batches)
        except Exception as exc:  # noqa: BLE001  (the batch's failures, each shrunk by Hypothesis)
            for leaf in _leaves(exc):
                key = failure_id(leaf)
                entry = failures.setdefault(key, {"failure": key, "message": str(leaf)[:600], "batches": 0,
                                                  "example": None})
                entry["batches"] += 1
                notes = getattr(leaf, "__notes__", [])
                entry["example"] = entry["example"] or "\n".join(notes)[:2000]
        batches += 1
    return {"target": target.name, "what": target.what, "minutes": minutes, "examples": examples,
            "seconds": round(60.0 * minutes + time.monotonic() - end, 1), "batches": batches,
            "distinct_failures": len(failures), "failures": list(failures.values())}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.fuzz", description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, default=10.0, help="per target")
    p.add_argument("--targets", nargs="+", choices=list(TARGETS), default=list(TARGETS))
    p.add_argument("--json", help="write the counts here")
    p.add_argument("--memory-gb", type=float, default=8.0, help="address space of this process: an input that "
                   "makes a parser allocate more is a MemoryError (a failure), not the machine's OOM killer")
    args = p.parse_args(argv)
    import resource

    limit = int(args.memory_gb * 2**30)
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    import logging

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("edge").setLevel(logging.ERROR)  # the damaged inputs' warnings: thousands of lines
    logging.getLogger("trainer").setLevel(logging.ERROR)
    results = []
    with tempfile.TemporaryDirectory(prefix="edge-fuzz-") as tmp:
        ctx = Context(Path(tmp))
        for name in args.targets:
            r = soak(TARGETS[name], ctx, args.minutes)
            results.append(r)
            print(f"{name:18s} {r['examples']:8d} examples in {r['seconds']:6.0f} s, {r['distinct_failures']} "
                  f"distinct failures" + "".join(f"\n    {f['failure']}" for f in r["failures"]), flush=True)
            save(args.json, {"minutes_per_target": args.minutes, "hang_s": HANG_S, "memory_gb": args.memory_gb,
                             "targets": results}, "bench.fuzz", argv)  # after each target: a run cut short keeps them
    return 1 if any(r["distinct_failures"] for r in results) else 0


if __name__ == "__main__":
    raise SystemExit(main())
