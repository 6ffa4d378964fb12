import os
from pathlib import Path

import pytest

from edge.files import atomic_write, dataset_meta_path, resolve_path


def test_atomic_write_replaces_whole_files_with_the_usual_mode(tmp_path):
    path = tmp_path / "new" / "x.bin"  # the folder is made
    atomic_write(path, b"first")
    assert path.read_bytes() == b"first"
    atomic_write(path, lambda fh: fh.write(b"second"))
    assert path.read_bytes() == b"second"
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's 0600
    assert os.listdir(path.parent) == ["x.bin"]


def test_atomic_write_failure_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "x.json"
    atomic_write(path, b"old")

    def broken(fh):
        fh.write(b"half of it")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(path, broken)
    assert path.read_bytes() == b"old" and os.listdir(tmp_path) == ["x.json"]


def test_resolve_path_is_relative_to_the_configuration_file(tmp_path, monkeypatch):
    config = tmp_path / "configs" / "cell.yaml"
    assert resolve_path("../data/x.npz", config) == tmp_path / "data" / "x.npz"
    assert resolve_path("/abs/x.npz", config) == Path("/abs/x.npz")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert resolve_path("~/x.npz", config) == tmp_path / "home" / "x.npz"
    assert resolve_path("x.npz", "") == Path("x.npz")  # no file: relative to the current folder


def test_dataset_meta_path_prefers_the_datasets_own(tmp_path):
    npz = tmp_path / "clips.npz"
    assert dataset_meta_path(npz) == tmp_path / "meta.json"
    (tmp_path / "clips.meta.json").write_text("{}")
    assert dataset_meta_path(npz) == tmp_path / "clips.meta.json"
    assert dataset_meta_path(npz, tmp_path / "other.json") == tmp_path / "other.json"
