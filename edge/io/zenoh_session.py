"""The one place that builds Zenoh configurations and opens sessions (``edge-predict``, ``edge-replay``,
the benches and the tests all come here).

Layering: an optional Zenoh JSON5 file first (TLS, authentication, ACL, anything Zenoh knows), then the
keys the cell YAML sets (``mode``, ``listen``, ``connect``, ``multicast_scouting``, ``shared_memory``,
``reconnect_s``) over it. Without a file the cell's defaults apply (peer, ``tcp/127.0.0.1:7447``, no multicast
scouting, no shared memory, a lost connection tried again every 0.5 s); with a file, a key the YAML leaves out
keeps the file's value.

Shared memory is off in every session this project opens without a file: Zenoh 1.x turns it on by
default, and each session then leaves segments of up to 16 MB in ``/dev/shm`` that outlive it, even
closed cleanly (with Zenoh 1.10, four files per pair of sessions; ``tests/test_session.py`` shows it).

A failure to open (a listen port in use, an unresolvable endpoint, a broken config file) is a
configuration problem: :func:`open_session` raises :class:`ConfigError` naming the file and the key.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import zenoh

from edge.config import CellConfig
from edge.typedconfig import ConfigError

#: Zenoh's own log (its Rust core) goes to stderr at this level unless RUST_LOG says otherwise.
ZENOH_LOG_DEFAULT = "warn"
_CELL_KEYS = {"mode": "mode", "listen": "listen/endpoints", "connect": "connect/endpoints",
              "multicast_scouting": "scouting/multicast/enabled",
              "shared_memory": "transport/shared_memory/enabled", "reconnect_s": "connect/retry"}


def _zenoh_value(name: str, value):
    """A cell key's value as Zenoh's configuration holds it (``reconnect_s``: a constant retry period)."""
    if name == "reconnect_s":
        ms = max(1, round(value * 1000))
        return {"period_init_ms": ms, "period_max_ms": ms, "period_increase_factor": 1}
    return value


def init_zenoh_log() -> None:
    """Zenoh's log through ``RUST_LOG`` (e.g. ``RUST_LOG=zenoh=debug``), ``warn`` when it is unset."""
    zenoh.init_log_from_env_or(ZENOH_LOG_DEFAULT)


def layered_config(file: str | os.PathLike | None = None, **keys) -> zenoh.Config:
    """A Zenoh configuration: ``file`` (JSON5) if given, then each of ``mode``, ``listen``, ``connect``,
    ``multicast_scouting``, ``shared_memory``, ``reconnect_s`` that is not None inserted over it. Raises
    ``zenoh.ZError`` or ``ValueError``."""
    conf = zenoh.Config.from_file(str(file)) if file else zenoh.Config()
    for name, value in keys.items():
        if name not in _CELL_KEYS:
            raise ValueError(f"unknown Zenoh cell key {name!r}")
        if value is not None:
            conf.insert_json5(_CELL_KEYS[name], json.dumps(_zenoh_value(name, value)))
    return conf


def loopback_peer(connect: list[str] | None, listen: list[str] | None = None,
                  file: str | os.PathLike | None = None) -> zenoh.Config:
    """A peer that connects to ``connect`` (and listens on ``listen``, default nothing), multicast off:
    the replay publisher, the benches' subscribers and the tests' clients."""
    return layered_config(file, mode=None if file else "peer", connect=connect,
                          listen=listen if listen is not None or file else [],
                          multicast_scouting=None if file else False, shared_memory=None if file else False)


def listen_endpoints(conf: zenoh.Config) -> list[str]:
    """The endpoints a configuration listens on (Zenoh may store them per mode)."""
    raw = json.loads(conf.get_json("listen/endpoints"))
    if isinstance(raw, dict):
        raw = raw.get(session_mode(conf), [])
    return list(raw or [])


def session_mode(conf: zenoh.Config) -> str:
    """The mode a configuration opens its session in (Zenoh's default: peer)."""
    return json.loads(conf.get_json("mode") or '"peer"') or "peer"


def zenoh_config(cfg: CellConfig, client_of_self: bool = False) -> zenoh.Config:
    """The predictor's session: ``zenoh.config_file`` (if set) with the cell's keys over it; with
    ``client_of_self``, a client of the predictor's own listen endpoints (the embedded replay: a client's
    frames are routed by the predictor to every subscriber connected to it, a second peer's would not be)."""
    z = cfg.zenoh
    file = cfg.resolve(z.config_file) if z.config_file else None
    try:
        conf = layered_config(file, **z.cell_keys())
    except Exception as exc:
        raise ConfigError(cfg.source_file, "zenoh.config_file" if file else "zenoh",
                          f"{file}: {exc}" if file else str(exc)) from None
    if not client_of_self:
        return conf
    own = [e.replace("0.0.0.0", "127.0.0.1") for e in listen_endpoints(conf)]
    return layered_config(mode="client", connect=own, listen=[], multicast_scouting=False,
                          shared_memory=z.cell_keys()["shared_memory"])


def open_session(cfg: CellConfig, client_of_self: bool = False) -> zenoh.Session:
    conf = zenoh_config(cfg, client_of_self)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        why = " ".join(str(exc).split())
        z = cfg.zenoh
        if client_of_self:
            key = "source.kind"
        elif z.connect and any(e in why for e in z.connect) and not any(e in why for e in (z.listen or [])):
            key = "zenoh.connect"
        elif z.listen is None and z.config_file:
            key = "zenoh.config_file"
        else:
            key = "zenoh.listen"
        raise ConfigError(cfg.source_file, key, f"cannot open the Zenoh session: {why}") from None


def open_peer(connect: list[str] | None, listen: list[str] | None = None,
              file: str | Path | None = None) -> zenoh.Session:
    return zenoh.open(loopback_peer(connect, listen, file))
