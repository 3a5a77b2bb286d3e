"""SICK LMS2xx serial protocol: a sans-I/O codec and a pyserial device session."""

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

__all__ = [
    "ACK", "MAX_LENGTH", "NAK", "STX", "Ack", "CorruptTelegram", "DecoderStats", "Nak",
    "Telegram", "TelegramDecoder", "encode_reply", "encode_request", "sick_crc16",
]
