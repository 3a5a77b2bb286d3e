"""Typed LMS2xx requests (host to device) and replies (device to host), without I/O.

Every message is a frozen dataclass that knows its own bytes, in both
directions, so the driver and the emulator share one codec::

    SwitchMode.stream_all().to_telegram()        # -> Telegram(0x00, 0x20, b"\\x24")
    parse_request(telegram)                      # emulator: Telegram -> Request
    parse_reply(telegram)                        # driver:   Telegram -> Reply
    StatusReply.build(baud=38400).to_telegram()  # emulator: a realistic B1h

``parse_reply`` raises :class:`~driver.errors.ProtocolError` when a known
response code carries data that does not fit it; ``parse_request`` does the
same for a known command with malformed data (the device answers such a
request with 92h). Unknown codes give :class:`UnknownRequest` /
:class:`UnknownReply`. Byte offsets below follow the protocol sheet
(shared/protocol/lms2xx.md): "payload" offsets count the response code as 0,
so data offset = payload offset - 1.
"""

from __future__ import annotations

import dataclasses
import struct
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from driver.errors import ConfigError, ProtocolError
from driver.framing import Telegram
from driver.scan import Units, Variant

#: Baud rate (bit/s) -> sub-command of 20h that switches to it.
BAUD_CODES = {38400: 0x40, 19200: 0x41, 9600: 0x42, 500000: 0x48}
#: Baud rate (bit/s) -> the word B1h reports at payload 116-117 for it.
BAUD_WORDS = {9600: 0x8067, 19200: 0x8033, 38400: 0x8019, 500000: 0x8001}
_BAUD_BY_CODE = {code: rate for rate, code in BAUD_CODES.items()}
_BAUD_BY_WORD = {word: rate for rate, word in BAUD_WORDS.items()}
#: The rates an LMS2xx can talk at, bit/s, slowest first: the one list every part uses.
BAUD_RATES = tuple(sorted(BAUD_CODES))
_BAUD_TEXT = ", ".join(map(str, BAUD_RATES))

#: The factory password of installation mode.
DEFAULT_PASSWORD = b"SICK_LMS"


class OperatingMode:
    """Operating modes (20h sub-commands; B1h payload 8 reports the current one)."""

    INSTALLATION = 0x00
    CALIBRATION = 0x01
    PASSWORD_RESET = 0x02
    DIAGNOSTIC = 0x10
    MIN_PER_SEGMENT = 0x20
    STREAM_ALL = 0x24
    ON_REQUEST = 0x25
    MEAN = 0x26
    SUBRANGE = 0x27
    MEAN_SUBRANGE = 0x28
    INTERLACED = 0x2A
    TEST_PASSWORD = 0x30


def check_baud(rate: int) -> int:
    """``rate`` if the device supports it, else :class:`ConfigError` naming the rates."""
    if rate not in BAUD_CODES:
        raise ConfigError(f"baud must be one of {_BAUD_TEXT} (got {rate!r})")
    return rate


#: Scans a mean may average (20h 26h/28h), and the value numbers a sub-range may span (27h/28h).
MEANS_RANGE = (2, 250)
SUBRANGE_LIMITS = (1, 401)


def check_means(means: int) -> int:
    """``means`` if the device can average that many scans (2..250), else :class:`ConfigError`."""
    lo, hi = MEANS_RANGE
    if isinstance(means, bool) or not isinstance(means, int) or not lo <= means <= hi:
        raise ConfigError(f"number of scans to average must be an integer {lo}..{hi} "
                          f"(got {means!r})")
    return means


def check_subrange(first: int, last: int) -> tuple[int, int]:
    """(first, last) if they are a sub-range the device accepts: 1-based value numbers,
    1 <= first <= last <= 401; else :class:`ConfigError`."""
    lo, hi = SUBRANGE_LIMITS
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in (first, last)) \
            or not lo <= first <= last <= hi:
        raise ConfigError(f"sub-range must be value numbers FIRST:LAST with {lo} <= FIRST <= "
                          f"LAST <= {hi} (got {first!r}:{last!r})")
    return first, last


def _fixed(name: str, data: bytes, n: int) -> None:
    if len(data) != n:
        raise ProtocolError(f"{name}: expected {n} data bytes, got {len(data)}")


# ====================================================================== requests

class Request:
    """Base of host-to-device messages. ``COMMAND`` is the command byte, ``REPLY``
    the response code that answers it, ``TIMEOUT`` the usual reply timeout in
    seconds (sicktoolbox's: 1 s normal, 3 s mode switch, 15 s configuration)."""

    __slots__ = ()
    COMMAND: ClassVar[int]
    REPLY: ClassVar[int]
    TIMEOUT: ClassVar[float] = 1.0

    def encode_data(self) -> bytes:
        return b""

    def to_telegram(self, address: int = 0) -> Telegram:
        return Telegram(address, self.COMMAND, self.encode_data())

    def encode(self, address: int = 0) -> bytes:
        """The request's bytes on the wire."""
        return self.to_telegram(address).encode()

    @classmethod
    def from_data(cls, data: bytes) -> Request:
        _fixed(f"{cls.__name__} ({cls.COMMAND:02X}h)", data, 0)
        return cls()


_REQUESTS: dict[int, type[Request]] = {}


def _request(cls):
    _REQUESTS[cls.COMMAND] = cls
    return cls


@_request
@dataclass(frozen=True, slots=True)
class SwitchMode(Request):
    """20h: switch operating mode (``mode`` = sub-command, ``params`` its data).

    The reply (A0h) comes at the old baud rate; a baud switch takes effect after it.
    """

    mode: int
    params: bytes = b""
    COMMAND: ClassVar[int] = 0x20
    REPLY: ClassVar[int] = 0xA0
    TIMEOUT: ClassVar[float] = 3.0

    @classmethod
    def installation(cls, password: bytes = DEFAULT_PASSWORD) -> SwitchMode:
        if len(password) != 8:
            raise ConfigError(f"installation password must be 8 bytes (got {len(password)})")
        return cls(OperatingMode.INSTALLATION, bytes(password))

    @classmethod
    def test_password(cls, password: bytes = DEFAULT_PASSWORD) -> SwitchMode:
        if len(password) != 8:
            raise ConfigError(f"installation password must be 8 bytes (got {len(password)})")
        return cls(OperatingMode.TEST_PASSWORD, bytes(password))

    @classmethod
    def stream_all(cls) -> SwitchMode:
        """24h: send all values of every scan continuously."""
        return cls(OperatingMode.STREAM_ALL)

    @classmethod
    def on_request(cls) -> SwitchMode:
        """25h: send values only on request (the power-on mode; stops streaming)."""
        return cls(OperatingMode.ON_REQUEST)

    @classmethod
    def interlaced(cls) -> SwitchMode:
        """2Ah: stream every partial scan as soon as it is measured."""
        return cls(OperatingMode.INTERLACED)

    @classmethod
    def mean(cls, means: int) -> SwitchMode:
        """26h: stream the mean of every ``means`` scans (2..250) as B6h."""
        return cls(OperatingMode.MEAN, bytes((check_means(means),)))

    @classmethod
    def subrange(cls, first: int, last: int) -> SwitchMode:
        """27h: stream values ``first``..``last`` (1-based, 1..401) of every scan as B7h."""
        first, last = check_subrange(first, last)
        return cls(OperatingMode.SUBRANGE, struct.pack("<HH", first, last))

    @classmethod
    def mean_subrange(cls, means: int, first: int, last: int) -> SwitchMode:
        """28h: stream the mean of every ``means`` scans, values ``first``..``last``, as BFh."""
        first, last = check_subrange(first, last)
        return cls(OperatingMode.MEAN_SUBRANGE, struct.pack("<BHH", check_means(means), first, last))

    @property
    def means(self) -> int | None:
        """The number of scans averaged (26h/28h), else None."""
        if self.mode in (OperatingMode.MEAN, OperatingMode.MEAN_SUBRANGE) and self.params:
            return self.params[0]
        return None

    @property
    def value_range(self) -> tuple[int, int] | None:
        """(first, last), 1-based value numbers of a sub-range (27h/28h), else None."""
        p = self.params[1:] if self.mode == OperatingMode.MEAN_SUBRANGE else self.params
        if self.mode in (OperatingMode.SUBRANGE, OperatingMode.MEAN_SUBRANGE) and len(p) == 4:
            return struct.unpack("<HH", p)
        return None

    @classmethod
    def baud(cls, rate: int) -> SwitchMode:
        """40h / 41h / 42h / 48h: switch to ``rate`` bit/s."""
        return cls(BAUD_CODES[check_baud(rate)])

    @property
    def baud_rate(self) -> int | None:
        """The rate this request switches to, or None if it is not a baud switch."""
        return _BAUD_BY_CODE.get(self.mode) if not self.params else None

    @property
    def password(self) -> bytes | None:
        if self.mode in (OperatingMode.INSTALLATION, OperatingMode.TEST_PASSWORD):
            return self.params
        return None

    def encode_data(self) -> bytes:
        return bytes((self.mode,)) + bytes(self.params)

    @classmethod
    def from_data(cls, data: bytes) -> SwitchMode:
        if not data:
            raise ProtocolError("SwitchMode (20h): no sub-command")
        return cls(data[0], bytes(data[1:]))


@_request
@dataclass(frozen=True, slots=True)
class RequestScan(Request):
    """30h: request measured values; ``mode`` 01h = all values of one scan."""

    mode: int = 1
    params: bytes = b""
    COMMAND: ClassVar[int] = 0x30
    REPLY: ClassVar[int] = 0xB0

    def encode_data(self) -> bytes:
        return bytes((self.mode,)) + bytes(self.params)

    @classmethod
    def from_data(cls, data: bytes) -> RequestScan:
        if not data:
            raise ProtocolError("RequestScan (30h): no mode byte")
        return cls(data[0], bytes(data[1:]))


@_request
@dataclass(frozen=True, slots=True)
class RequestStatus(Request):
    """31h: request the status block (B1h)."""

    COMMAND: ClassVar[int] = 0x31
    REPLY: ClassVar[int] = 0xB1


@_request
@dataclass(frozen=True, slots=True)
class RequestErrors(Request):
    """32h: request the error memory (B2h)."""

    COMMAND: ClassVar[int] = 0x32
    REPLY: ClassVar[int] = 0xB2


@_request
@dataclass(frozen=True, slots=True)
class RequestType(Request):
    """3Ah: request the type string (BAh)."""

    COMMAND: ClassVar[int] = 0x3A
    REPLY: ClassVar[int] = 0xBA


@_request
@dataclass(frozen=True, slots=True)
class SetVariant(Request):
    """3Bh: set field of view (``angle``, degrees) and ``resolution`` (1/100 degree)."""

    angle: int
    resolution: int
    COMMAND: ClassVar[int] = 0x3B
    REPLY: ClassVar[int] = 0xBB

    @classmethod
    def of(cls, variant: Variant | str) -> SetVariant:
        v = Variant.parse(variant)
        return cls(v.angle, v.resolution)

    def encode_data(self) -> bytes:
        return struct.pack("<HH", self.angle, self.resolution)

    @classmethod
    def from_data(cls, data: bytes) -> SetVariant:
        _fixed("SetVariant (3Bh)", data, 4)
        return cls(*struct.unpack("<HH", data))


@_request
@dataclass(frozen=True, slots=True)
class ReadConfig(Request):
    """74h: read the configuration block (F4h)."""

    COMMAND: ClassVar[int] = 0x74
    REPLY: ClassVar[int] = 0xF4


@_request
@dataclass(frozen=True, slots=True)
class Reset(Request):
    """10h: software reset; answered by 91h, then 90h once the device is up again."""

    COMMAND: ClassVar[int] = 0x10
    REPLY: ClassVar[int] = 0x91


@_request
@dataclass(frozen=True, slots=True)
class SetPermanentBaud(Request):
    """66h: 00h = always power up at 9600 (default), 01h = keep the current rate."""

    flag: int = 0
    COMMAND: ClassVar[int] = 0x66
    REPLY: ClassVar[int] = 0xE6

    def encode_data(self) -> bytes:
        return bytes((self.flag,))

    @classmethod
    def from_data(cls, data: bytes) -> SetPermanentBaud:
        _fixed("SetPermanentBaud (66h)", data, 1)
        return cls(data[0])


@dataclass(frozen=True, slots=True)
class UnknownRequest(Request):
    """A request with a command this module does not know."""

    command: int
    data: bytes = b""

    def encode_data(self) -> bytes:
        return self.data

    def to_telegram(self, address: int = 0) -> Telegram:
        return Telegram(address, self.command, self.data)


# ================================================================ config block

_CONFIG_FORMAT = struct.Struct("<HBBBBBBBBBBB5s5s5sBBHH")
CONFIG_BLOCK_SIZE = _CONFIG_FORMAT.size  # 34
_REALTIME_BIT = 0x02


@dataclass(frozen=True, slots=True)
class ConfigBlock:
    """The 34-byte configuration block read by 74h (F4h) and written by 77h.

    Field order is the byte order. ``blanking`` in cm; ``stop_threshold``
    (LMS200/220, mV); ``peak_threshold`` is block B-high: peak threshold / black
    extension 0-3 on an LMS200/220, sensitivity on an LMS211/221/291;
    ``availability`` bits: 0 high availability, 1 send real-time indices (see
    :attr:`realtime_indices`), 2 dazzle has no effect on the outputs;
    ``measuring_mode`` a :class:`~driver.scan.MeasuringMode` code; ``units`` 0 cm,
    1 mm; contours are 5 bytes each (reference, +tol, -tol, start, stop);
    ``restart_times_bc`` and ``dazzle_multiple_evaluation`` are WORDs.
    """

    blanking: int = 0
    stop_threshold: int = 0x46
    peak_threshold: int = 0
    availability: int = 0
    measuring_mode: int = 0
    units: int = 1
    temporary_field: int = 0
    subtractive_fields: int = 0
    multiple_evaluation: int = 2
    restart_mode: int = 0
    restart_time: int = 0
    multiple_evaluation_suppressed: int = 0
    contour_a: bytes = bytes(5)
    contour_b: bytes = bytes(5)
    contour_c: bytes = bytes(5)
    pixel_evaluation: int = 0
    single_value_evaluation: int = 0
    restart_times_bc: int = 0
    dazzle_multiple_evaluation: int = 0

    def __post_init__(self) -> None:
        try:
            self.to_bytes()
        except struct.error as e:
            raise ConfigError(f"configuration block: {e}") from None
        for name in ("contour_a", "contour_b", "contour_c"):
            if len(getattr(self, name)) != 5:
                raise ConfigError(f"configuration block: {name} must be 5 bytes")

    @property
    def realtime_indices(self) -> bool:
        """Whether B0 telegrams carry the scan and telegram counters."""
        return bool(self.availability & _REALTIME_BIT)

    @classmethod
    def from_bytes(cls, block: bytes) -> ConfigBlock:
        if len(block) != CONFIG_BLOCK_SIZE:
            raise ProtocolError(f"configuration block: expected {CONFIG_BLOCK_SIZE} bytes, "
                                f"got {len(block)}")
        return cls(*_CONFIG_FORMAT.unpack(block))

    def to_bytes(self) -> bytes:
        return _CONFIG_FORMAT.pack(*(getattr(self, f.name) for f in dataclasses.fields(self)))

    def replace(self, **changes) -> ConfigBlock:
        """A copy with ``changes``; ``realtime_indices=bool`` sets availability bit 1."""
        if "realtime_indices" in changes:
            on = changes.pop("realtime_indices")
            avail = changes.get("availability", self.availability)
            changes["availability"] = (avail | _REALTIME_BIT) if on else (avail & ~_REALTIME_BIT)
        return dataclasses.replace(self, **changes)


@_request
@dataclass(frozen=True, slots=True)
class WriteConfig(Request):
    """77h: write the configuration block (installation mode; writes EEPROM)."""

    config: ConfigBlock
    COMMAND: ClassVar[int] = 0x77
    REPLY: ClassVar[int] = 0xF7
    TIMEOUT: ClassVar[float] = 15.0

    def encode_data(self) -> bytes:
        return self.config.to_bytes()

    @classmethod
    def from_data(cls, data: bytes) -> WriteConfig:
        return cls(ConfigBlock.from_bytes(data))


# ======================================================================= replies

class Reply:
    """Base of device-to-host messages; ``CODE`` is the response code."""

    __slots__ = ()
    CODE: ClassVar[int]

    def encode_data(self) -> bytes:
        return b""

    def to_telegram(self, address: int = 0, status: int = 0x10) -> Telegram:
        return Telegram(0x80 | address, self.CODE, self.encode_data(), status)

    def encode(self, address: int = 0, status: int = 0x10) -> bytes:
        """The reply's bytes on the wire."""
        return self.to_telegram(address, status).encode()

    @classmethod
    def from_data(cls, data: bytes) -> Reply:
        _fixed(f"{cls.__name__} ({cls.CODE:02X}h)", data, 0)
        return cls()


_REPLIES: dict[int, type[Reply]] = {}


def _reply(cls):
    _REPLIES[cls.CODE] = cls
    return cls


class _TypeText:
    """``"<model>;<type key>;<firmware> "`` as BAh and 90h send it."""

    __slots__ = ()
    text: str

    def _part(self, i: int) -> str:
        parts = self.text.strip().split(";")
        return parts[i].strip() if i < len(parts) else ""

    @property
    def model(self) -> str:
        """e.g. ``"LMS200"``."""
        return self._part(0)

    @property
    def type_key(self) -> str:
        """e.g. ``"301063"`` or ``"S18063"``."""
        return self._part(1)

    @property
    def firmware(self) -> str:
        """e.g. ``"V02.10"``."""
        return self._part(2)

    def encode_data(self) -> bytes:
        return self.text.encode("latin-1")

    @classmethod
    def from_data(cls, data: bytes):
        return cls(bytes(data).decode("latin-1"))


@_reply
@dataclass(frozen=True, slots=True)
class PowerOn(_TypeText, Reply):
    """90h: sent unsolicited at power-on and after a reset, with the type string."""

    text: str = "LMS200;301063;V02.10 "
    CODE: ClassVar[int] = 0x90


@_reply
@dataclass(frozen=True, slots=True)
class ResetAck(Reply):
    """91h: reset confirmed."""

    CODE: ClassVar[int] = 0x91


@_reply
@dataclass(frozen=True, slots=True)
class BadCommand(Reply):
    """92h: the last request was framed correctly but not valid."""

    CODE: ClassVar[int] = 0x92


@_reply
@dataclass(frozen=True, slots=True)
class ModeSwitched(Reply):
    """A0h: reply to 20h; ``ok`` False when refused (bad password, not allowed)."""

    ok: bool = True
    CODE: ClassVar[int] = 0xA0

    def encode_data(self) -> bytes:
        return b"\x00" if self.ok else b"\x01"

    @classmethod
    def from_data(cls, data: bytes) -> ModeSwitched:
        _fixed("ModeSwitched (A0h)", data, 1)
        return cls(data[0] == 0)


_VALUE_DTYPE = np.dtype("<u2")


@_reply
@dataclass(frozen=True, eq=False, slots=True)
class MeasuredValues(Reply):
    """B0h: one scan's (or one partial scan's) raw value words.

    ``values`` uint16 array of the words as sent (distance + flag bits, see
    :func:`driver.scan.decode_scan`); ``units`` from the count word; ``partial``
    0..3 the partial-scan number (x.00, x.25, x.50, x.75 deg) and
    ``interlaced`` the count word's bit 13; ``scan_counter`` /
    ``telegram_counter`` the real-time indices (0..255) when the device sends
    them (the data length says whether it does), else None.
    """

    values: np.ndarray
    units: Units = Units.MM
    partial: int = 0
    interlaced: bool = False
    scan_counter: int | None = None
    telegram_counter: int | None = None
    CODE: ClassVar[int] = 0xB0

    def __post_init__(self) -> None:
        v = self.values
        if not (isinstance(v, np.ndarray) and v.dtype == _VALUE_DTYPE and v.ndim == 1):
            object.__setattr__(self, "values", np.asarray(v, dtype=_VALUE_DTYPE).reshape(-1))
        if len(self.values) > 0x3FF:
            raise ProtocolError(f"measured values: at most 1023 values, got {len(self.values)}")
        if (self.scan_counter is None) != (self.telegram_counter is None):
            raise ValueError("scan_counter and telegram_counter go together")

    @property
    def count_word(self) -> int:
        return (len(self.values) | (self.partial & 3) << 11 | bool(self.interlaced) << 13
                | int(self.units) << 14)

    #: The first (0-based, into the variant's values) and number of scans averaged;
    #: a B0h is every value of one scan.
    first_index: ClassVar[int] = 0
    means: ClassVar[int] = 1

    def _header(self) -> bytes:
        """The bytes before the count word (none in a B0h)."""
        return b""

    def encode_data(self) -> bytes:
        out = (self._header() + self.count_word.to_bytes(2, "little")
               + self.values.astype(_VALUE_DTYPE).tobytes())
        if self.scan_counter is not None:
            out += bytes((self.scan_counter, self.telegram_counter))
        return out

    @classmethod
    def from_data(cls, data: bytes) -> MeasuredValues:
        return cls(**_values_fields("measured values (B0h)", data))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, MeasuredValues):
            return NotImplemented
        return (type(self) is type(other) and self._header() == other._header()
                and self.units == other.units and self.partial == other.partial
                and self.interlaced == other.interlaced
                and self.scan_counter == other.scan_counter
                and self.telegram_counter == other.telegram_counter
                and np.array_equal(self.values, other.values))

    __hash__ = None  # type: ignore[assignment]


def _values_fields(name: str, data: bytes) -> dict:
    """The fields of a count word, its values and the optional real-time indices
    (``data`` from the count word on), as keyword arguments of :class:`MeasuredValues`."""
    if len(data) < 2:
        raise ProtocolError(f"{name}: {len(data)} data bytes, no count word")
    count = data[0] | data[1] << 8
    n = count & 0x3FF
    extra = len(data) - 2 - 2 * n
    if extra == 0:
        scan_counter = telegram_counter = None
    elif extra == 2:
        scan_counter, telegram_counter = data[-2], data[-1]
    else:
        raise ProtocolError(f"{name}: count word says {n} values but there "
                            f"are {len(data) - 2} bytes after it")
    unit_bits = count >> 14
    if unit_bits > 1:
        raise ProtocolError(f"{name}: reserved units bits {unit_bits:02b}")
    return dict(values=np.frombuffer(data, dtype=_VALUE_DTYPE, count=n, offset=2),
                units=Units(unit_bits), partial=(count >> 11) & 3,
                interlaced=bool(count & 0x2000), scan_counter=scan_counter,
                telegram_counter=telegram_counter)


def _check_header_means(name: str, means: int) -> None:
    if not MEANS_RANGE[0] <= means <= MEANS_RANGE[1]:
        raise ProtocolError(f"{name}: the mean of {means} scans (the device averages "
                            f"{MEANS_RANGE[0]}..{MEANS_RANGE[1]})")


def _check_header_range(name: str, first: int, last: int, n: int) -> None:
    if not SUBRANGE_LIMITS[0] <= first <= last <= SUBRANGE_LIMITS[1] or last - first + 1 != n:
        raise ProtocolError(f"{name}: sub-range {first}..{last} with {n} values "
                            f"(needs 1 <= first <= last <= 401 and last - first + 1 values)")


@_reply
@dataclass(frozen=True, eq=False, slots=True)
class MeanValues(MeasuredValues):
    """B6h (mode 26h): the mean of ``n_means`` scans (2..250), every value.

    Data: BYTE n_means, then a B0h body (count word, values, [indices])."""

    n_means: int = 2
    CODE: ClassVar[int] = 0xB6

    @property
    def means(self) -> int:  # type: ignore[override]
        return self.n_means

    def _header(self) -> bytes:
        return bytes((self.n_means,))

    @classmethod
    def from_data(cls, data: bytes) -> MeanValues:
        name = "mean values (B6h)"
        if len(data) < 1:
            raise ProtocolError(f"{name}: no data")
        _check_header_means(name, data[0])
        return cls(n_means=data[0], **_values_fields(name, data[1:]))


@_reply
@dataclass(frozen=True, eq=False, slots=True)
class SubrangeValues(MeasuredValues):
    """B7h (mode 27h): values ``first``..``last`` of one scan (1-based value numbers
    of the variant's scan, as sent). Data: WORD first, WORD last, then a B0h body."""

    first: int = 1
    last: int = 1
    CODE: ClassVar[int] = 0xB7

    @property
    def first_index(self) -> int:  # type: ignore[override]
        return self.first - 1

    def _header(self) -> bytes:
        return struct.pack("<HH", self.first, self.last)

    @classmethod
    def from_data(cls, data: bytes) -> SubrangeValues:
        name = "sub-range values (B7h)"
        if len(data) < 4:
            raise ProtocolError(f"{name}: {len(data)} data bytes, no sub-range")
        first, last = struct.unpack_from("<HH", data)
        fields = _values_fields(name, data[4:])
        _check_header_range(name, first, last, len(fields["values"]))
        return cls(first=first, last=last, **fields)


@_reply
@dataclass(frozen=True, eq=False, slots=True)
class MeanSubrangeValues(MeasuredValues):
    """BFh (mode 28h): the mean of ``n_means`` scans, values ``first``..``last``.

    Data: BYTE n_means, WORD first, WORD last, then a B0h body."""

    n_means: int = 2
    first: int = 1
    last: int = 1
    CODE: ClassVar[int] = 0xBF

    @property
    def means(self) -> int:  # type: ignore[override]
        return self.n_means

    @property
    def first_index(self) -> int:  # type: ignore[override]
        return self.first - 1

    def _header(self) -> bytes:
        return struct.pack("<BHH", self.n_means, self.first, self.last)

    @classmethod
    def from_data(cls, data: bytes) -> MeanSubrangeValues:
        name = "mean sub-range values (BFh)"
        if len(data) < 5:
            raise ProtocolError(f"{name}: {len(data)} data bytes, no sub-range")
        means, first, last = struct.unpack_from("<BHH", data)
        _check_header_means(name, means)
        fields = _values_fields(name, data[5:])
        _check_header_range(name, first, last, len(fields["values"]))
        return cls(n_means=means, first=first, last=last, **fields)


# B1h status block: field -> (data offset, struct format). Data offset = payload
# offset in the protocol sheet - 1; the block is 152 bytes.
STATUS_SIZE = 152
_STATUS_FIELDS: dict[str, tuple[int, str]] = {
    "firmware": (0, "7s"),
    "operating_mode": (7, "B"),
    "device_status": (8, "B"),
    "serial_number": (9, "8s"),
    "type_variant": (17, "B"),
    "pollution": (18, "8H"),
    "reference_pollution": (34, "4H"),
    "pollution_calibration": (42, "8H"),
    "reference_calibration": (58, "4H"),
    "motor_revolutions": (66, "H"),
    "measuring_mode": (101, "B"),
    "angle": (106, "H"),
    "resolution": (108, "H"),
    "restart_mode": (110, "B"),
    "restart_time": (111, "H"),
    "baud_word": (115, "H"),
    "evaluation_number": (117, "B"),
    "permanent_baud": (118, "B"),
    "address": (119, "B"),
    "active_field_set": (120, "B"),
    "units": (121, "B"),
    "laser_on": (122, "B"),
    "boot_prom": (123, "7s"),
}
_STATUS_STRUCTS = {name: (off, struct.Struct("<" + fmt)) for name, (off, fmt) in
                   _STATUS_FIELDS.items()}


def _status_field(name: str, doc: str) -> property:
    off, st = _STATUS_STRUCTS[name]

    def get(self):
        v = st.unpack_from(self.raw, off)
        if len(v) > 1:
            return v
        v = v[0]
        return v.decode("latin-1").strip() if isinstance(v, bytes) else v

    return property(get, doc=doc)


@_reply
@dataclass(frozen=True, slots=True)
class StatusReply(Reply):
    """B1h: the device's 152-byte status block, ``raw``, with its fields decoded.

    Decoded (protocol sheet section 3, verified on a real LMS200): ``firmware``,
    ``operating_mode`` (an :class:`OperatingMode` code), ``device_status`` (non-zero
    = error), ``angle`` (degrees) / ``resolution`` (1/100 deg) and :attr:`variant`,
    ``measuring_mode``, ``units``, ``baud_word`` and :attr:`baud` (bit/s),
    ``permanent_baud``, ``address``, ``motor_revolutions`` (microseconds per 1/90
    revolution) and :attr:`revolution_period` (seconds), ``boot_prom``, ...
    :meth:`build` makes one from fields (for the emulator).
    """

    raw: bytes
    CODE: ClassVar[int] = 0xB1

    def __post_init__(self) -> None:
        _fixed("status (B1h)", self.raw, STATUS_SIZE)

    firmware = _status_field("firmware", "Firmware version, e.g. 'V02.10'.")
    operating_mode = _status_field("operating_mode", "Current operating mode (20h sub-command).")
    device_status = _status_field("device_status", "Non-zero when the device has an error.")
    serial_number = _status_field("serial_number", "8 ASCII bytes (reserved in the manual).")
    type_variant = _status_field("type_variant", "0 standard (type 6), 1 special (211/221-S19/S20).")
    pollution = _status_field("pollution", "8 pollution WORDs.")
    reference_pollution = _status_field("reference_pollution", "4 reference pollution WORDs.")
    pollution_calibration = _status_field("pollution_calibration", "8 WORDs.")
    reference_calibration = _status_field("reference_calibration", "4 WORDs.")
    motor_revolutions = _status_field("motor_revolutions",
                                      "Microseconds per 1/90 mirror revolution (148 at 75 Hz).")
    measuring_mode = _status_field("measuring_mode", "77h measuring mode code.")
    angle = _status_field("angle", "Field of view, degrees.")
    resolution = _status_field("resolution", "Angular resolution, 1/100 degree.")
    restart_mode = _status_field("restart_mode", "Restart mode.")
    restart_time = _status_field("restart_time", "Restart time.")
    baud_word = _status_field("baud_word", "Baud word (see BAUD_WORDS).")
    evaluation_number = _status_field("evaluation_number", "Multiple evaluation (1-125).")
    permanent_baud = _status_field("permanent_baud", "1 if the baud rate survives power cycles.")
    address = _status_field("address", "Device address.")
    active_field_set = _status_field("active_field_set", "Active field set.")
    units = _status_field("units", "0 cm, 1 mm.")
    laser_on = _status_field("laser_on", "1 when the laser is on.")
    boot_prom = _status_field("boot_prom", "Boot PROM version.")

    @property
    def baud(self) -> int | None:
        """Current baud rate in bit/s, None for an unknown baud word."""
        return _BAUD_BY_WORD.get(self.baud_word)

    @property
    def variant(self) -> Variant | None:
        """The field of view / resolution as a Variant, None if not a 3Bh variant."""
        try:
            return Variant(self.angle, self.resolution)
        except ConfigError:
            return None

    @property
    def revolution_period(self) -> float:
        """Mirror revolution period in seconds (13.32 ms at 75 Hz)."""
        return self.motor_revolutions * 90e-6

    def encode_data(self) -> bytes:
        return self.raw

    @classmethod
    def from_data(cls, data: bytes) -> StatusReply:
        return cls(bytes(data))

    def with_fields(self, **fields) -> StatusReply:
        """A copy with fields changed. Besides the raw field names this takes
        ``baud`` (bit/s), ``variant`` (Variant or "180/0.5"); strings are padded
        with spaces as the device pads them; enums are stored as their codes."""
        raw = bytearray(self.raw)
        if "baud" in fields:
            fields["baud_word"] = BAUD_WORDS[check_baud(fields.pop("baud"))]
        if "variant" in fields:
            v = Variant.parse(fields.pop("variant"))
            fields["angle"], fields["resolution"] = v.angle, v.resolution
        for name, value in fields.items():
            if name not in _STATUS_STRUCTS:
                raise TypeError(f"StatusReply has no field {name!r}")
            off, st = _STATUS_STRUCTS[name]
            if isinstance(value, str):
                n = st.size
                value = value.encode("latin-1")[:n].ljust(n, b" ")
            values = tuple(value) if isinstance(value, tuple | list) else (value,)
            try:
                st.pack_into(raw, off, *(int(v) if not isinstance(v, bytes) else v
                                         for v in values))
            except struct.error as e:
                raise ConfigError(f"status field {name}: {e}") from None
        return StatusReply(bytes(raw))

    @classmethod
    def build(cls, **fields) -> StatusReply:
        """A plausible status block of an LMS200 at power-on, with ``fields`` applied
        (see :meth:`with_fields`)."""
        return _STATUS_TEMPLATE.with_fields(**fields)

    def __repr__(self) -> str:
        return (f"StatusReply(firmware={self.firmware!r}, operating_mode={self.operating_mode:#04x}, "
                f"device_status={self.device_status}, variant={self.angle}/{self.resolution}, "
                f"measuring_mode={self.measuring_mode:#04x}, units={self.units}, "
                f"baud={self.baud}, permanent_baud={self.permanent_baud}, "
                f"address={self.address})")


_STATUS_TEMPLATE = StatusReply(bytes(STATUS_SIZE)).with_fields(
    firmware="V02.10", operating_mode=OperatingMode.ON_REQUEST, device_status=0,
    serial_number="00000000", type_variant=0, pollution=(120,) * 8,
    reference_pollution=(300,) * 4, pollution_calibration=(100,) * 8,
    reference_calibration=(250,) * 4, motor_revolutions=148, measuring_mode=0,
    angle=180, resolution=50, restart_mode=0, restart_time=0, baud_word=BAUD_WORDS[9600],
    evaluation_number=2, permanent_baud=0, address=0, active_field_set=1, units=1,
    laser_on=1, boot_prom="V02.00",
)


@_reply
@dataclass(frozen=True, slots=True)
class ErrorsReply(Reply):
    """B2h: the error memory as (type, number) pairs; type 0 none, 1 info,
    2 warning, 3 error, 4 fatal, +80h when no longer current."""

    errors: tuple[tuple[int, int], ...] = ()
    CODE: ClassVar[int] = 0xB2

    def encode_data(self) -> bytes:
        return bytes(b for pair in self.errors for b in pair)

    @classmethod
    def from_data(cls, data: bytes) -> ErrorsReply:
        if len(data) % 2:
            raise ProtocolError(f"errors (B2h): odd data length {len(data)}")
        return cls(tuple((data[i], data[i + 1]) for i in range(0, len(data), 2)))

    @property
    def current(self) -> tuple[tuple[int, int], ...]:
        """The errors still present (type without the 80h bit, above 0)."""
        return tuple(e for e in self.errors if not e[0] & 0x80 and e[0] & 0x7F)


@_reply
@dataclass(frozen=True, slots=True)
class TypeReply(_TypeText, Reply):
    """BAh: the type string, e.g. ``"LMS200;301063;V02.10 "`` (see ``model``,
    ``type_key``, ``firmware``)."""

    text: str = "LMS200;301063;V02.10 "
    CODE: ClassVar[int] = 0xBA


@_reply
@dataclass(frozen=True, slots=True)
class VariantReply(Reply):
    """BBh: ``ok`` True if the new variant is active; ``angle`` (deg) /
    ``resolution`` (1/100 deg) now in force."""

    ok: bool
    angle: int
    resolution: int
    CODE: ClassVar[int] = 0xBB

    def encode_data(self) -> bytes:
        return struct.pack("<BHH", 1 if self.ok else 0, self.angle, self.resolution)

    @classmethod
    def from_data(cls, data: bytes) -> VariantReply:
        _fixed("variant (BBh)", data, 5)
        ok, angle, res = struct.unpack("<BHH", data)
        return cls(ok == 1, angle, res)


@_reply
@dataclass(frozen=True, slots=True)
class ConfigReply(Reply):
    """F4h: the configuration block."""

    config: ConfigBlock
    CODE: ClassVar[int] = 0xF4

    def encode_data(self) -> bytes:
        return self.config.to_bytes()

    @classmethod
    def from_data(cls, data: bytes) -> ConfigReply:
        return cls(ConfigBlock.from_bytes(data))


@_reply
@dataclass(frozen=True, slots=True)
class ConfigWritten(Reply):
    """F7h: ``ok`` True if the 77h block was accepted; ``config`` the block now in
    force (None when the device sent less than a full block, as older firmware may)."""

    ok: bool
    config: ConfigBlock | None = None
    CODE: ClassVar[int] = 0xF7

    def encode_data(self) -> bytes:
        return (b"\x01" if self.ok else b"\x00") + (self.config.to_bytes() if self.config else b"")

    @classmethod
    def from_data(cls, data: bytes) -> ConfigWritten:
        if not data:
            raise ProtocolError("config written (F7h): no data")
        block = data[1:]
        config = ConfigBlock.from_bytes(block) if len(block) == CONFIG_BLOCK_SIZE else None
        return cls(data[0] == 1, config)


@_reply
@dataclass(frozen=True, slots=True)
class PermanentBaudReply(Reply):
    """E6h: reply to 66h; ``ok`` True when accepted."""

    ok: bool = True
    CODE: ClassVar[int] = 0xE6

    def encode_data(self) -> bytes:
        return b"\x01" if self.ok else b"\x00"

    @classmethod
    def from_data(cls, data: bytes) -> PermanentBaudReply:
        _fixed("permanent baud (E6h)", data, 1)
        return cls(data[0] == 1)


@dataclass(frozen=True, slots=True)
class UnknownReply(Reply):
    """A reply with a response code this module does not decode."""

    code: int
    data: bytes = b""
    status: int | None = 0x10

    def encode_data(self) -> bytes:
        return self.data

    def to_telegram(self, address: int = 0, status: int | None = None) -> Telegram:
        return Telegram(0x80 | address, self.code, self.data,
                        self.status if status is None else status)


# ===================================================================== dispatch

def parse_request(telegram: Telegram) -> Request:
    """The typed request in a host-to-device telegram (emulator side).

    Raises :class:`ProtocolError` for a known command whose data does not fit it.
    """
    cls = _REQUESTS.get(telegram.command)
    if cls is None:
        return UnknownRequest(telegram.command, bytes(telegram.data))
    return cls.from_data(telegram.data)


def parse_reply(telegram: Telegram) -> Reply:
    """The typed reply in a device-to-host telegram (driver side).

    Raises :class:`ProtocolError` for a known response code whose data does not fit it.
    """
    cls = _REPLIES.get(telegram.command)
    if cls is None:
        return UnknownReply(telegram.command, bytes(telegram.data), telegram.status)
    return cls.from_data(telegram.data)


REQUEST_TYPES = dict(_REQUESTS)
REPLY_TYPES = dict(_REPLIES)

__all__ = [
    "BAUD_CODES", "BAUD_RATES", "BAUD_WORDS", "CONFIG_BLOCK_SIZE", "DEFAULT_PASSWORD", "REPLY_TYPES",
    "REQUEST_TYPES", "STATUS_SIZE", "BadCommand", "ConfigBlock", "ConfigReply", "ConfigWritten",
    "MEANS_RANGE", "SUBRANGE_LIMITS", "ErrorsReply", "MeanSubrangeValues", "MeanValues",
    "MeasuredValues", "ModeSwitched", "OperatingMode", "PermanentBaudReply",
    "PowerOn", "ReadConfig", "Reply", "Request", "RequestErrors", "RequestScan",
    "RequestStatus", "RequestType", "Reset", "ResetAck", "SetPermanentBaud", "SetVariant",
    "StatusReply", "SubrangeValues", "SwitchMode", "TypeReply", "UnknownReply", "UnknownRequest",
    "VariantReply", "WriteConfig", "check_baud", "check_means", "check_subrange", "parse_reply", "parse_request",
]
