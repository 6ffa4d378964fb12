"""How a replay plays: rate, speed, looping, people, and the faults it injects (:class:`ReplayOptions`)."""

from __future__ import annotations

import re
from dataclasses import dataclass

from edge.config import ReplaySection
from edge.recording.loaders import is_recording


@dataclass
class ReplayOptions:
    rate_hz: float | None = None  # npz: publish rate; default the clip's
    speed: float = 1.0
    loop: bool = False  # npz
    tracks: int = 1  # npz: this many people, the same clips shifted 1.5 m sideways and 1 s in time
    track_prefix: str = "person"  # npz: track ids person1, person2, ...
    track_period_s: float | None = None  # npz: every this many seconds a track's id is replaced by a fresh one
    track_pause_s: float = 4.0  # npz: ... after a pause this long without its frames (the old one expires)
    drop_joints: float = 0.0  # npz: probability that a joint is reported missing in a frame
    drop_frames: float = 0.0  # npz: probability that a frame is not sent at all
    noise_std: float = 0.0  # npz: m, Gaussian noise on every coordinate
    jitter_std: float = 0.0  # npz: s, Gaussian noise on the capture stamps
    clock_offset: float = 0.0  # npz: s added to every capture stamp
    duration: float | None = None  # stop after this many seconds (wall)
    seed: int = 0
    frame_id: str = "cell"  # npz
    subject: str | None = None  # npz: default the first subject
    clip: str | None = None  # npz: default every clip of the subject, one after another
    meta: str | None = None  # npz: its metadata; default <stem>.meta.json or meta.json beside it
    restamp: bool = True  # mcap: capture stamps moved to the replay's clock (False: sent as recorded)

    #: the options a recording does not use, and why (a recording is replayed once, as recorded)
    NPZ_ONLY = {**ReplaySection.NPZ_ONLY, "meta": "a recording carries its own metadata",
                **{k: "a recording is replayed as recorded, without injected faults"
                   for k in ("drop_joints", "drop_frames", "noise_std", "jitter_std", "clock_offset")},
                **{k: "it replays the recorded tracks" for k in ("track_prefix", "track_period_s", "track_pause_s")}}

    def __post_init__(self):
        def check(ok, name, why):
            if not ok:
                raise ValueError(f"{name}: {why}, got {getattr(self, name)!r}")

        check(self.speed > 0, "speed", "must be positive")
        check(self.rate_hz is None or 1 <= self.rate_hz <= 1000, "rate_hz", "must be in 1..1000 Hz")
        check(self.tracks >= 1, "tracks", "must be at least 1")
        check(bool(re.fullmatch(r"[A-Za-z0-9_-]{1,40}", self.track_prefix)), "track_prefix",
              "must be 1-40 letters, digits, '_' or '-'")
        check(self.track_period_s is None or self.track_period_s > 0, "track_period_s", "must be positive")
        check(self.track_pause_s >= 0, "track_pause_s", "must not be negative")
        for name in ("drop_joints", "drop_frames"):
            check(0 <= getattr(self, name) <= 1, name, "must be a probability in [0, 1]")
        for name in ("noise_std", "jitter_std"):
            check(getattr(self, name) >= 0, name, "must not be negative")
        check(self.duration is None or self.duration > 0, "duration", "must be positive")

    @classmethod
    def from_section(cls, section: ReplaySection, frame_id: str = "cell") -> ReplayOptions:
        """The options of the cell's ``source.replay`` (npz defaults: loop, one track, the clip's rate)."""
        npz = not is_recording(section.path)
        return cls(rate_hz=section.rate_hz, speed=section.speed,
                   loop=(True if section.loop is None else section.loop) if npz else bool(section.loop),
                   tracks=section.tracks or 1, subject=section.subject, clip=section.clip, frame_id=frame_id)

    def recording_conflicts(self) -> list[str]:
        """``"name: not used for a .mcap recording (why)"`` for each npz-only option set to other than its default."""
        defaults = ReplayOptions()
        return [f"{name}: not used for a .mcap recording ({why})" for name, why in self.NPZ_ONLY.items()
                if getattr(self, name) != getattr(defaults, name)]
