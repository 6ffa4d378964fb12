"""The hypotheses' way back from a model process (~1 MB per person): a file in shared memory that both
processes map (its name is removed as soon as both have it open); the rest of a reply goes through the pipe.
Writing a megabyte into a pipe takes several context switches between the two processes per call.
Where there is no shared memory, or a reply does not fit, the hypotheses go through the pipe too."""

from __future__ import annotations

import logging
import mmap
import os
import tempfile
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)

SHARED_DIR = "/dev/shm"


@dataclass(frozen=True)
class InBuffer:
    """A reply's hypotheses lie in the shared buffer (``shape``, ``dtype``), not in the message."""

    shape: tuple
    dtype: str


def shared_file(size: int) -> str | None:
    """A new file of ``size`` bytes in shared memory for the hypotheses' way back, or None (then the pipe)."""
    path = None
    try:
        fd, path = tempfile.mkstemp(prefix="edge-model-", dir=SHARED_DIR)
        try:
            os.ftruncate(fd, size)  # sparse: the child reserves space as it needs it (SharedOut.fits)
        finally:
            os.close(fd)
        return path
    except OSError as exc:
        log.info("no shared memory for the model process (%s): hypotheses come back through the pipe", exc)
        if path is not None:
            os.unlink(path)
        return None


class SharedIn:
    """The parent's side of the shared buffer: a new file (``path``) mapped, each reply's hypotheses copied out."""

    def __init__(self, path: str, size: int):
        self.path = path
        with open(path, "r+b") as fh:
            self.map = mmap.mmap(fh.fileno(), size)

    @classmethod
    def create(cls, size: int) -> SharedIn | None:
        """A buffer of ``size`` bytes, or None where there is no shared memory (then the pipe)."""
        path = shared_file(size)
        if path is None:
            return None
        try:
            return cls(path, size)
        except OSError as exc:
            log.info("cannot map %s (%s): hypotheses come back through the pipe", path, exc)
            os.unlink(path)
            return None

    def read(self, ref: InBuffer) -> np.ndarray:
        """The hypotheses ``ref`` names, copied out before the next call writes over them."""
        return np.frombuffer(self.map, ref.dtype, int(np.prod(ref.shape))).reshape(ref.shape).copy()

    def close(self) -> None:
        self.map.close()


class SharedOut:
    """The child's side of the shared buffer. Space is reserved (``posix_fallocate``) before a write needs it:
    on a full ``/dev/shm`` (a container's is 64 MB by default) a write into unreserved pages of the mapping
    would kill the process with SIGBUS; a reservation that fails sends those hypotheses through the pipe."""

    def __init__(self, path: str, size: int):
        self.size, self.reserved = size, 0
        self.fd = os.open(path, os.O_RDWR)
        try:
            self.map = mmap.mmap(self.fd, size)
        except BaseException:
            os.close(self.fd)
            raise

    def fits(self, nbytes: int) -> bool:
        if nbytes > self.size:
            return False
        if nbytes > self.reserved:
            try:
                os.posix_fallocate(self.fd, 0, nbytes)
            except OSError:
                return False
            self.reserved = nbytes
        return True

    def put(self, hyps: np.ndarray) -> InBuffer | np.ndarray:
        """``hyps`` written into the buffer, and what names them there; ``hyps`` itself where they do not fit
        (too many, no space: the pipe)."""
        if not self.fits(hyps.nbytes):
            return hyps
        np.copyto(np.frombuffer(self.map, hyps.dtype, hyps.size).reshape(hyps.shape), hyps)
        return InBuffer(hyps.shape, hyps.dtype.str)
