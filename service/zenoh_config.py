"""Zenoh session configuration with safe defaults.

Zenoh's own default config scouts on UDP multicast and listens on every
interface; the service never uses it. :func:`session_config` builds a peer that
listens on ``tcp/127.0.0.1:7447`` only with multicast *and* gossip scouting
off, so nothing leaves the machine unless endpoints are given explicitly. A
user config file (``--zenoh-config``, Zenoh's JSON5) is loaded as is: TLS,
access control and routers work exactly as Zenoh documents them.

Several daemons on one machine (:func:`local_mesh_config`, the default of
``scanlines run``): each daemon's session listens on an ephemeral
``tcp/127.0.0.1`` port, connects to the meeting point ``tcp/127.0.0.1:7447``
and has gossip scouting on (multicast stays off; every locator it can learn is
a loopback one). The first daemon's session also listens on the meeting
point (so a plain client there gets its data as with a single daemon); a
daemon that takes it over later holds it with a second, data-less session
(:func:`meeting_point_config`) linked to its own. Whoever holds the meeting point tells a
newcomer the endpoints of the others, so every peer (daemons,
``scanlines listen``) ends up connected to every other one directly: peers do
not forward each other's data, a direct link does. The daemons that do not
hold it try once a second to take it (see ``ZenohSink``), so when its holder
exits, another one takes it over and later subscribers still find every sensor.
"""

from __future__ import annotations

import ipaddress
import json
import os
import re
from collections.abc import Mapping, Sequence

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
    nowhere and connects to ``connect`` (by default the local daemon). Gossip is on
    when every endpoint is a loopback one, so that through the meeting point it
    learns (and connects to) every daemon on this machine (see the module doc)."""
    conf = session_config(listen=None if config_file else (), connect=list(connect),
                          config_file=config_file)
    if config_file is None and connect and all(is_loopback(e) for e in connect):
        conf.insert_json5("scouting/gossip/enabled", "true")
    return conf


#: Environment variable that moves the local meeting point off 7447 (tests, or two
#: independent installations on one machine): a TCP port on 127.0.0.1.
MEETING_PORT_ENV = "SCANLINES_ZENOH_PORT"
#: The ephemeral loopback endpoint every daemon of the local mesh listens on as well.
EPHEMERAL_LOOPBACK = "tcp/127.0.0.1:0"


def meeting_endpoint(environ: Mapping[str, str] | None = None) -> str:
    """The local meeting point: ``tcp/127.0.0.1:7447``, or the port in $SCANLINES_ZENOH_PORT."""
    env = os.environ if environ is None else environ
    raw = env.get(MEETING_PORT_ENV, "").strip()
    if not raw:
        return DEFAULT_ENDPOINT
    if not raw.isdigit() or not 0 < int(raw) < 65536:
        raise ConfigError(f"{MEETING_PORT_ENV}: invalid port {raw!r}; accepted: 1..65535 "
                          "(unset it for the default 7447)")
    return f"tcp/127.0.0.1:{int(raw)}"


def local_mesh_config(connect: Sequence[str] = (), meeting: str | None = None,
                      hold: bool = False) -> zenoh.Config:
    """A daemon's session in the local mesh (the default of ``scanlines run``): listen on
    an ephemeral loopback port, and with ``hold`` on ``meeting`` too, else connect to it;
    connect to ``connect``; gossip on while every endpoint is loopback."""
    meeting = meeting or meeting_endpoint()
    extra = [e for e in connect if e != meeting]
    if hold:
        conf = session_config(listen=[meeting, EPHEMERAL_LOOPBACK], connect=extra)
    else:
        conf = session_config(listen=[EPHEMERAL_LOOPBACK], connect=[meeting, *extra])
    if all(is_loopback(e) for e in extra):
        conf.insert_json5("scouting/gossip/enabled", "true")
    return conf


def meeting_point_config(meeting: str, own: Sequence[str]) -> zenoh.Config:
    """The session that holds the meeting point: listens on ``meeting`` only (an open
    fails at once when it is taken: Zenoh's own listen retry would make close() wait
    10 s), linked to this daemon's data session at ``own``, gossip on (all loopback)."""
    conf = session_config(listen=[meeting], connect=list(own))
    conf.insert_json5("scouting/gossip/enabled", "true")
    return conf


#: Protocols whose address is host:port (the others, e.g. unixsock-stream, take a path).
HOST_PORT_PROTOCOLS = frozenset({"tcp", "udp", "tls", "quic", "ws"})
_PROTOCOL = re.compile(r"^[a-z0-9][a-z0-9-]*$")
_HOST_PORT = re.compile(r"^(?:\[[0-9A-Fa-f:.]+\]|[^:\[\]\s/]+):(?P<port>\d{1,5})$")


def endpoint_ok(endpoint: str) -> bool:
    """Whether ``endpoint`` is one Zenoh can listen on or connect to, as far as can be told
    before opening a session: Zenoh's own parser takes it (``<protocol>/<address>
    [?<metadata>][#<config>]``: a Config refuses anything else), its protocol is written
    as Zenoh names them (lower case), and for tcp/udp/tls/quic/ws its address is
    ``host:port`` with a port 0..65535 (Zenoh checks that only when the session opens,
    with a message naming no option)."""
    try:
        zenoh.Config().insert_json5("connect/endpoints", json.dumps([endpoint]))
    except Exception:  # noqa: BLE001 - zenoh raises its own error type
        return False
    proto, _, rest = endpoint.partition("/")
    if not _PROTOCOL.match(proto):
        return False
    if proto not in HOST_PORT_PROTOCOLS:
        return True
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    hp = _HOST_PORT.match(address)
    return hp is not None and int(hp["port"]) <= 65535


def endpoint_host_port(endpoint: str) -> tuple[str, str, int | None]:
    """``tcp/[::1]:7447?x=y`` -> ("tcp", "::1", 7447); the port is None for path endpoints."""
    proto, _, addr = re.split(r"[?#]", endpoint, maxsplit=1)[0].partition("/")
    host, sep, port = addr.rpartition(":")
    if not sep or not port.isdigit():
        return proto, addr, None
    return proto, host.strip("[]"), int(port)


def is_loopback(endpoint: str) -> bool:
    """Whether ``endpoint`` names this machine only (127.0.0.0/8, ::1, localhost)."""
    _, host, _ = endpoint_host_port(endpoint)
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


#: Transport (kernel socket kind) of each Zenoh protocol that runs over IP.
_TRANSPORT = {"tcp": "tcp", "tls": "tcp", "ws": "tcp", "udp": "udp", "quic": "udp"}


def real_endpoints(configured: Sequence[str], bound: set) -> list[str]:
    """The endpoints a session really listens on: each socket in ``bound``
    (:class:`service.sockets.Bound`, those that appeared while it opened) named with the
    protocol of the configured endpoint it serves (same transport and port, or port 0)."""
    out = []
    for b in sorted(bound, key=lambda b: (b.transport, b.port, b.host)):
        proto = b.transport
        for e in configured:
            p, _, port = endpoint_host_port(e)
            if _TRANSPORT.get(p) == b.transport and port in (b.port, 0):
                proto = p
                if port == b.port:
                    break
        out.append(f"{proto}/{b.address()}")
    return out


def configured_listen(conf: zenoh.Config) -> list[str]:
    """The listen endpoints a config asks for (Zenoh's per-mode default when it names none)."""
    value = json.loads(conf.get_json("listen/endpoints"))
    if isinstance(value, dict):
        mode = json.loads(conf.get_json("mode")) or "peer"
        value = value.get(mode, [])
    return list(value or [])


_IN_USE = re.compile(r"(?:listener bound to|bind to)\s+(\S+?):?\s+.*(?:in use|os error 98)",
                     re.IGNORECASE | re.DOTALL)


def open_error_message(exc: BaseException, option: str = "--listen") -> str:
    """Zenoh's open error as one short line: an endpoint in use names the endpoint and
    ``option``; anything else loses the Rust source paths."""
    text = " ".join(str(exc).split())
    m = _IN_USE.search(text)
    if m:
        return (f"{option}: {m[1]}: address already in use (by another scanlines run? "
                f"check with: ss -ltnp | grep :{endpoint_host_port(m[1])[2]}); choose another "
                f"endpoint, or leave {option} out to join the Zenoh peers already there")
    return re.sub(r"\s+at /\S+", "", text)[:300]
