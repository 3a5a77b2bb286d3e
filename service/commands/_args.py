"""argparse types shared by the device-facing sub-commands (scan, emulate).

Each turns the driver's own parser into an argparse type, so a bad value is
reported by argparse (exit 2) with the driver's message naming the accepted
values.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import TypeVar

from driver.errors import ConfigError
from driver.messages import BAUD_RATES
from driver.scan import MeasuringMode, Units, Variant
from service.config import VARIANTS

T = TypeVar("T")

RATES_TEXT = ", ".join(map(str, BAUD_RATES))
#: The scan variants as every command lists them (driver.scan.VARIANTS, in its order).
VARIANTS_TEXT = ", ".join(VARIANTS)


def baud(text: str) -> int:
    try:
        rate = int(text)
    except ValueError:
        rate = None
    if rate not in BAUD_RATES:
        raise argparse.ArgumentTypeError(f"{text!r} is not a rate an LMS2xx talks at; "
                                         f"choose from {RATES_TEXT}")
    return rate


def _from_parser(parse: Callable[[str], T]) -> Callable[[str], T]:
    def parse_arg(text: str) -> T:
        try:
            return parse(text)
        except ConfigError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    parse_arg.__name__ = getattr(parse, "__name__", "value")
    return parse_arg


variant = _from_parser(Variant.parse)
units = _from_parser(Units.parse)
measuring_mode = _from_parser(MeasuringMode.parse)
