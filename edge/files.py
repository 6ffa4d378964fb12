"""Files, said once for edge and trainer: paths in configuration files and on command lines (shipped files by
name), a dataset's metadata, atomic writes.

No numpy, no torch: only the standard library.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import tempfile
from importlib import resources
from pathlib import Path
from typing import BinaryIO, Callable

PathLike = str | os.PathLike


def _new_file_mode() -> int:
    umask = os.umask(0)  # reading the umask means setting it: done once, at import, not per write (threads)
    os.umask(umask)
    return 0o666 & ~umask


_NEW_FILE_MODE = _new_file_mode()


SHIPPED_PREFIX = "shipped:"
# what ``shipped:NAME`` names: files of the installed package's edge/assets (from a wheel as from the repository)
SHIPPED = {
    "transfusion-cmu": "transfusion-cmu.safetensors",  # the default: a one-step two-block student
    "transfusion-cmu-4block": "transfusion-cmu-4block.safetensors",  # four blocks: slower, more accurate
    "transfusion-cmu-1block": "transfusion-cmu-1block.safetensors",  # one block: faster, less accurate
    "transfusion-cmu-teacher": "transfusion-cmu-teacher.safetensors",  # the 100-step teacher of the three
    "demo-clips": "demo_clips.npz",  # CMU mocap clips (17 joints, 50 Hz), described by demo_clips.meta.json
}


DEMO_CELL = "cell.yaml"  # the demo cell configuration in edge/assets (``edge-predict --demo``; configs/cell.yaml)


class ShippedNameError(ValueError):
    """``shipped:NAME`` with a NAME that is not one of :data:`SHIPPED`; the message lists those that are."""


def asset(filename: str) -> Path:
    """The installed package's file ``edge/assets/<filename>`` (the package must be installed as files, as a
    wheel is, not imported from a zip)."""
    return Path(str(resources.files("edge") / "assets" / filename))


def shipped_path(name: str) -> Path:
    """The file that ``shipped:<name>`` names."""
    if name not in SHIPPED:
        raise ShippedNameError(f"no shipped file {SHIPPED_PREFIX}{name} (shipped: "
                               f"{', '.join(SHIPPED_PREFIX + n for n in SHIPPED)})")
    return asset(SHIPPED[name])


def path_argument(value: str) -> str:
    """A path on a command line (an argparse ``type``): ``shipped:NAME`` as :func:`shipped_path`, any other as given."""
    if not value.startswith(SHIPPED_PREFIX):
        return value
    try:
        return str(shipped_path(value[len(SHIPPED_PREFIX):]))
    except ShippedNameError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def resolve_path(path: PathLike, relative_to_file: PathLike | None) -> Path:
    """``path`` as written in the configuration file ``relative_to_file``: ``shipped:NAME`` the shipped file
    (:func:`shipped_path`; :class:`ShippedNameError` for an unknown NAME), else ``~`` expanded and a relative
    path taken relative to that file's folder (made absolute). With no file, a relative path stays relative to
    the current directory."""
    if str(path).startswith(SHIPPED_PREFIX):
        return shipped_path(str(path)[len(SHIPPED_PREFIX):])
    p = Path(path).expanduser()
    if p.is_absolute() or not relative_to_file:
        return p
    return (Path(relative_to_file).expanduser().parent / p).resolve()


def dataset_meta_path(npz: PathLike, meta: PathLike | None = None) -> Path:
    """The metadata JSON of dataset ``npz``: ``meta`` if given, else ``<stem>.meta.json`` beside the npz
    if it exists, else ``meta.json`` beside it."""
    if meta:
        return Path(meta)
    npz = Path(npz)
    own = npz.with_name(npz.stem + ".meta.json")
    return own if own.exists() else npz.with_name("meta.json")


def atomic_write(path: PathLike, write: Callable[[BinaryIO], object] | bytes) -> None:
    """Replace ``path`` with what ``write(file)`` writes (or with the bytes ``write``), all or nothing.

    A temporary file in the same folder (created with it if need be) is written, flushed and fsynced, given
    the mode of a new file (0666 less the umask), renamed over ``path`` with ``os.replace`` and the folder is
    fsynced where the platform allows, so a reader or a crash never sees a partial file. On any failure the
    temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            if isinstance(write, (bytes, bytearray, memoryview)):
                fh.write(write)
            else:
                write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, _NEW_FILE_MODE)  # mkstemp creates 0600
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    _fsync_folder(path.parent)


def _fsync_folder(folder: Path) -> None:
    """Make the rename durable; not every platform can open a folder (Windows cannot)."""
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def sha256_of(path: PathLike) -> str:
    """The hex sha256 of a file's content, read in blocks (checkpoint ids, fine-tuning provenance)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
