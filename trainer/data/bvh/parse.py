"""BVH files into a joint table: any channel order, position channels on any joint, End Sites (channel-less
joints named ``<parent>_End``), free-form whitespace; malformed input is a :class:`BvhError` naming the file
and line."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..dataset import DatasetError


class BvhError(DatasetError):
    """A BVH file that cannot be read or converted; the message names the file.

    A :class:`DatasetError` (hence ``ValueError``), so ``trainer import-bvh`` reports it without a traceback.
    """


#: Channel name -> (``position`` or ``rotation``, axis 0-2).
CHANNELS = {f"{a}{k}": (k, i) for i, a in enumerate("xyz") for k in ("position", "rotation")}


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


class _Hierarchy:
    """The HIERARCHY section's tokens (with their line numbers) read into the joint table."""

    def __init__(self, path: Path, lines: list[str], motion_line: int):
        self.path, self.toks, self.pos = path, list(_tokens(lines, motion_line)), 0
        self.names: list[str] = []
        self.parents: list[int] = []
        self.offsets: list[list[float]] = []
        self.channels: list[tuple[str, ...]] = []
        self.end_site: list[bool] = []
        self.stack: list[int] = []  # the open joints

    def fail(self, msg: str, at: int | None = None):
        toks = self.toks
        line = toks[min(at if at is not None else self.pos, len(toks) - 1)][1] if toks else 1
        raise BvhError(f"{self.path}: line {line}: {msg}")

    def take(self, expected: str | None = None, what: str | None = None) -> str:
        if self.pos >= len(self.toks):
            self.fail(f"unexpected end of the HIERARCHY section (expected {what or repr(expected or 'more')})")
        tok = self.toks[self.pos][0]
        if expected is not None and tok.upper() != expected.upper():
            self.fail(f"expected '{expected}', found '{tok}'")
        self.pos += 1
        return tok

    def number(self) -> float:
        tok = self.take()
        try:
            v = float(tok)
        except ValueError:
            self.fail(f"expected a number, found '{tok}'", self.pos - 1)
        if not np.isfinite(v):
            self.fail(f"non-finite number '{tok}'", self.pos - 1)
        return v

    def next_is(self, word: str) -> bool:
        return self.pos < len(self.toks) and self.toks[self.pos][0].upper() == word

    def channel_list(self, name: str) -> tuple[str, ...]:
        self.take("CHANNELS")
        n_tok = self.take()
        if not n_tok.isdigit():
            self.fail(f"expected a channel count, found '{n_tok}'", self.pos - 1)
        chans = tuple(self.take().lower() for _ in range(int(n_tok)))
        bad = [c for c in chans if c not in CHANNELS]
        if bad:
            self.fail(f"joint '{name}': unknown channel(s) {bad}")
        if len(set(chans)) != len(chans):
            self.fail(f"joint '{name}': repeated channel in {list(chans)}")
        return chans

    def open_joint(self, name: str, parent: int, is_end: bool) -> None:
        self.take("{")
        self.take("OFFSET")
        off = [self.number(), self.number(), self.number()]
        chans = self.channel_list(name) if not is_end and self.next_is("CHANNELS") else ()
        if name in self.names:
            self.fail(f"duplicate joint name '{name}'")
        self.names.append(name)
        self.parents.append(parent)
        self.offsets.append(off)
        self.channels.append(chans)
        self.end_site.append(is_end)
        self.stack.append(len(self.names) - 1)

    def open_parent(self) -> int:
        """The innermost open joint, the parent of the next one."""
        if self.end_site[self.stack[-1]]:
            self.fail("an End Site cannot have children")
        return self.stack[-1]

    def end_site_name(self, parent: int) -> str:
        base = f"{self.names[parent]}_End"
        name, k = base, 2
        while name in self.names:
            name, k = f"{base}{k}", k + 1
        return name

    def read(self) -> _Hierarchy:
        self.take("HIERARCHY")
        self.take("ROOT")
        self.open_joint(self.take(), -1, False)
        while self.stack:  # iterative descent
            tok = self.take(what="'JOINT', 'End Site' or '}'")
            up = tok.upper()
            if up == "}":
                self.stack.pop()
            elif up == "JOINT":
                parent = self.open_parent()
                self.open_joint(self.take(), parent, False)
            elif up == "END":
                self.take("Site")
                parent = self.open_parent()
                self.open_joint(self.end_site_name(parent), parent, True)
            else:
                self.fail(f"expected 'JOINT', 'End Site' or '}}', found '{tok}'", self.pos - 1)
        if self.pos < len(self.toks):
            if self.next_is("ROOT"):
                self.fail("several ROOT joints are not supported")
            self.fail(f"unexpected '{self.toks[self.pos][0]}' after the hierarchy")
        return self


def _motion_header(path: Path, lines: list[str], motion_line: int) -> tuple[int, float, int]:
    """``Frames: N`` and ``Frame Time: t`` after the MOTION line: N, t and the index of the line after them."""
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
    try:
        frame_time = float(m_time.group(1))
    except ValueError:
        frame_time = float("nan")
    if not (np.isfinite(frame_time) and frame_time > 0):
        raise BvhError(f"{path}: line {header[1][0] + 1}: bad frame time '{m_time.group(1)}'")
    return int(m_frames.group(1)), frame_time, i


def _motion_values(path: Path, lines: list[str], first: int, n_frames: int, n_channels: int) -> np.ndarray:
    """The MOTION numbers from line index ``first`` on, ``[n_frames, n_channels]``."""
    data_lines = lines[first:]
    try:
        values = np.array(" ".join(data_lines).split(), dtype=np.float64)
    except ValueError:
        for k, ln in enumerate(data_lines):
            for tok in ln.split():
                try:
                    float(tok)
                except ValueError:
                    raise BvhError(f"{path}: line {first + k + 1}: '{tok}' is not a number") from None
        raise
    if values.size != n_frames * n_channels:
        rows = [(first + k + 1, len(ln.split())) for k, ln in enumerate(data_lines) if ln.strip()]
        bad = next((r for r in rows if r[1] != n_channels), None)
        detail = f"; line {bad[0]} has {bad[1]} values" if bad else f"; found {len(rows)} frame lines"
        raise BvhError(f"{path}: MOTION holds {values.size} values, expected {n_frames} frames x {n_channels} "
                       f"channels = {n_frames * n_channels}{detail}")
    if not np.isfinite(values).all():
        raise BvhError(f"{path}: MOTION holds NaN or infinite values")
    return values.reshape(n_frames, n_channels)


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
    h = _Hierarchy(path, lines, motion_line).read()
    n_frames, frame_time, first = _motion_header(path, lines, motion_line)
    n_channels = sum(len(c) for c in h.channels)
    if n_frames < 1:
        raise BvhError(f"{path}: the file holds no frames ('Frames: {n_frames}')")
    if n_channels == 0:
        raise BvhError(f"{path}: the hierarchy declares no channels")
    motion = _motion_values(path, lines, first, n_frames, n_channels)
    starts = np.concatenate([[0], np.cumsum([len(c) for c in h.channels])[:-1]]).astype(int).tolist()
    return Bvh(path, h.names, h.parents, np.asarray(h.offsets, np.float64), h.channels, h.end_site, frame_time,
               motion, starts)
