"""Files, said once for edge and trainer: paths in configuration files, a dataset's metadata, atomic writes.

No numpy, no torch: only the standard library.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path
from typing import BinaryIO, Callable

PathLike = str | os.PathLike


def _new_file_mode() -> int:
    umask = os.umask(0)  # reading the umask means setting it: done once, at import, not per write (threads)
    os.umask(umask)
    return 0o666 & ~umask


_NEW_FILE_MODE = _new_file_mode()


def resolve_path(path: PathLike, relative_to_file: PathLike | None) -> Path:
    """``path`` as written in the configuration file ``relative_to_file``: ``~`` expanded, and a relative
    path taken relative to that file's folder (made absolute). With no file, a relative path stays
    relative to the current directory."""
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
