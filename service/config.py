"""Settings of ``scanlines run``: one table of options drives the flags and the TOML file.

Every option is a command-line flag and a key of the same name in the TOML file
given with ``--config`` (dashes or underscores, flat, no tables)::

    # scanlines.toml
    port = "/dev/ttyUSB0"
    baud = 38400
    variant = "180/0.5"
    sensor = "front"
    listen = ["tcp/0.0.0.0:7447"]
    rerun = "save run.rrd"

Precedence: built-in defaults, then the file, then the flags. A bad value (in
either place) raises :class:`ConfigError` naming the option and the values it
accepts; the CLI turns that into one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import os
import re
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

#: Baud rates an LMS2xx can be switched to.
BAUD_RATES = (9600, 19200, 38400, 500000)
#: Scan variants (angle/resolution in degrees) the LMS2xx family supports.
VARIANTS = ("100/0.25", "100/0.5", "100/1", "180/0.5", "180/1")
UNITS = ("mm", "cm")
METHODS = ("wsac", "smsm", "iepf")
RERUN_MODES = ("auto", "spawn", "connect", "serve", "save", "off")
#: Default Zenoh endpoint: the daemon listens here, ``scanlines listen`` connects here.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: Baud used for the built-in emulator (no --port) and for a real port.
EMULATOR_BAUD = 500000
DEFAULT_PORT_BAUD = 38400
DEFAULT_RERUN_PORT = 9876

_CHUNK = re.compile(r"^[^/*$?#]+$")
_ENDPOINT = re.compile(r"^(?P<proto>[a-z0-9][a-z0-9-]*)/(?P<addr>[^\s?#]+)(?:[?#]\S*)?$")
#: Protocols whose address is host:port (the others, e.g. unixsock-stream, take a path).
_HOST_PORT_PROTOCOLS = frozenset({"tcp", "udp", "tls", "quic", "ws"})
_HOST_PORT = re.compile(r"^(?:\[[0-9A-Fa-f:.]+\]|[^:\[\]]+):(?P<port>\d{1,5})$")


def _endpoint_ok(item: str) -> bool:
    m = _ENDPOINT.match(item)
    if m is None:
        return False
    if m["proto"] not in _HOST_PORT_PROTOCOLS:
        return True
    hp = _HOST_PORT.match(m["addr"])
    return hp is not None and int(hp["port"]) <= 65535


class ConfigError(ValueError):
    """A bad option value (exit status 2); the message names the option and what it accepts."""

    exit_code = 2


@dataclass(frozen=True)
class RerunTarget:
    """Where Rerun output goes: ``mode`` one of RERUN_MODES; ``url`` for connect, ``path`` for save,
    ``port`` for serve (TCP port on 127.0.0.1)."""

    mode: str = "auto"
    url: str | None = None
    path: str | None = None
    port: int = DEFAULT_RERUN_PORT

    def resolved(self, environ: dict[str, str] | None = None) -> RerunTarget:
        """``auto`` becomes ``spawn`` when a display is available, else ``serve``."""
        if self.mode != "auto":
            return self
        env = os.environ if environ is None else environ
        has_display = bool(env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"))
        return RerunTarget("spawn" if has_display else "serve", self.url, self.path, self.port)


@dataclass(frozen=True)
class ServiceConfig:
    """Everything ``scanlines run`` needs. Units: seconds, baud in bit/s."""

    port: str | None = None
    baud: int | None = None
    variant: str = "180/0.5"
    units: str = "mm"
    method: str = "wsac"
    sensor: str = "lms0"
    prefix: str = "scanlines"
    listen: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    connect: tuple[str, ...] = ()
    zenoh_config: str | None = None
    publish_scan: bool = True
    rerun: RerunTarget = field(default_factory=RerunTarget)
    status_interval: float = 5.0
    #: The options set by the file or a flag (the others are defaults).
    given: frozenset[str] = field(default=frozenset(), compare=False)

    @property
    def effective_baud(self) -> int:
        if self.baud is not None:
            return self.baud
        return EMULATOR_BAUD if self.port is None else DEFAULT_PORT_BAUD

    @property
    def variant_degrees(self) -> tuple[int, float]:
        """(angle in degrees, resolution in degrees)."""
        angle, res = self.variant.split("/")
        return int(angle), float(res)


# ------------------------------------------------------------------ validators

def _choice(name: str, choices: tuple) -> Callable[[Any], Any]:
    def check(value: Any) -> Any:
        v = value.lower() if isinstance(value, str) else value
        if v not in choices:
            raise ConfigError(f"--{name}: invalid value {value!r}; accepted: "
                              + ", ".join(str(c) for c in choices))
        return v
    return check


def _baud(value: Any) -> int:
    try:
        rate = int(value)
    except (TypeError, ValueError):
        rate = None
    if rate not in BAUD_RATES:
        raise ConfigError(f"--baud: invalid value {value!r}; accepted: "
                          + ", ".join(map(str, BAUD_RATES)))
    return rate


def _variant(value: Any) -> str:
    text = str(value).strip()
    try:
        angle, res = text.split("/")
        canonical = f"{int(angle)}/{float(res):g}"
    except ValueError:
        canonical = None
    if canonical not in VARIANTS:
        raise ConfigError(f"--variant: invalid value {value!r}; accepted: " + ", ".join(VARIANTS))
    return canonical


def _key_chunks(name: str, single: bool) -> Callable[[Any], str]:
    def check(value: Any) -> str:
        text = str(value)
        chunks = text.split("/")
        if not text or (single and len(chunks) != 1) or not all(_CHUNK.match(c) for c in chunks):
            what = "one key-expression chunk" if single else "key-expression chunks separated by /"
            raise ConfigError(f"--{name}: invalid value {value!r}; accepted: {what}, "
                              "without '*', '$', '?', '#' or empty chunks (e.g. 'lms0')")
        return text
    return check


def _endpoints(name: str) -> Callable[[Any], tuple[str, ...]]:
    def check(value: Any) -> tuple[str, ...]:
        items = [value] if isinstance(value, str) else list(value or ())
        for item in items:
            if not isinstance(item, str) or not _endpoint_ok(item):
                raise ConfigError(f"--{name}: invalid endpoint {item!r}; accepted: Zenoh locators "
                                  "like tcp/127.0.0.1:7447, tcp/192.168.1.20:7447, tls/host:7447 "
                                  "(host:port, port 0..65535)")
        return tuple(items)
    return check


def _existing_file(name: str) -> Callable[[Any], str]:
    def check(value: Any) -> str:
        if not Path(str(value)).is_file():
            raise ConfigError(f"--{name}: file not found: {value}")
        return str(value)
    return check


def _positive_float(name: str) -> Callable[[Any], float]:
    def check(value: Any) -> float:
        try:
            x = float(value)
        except (TypeError, ValueError):
            x = -1.0
        if not x > 0:
            raise ConfigError(f"--{name}: invalid value {value!r}; accepted: a number of seconds > 0")
        return x
    return check


def _bool(name: str) -> Callable[[Any], bool]:
    def check(value: Any) -> bool:
        if isinstance(value, bool):
            return value
        text = str(value).lower()
        if text in ("1", "true", "yes", "on"):
            return True
        if text in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"--{name}: invalid value {value!r}; accepted: true, false")
    return check


def parse_rerun(value: Any) -> RerunTarget:
    """``spawn``, ``connect URL``, ``serve [PORT]``, ``save FILE``, ``off`` or ``auto``."""
    words = value.split() if isinstance(value, str) else [str(v) for v in value]
    usage = ("accepted: auto, spawn, connect URL, serve [PORT], save FILE, off "
             "(e.g. --rerun save run.rrd, --rerun connect rerun+http://127.0.0.1:9876/proxy)")
    if not words or words[0].lower() not in RERUN_MODES:
        raise ConfigError(f"--rerun: invalid value {' '.join(words)!r}; {usage}")
    mode, rest = words[0].lower(), words[1:]
    if mode in ("connect", "save") and len(rest) != 1:
        raise ConfigError(f"--rerun {mode}: needs exactly one {'URL' if mode == 'connect' else 'FILE'}; {usage}")
    if mode == "connect":
        if not re.match(r"^rerun(\+https?)?://", rest[0]):
            raise ConfigError(f"--rerun connect: invalid URL {rest[0]!r}; accepted: "
                              "rerun+http://HOST:PORT/proxy")
        return RerunTarget(mode, url=rest[0])
    if mode == "save":
        return RerunTarget(mode, path=rest[0])
    if mode == "serve":
        if len(rest) > 1 or (rest and not (rest[0].isdigit() and 0 < int(rest[0]) < 65536)):
            raise ConfigError(f"--rerun serve: invalid port {' '.join(rest)!r}; accepted: 1..65535")
        return RerunTarget(mode, port=int(rest[0]) if rest else DEFAULT_RERUN_PORT)
    if rest:
        raise ConfigError(f"--rerun {mode}: takes no argument; {usage}")
    return RerunTarget(mode)


# ---------------------------------------------------------------- option table

@dataclass(frozen=True)
class Option:
    """One setting: its flag ``--name``, the ServiceConfig field, how to check it, its help."""

    name: str
    attr: str
    check: Callable[[Any], Any]
    help: str
    metavar: str | None = None
    nargs: str | None = None
    action: str | None = None


OPTIONS: tuple[Option, ...] = (
    Option("port", "port", str, "serial port of the laser (e.g. /dev/ttyUSB0); without it the "
           "built-in LMS2xx emulator runs (default: emulator)", "PATH"),
    Option("baud", "baud", _baud, "serial rate to run the device at: " + ", ".join(map(str, BAUD_RATES))
           + f" (default: {DEFAULT_PORT_BAUD} on a real port, {EMULATOR_BAUD} with the emulator)", "B"),
    Option("variant", "variant", _variant, "scan angle/resolution in degrees: " + ", ".join(VARIANTS)
           + " (default: 180/0.5)", "A/R"),
    Option("units", "units", _choice("units", UNITS), "range units on the wire: mm (8 m range) or cm "
           "(80 m) (default: mm)", "U"),
    Option("method", "method", _choice("method", METHODS), "line extraction method: "
           + ", ".join(METHODS) + " (default: wsac)", "M"),
    Option("sensor", "sensor", _key_chunks("sensor", True), "sensor name, the key chunk after the "
           "prefix (default: lms0)", "NAME"),
    Option("prefix", "prefix", _key_chunks("prefix", False), "Zenoh key prefix (default: scanlines)",
           "KEY"),
    Option("listen", "listen", _endpoints("listen"), "Zenoh endpoint to listen on; repeatable "
           f"(default: {DEFAULT_ENDPOINT} only, i.e. this machine)", "ENDPOINT", action="append"),
    Option("connect", "connect", _endpoints("connect"), "Zenoh endpoint to connect to (a router or a "
           "peer); repeatable (default: none)", "ENDPOINT", action="append"),
    Option("zenoh-config", "zenoh_config", _existing_file("zenoh-config"), "Zenoh JSON5 config file, "
           "used as is (TLS, access control, routers); --listen/--connect given too are applied on "
           "top (default: the safe built-in config: peer, loopback, no scouting)", "FILE"),
    Option("publish-scan", "publish_scan", _bool("publish-scan"), "also publish every scan on "
           "<prefix>/<sensor>/scan: true or false (default: true)", "BOOL"),
    Option("rerun", "rerun", parse_rerun, "Rerun output: auto, spawn, connect URL, serve [PORT], "
           "save FILE, off (default: auto = spawn the viewer when a display is available, else serve "
           f"on 127.0.0.1:{DEFAULT_RERUN_PORT} and print the command to connect a viewer)",
           "MODE", nargs="+"),
    Option("status-interval", "status_interval", _positive_float("status-interval"),
           "seconds between status log lines and status messages (default: 5)", "S"),
)

_BY_KEY = {o.name: o for o in OPTIONS} | {o.name.replace("-", "_"): o for o in OPTIONS}


def add_arguments(parser: argparse.ArgumentParser, exclude: tuple[str, ...] = ()) -> None:
    """Add every option (and ``--config``) to ``parser``; unset flags stay None so the file can fill them."""
    parser.add_argument("--config", metavar="FILE.toml", default=None,
                        help="TOML file with any of these options as top-level keys; flags win "
                             "(default: none)")
    for opt in OPTIONS:
        if opt.name in exclude:
            continue
        kwargs: dict[str, Any] = {"metavar": opt.metavar, "help": opt.help, "default": None,
                                  "dest": opt.attr}
        if opt.action:
            kwargs["action"] = opt.action
        if opt.nargs:
            kwargs["nargs"] = opt.nargs
        parser.add_argument(f"--{opt.name}", **kwargs)


def load_toml(path: str | os.PathLike) -> dict[str, Any]:
    """Read a config file; returns ``{attr: raw value}``. Unknown keys are an error."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"--config: file not found: {p}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"--config: {p} is not valid TOML: {exc}") from None
    out: dict[str, Any] = {}
    for key, value in data.items():
        opt = _BY_KEY.get(key)
        if opt is None:
            raise ConfigError(f"--config: unknown key {key!r} in {p}; accepted: "
                              + ", ".join(o.name for o in OPTIONS))
        out[opt.attr] = (opt, value)
    return out


def from_sources(args: argparse.Namespace | None = None, file_values: dict | None = None) -> ServiceConfig:
    """Build a :class:`ServiceConfig` from defaults < TOML file < flags, validating every value."""
    values: dict[str, Any] = {}
    if file_values is None and args is not None and getattr(args, "config", None):
        file_values = load_toml(args.config)
    for attr, (opt, raw) in (file_values or {}).items():
        values[attr] = opt.check(raw)
    if args is not None:
        for opt in OPTIONS:
            raw = getattr(args, opt.attr, None)
            if raw is not None:
                values[opt.attr] = opt.check(raw)
    return ServiceConfig(**values, given=frozenset(values))
