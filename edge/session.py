"""The one place that builds Zenoh configurations and opens sessions for ``edge-predict``.

A failure to open (a listen port in use, an unresolvable endpoint, a broken config file) is a
configuration problem: :func:`open_session` raises :class:`ConfigError` naming the file and the key.
"""

from __future__ import annotations

import json

import zenoh

from .config import CellConfig
from .typedconfig import ConfigError


def zenoh_config(cfg: CellConfig, client_of_self: bool = False) -> zenoh.Config:
    """The predictor's session from the cell's keys (or its ``zenoh.config_file``); with ``client_of_self``,
    a client of the predictor's own listen endpoints (the embedded replay: a client's frames are routed by
    the predictor to every subscriber connected to it, a second peer's would not be)."""
    z = cfg.zenoh
    if client_of_self:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([e.replace("0.0.0.0", "127.0.0.1") for e in z.listen]))
        conf.insert_json5("listen/endpoints", "[]")
        conf.insert_json5("scouting/multicast/enabled", "false")
        return conf
    if z.config_file:
        path = cfg.resolve(z.config_file)
        try:
            return zenoh.Config.from_file(str(path))
        except Exception as exc:
            raise ConfigError(cfg.source_file, "zenoh.config_file", f"{path}: {exc}") from None
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(z.mode))
    conf.insert_json5("listen/endpoints", json.dumps(z.listen))
    conf.insert_json5("connect/endpoints", json.dumps(z.connect))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(z.multicast_scouting))
    return conf


def open_session(cfg: CellConfig, client_of_self: bool = False) -> zenoh.Session:
    try:
        return zenoh.open(zenoh_config(cfg, client_of_self))
    except zenoh.ZError as exc:
        why = " ".join(str(exc).split())
        z = cfg.zenoh
        if client_of_self:
            key = "source.kind"
        elif z.config_file:
            key = "zenoh.config_file"
        elif any(e in why for e in z.connect) and not any(e in why for e in z.listen):
            key = "zenoh.connect"
        else:
            key = "zenoh.listen"
        raise ConfigError(cfg.source_file, key, f"cannot open the Zenoh session: {why}") from None
