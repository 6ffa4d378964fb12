"""``edge-predict``: the command line around :class:`edge.runtime.app.EdgeApp` (signals: SIGINT/SIGTERM stop it,
SIGHUP asks for a hot swap of the configured checkpoint, see :mod:`edge.runtime.swap`)."""

from __future__ import annotations

import argparse
import logging
import queue
import signal
import sys
import time
from pathlib import Path

from edge.config import load_config
from edge.config_reference import write_starter
from edge.files import DEMO_CELL, asset
from edge.io.zenoh_session import init_zenoh_log
from edge.runtime.app import EdgeApp
from edge.runtime.status import setup_logging
from edge.typedconfig import ConfigError

log = logging.getLogger("edge")
DEFAULT_CONFIG = "configs/cell.yaml"
WAKE_S = 0.2  # the main thread wakes this often: a signal the kernel gave another thread is handled within it


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="edge-predict", description="Streaming TransFusion motion prediction.")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--config", help=f"the cell's YAML (default: {DEFAULT_CONFIG}, the checkout's demo)")
    which.add_argument("--demo", action="store_true", help="the demo cell shipped with the package (no --config "
                       "needed; recordings in ./recordings unless --recordings)")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--check-input", action="store_true", help="listen to the cell's skeleton keys without running "
                   "the model and report per track whether its frames would be accepted and predicted, and if not why "
                   "(exit 0: all would; docs/checking-input.md)")
    p.add_argument("--seconds", type=float, default=5.0, help="with --check-input: how long to listen (default 5)")
    p.add_argument("--listen", action="append", help="override zenoh.listen (repeatable)")
    p.add_argument("--recordings", help="override recording.folder")
    p.add_argument("--view", choices=["none", "auto", "foxglove", "rerun"], help="override view.backend (none: no "
                   "live view, so none of its ports is taken)")
    init = p.add_subparsers(dest="command", title="commands", metavar="init").add_parser(
        "init", help="write a starter configuration: every key with its default and what it does")
    init.add_argument("path", help="the file to write, e.g. cell.yaml")
    init.add_argument("--force", action="store_true", help="replace the file if it exists")
    args = p.parse_args(argv)
    setup_logging()
    if args.command == "init":
        return write_starter(args.path, args.force)
    if not args.demo and args.config is None and not Path(DEFAULT_CONFIG).is_file():
        log.error("no %s here: edge-predict --demo runs the shipped demo, edge-predict init cell.yaml writes a "
                  "starter configuration for a cell, --config names one", DEFAULT_CONFIG)
        return 2
    init_zenoh_log()
    # a handler only queues the signal (SimpleQueue.put is safe there); the main thread logs and acts on it
    signals: queue.SimpleQueue[int] = queue.SimpleQueue()
    signal.signal(signal.SIGHUP, lambda signum, _: signals.put(signum))  # from the start: never kills the process
    try:
        cfg = load_config(asset(DEMO_CELL) if args.demo else args.config or DEFAULT_CONFIG)
        cfg.zenoh.listen = args.listen or cfg.zenoh.listen
        cfg.view.backend = args.view or cfg.view.backend
        recordings = args.recordings or ("recordings" if args.demo else None)  # never beside the installed package
        cfg.recording.folder = str(Path(recordings).resolve()) if recordings else cfg.recording.folder
        logging.getLogger().setLevel(cfg.log.level.upper())
        if args.check_input:
            from edge.runtime.doctor import check_input

            return check_input(cfg, args.seconds)
        app = EdgeApp(cfg).start()
    except ConfigError as exc:
        log.error("%s", exc)
        return 2
    while not signals.empty():
        log.info("SIGHUP received while starting: ignored (nothing served yet)")
        signals.get()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _: signals.put(signum))
    log.info("running: SIGHUP loads %s again (a hot swap), SIGINT or SIGTERM stops", app.models.path)
    serve_until_stopped(app, signals, args.duration)
    app.stop()
    return 0


def serve_until_stopped(app: EdgeApp, signals: queue.SimpleQueue, duration: float | None) -> None:
    """Act on the queued signals until SIGINT or SIGTERM (or ``duration`` seconds): SIGHUP asks for a swap.

    The wait is never unbounded: Python runs a handler only in the main thread, and a signal the kernel delivers
    to another thread (any of Zenoh's or torch's) does not wake a main thread blocked without a timeout."""
    end = None if duration is None else time.monotonic() + duration
    while end is None or (left := end - time.monotonic()) > 0:
        try:
            signum = signals.get(timeout=WAKE_S if end is None else min(WAKE_S, left))
        except queue.Empty:
            continue
        if signum == signal.SIGHUP:
            log.info("SIGHUP received: loading %s", app.models.path)
            app.models.request_in_background("SIGHUP")
        else:
            log.info("%s received, shutting down", signal.Signals(signum).name)
            return


if __name__ == "__main__":
    sys.exit(main())
