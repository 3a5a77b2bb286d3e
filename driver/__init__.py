"""SICK LMS2xx serial protocol: a sans-I/O codec and a pyserial device session."""

from driver.errors import (
    CommandRefused,
    ConfigError,
    DeviceTimeout,
    DriverError,
    NoDeviceError,
    PortError,
    ProtocolError,
)
from driver.framing import (
    ACK,
    MAX_LENGTH,
    NAK,
    STX,
    Ack,
    CorruptTelegram,
    DecoderStats,
    Nak,
    Telegram,
    TelegramDecoder,
    encode_reply,
    encode_request,
    sick_crc16,
)
from driver.scan import (
    VARIANTS,
    DeviceConfig,
    MeasuringMode,
    Reason,
    Scan,
    Units,
    Variant,
    decode_scan,
    encode_values,
)

__all__ = [
    "ACK", "MAX_LENGTH", "NAK", "STX", "Ack", "CorruptTelegram", "DecoderStats", "Nak",
    "Telegram", "TelegramDecoder", "encode_reply", "encode_request", "sick_crc16",
    "CommandRefused", "ConfigError", "DeviceTimeout", "DriverError", "NoDeviceError",
    "PortError", "ProtocolError",
    "VARIANTS", "DeviceConfig", "MeasuringMode", "Reason", "Scan", "Units", "Variant",
    "decode_scan", "encode_values",
]
