"""LMS2xx telegram framing and the SICK CRC-16, without any I/O.

A telegram on the wire, in both directions::

    STX(02) ADDR LEN_LO LEN_HI CMD DATA... [STATUS] CRC_LO CRC_HI

``LEN`` counts CMD + DATA (+ STATUS), not the CRC. Host-to-device telegrams
carry the device address (0x00..0x7F) and no status byte; device-to-host
telegrams carry ``0x80 | address`` and end with a status byte. The CRC covers
everything from STX through the status byte.

:class:`TelegramDecoder` turns an arbitrary chunking of the byte stream into
events (:class:`Telegram`, :class:`Ack`, :class:`Nak`, :class:`CorruptTelegram`).
It resynchronises by backtracking: when a candidate frame fails (implausible
header, bad CRC, or the line goes idle mid-frame) the search resumes one byte
after the false STX, so a false ``02 80`` inside a payload never swallows the
telegram that follows it. Its buffer never holds more than one maximal
telegram plus the chunk being fed, and every byte is examined a bounded number
of times, so no input can make it slow or large.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

STX = 0x02
ACK = 0x06
NAK = 0x15

#: Largest length field the device can send (its output buffer is 812 bytes).
MAX_LENGTH = 812
#: Bytes of a telegram besides what the length field counts: STX, ADDR, LEN(2), CRC(2).
FRAME_OVERHEAD = 6

#: Response codes an LMS2xx sends (command | 0x80, plus 90h power-on and 91h reset).
REPLY_CODES = frozenset(
    {0x90, 0x91, 0x92, 0xA0, 0xB0, 0xB1, 0xB2, 0xB6, 0xB7, 0xBA, 0xBB, 0xBE, 0xBF,
     0xC4, 0xE6, 0xF4, 0xF5, 0xF6, 0xF7, 0xFB, 0xFC}
)


# --------------------------------------------------------------------------- CRC

def sick_crc16_reference(data: bytes) -> int:
    """The SICK CRC-16 exactly as the telegram listing describes it (slow, literal)."""
    crc, prev = 0, 0
    for b in data:
        crc = ((crc << 1) & 0xFFFF) ^ (0x8005 if crc & 0x8000 else 0)
        crc ^= (prev << 8) | b
        prev = b
    return crc


def _crc_tables(max_len: int) -> np.ndarray:
    # The CRC is linear over GF(2): crc_n = XOR_k F^(n-k)(w_k) with F the
    # shift-and-reduce step and w_k = (d_{k-1} << 8) | d_k. Byte d at distance j
    # from the end therefore contributes F^j(d) ^ F^(j-1)(d << 8), which we
    # tabulate once; a CRC is then one gather and one XOR-reduction.
    def step(c: np.ndarray) -> np.ndarray:
        return ((c << 1) & 0xFFFF) ^ np.where(c & 0x8000, 0x8005, 0).astype(np.uint32)

    d = np.arange(256, dtype=np.uint32)
    table = np.empty((max_len, 256), dtype=np.uint16)
    lo = d.copy()            # F^j(d)
    hi = np.zeros(256, dtype=np.uint32)  # F^(j-1)(d << 8); zero for j = 0
    hi_next = d << 8
    for j in range(max_len):
        table[j] = (lo ^ hi).astype(np.uint16)
        lo = step(lo)
        hi = hi_next
        hi_next = step(hi_next)
    return table


_CRC_TABLE = _crc_tables(MAX_LENGTH + 8)
_REVERSED_INDEX = np.arange(MAX_LENGTH + 8 - 1, -1, -1, dtype=np.intp)
_SHORT = 48  # below this a plain loop beats numpy's call overhead


def sick_crc16(data: bytes | bytearray | memoryview) -> int:
    """SICK CRC-16 of ``data`` (as sent, little-endian, after the covered bytes)."""
    n = len(data)
    if n <= _SHORT or n > len(_CRC_TABLE):
        return sick_crc16_reference(bytes(data))
    arr = np.frombuffer(data, dtype=np.uint8)
    return int(np.bitwise_xor.reduce(_CRC_TABLE[_REVERSED_INDEX[-n:], arr]))


# ------------------------------------------------------------------------ events

@dataclass(frozen=True, slots=True)
class Telegram:
    """One framed telegram.

    ``address`` is the address byte as on the wire (``0x80 | device address``
    for replies). ``command`` is the command (host to device, 0x00..0x8F) or the
    response code (device to host, >= 0x90). ``status`` is the trailing status
    byte of device replies and ``None`` for host requests. ``end`` is the stream
    offset just past the telegram's last CRC byte when it came from a decoder
    (used to timestamp it); it does not take part in equality.
    """

    address: int
    command: int
    data: bytes = b""
    status: int | None = None
    end: int | None = field(default=None, compare=False)

    @property
    def from_device(self) -> bool:
        return bool(self.address & 0x80)

    def encode(self) -> bytes:
        """The telegram's bytes on the wire, CRC included."""
        body = bytes((self.command,)) + bytes(self.data)
        if self.status is not None:
            body += bytes((self.status,))
        head = bytes((STX, self.address, len(body) & 0xFF, len(body) >> 8))
        frame = head + body
        crc = sick_crc16(frame)
        return frame + bytes((crc & 0xFF, crc >> 8))

    def __len__(self) -> int:
        return FRAME_OVERHEAD + 1 + len(self.data) + (self.status is not None)


@dataclass(frozen=True, slots=True)
class Ack:
    """A bare ACK byte (06h): the device accepted a request."""

    end: int | None = field(default=None, compare=False)


@dataclass(frozen=True, slots=True)
class Nak:
    """A bare NAK byte (15h): the device received a frame with a bad CRC."""

    end: int | None = field(default=None, compare=False)


@dataclass(frozen=True, slots=True)
class CorruptTelegram:
    """A frame header was found but the frame was rejected.

    ``reason`` is one of ``"crc"`` (CRC mismatch), ``"length"`` (length field
    outside 1..812 or below the minimum for the direction), ``"code"`` (a
    response code the device never sends) or ``"truncated"`` (the line went idle
    before the frame was complete). ``address`` and ``command`` are what the
    header claimed (``command`` is ``None`` when the header was cut short).
    """

    reason: str
    address: int
    command: int | None
    length: int | None
    end: int | None = field(default=None, compare=False)


Event = Telegram | Ack | Nak | CorruptTelegram


@dataclass(slots=True)
class DecoderStats:
    """Counters of a :class:`TelegramDecoder` since it was created."""

    telegrams: int = 0
    acks: int = 0
    naks: int = 0
    crc_errors: int = 0
    length_errors: int = 0
    code_errors: int = 0
    truncated: int = 0
    resyncs: int = 0
    bytes_in: int = 0
    bytes_discarded: int = 0

    @property
    def errors(self) -> int:
        return self.crc_errors + self.length_errors + self.code_errors + self.truncated


# ----------------------------------------------------------------------- decoder

class TelegramDecoder:
    """Streaming, resynchronising telegram decoder (bytes in, events out).

    Parameters
    ----------
    from_device:
        ``True`` to decode device-to-host telegrams (address ``0x80|address``,
        status byte, known response code); ``False`` to decode host-to-device
        requests (address 0x00..0x7F, no status byte), as the emulator does.
    address:
        Device address (0..0x7F) to accept from the device; ``None`` accepts any.
        Ignored when ``from_device`` is ``False`` (all request addresses are
        framed; the device decides whether a request is meant for it).
    report_ack_nak:
        Report bare 06h / 15h bytes found between telegrams as :class:`Ack` /
        :class:`Nak` events (only one that stands right before an STX or at the
        end of the received bytes: see ``_skip``). Line noise can still fake one:
        treat them as hints while a request is outstanding.

    ``feed(data)`` returns the events completed by ``data``; ``expire()`` tells
    the decoder the line has been idle longer than the device's inter-byte
    limit, so a partial frame is abandoned and what follows its STX rescanned.
    The decoder never raises on any input.
    """

    def __init__(self, *, from_device: bool = True, address: int | None = 0,
                 report_ack_nak: bool = True, max_length: int = MAX_LENGTH) -> None:
        self.from_device = from_device
        self.address = address
        self.report_ack_nak = report_ack_nak
        self.max_length = max_length
        self.stats = DecoderStats()
        self._buf = bytearray()
        self._base = 0  # stream offset of self._buf[0]
        if from_device:
            self._min_length = 2  # response code + status
        else:
            self._min_length = 1  # command
        self._addr_byte = None if address is None or not from_device else 0x80 | address

    @property
    def pending(self) -> int:
        """Bytes held back waiting for the rest of a frame."""
        return len(self._buf)

    @property
    def offset(self) -> int:
        """Total bytes fed so far (stream offset of the next byte)."""
        return self._base + len(self._buf)

    def reset(self) -> None:
        """Drop everything buffered (e.g. after the port was reopened)."""
        self.stats.bytes_discarded += len(self._buf)
        self._base += len(self._buf)
        self._buf.clear()

    def feed(self, data: bytes | bytearray | memoryview) -> list[Event]:
        if data:
            self.stats.bytes_in += len(data)
            self._buf += data
        return self._scan(final=False)

    def expire(self) -> list[Event]:
        """Abandon a partial frame after an idle line; rescan the bytes after its STX."""
        return self._scan(final=True)

    # -- internals ------------------------------------------------------------

    def _header_ok(self, addr: int) -> bool:
        if self.from_device:
            if self._addr_byte is None:
                return addr >= 0x80
            return addr == self._addr_byte
        return addr < 0x80

    def _skip(self, buf: bytearray, start: int, stop: int, events: list[Event]) -> None:
        """Account for bytes start..stop that belong to no telegram.

        A real ACK is followed by the reply telegram and a real NAK by silence, so
        only a 06h / 15h that ends the skipped run right before an STX or at the
        end of what has arrived is reported; one inside line noise is discarded.
        """
        if stop <= start:
            return
        last = buf[stop - 1]
        if self.report_ack_nak and last in (ACK, NAK) and (stop == len(buf) or buf[stop] == STX):
            self.stats.bytes_discarded += stop - start - 1
            if last == ACK:
                self.stats.acks += 1
                events.append(Ack(end=self._base + stop))
            else:
                self.stats.naks += 1
                events.append(Nak(end=self._base + stop))
            return
        self.stats.bytes_discarded += stop - start

    def _scan(self, final: bool) -> list[Event]:
        events: list[Event] = []
        buf = self._buf
        n = len(buf)
        pos = 0  # everything before pos is accounted for
        search = 0
        while True:
            i = buf.find(STX, search)
            if i < 0:
                self._skip(buf, pos, n, events)
                pos = n
                break
            # Every STX before i has been rejected, so bytes before i are settled.
            self._skip(buf, pos, i, events)
            pos = i
            if n - i < 2:  # a lone STX at the end
                if final:
                    self._skip(buf, pos, n, events)
                    pos = n
                break
            addr = buf[i + 1]
            if not self._header_ok(addr):
                search = i + 1
                continue
            if n - i < 5:
                if not final:
                    break
                self._reject("truncated", addr, None, None, n, events)
                search = i + 1
                continue
            length = buf[i + 2] | (buf[i + 3] << 8)
            cmd = buf[i + 4]
            if length < self._min_length or length > self.max_length:
                self._reject("length", addr, cmd, length, i + 5, events)
                search = i + 1
                continue
            if (cmd not in REPLY_CODES) if self.from_device else (cmd >= 0x90):
                self._reject("code", addr, cmd, length, i + 5, events)
                search = i + 1
                continue
            total = length + FRAME_OVERHEAD
            if n - i < total:
                if not final:
                    break
                self._reject("truncated", addr, cmd, length, n, events)
                search = i + 1
                continue
            frame = buf[i:i + total]
            if sick_crc16(frame[:-2]) != frame[-2] | (frame[-1] << 8):
                self._reject("crc", addr, cmd, length, i + total, events)
                search = i + 1
                continue
            if self.from_device:
                data, status = bytes(frame[5:-3]), frame[-3]
            else:
                data, status = bytes(frame[5:-2]), None
            self.stats.telegrams += 1
            events.append(Telegram(addr, cmd, data, status, end=self._base + i + total))
            pos = search = i + total
        if pos:
            del buf[:pos]
            self._base += pos
        return events

    def _reject(self, reason: str, addr: int, cmd: int | None, length: int | None,
                end: int, events: list[Event]) -> None:
        st = self.stats
        if reason == "crc":
            st.crc_errors += 1
        elif reason == "length":
            st.length_errors += 1
        elif reason == "code":
            st.code_errors += 1
        else:
            st.truncated += 1
        st.resyncs += 1
        events.append(CorruptTelegram(reason, addr, cmd, length, end=self._base + end))


def encode_request(command: int, data: bytes = b"", address: int = 0) -> bytes:
    """Bytes of a host-to-device request telegram."""
    return Telegram(address, command, bytes(data)).encode()


def encode_reply(code: int, data: bytes = b"", status: int = 0x10, address: int = 0) -> bytes:
    """Bytes of a device-to-host reply telegram."""
    return Telegram(0x80 | address, code, bytes(data), status).encode()
