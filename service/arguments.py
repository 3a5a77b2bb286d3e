"""argparse types of the device-facing commands (``scan``, ``emulate``), from the one set
of checks in :mod:`service.validators`; each gives the driver's own type.

A bad value is argparse's usage error (exit status 2) naming the option and the values
it accepts: ``argument --baud: invalid value '115200'; accepted: 9600, 19200, 38400, 500000``.
"""

from __future__ import annotations

from driver.scan import Units, Variant
from service import validators
from service.validators import RATES_TEXT, VARIANTS_TEXT

baud = validators.argtype(validators.baud(), name="baud")
variant = validators.argtype(validators.variant(), Variant.parse, name="variant")
units = validators.argtype(validators.units(), Units.parse, name="units")
measuring_mode = validators.argtype(validators.measuring_mode(), name="measuring_mode")

__all__ = ["RATES_TEXT", "VARIANTS_TEXT", "baud", "measuring_mode", "units", "variant"]
