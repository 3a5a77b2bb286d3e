"""The one set of option checks: the TOML config, ``scanlines run``'s flags and every other
command's flags go through these.

Each check takes the raw value (a flag's text or a TOML value) and returns it canonical,
or raises :class:`OptionError`: a ``ConfigError`` (exit status 2) whose message names the
option and the values it accepts, ``--baud: invalid value '115200'; accepted: 9600, ...``.
:func:`argtype` makes a check an argparse ``type=``; argparse then prints
``argument --baud: invalid value '115200'; accepted: ...`` and exits 2.
"""

from __future__ import annotations

import argparse
import math
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from driver.errors import ConfigError
from driver.messages import BAUD_RATES
from driver.scan import VARIANTS as _DRIVER_VARIANTS
from driver.scan import MeasuringMode
from mapping import METHODS

T = TypeVar("T")
Check = Callable[[Any], T]

#: Scan variants (angle/resolution in degrees) in the driver's order (driver.scan.VARIANTS,
#: the one list every command shows).
VARIANTS = tuple(f"{angle}/{res / 100:g}" for angle, res in _DRIVER_VARIANTS)
UNITS = ("mm", "cm")
RATES_TEXT = ", ".join(map(str, BAUD_RATES))
VARIANTS_TEXT = ", ".join(VARIANTS)

_CHUNK = re.compile(r"^[^/*$?#]+$")


class OptionError(ConfigError):
    """A bad value of the option ``option`` (without dashes); ``detail`` says what is wrong
    and what it accepts. ``str()``: ``--option: detail``."""

    def __init__(self, option: str, detail: str) -> None:
        super().__init__(f"--{option}: {detail}")
        self.option = option
        self.detail = detail


def invalid(option: str, value: Any, accepted: str) -> OptionError:
    """``--option: invalid value 'x'; accepted: ...``."""
    return OptionError(option, f"invalid value {value!r}; accepted: {accepted}")


def argtype(check: Check[T], convert: Callable[[T], Any] | None = None,
            name: str | None = None) -> Callable[[str], Any]:
    """``check`` as an argparse ``type=`` (its OptionError becomes argparse's usage error,
    exit status 2); ``convert`` turns the canonical value into what the command uses
    (e.g. ``driver.scan.Variant.parse``)."""
    def parse_arg(text: str) -> Any:
        try:
            value = check(text)
        except OptionError as exc:
            raise argparse.ArgumentTypeError(exc.detail) from None
        return convert(value) if convert else value

    parse_arg.__name__ = name or getattr(check, "__name__", "value")
    return parse_arg


def choice(option: str, choices: tuple) -> Check:
    """One of ``choices`` (a string is lower-cased first)."""
    def check(value: Any) -> Any:
        v = value.lower() if isinstance(value, str) else value
        if v not in choices:
            raise invalid(option, value, ", ".join(str(c) for c in choices))
        return v
    check.__name__ = option
    return check


def baud(option: str = "baud") -> Check[int]:
    """A rate an LMS2xx talks at (``driver.messages.BAUD_RATES``), as an int; a float or a
    boolean is no rate (``500000.9``, ``true``)."""
    def check(value: Any) -> int:
        try:
            rate = None if isinstance(value, (bool, float)) else int(value)
        except (TypeError, ValueError):
            rate = None
        if rate not in BAUD_RATES:
            raise invalid(option, value, RATES_TEXT)
        return rate
    check.__name__ = option
    return check


def variant(option: str = "variant") -> Check[str]:
    """A scan variant, canonical (``"180/0.50"`` -> ``"180/0.5"``)."""
    def check(value: Any) -> str:
        text = str(value).strip()
        try:
            angle, res = text.split("/")
            canonical = f"{int(angle)}/{float(res):g}"
        except ValueError:
            canonical = None
        if canonical not in VARIANTS:
            raise invalid(option, value, VARIANTS_TEXT)
        return canonical
    check.__name__ = option
    return check


def units(option: str = "units") -> Check[str]:
    return choice(option, UNITS)


def method(option: str = "method") -> Check[str]:
    """A line extraction method (``mapping.METHODS``)."""
    return choice(option, METHODS)


def measuring_mode(option: str = "measuring-mode", distances_only: bool = False) -> Check:
    """A 77h measuring mode, ``driver.scan.MeasuringMode``: its code (``4``, ``0x04``,
    ``04h``) or name; ``distances_only``: not the reflectivity mode (no distances)."""
    modes = [m for m in MeasuringMode if m.name != "DEFAULT" and (m.has_distances or not distances_only)]
    accepted = (", ".join(f"{m.value:#04x}" for m in modes) + " (00h-02h 8 m, 03h-04h 16 m, "
                "05h-06h and 0Fh 32 m" + ("" if distances_only else ", 3Fh reflectivity")
                + ") or a mode name")

    def check(value: Any) -> MeasuringMode:
        text = str(value).strip()
        if re.fullmatch(r"[0-9a-fA-F]{1,2}[hH]", text):
            text = "0x" + text[:-1]
        try:
            mode = MeasuringMode.parse(text)
        except ConfigError:
            mode = None
        if mode is None or mode not in modes:
            raise invalid(option, value, accepted)
        return mode
    check.__name__ = option
    return check


def key_chunks(option: str, single: bool) -> Check[str]:
    """A Zenoh key: one chunk (``single``) or chunks separated by ``/``, no wildcards."""
    def check(value: Any) -> str:
        text = value if isinstance(value, str) else ""
        chunks = text.split("/")
        if not text or (single and len(chunks) != 1) or not all(_CHUNK.match(c) for c in chunks):
            what = "one key-expression chunk" if single else "key-expression chunks separated by /"
            raise invalid(option, value, f"{what}, without '*', '$', '?', '#' or empty chunks "
                          "(e.g. 'lms0')")
        return text
    check.__name__ = option
    return check


def endpoints(option: str, allow_none: bool = True) -> Check[tuple[str, ...]]:
    """Zenoh endpoints (one string or a list), as a tuple; each one Zenoh's parser takes
    and, for tcp/udp/tls/quic/ws, ``host:port`` (:func:`service.zenoh_config.endpoint_ok`)."""
    def check(value: Any) -> tuple[str, ...]:
        from service.config import DEFAULT_ENDPOINT
        from service.zenoh_config import endpoint_ok

        items = [value] if isinstance(value, str) else list(value or ())
        if not items and not allow_none:
            raise OptionError(option, "no endpoint given; accepted: one or more Zenoh locators "
                              f"like {DEFAULT_ENDPOINT} (the default)")
        for item in items:
            if not isinstance(item, str) or not endpoint_ok(item):
                raise OptionError(option, f"invalid endpoint {item!r}; accepted: Zenoh locators "
                                  "like tcp/127.0.0.1:7447, tcp/192.168.1.20:7447, tls/host:7447 "
                                  "(host:port, port 0..65535)")
        return tuple(items)
    check.__name__ = option
    return check


def existing_file(option: str) -> Check[str]:
    def check(value: Any) -> str:
        if not Path(str(value)).is_file():
            raise OptionError(option, f"file not found: {value}")
        return str(value)
    check.__name__ = option
    return check


def positive_seconds(option: str) -> Check[float]:
    """A finite number of seconds > 0 (a boolean is none)."""
    def check(value: Any) -> float:
        try:
            x = -1.0 if isinstance(value, bool) else float(value)
        except (TypeError, ValueError):
            x = -1.0
        if not (x > 0 and math.isfinite(x)):
            raise invalid(option, value, "a number of seconds > 0")
        return x
    check.__name__ = option
    return check


def key_expr(option: str) -> Check[str]:
    """A Zenoh key expression (wildcards allowed) that Zenoh itself accepts, in canonical form."""
    def check(value: Any) -> str:
        import zenoh

        text = value if isinstance(value, str) else ""
        try:
            if not text.strip():
                raise ValueError("empty")
            zenoh.KeyExpr(text)
        except Exception:  # noqa: BLE001 - zenoh.ZError or ValueError: not a key expression
            raise invalid(option, value, "a Zenoh key expression: chunks separated by /, no "
                          "empty chunks, no leading or trailing /, no '?' or '#', '*' and '**' "
                          "only as whole chunks (e.g. robot/odom)") from None
        return text
    check.__name__ = option
    return check


def rate_hz(option: str, zero_means: str) -> Check[float]:
    """A finite rate in Hz >= 0 (a boolean is none); 0 means ``zero_means``."""
    def check(value: Any) -> float:
        try:
            x = -1.0 if isinstance(value, bool) else float(value)
        except (TypeError, ValueError):
            x = -1.0
        if not (x >= 0 and math.isfinite(x)):
            raise invalid(option, value, f"a rate in Hz >= 0 (0 = {zero_means}; e.g. --{option} 1)")
        return x
    check.__name__ = option
    return check


def device_path(option: str) -> Check[str]:
    def check(value: Any) -> str:
        if not isinstance(value, str) or not value.strip():
            raise invalid(option, value, "a device path such as /dev/ttyUSB0")
        return value
    check.__name__ = option
    return check


def boolean(option: str) -> Check[bool]:
    """true/false (also 1/0, yes/no, on/off as text)."""
    def check(value: Any) -> bool:
        if isinstance(value, bool):
            return value
        text = str(value).lower()
        if text in ("1", "true", "yes", "on"):
            return True
        if text in ("0", "false", "no", "off"):
            return False
        raise invalid(option, value, "true, false")
    check.__name__ = option
    return check


__all__ = ["BAUD_RATES", "METHODS", "RATES_TEXT", "UNITS", "VARIANTS", "VARIANTS_TEXT", "Check",
           "OptionError", "argtype", "baud", "boolean", "choice", "device_path", "endpoints",
           "existing_file", "invalid", "key_chunks", "key_expr", "rate_hz", "measuring_mode", "method",
           "positive_seconds", "units", "variant"]
