"""Settings of ``scanlines run``: one table of options drives the flags and the TOML file.

Every option is a command-line flag and a key of the same name in the TOML file
given with ``--config`` (dashes or underscores, flat, no tables)::

    # scanlines.toml
    port = "/dev/ttyUSB0"
    baud = 38400
    variant = "180/0.5"
    sensor = "front"
    listen = ["tcp/0.0.0.0:7447"]
    rerun = "save:run.rrd"

Precedence: built-in defaults, then the file, then the flags. A bad value (in
either place) raises :class:`ConfigError` naming the option and the values it
accepts; the CLI turns that into one line on stderr and exit status 2. File
values must have the TOML type of their option (a number is not a string, a
boolean is not a number, a float is not an integer, an array is not a string):
nothing is coerced.

The checks themselves are :mod:`service.validators`, shared with the other commands;
:class:`ConfigError` is ``driver.errors.ConfigError`` (one class for every bad value).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from driver.errors import ConfigError
from service import validators
from service.validators import BAUD_RATES, METHODS, VARIANTS

RERUN_MODES = ("auto", "spawn", "connect", "serve", "save", "off")
#: Default Zenoh endpoint: the daemon listens here, ``scanlines listen`` connects here.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: Baud used for the built-in emulator (no --port) and for a real port.
EMULATOR_BAUD = 500000
DEFAULT_PORT_BAUD = 38400
DEFAULT_RERUN_PORT = 9876
#: ``--poses``: the motion source of a CARMEN replay's tracking.
POSE_MODES = ("none", "odom", "log")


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
    mcap: str | None = None
    frame_id: str = "laser"
    ros2: bool = False
    ros2_domain: int = 0
    ros2_node: str = "scanlines"
    ros2_namespace: str = "/"
    ros2_scan_topic: str = "scan"
    ros2_lines_topic: str = "lines"
    tracking: bool = True
    poses: str = "none"
    pose_key: str | None = None
    map_rate: float = 1.0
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


# ------------------------------------------------------------------ --rerun

#: How --rerun is written: MODE or MODE:ARG (MODE ARG, with a space, is read too).
RERUN_USAGE = ("accepted: auto, spawn, connect:URL, serve[:PORT], save:FILE, off "
               "(e.g. --rerun save:run.rrd, --rerun serve:9877, "
               "--rerun connect:rerun+http://127.0.0.1:9876/proxy)")
_RERUN_VALUE = re.compile(r"^\s*(?P<mode>[A-Za-z]+)(?:(?::|\s+)(?P<arg>.*))?$", re.DOTALL)


def split_rerun(value: Any) -> tuple[str, str | None]:
    """``"save:run.rrd"``, ``"save run.rrd"`` or ``["save", "run.rrd"]`` -> ``("save", "run.rrd")``;
    ``"off"`` -> ``("off", None)``. The mode is lower-cased; ConfigError if there is none."""
    text = " ".join(map(str, value)) if isinstance(value, (list, tuple)) else str(value)
    m = _RERUN_VALUE.match(text)
    if m is None or m["mode"].lower() not in RERUN_MODES:
        raise ConfigError(f"--rerun: invalid value {text!r}; {RERUN_USAGE}")
    arg = None if m["arg"] is None else m["arg"].strip()
    return m["mode"].lower(), arg


def parse_rerun(value: Any) -> RerunTarget:
    """``auto``, ``spawn``, ``connect:URL``, ``serve[:PORT]``, ``save:FILE``, ``off`` (one value;
    ``MODE ARG`` with a space and a TOML array ``["save", "FILE"]`` are read too)."""
    mode, arg = split_rerun(value)
    if mode in ("connect", "save") and not arg:
        what = "URL" if mode == "connect" else "FILE"
        raise ConfigError(f"--rerun {mode}: needs a {what}, as --rerun {mode}:{what}; {RERUN_USAGE}")
    if mode == "connect":
        if not re.match(r"^rerun(\+https?)?://\S+$", arg):
            raise ConfigError(f"--rerun connect: invalid URL {arg!r}; accepted: "
                              "rerun+http://HOST:PORT/proxy")
        return RerunTarget(mode, url=arg)
    if mode == "save":
        return RerunTarget(mode, path=arg)
    if mode == "serve":
        if arg is None:
            return RerunTarget(mode, port=DEFAULT_RERUN_PORT)
        if not (arg.isdigit() and 0 < int(arg) < 65536):
            raise ConfigError(f"--rerun serve: invalid port {arg!r}; accepted: 1..65535 "
                              "(e.g. --rerun serve:9877)")
        return RerunTarget(mode, port=int(arg))
    if arg is not None:
        raise ConfigError(f"--rerun {mode}: takes no argument (got {arg!r}); {RERUN_USAGE}")
    return RerunTarget(mode)


# ---------------------------------------------------------------- option table

@dataclass(frozen=True)
class Option:
    """One setting: its flag ``--name``, the ServiceConfig field, how to check it, its help;
    ``toml`` the TOML types its key accepts (see :func:`toml_kind`) and ``example`` a line
    of TOML that sets it."""

    name: str
    attr: str
    check: Callable[[Any], Any]
    help: str
    metavar: str | None = None
    nargs: str | None = None
    const: str | None = None
    action: str | None = None
    toml: tuple[str, ...] = ("string",)
    example: str = ""


#: TOML kinds as an error message names them.
_KIND_TEXT = {"string": "a string", "integer": "an integer", "float": "a float",
              "boolean": "true or false", "array of strings": "an array of strings",
              "array": "an array", "table": "a table", "date/time": "a date/time"}


def toml_kind(value: Any) -> str:
    """The TOML type of a parsed value: string, integer, float, boolean, array of strings,
    array (of anything else), table or date/time."""
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int):
        return "integer"
    for kind, types in (("float", float), ("string", str), ("table", dict)):
        if isinstance(value, types):
            return kind
    if isinstance(value, list):
        return "array of strings" if all(isinstance(v, str) for v in value) else "array"
    return "date/time"


def _toml_text(value: Any) -> str:
    """A value as TOML writes it (true, 7447, "a", ["a", 1])."""
    try:
        return json.dumps(value, default=str)
    except (TypeError, ValueError):
        return repr(value)


def check_toml_type(opt: Option, key: str, value: Any, path: str | os.PathLike) -> None:
    """ConfigError unless ``value`` (the file's ``key``) has a TOML type ``opt`` accepts:
    a number is not a string, a boolean is not a number, a float is not an integer."""
    kind = toml_kind(value)
    if kind in opt.toml:
        return
    accepted = " or ".join(_KIND_TEXT[k] for k in opt.toml)
    raise ConfigError(f"--config {path}: {key} = {_toml_text(value)} is {_KIND_TEXT[kind]}; "
                      f"accepted: {accepted}" + (f" (e.g. {opt.example})" if opt.example else ""))


_ENDPOINTS_TOML = ("string", "array of strings")


def output_file(option: str) -> Callable[[Any], str]:
    """A file to create (or truncate): its folder must exist and it must not be a folder."""
    def check(value: Any) -> str:
        path = Path(str(value))
        if not str(value).strip():
            raise validators.OptionError(option, "needs a file name (e.g. --mcap run.mcap)")
        if path.is_dir():
            raise validators.OptionError(option, f"{value} is a directory; accepted: a file to "
                                         "write (e.g. --mcap run.mcap)")
        if not path.absolute().parent.is_dir():
            raise validators.OptionError(option, f"folder not found: {path.absolute().parent}")
        return str(value)
    check.__name__ = option
    return check


_FRAME_ID = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_./-]*$")


def frame_id(value: Any) -> str:
    """A ROS 2 tf frame name: letters, digits, ``_``, ``.``, ``/``, ``-``, not starting
    with ``/``, ``.`` or ``-``."""
    if not (isinstance(value, str) and _FRAME_ID.match(value)):
        raise validators.invalid("frame-id", value, "a tf frame name of letters, digits, "
                                 "_ . / - (e.g. laser, base_scan)")
    return value


#: ROS_DOMAIN_ID's range (ROS 2's DDS port arithmetic; rmw_zenoh keeps it).
ROS_DOMAIN_MAX = 232


def ros2_domain(value: Any) -> int:
    """A ROS domain id: an integer 0..232 (a TOML integer, or its digits on the command line)."""
    text = str(value).strip()
    if isinstance(value, (bool, float)) or not text.isdigit() \
            or int(text) > ROS_DOMAIN_MAX:
        raise validators.invalid("ros2-domain", value, f"an integer 0..{ROS_DOMAIN_MAX} "
                                 "(ROS_DOMAIN_ID, e.g. --ros2-domain 0)")
    return int(text)


def ros2_name(option: str) -> Callable[[Any], str]:
    """A ROS name checked by :mod:`service.ros2.rmw_zenoh` (node name, namespace, topic),
    its error naming ``option``; a namespace comes back absolute (``robot1`` -> ``/robot1``)."""
    from service.ros2 import rmw_zenoh

    checks = {"ros2-node": rmw_zenoh.check_node_name, "ros2-namespace": rmw_zenoh.check_namespace}

    def check(value: Any) -> str:
        if not isinstance(value, str):
            raise validators.invalid(option, value, "a string")
        try:
            if option in checks:
                return checks[option](value)
            rmw_zenoh.fully_qualified_name(value, "/")
        except ValueError as exc:
            raise validators.OptionError(option, f"invalid value {value!r}; "
                                         + str(exc).split(": ", 1)[1]) from None
        return value
    check.__name__ = option
    return check


OPTIONS: tuple[Option, ...] = (
    Option("port", "port", validators.device_path("port"), "serial port of the laser (e.g. /dev/ttyUSB0); without "
           "it the built-in LMS2xx emulator runs (default: emulator)", "PATH",
           example='port = "/dev/ttyUSB0"'),
    Option("baud", "baud", validators.baud(), "serial rate to run the device at: " + ", ".join(map(str, BAUD_RATES))
           + f" (default: {DEFAULT_PORT_BAUD} on a real port, {EMULATOR_BAUD} with the emulator)", "B",
           toml=("integer",), example="baud = 500000"),
    Option("variant", "variant", validators.variant(), "scan angle/resolution in degrees: " + ", ".join(VARIANTS)
           + " (default: 180/0.5)", "A/R", example='variant = "180/0.5"'),
    Option("units", "units", validators.units(), "range units on the wire: mm (8 m range) or cm "
           "(80 m) (default: mm)", "U", example='units = "mm"'),
    Option("method", "method", validators.method(), "line extraction method: "
           + ", ".join(METHODS) + " (default: wsac)", "M", example='method = "wsac"'),
    Option("sensor", "sensor", validators.key_chunks("sensor", True), "sensor name, the key chunk after the "
           "prefix (default: lms0)", "NAME", example='sensor = "front"'),
    Option("prefix", "prefix", validators.key_chunks("prefix", False), "Zenoh key prefix (default: scanlines)",
           "KEY", example='prefix = "scanlines"'),
    Option("listen", "listen", validators.endpoints("listen", allow_none=False), "Zenoh endpoint to listen "
           f"on; repeatable (default: {DEFAULT_ENDPOINT} only, i.e. this machine)", "ENDPOINT",
           action="append", toml=_ENDPOINTS_TOML, example=f'listen = ["{DEFAULT_ENDPOINT}"]'),
    Option("connect", "connect", validators.endpoints("connect", allow_none=True), "Zenoh endpoint to connect "
           "to (a router or a peer); repeatable (default: none)", "ENDPOINT", action="append",
           toml=_ENDPOINTS_TOML, example='connect = ["tcp/192.168.1.10:7447"]'),
    Option("zenoh-config", "zenoh_config", validators.existing_file("zenoh-config"), "Zenoh JSON5 config file, "
           "used as is (TLS, access control, routers); --listen/--connect given too are applied on "
           "top (default: the safe built-in config: peer, loopback, no scouting)", "FILE",
           example='zenoh-config = "robot.json5"'),
    Option("publish-scan", "publish_scan", validators.boolean("publish-scan"), "also publish every scan on "
           "<prefix>/<sensor>/scan: true or false (default: true)", "BOOL", toml=("boolean",),
           example="publish-scan = false"),
    Option("rerun", "rerun", parse_rerun, "Rerun output, one value: auto, spawn, connect:URL, "
           "serve[:PORT], save:FILE, off (default: auto = spawn the viewer when a display is "
           f"available, else serve on 127.0.0.1:{DEFAULT_RERUN_PORT} and print the command to "
           "connect a viewer)", "MODE[:ARG]", toml=("string", "array of strings"),
           example='rerun = "save:/var/log/scanlines/front.rrd"'),
    Option("mcap", "mcap", output_file("mcap"), "record to an MCAP file: /scan "
           "(sensor_msgs/msg/LaserScan), /lines (visualization_msgs/msg/MarkerArray) and the "
           "lines JSON, for Foxglove and ros2 bag (default: none)", "FILE",
           example='mcap = "/var/log/scanlines/front.mcap"'),
    Option("frame-id", "frame_id", frame_id, "frame_id of the ROS 2 messages (default: laser)",
           "FRAME", example='frame-id = "laser"'),
    Option("ros2", "ros2", validators.boolean("ros2"), "publish to ROS 2 the way rmw_zenoh does "
           "(Jazzy and later): sensor_msgs/msg/LaserScan on the scan topic, "
           "visualization_msgs/msg/MarkerArray on the lines topic, and the node's and topics' "
           "liveliness tokens; --no-ros2 turns it off again (default: off)", None,
           action=argparse.BooleanOptionalAction, toml=("boolean",), example="ros2 = true"),
    Option("ros2-domain", "ros2_domain", ros2_domain, "ROS domain id (ROS_DOMAIN_ID) of --ros2: "
           f"0..{ROS_DOMAIN_MAX} (default: 0)", "ID", toml=("integer",), example="ros2-domain = 0"),
    Option("ros2-node", "ros2_node", ros2_name("ros2-node"), "ROS node name of --ros2 "
           "(default: scanlines)", "NAME", example='ros2-node = "scanlines"'),
    Option("ros2-namespace", "ros2_namespace", ros2_name("ros2-namespace"), "ROS namespace of "
           "the node and its relative topics (default: /)", "NS",
           example='ros2-namespace = "/robot1"'),
    Option("ros2-scan-topic", "ros2_scan_topic", ros2_name("ros2-scan-topic"), "LaserScan topic, "
           "relative to the namespace or absolute (default: scan)", "TOPIC",
           example='ros2-scan-topic = "scan"'),
    Option("ros2-lines-topic", "ros2_lines_topic", ros2_name("ros2-lines-topic"), "MarkerArray "
           "topic of the lines, relative to the namespace or absolute (default: lines)", "TOPIC",
           example='ros2-lines-topic = "lines"'),
    Option("tracking", "tracking", validators.boolean("tracking"), "track the lines across "
           "scans and build the line map: each line gets a stable track id, the pose of every "
           "scan goes out on <prefix>/<sensor>/pose and the map on <prefix>/<sensor>/map; "
           "--no-tracking turns it off (default: on)", None,
           action=argparse.BooleanOptionalAction, toml=("boolean",), example="tracking = false"),
    Option("poses", "poses", validators.choice("poses", POSE_MODES), "replay of a CARMEN log: "
           "the motion source of tracking: none (the lines alone), odom (its ODOM records, the "
           "last before each scan, as the prior the lines correct), log (its FLASER poses, "
           "trusted) (default: none)", "SRC", example='poses = "odom"'),
    Option("pose-key", "pose_key", validators.key_expr("pose-key"), "Zenoh key expression of "
           'odometry poses, JSON {"stamp", "x", "y", "theta"} (s, m, rad; the robot\'s, x '
           "forward): the last one at or before each scan is the prior the lines correct "
           "(default: none)", "KEY", example='pose-key = "robot/odom"'),
    Option("map-rate", "map_rate", validators.rate_hz("map-rate", "only on query"), "Hz at "
           "which the line map is published on <prefix>/<sensor>/map (0 = only on query) "
           "(default: 1)", "HZ", toml=("integer", "float"), example="map-rate = 1"),
    Option("status-interval", "status_interval", validators.positive_seconds("status-interval"),
           "seconds between status log lines and status messages (default: 5)", "S",
           toml=("integer", "float"), example="status-interval = 5"),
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
        kwargs: dict[str, Any] = {"help": opt.help, "default": None, "dest": opt.attr}
        if opt.metavar is not None:  # a switch (BooleanOptionalAction) takes none
            kwargs["metavar"] = opt.metavar
        if opt.action:
            kwargs["action"] = opt.action
        if opt.nargs:
            kwargs["nargs"] = opt.nargs
        if opt.const is not None:
            kwargs["const"] = opt.const
        parser.add_argument(f"--{opt.name}", **kwargs)


def load_toml(path: str | os.PathLike) -> dict[str, Any]:
    """Read a config file; returns ``{attr: raw value}``. Unknown keys are an error."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"--config: file not found: {p}") from None
    except OSError as exc:  # a directory, no permission
        raise ConfigError(f"--config: cannot read {p}: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"--config: {p} is not valid TOML: not UTF-8 text at byte "
                          f"{exc.start}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"--config: {p} is not valid TOML: {exc}") from None
    out: dict[str, Any] = {}
    for key, value in data.items():
        opt = _BY_KEY.get(key)
        if opt is None:
            raise ConfigError(f"--config: unknown key {key!r} in {p}; accepted: "
                              + ", ".join(o.name for o in OPTIONS))
        check_toml_type(opt, key, value, p)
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
