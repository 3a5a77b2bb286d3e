"""Exceptions of the driver.

Every exception carries an ``exit_code`` that ``service/cli.py`` turns into the
process exit status (with a one-line message instead of a traceback): 2 for
problems the user must fix (wrong port, nothing attached, a bad option value),
1 for failures while talking to a device.
"""

from __future__ import annotations


class DriverError(Exception):
    """Base class of all driver errors."""

    exit_code: int = 1


class PortError(DriverError):
    """The serial port cannot be opened (not found, permission denied, busy)."""

    exit_code = 2


class NoDeviceError(DriverError):
    """Nothing answers on the port at any of the baud rates tried."""

    exit_code = 2


class DeviceTimeout(DriverError):
    """The device did not answer a request in time (after the retries)."""


class ProtocolError(DriverError):
    """Bytes that frame correctly but do not fit the protocol (e.g. a reply whose
    data does not match its response code)."""


class CommandRefused(DriverError):
    """The device answered but refused the request (92h, or a failure code in
    A0h / BBh / F7h / E6h)."""


class ConfigError(DriverError, ValueError):
    """A bad configuration value (variant, baud, units, ...).

    The message names the option and the accepted values.
    """

    exit_code = 2


__all__ = [
    "CommandRefused", "ConfigError", "DeviceTimeout", "DriverError", "NoDeviceError",
    "PortError", "ProtocolError",
]
