"""Zenoh session configuration with safe defaults.

Zenoh's own default config scouts on UDP multicast and listens on every
interface; the service never uses it. :func:`session_config` builds a peer that
listens on ``tcp/127.0.0.1:7447`` only with multicast *and* gossip scouting
off, so nothing leaves the machine unless endpoints are given explicitly. A
user config file (``--zenoh-config``, Zenoh's JSON5) is loaded as is: TLS,
access control and routers work exactly as Zenoh documents them.
"""

from __future__ import annotations

import json
from collections.abc import Sequence

import zenoh

from service.config import DEFAULT_ENDPOINT, ConfigError


def session_config(listen: Sequence[str] | None = (DEFAULT_ENDPOINT,),
                   connect: Sequence[str] | None = (),
                   config_file: str | None = None,
                   mode: str = "peer") -> zenoh.Config:
    """A :class:`zenoh.Config`.

    Without ``config_file``: ``mode`` (peer), the given listen and connect
    endpoints, multicast and gossip scouting off. With ``config_file``: that
    file untouched, except that ``listen`` / ``connect`` not ``None`` replace
    the file's endpoint lists (the CLI passes ``None`` unless the flag was given).
    """
    if config_file is not None:
        conf = load_config_file(config_file)
    else:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(mode))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "false")
        listen = () if listen is None else listen
        connect = () if connect is None else connect
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect is not None:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return conf


def load_config_file(path: str) -> zenoh.Config:
    """Zenoh's own JSON5 config from ``path``; a missing or malformed file is a
    :class:`ConfigError` naming ``--zenoh-config`` (Zenoh's message, first line)."""
    try:
        with open(path, encoding="utf-8"):
            pass
    except OSError as exc:
        raise ConfigError(f"--zenoh-config: file not found or unreadable: {path} "
                          f"({exc.strerror})") from None
    try:
        return zenoh.Config.from_file(path)
    except Exception as exc:  # noqa: BLE001 - zenoh raises its own ZError
        detail = " ".join(str(exc).split())
        detail = detail.split(" at /")[0]  # drop the Rust source location
        raise ConfigError(f"--zenoh-config: {path} is not a valid Zenoh config (JSON5): "
                          f"{detail[:300]}") from None


def client_config(connect: Sequence[str] = (DEFAULT_ENDPOINT,),
                  config_file: str | None = None) -> zenoh.Config:
    """What a subscriber such as ``scanlines listen`` uses: a peer that listens
    nowhere and connects to ``connect`` (by default the local daemon)."""
    return session_config(listen=None if config_file else (), connect=list(connect),
                          config_file=config_file)
