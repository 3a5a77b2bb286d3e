"""SICK LMS2xx serial protocol: a sans-I/O codec and a pyserial device session.

The names a user needs, here::

    from driver import LMS2xx, Variant, Units
    with LMS2xx("/dev/ttyUSB0", baud=38400, variant=Variant(180, 50), units=Units.MM) as laser:
        for scan in laser.scans():
            ...  # scan.ranges (m, NaN = no return), scan.angles (rad), scan.reasons

and the codec's entry points (``TelegramDecoder(...).feed(bytes)`` -> events,
``parse_reply`` / ``parse_request`` -> typed messages, ``decode_scan``). The typed
requests and replies themselves are in :mod:`driver.messages`, the framing details
(``STX``, ``ACK``, ``sick_crc16``, ...) in :mod:`driver.framing`.

``LMS2xx`` and its companions are imported on first use, so the codec alone does not
load pyserial.
"""

from __future__ import annotations

import importlib

from driver.errors import (
    CommandRefused,
    ConfigError,
    DeviceTimeout,
    DriverError,
    NoDeviceError,
    PortError,
    ProtocolError,
)
from driver.framing import Ack, CorruptTelegram, Nak, Telegram, TelegramDecoder
from driver.messages import BAUD_RATES, parse_reply, parse_request
from driver.scan import (
    VARIANTS,
    DeviceConfig,
    MeasuringMode,
    Reason,
    Scan,
    Units,
    Variant,
    decode_scan,
)

#: The device session's public names and their modules, imported on first use
#: (driver.session imports pyserial).
_LAZY = {"LMS2xx": "driver.session", "SessionEvent": "driver.session",
         "SessionStats": "driver.session", "Timeouts": "driver.session",
         "Backoff": "driver.session", "Conversation": "driver.conversation",
         "SessionSettings": "driver.settings"}

__all__ = [
    # the device session, and the sans-I/O conversation inside it
    "LMS2xx", "SessionEvent", "SessionStats", "Timeouts", "Backoff", "Conversation",
    "SessionSettings",
    # scans and their configuration
    "Scan", "Variant", "VARIANTS", "Units", "MeasuringMode", "Reason", "DeviceConfig", "BAUD_RATES",
    # errors (each with the exit_code the CLI honours)
    "DriverError", "PortError", "NoDeviceError", "DeviceTimeout", "ProtocolError",
    "CommandRefused", "ConfigError",
    # the codec's entry points
    "Telegram", "TelegramDecoder", "Ack", "Nak", "CorruptTelegram", "parse_reply",
    "parse_request", "decode_scan",
]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'driver' has no attribute {name!r}")
