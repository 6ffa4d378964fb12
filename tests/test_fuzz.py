"""Fuzzing of every parser that untrusted or user bytes reach (bench/fuzz.py's targets, a short derandomized run
of each), the harness itself (a planted bug and a hang are found), and the inputs the fuzzer found, kept."""

from __future__ import annotations

import json
import struct
import time

import pytest

from bench.fuzz import LAUGHS, TARGETS, Context, Target, cdr_strategy, refused, run, time_limit
from edge.config import load_config
from edge.messages import skeleton_cdr
from edge.typedconfig import ConfigError

# examples per target: about two seconds each on one core (the slower targets are e2e)
EXAMPLES = {"skeleton_cdr": 150, "frame_decoder": 100, "attachment": 300, "ros2_topic": 100, "cell_yaml": 120,
            "edge_recover": 100, "import_recordings": 100, "checkpoint": 150, "client_prediction": 100}
SLOW = {"frame_decoder", "ros2_topic", "cell_yaml", "edge_recover", "import_recordings"}


@pytest.fixture(scope="module")
def ctx(tmp_path_factory) -> Context:
    return Context(tmp_path_factory.mktemp("fuzz"))


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.e2e) if n in SLOW else n for n in TARGETS])
def test_target(ctx, name):
    target = TARGETS[name]
    assert run(target, ctx, EXAMPLES[name], deadline_ms=target.deadline_ms) == EXAMPLES[name]


def test_every_target_has_a_short_run():
    assert set(EXAMPLES) == set(TARGETS)


def test_the_fuzzer_finds_a_planted_bug(ctx):
    """A reader that fails once it has read two joint names one by one (past the header, off the fast path) is
    caught: the inputs reach deep into the message."""
    def check(ctx, example):
        names, payload, _ = example
        fields = refused((skeleton_cdr.CdrError,), skeleton_cdr.SkeletonReader(names).read, payload)
        if fields is not None and fields.joint_names is not None and len(fields.joint_names) >= 2:
            raise IndexError("planted")

    with pytest.raises(Exception, match="planted"):
        run(Target("planted", "", cdr_strategy, check, 2000), ctx, 300)


def test_a_hang_is_a_failure_and_the_outer_timer_is_kept():
    import signal

    signal.setitimer(signal.ITIMER_REAL, 50.0)  # as pytest-timeout's, say
    try:
        with pytest.raises(AssertionError, match="hang: over 0.2 s"), time_limit(0.2):
            while True:
                time.sleep(0.01)
        left, _ = signal.getitimer(signal.ITIMER_REAL)
        assert 49.0 < left < 50.0
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)


@pytest.mark.parametrize("data, words", [
    (b"\xfb{}\n", "not UTF-8 text (byte 0"),  # a byte that is not UTF-8: a UnicodeDecodeError went through
    (b"\x7f}\n", "not valid YAML (character 1): character #x007f: special characters are not allowed"),  # 2 lines
    (b"filter:\n  measurement_std: 1" + b"0" * 400 + b"\n", "key 'filter.measurement_std': must be a number within"),
    (b"x: " + b"1" * 5000 + b"\n", "not valid YAML: Exceeds the limit (4300 digits)"),  # PyYAML's ValueError
    (b'zenoh:\n  "\\r": null\n', r"key 'zenoh.\r': unknown key"),  # a control character in a key, shown escaped
    (b'skeleton:\n  preset: "\\ud800"\n', "key 'skeleton.preset': must be Unicode text"),  # UnicodeEncodeError, as a path
    (b'zenoh:\n  "\\ud800": null\n', r"key 'zenoh.\ud800': unknown key"),
    (b'source:\n  replay:\n    path: "\\0"\n', "key 'source.replay.path': must not hold a NUL character"),  # ValueError
])
def test_cell_files_the_fuzzer_found_are_one_line_config_errors(tmp_path, data, words):
    path = tmp_path / "cell.yaml"
    path.write_bytes(data)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(info.value).startswith(f"{path}: ") and words in str(info.value) and str(info.value).isprintable()


def test_a_preset_name_too_long_for_a_file_name_is_a_config_error(tmp_path):
    """The preset was looked up as a file, and a name past the file system's limit raised ENAMETOOLONG."""
    from edge.io.skeletons import SkeletonMap

    path = tmp_path / "cell.yaml"
    path.write_text("skeleton:\n  preset: " + "y" * 300 + "\n")
    with pytest.raises(ConfigError, match="key 'skeleton.preset': no shipped skeleton preset 'yyy"):
        SkeletonMap.from_config(load_config(path))


def test_aliases_that_multiply_a_value_cost_its_error_no_more_than_the_value(tmp_path):
    """A billion laughs (nine levels of nine aliases) where a string belongs: the error shows the value cut,
    instead of writing out its 9^9 leaves."""
    path = tmp_path / "cell.yaml"
    path.write_text(f"zenoh: {{cell: {LAUGHS}}}\n")
    start = time.monotonic()
    with pytest.raises(ConfigError, match=r"key 'zenoh.cell': must be a string, got \[\['x', 'x'.*\.\.\.\]") as info:
        load_config(path)
    assert time.monotonic() - start < 2.0 and len(str(info.value)) < 1000


@pytest.mark.parametrize("key, value", [("model_rate", "0"), ("model_rate", "nan"), ("model_rate", "1e300"),
                                        ("up_axis", "0"),
                                        ("model_joints", "[]"), ("model_parents", "17"),
                                        ("model_joints", '["Hip", "RHip", "RKnee", "RAnkle", "LHip"]')])
def test_recordings_whose_skeleton_metadata_the_fuzzer_damaged_are_skipped_with_the_reason(ctx, tmp_path, key,
                                                                                          value):
    """A rate of 0 divided by zero (a traceback), one of 1e300 asked numpy for a grid of 10^300 frames (its
    ValueError); a skeleton the trainer cannot read was written into the dataset."""
    from bench.fuzz import META_KEYS, rewrite_metadata
    from trainer.data.dataset import DatasetError
    from trainer.data.recordings import import_recordings

    (tmp_path / "edge-20260101-000000-1-000.mcap").write_bytes(
        rewrite_metadata(ctx.recording_bytes, META_KEYS.index(key), value))
    with pytest.raises(DatasetError, match=r"1 files skipped: .*(skeleton metadata is not a skeleton|model_rate|"
                                           r"a filtered frame of 17 joints)"):
        import_recordings([str(tmp_path)], tmp_path / "out.npz", min_seconds=1.0)


def _header_edited(data: bytes, edit) -> bytes:
    """A safetensors file's bytes with its JSON header changed by ``edit`` (in place), written back whole."""
    (n,) = struct.unpack_from("<Q", data)
    header = json.loads(data[8:8 + n])
    edit(header)
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    return struct.pack("<Q", len(text)) + text + data[8 + n:]


def _metadata(key: str, change):
    """An edit of metadata ``key``: ``change`` returns the new rate, or edits a JSON value in place."""
    def edit(header):
        meta = header["__metadata__"]
        if key == "rate":
            meta[key] = change(meta[key])
        else:
            value = json.loads(meta[key])
            change(value)
            meta[key] = json.dumps(value)

    return edit


@pytest.mark.parametrize("key, change, words", [
    ("rate", lambda v: "nan", "rate nan must be a positive number"),  # it loaded, at NaN frames per second
    ("rate", lambda v: "-50.0", "rate -50.0 must be a positive number"),
    ("model", lambda v: v.update(depth=10**9), "has 1000000000 blocks, the weights 2"),  # built a billion blocks
    ("model", lambda v: v.update(width=2**31, ff_width=2**31), "cannot be built"),  # a RuntimeError, or the memory
    ("model", lambda v: v.update(ff_width=10**400), "cannot be built"),  # torch's TypeError and its C++ stack trace
    ("skeleton", lambda v: v["parents"].__setitem__(3, float("inf")), "bad metadata"),  # OverflowError
])
def test_checkpoints_the_fuzzer_damaged_are_checkpoint_errors(ctx, tmp_path, key, change, words):
    from edge.model.checkpoint import CheckpointError, load_checkpoint

    path = tmp_path / "damaged.safetensors"
    path.write_bytes(_header_edited(ctx.checkpoint_bytes, _metadata(key, change)))
    with pytest.raises(CheckpointError, match=words) as info:
        load_checkpoint(path)
    assert str(info.value).isprintable() and len(str(info.value)) < 1000


def _bf16(header):
    header["normalisation.std"].update(dtype="BF16", shape=[102])  # the same 204 bytes, read as 102 bfloat16


def _newline_name(header):
    header["x\ny"] = header.pop("condition_normalisation.mean")
    header["x\ny"]["data_offsets"] = [4, 208]


@pytest.mark.parametrize("edit, words", [
    (_bf16, r"tensors \['normalisation.std'\] are not float32"),  # numpy's TypeError on bfloat16 went through
    (_newline_name, r"invalid offset for tensor `x\\ny`"),  # safetensors' message held the name's newline
])
def test_checkpoint_headers_the_fuzzer_damaged_are_one_line_checkpoint_errors(ctx, tmp_path, edit, words):
    from edge.model.checkpoint import CheckpointError, load_checkpoint

    path = tmp_path / "damaged.safetensors"
    path.write_bytes(_header_edited(ctx.checkpoint_bytes, edit))
    with pytest.raises(CheckpointError, match=words) as info:
        load_checkpoint(path)
    assert str(info.value).isprintable()
