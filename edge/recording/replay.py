"""``edge-replay``: publish a dataset clip (npz) or a recording (mcap) onto Zenoh as a mocap system would.

At real time or any speed, with faults on demand: drop joints or whole frames, add noise, jitter
the timestamps, offset the clock, make people come and go. The tool for demos, tests and reproducing
a field problem; the embedded demo runs the same :class:`ReplaySource` in-process, on its own Zenoh
session, and so does this command line.

Everything is prepared before the replay clock starts (clips resampled, recordings decoded, the
typestore built, publishers declared), so the first frame leaves on time and no frames bunch up
behind it. A frame's capture stamp is the time it is scheduled to leave: a consumer that measures
"arrival minus capture stamp" sees only the transport's latency.
"""

from __future__ import annotations

import argparse
import logging
import sys

from edge.files import path_argument
from edge.recording.loaders import is_recording
from edge.recording.options import ReplayOptions
from edge.recording.source import ReplaySource

log = logging.getLogger(__name__)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="edge-replay", description=__doc__.split("\n\n")[0])
    p.add_argument("source", type=path_argument, help="a dataset .npz (positions_3d layout), an edge recording .mcap, "
                   "or shipped:demo-clips")
    p.add_argument("--meta", help="npz metadata (default: <stem>.meta.json or meta.json beside it)")
    p.add_argument("--subject")
    p.add_argument("--clip")
    p.add_argument("--connect", help="Zenoh endpoint to connect to (default tcp/127.0.0.1:7447, or the "
                   "--zenoh-config file's)")
    p.add_argument("--zenoh-config", help="a Zenoh JSON5 configuration file (TLS, auth); --connect goes over it")
    p.add_argument("--prefix", help="key prefix (default hrc; a recording: its recorded keys)")
    p.add_argument("--cell", help="cell name (default cell1; a recording: its recorded keys)")
    p.add_argument("--rate", type=float, help="publish rate in Hz (interpolated); default the clip's")
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument("--loop", action="store_true")
    p.add_argument("--tracks", type=int, default=1)
    p.add_argument("--track-period", type=float, metavar="S",
                   help="every S seconds each track leaves and comes back under a new id (person1-r1, ...)")
    p.add_argument("--track-pause", type=float, default=4.0, metavar="S",
                   help="with --track-period: seconds a track is away before its new id appears (default 4)")
    p.add_argument("--drop-joints", type=float, default=0.0)
    p.add_argument("--drop-frames", type=float, default=0.0)
    p.add_argument("--noise", type=float, default=0.0, help="m")
    p.add_argument("--jitter", type=float, default=0.0, help="s")
    p.add_argument("--clock-offset", type=float, default=0.0, help="s")
    p.add_argument("--duration", type=float)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-restamp", action="store_true", help="mcap: send recorded capture stamps unchanged")
    return p


def main(argv: list[str] | None = None) -> int:
    p = _parser()
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        opts = ReplayOptions(rate_hz=args.rate, speed=args.speed, loop=args.loop, tracks=args.tracks,
                             track_period_s=args.track_period, track_pause_s=args.track_pause,
                             drop_joints=args.drop_joints, drop_frames=args.drop_frames, noise_std=args.noise,
                             jitter_std=args.jitter, clock_offset=args.clock_offset, duration=args.duration,
                             seed=args.seed, subject=args.subject, clip=args.clip, meta=args.meta,
                             restamp=not args.no_restamp)
    except ValueError as exc:
        p.error(str(exc))
    if is_recording(args.source):
        conflicts = opts.recording_conflicts()
        if conflicts:
            p.error(conflicts[0])
        base = None if args.prefix is None and args.cell is None else f"{args.prefix or 'hrc'}/{args.cell or 'cell1'}"
    else:
        if args.no_restamp:
            p.error("--no-restamp: only for a .mcap recording")
        base = f"{args.prefix or 'hrc'}/{args.cell or 'cell1'}"

    import zenoh

    from edge.io.zenoh_session import init_zenoh_log, open_peer

    init_zenoh_log()
    try:
        connect = [args.connect] if args.connect else None if args.zenoh_config else ["tcp/127.0.0.1:7447"]
        session = open_peer(connect, file=args.zenoh_config)
    except (zenoh.ZError, ValueError) as exc:
        log.error("cannot open the Zenoh session (%s): %s", args.zenoh_config or args.connect, exc)
        return 2
    try:
        try:
            source = ReplaySource(session, base, args.source, opts)
        except (ValueError, OSError) as exc:
            log.error("%s", exc)
            return 2
        try:
            source.run()
        except KeyboardInterrupt:
            pass
        log.info("published %d frames", source.published)
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
