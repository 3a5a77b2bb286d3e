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

from service.config import DEFAULT_ENDPOINT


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
        conf = zenoh.Config.from_file(config_file)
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


def client_config(connect: Sequence[str] = (DEFAULT_ENDPOINT,),
                  config_file: str | None = None) -> zenoh.Config:
    """What a subscriber such as ``scanlines listen`` uses: a peer that listens
    nowhere and connects to ``connect`` (by default the local daemon)."""
    return session_config(listen=None if config_file else (), connect=list(connect),
                          config_file=config_file)
