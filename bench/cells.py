"""Cells on loopback for the benchmarks: a free port, a client session, ``edge-predict`` and ``edge-replay`` as
processes of their own; and what every result file records (the command, the commit, the machine)."""

from __future__ import annotations

import json
import os
import platform
import shlex
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EDGE_PREDICT = [sys.executable, "-m", "edge.runtime.cli"]  # the edge-predict command, run from ROOT
EDGE_REPLAY = [sys.executable, "-m", "edge.recording.replay"]  # the edge-replay command, run from ROOT


def free_port() -> int:
    """A TCP port on loopback that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def open_client(port: int, listen_port: int | None = None):
    """A Zenoh peer session connected to ``tcp/127.0.0.1:<port>`` (listening on ``listen_port`` when given)."""
    from edge.io.zenoh_session import open_peer

    return open_peer([f"tcp/127.0.0.1:{port}"], [f"tcp/127.0.0.1:{listen_port}"] if listen_port else [])


def edge_predict(config: Path, *args: str, **popen) -> subprocess.Popen:
    """``edge-predict --config <config> <args>`` started from ROOT; ``popen``: :class:`subprocess.Popen`'s
    keywords (where its output goes)."""
    return subprocess.Popen([*EDGE_PREDICT, "--config", str(config), *args], cwd=ROOT, **popen)


def wait_alive(session, key: str, timeout: float = 120.0) -> bool:
    """Whether a liveliness token on ``key`` became visible to ``session`` within ``timeout`` seconds."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        if any(r.ok for r in session.liveliness().get(key, timeout=0.5)):
            return True
    return False


def machine() -> dict:
    """The commit (and whether the work tree differs from it) and the machine the numbers come from."""
    def git(*a: str) -> str:
        return subprocess.run(["git", *a], check=False, cwd=ROOT, capture_output=True, text=True).stdout.strip()

    info = Path("/proc/cpuinfo")
    names = [line.split(":", 1)[1].strip() for line in (info.read_text().splitlines() if info.exists() else [])
             if line.startswith("model name")]
    return {"commit": git("rev-parse", "--short", "HEAD"), "uncommitted_changes": bool(git("status", "--porcelain")),
            "cpu": names[0] if names else platform.processor(), "cpu_count": os.cpu_count(),
            "cores_usable": len(os.sched_getaffinity(0)), "platform": platform.platform()}


def save(path: str | None, result: dict, module: str, argv: list[str] | None = None) -> None:
    """``result`` as JSON in ``path`` (nothing when None; its folder made), after the command that made it
    (``python -m <module>`` and ``argv``, by default this process's arguments) and :func:`machine`."""
    if not path:
        return
    args = sys.argv[1:] if argv is None else argv
    head = {"command": " ".join(["python", "-m", module, *map(shlex.quote, args)]), "machine": machine()}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(head | result, indent=2) + "\n")
