"""``edge-predict``: the command line around :class:`edge.runtime.app.EdgeApp` (signals: SIGINT/SIGTERM stop it,
SIGHUP asks for a hot swap of the configured checkpoint, see :mod:`edge.runtime.swap`)."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path

from edge.config import load_config
from edge.io.zenoh_session import init_zenoh_log
from edge.runtime.app import EdgeApp
from edge.runtime.status import setup_logging
from edge.typedconfig import ConfigError

log = logging.getLogger("edge")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="edge-predict", description="Streaming TransFusion motion prediction.")
    p.add_argument("--config", default="configs/cell.yaml")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--listen", action="append", help="override zenoh.listen (repeatable)")
    p.add_argument("--recordings", help="override recording.folder")
    args = p.parse_args(argv)
    setup_logging()
    init_zenoh_log()
    app = None

    def on_hangup(*_) -> None:
        if app is None:
            log.info("SIGHUP received while starting: ignored (nothing serves yet)")
        else:
            log.info("SIGHUP received: loading %s", app.models.path)
            app.models.request_in_background("SIGHUP")

    signal.signal(signal.SIGHUP, on_hangup)  # from the start: SIGHUP never kills the process
    try:
        cfg = load_config(args.config)
        cfg.zenoh.listen = args.listen or cfg.zenoh.listen
        cfg.recording.folder = str(Path(args.recordings).resolve()) if args.recordings else cfg.recording.folder
        logging.getLogger().setLevel(cfg.log.level.upper())
        app = EdgeApp(cfg).start()
    except ConfigError as exc:
        log.error("%s", exc)
        return 2
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _: (log.info("%s received, shutting down", signal.Signals(signum).name),
                                              done.set()))
    log.info("running: SIGHUP loads %s again (a hot swap), SIGINT or SIGTERM stops", app.models.path)
    done.wait(args.duration)
    app.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
