"""The one replay source (:class:`ReplaySource`): the file, the options and the replayer that plays it."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from edge.config import CellConfig, ReplaySection
from edge.recording.loaders import is_recording, load_mcap_frames, load_npz_clips
from edge.recording.options import ReplayOptions
from edge.recording.replayers import RecordingReplayer, Replayer
from edge.typedconfig import ConfigError


class ReplaySource:
    """The one replay source, for ``edge-predict``'s embedded replay and for ``edge-replay``: a dataset
    ``.npz`` (its clips through :class:`Replayer`) or an edge recording ``.mcap`` (its frames through
    :class:`RecordingReplayer`), chosen by the file's suffix.

    ``ReplaySource(session, base, path, options, frame_id).start()`` publishes from a daemon thread and
    returns the source; ``.stop()`` stops and joins it (idempotent; with ``close_session`` it then closes
    the session, which the source owns); ``.run()`` replays in the calling thread instead; ``.wait()``
    waits for a replay that ends by itself; ``.published`` counts frames sent. ``options`` is the cell's
    ``source.replay`` section or :class:`ReplayOptions`; ``base`` is ``<prefix>/<cell>`` (for a recording,
    None keeps the recorded keys). Raises ValueError for an option a recording does not use, or a
    subject or clip the dataset lacks. Everything is loaded and prepared here, before any clock starts."""

    def __init__(self, session, base: str | None, path: str | os.PathLike,
                 options: ReplaySection | ReplayOptions | None = None, frame_id: str | None = None,
                 close_session: bool = False):
        self.session, self.path, self.close_session = session, Path(path), close_session
        if isinstance(options, ReplaySection):
            options = ReplayOptions.from_section(options, frame_id or "cell")
        elif frame_id is not None:
            options = dataclasses.replace(options or ReplayOptions(), frame_id=frame_id)
        self.options = o = options or ReplayOptions()
        if is_recording(self.path):
            conflicts = o.recording_conflicts()
            if conflicts:
                raise ValueError(f"{self.path}: {conflicts[0]}")
            self.player: Replayer | RecordingReplayer = RecordingReplayer(
                session, load_mcap_frames(self.path), base, o.speed, o.restamp, o.duration)
        else:
            clips, names, rate = load_npz_clips(self.path, o.subject, o.clip, o.meta)
            self.player = Replayer(session, base or "hrc/cell1", clips, names, rate, o)

    @classmethod
    def from_config(cls, cfg: CellConfig, session, close_session: bool = True) -> ReplaySource:
        """The cell's ``source.replay`` on ``session`` (which :meth:`stop` closes, unless ``close_session`` is
        False); a file it cannot replay is a ConfigError naming the key (and the session is closed)."""
        r = cfg.source.replay
        try:
            return cls(session, cfg.zenoh.base, cfg.resolve(r.path), r, cfg.skeleton.frame_id, close_session)
        except (ValueError, OSError, KeyError) as exc:
            if close_session:
                session.close()
            text = str(exc)
            key = next((f"source.replay.{k}" for k in ("subject", "clip") if f"no {k}" in text), "source.replay.path")
            raise ConfigError(cfg.source_file, key, text) from None

    @property
    def published(self) -> int:
        return self.player.published

    @property
    def error(self) -> BaseException | None:
        return self.player.error

    running = property(lambda self: self.player.running, doc="whether the player's thread is sending")

    def start(self) -> ReplaySource:
        self.player.start()
        return self

    def run(self) -> None:
        self.player.run()

    def wait(self, timeout: float | None = None) -> bool:
        return self.player.wait(timeout)

    def stop(self, timeout: float = 5.0) -> None:
        self.player.stop(timeout)
        if self.close_session and self.session is not None:
            session, self.session = self.session, None
            session.close()
