"""The files the service writes and reads, apart from the pipeline that plays them.

- ``scanlines-raw`` version 1, what ``scanlines record`` writes (all integers
  little-endian)::

    b"SCANLINES-RAW/1\\n"                     16-byte magic
    one line of JSON, then b"\\n":            {"format": "scanlines-raw", "version": 1,
                                              "port": ..., "baud": 500000, "variant": "180/0.5",
                                              "units": "mm", "measuring_mode": 0,
                                              "model": "LMS200", "started": <epoch s>}
    then records, back to back, until EOF:
        float64  t       time.time() when the read that returned these bytes completed
        uint32   n       number of bytes
        n bytes          the bytes as received (device-to-host direction only)

  :class:`RawWriter` writes it, :func:`read_raw` reads its records; a file cut short is
  read up to its last complete record (:attr:`RawRecords.truncated`).
- What ``scanlines replay`` (and the bench's real-log evaluation) reads as scans:
  :func:`detect_format` tells a ``scanlines-raw`` recording, a CARMEN log, a host's text
  log of the device's telegrams and a bare device capture apart;
  :class:`RawRecording` decodes the device streams with the driver's codec,
  :class:`CarmenReplay` the CARMEN logs.
"""

from __future__ import annotations

import json
import math
import re
import struct
import threading
import time
import zlib
from collections import Counter
from collections.abc import Callable, Iterator
from datetime import UTC
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from service.console import plural

MAGIC = b"SCANLINES-RAW/1\n"
RECORD = struct.Struct("<dI")
#: Longest header line read (bytes); a longer one is not a scanlines-raw header.
MAX_HEADER = 64 * 1024
#: Largest record a reader accepts (bytes): a serial read returns far less, so a
#: longer length is a corrupt record, not a reason to allocate it.
MAX_RECORD = 16 * 1024 * 1024
#: A record time (time.time()) must be within [0, MAX_TIME) s, else it is re-timed.
MAX_TIME = 1e10


class RawWriter:
    """Appends timestamped chunks to a ``scanlines-raw`` file (thread-safe).

    With ``header`` the magic and header are written at once; without, chunks are
    kept in memory until :meth:`start` writes the header (known only once the
    device is set up) and then them.
    """

    def __init__(self, fh: BinaryIO, header: dict[str, Any] | None = None) -> None:
        self.fh = fh
        self.lock = threading.Lock()
        self.bytes = 0
        self.records = 0
        self._early: list[tuple[float, bytes]] | None = []
        if header is not None:
            self.start(header)

    @property
    def started(self) -> bool:
        return self._early is None

    def start(self, header: dict[str, Any]) -> None:
        """Write the magic and ``header``, then the chunks received before."""
        with self.lock:
            if self._early is None:
                return
            self.fh.write(MAGIC)
            self.fh.write(json.dumps({"format": "scanlines-raw", "version": 1} | header).encode() + b"\n")
            early, self._early = self._early, None
            for t, data in early:
                self._put(t, data)

    def write(self, t: float, data: bytes) -> None:
        with self.lock:
            if self._early is not None:
                self._early.append((t, data))
            else:
                self._put(t, data)

    def _put(self, t: float, data: bytes) -> None:
        self.fh.write(RECORD.pack(t, len(data)))
        self.fh.write(data)
        self.bytes += len(data)
        self.records += 1


class RecordingError(ValueError):
    """A file that is not a readable ``scanlines-raw`` recording (exit status 2)."""

    exit_code = 2


#: Header keys a reader uses, with the JSON types they must have.
HEADER_TYPES: dict[str, tuple[type, ...]] = {
    "format": (str,), "version": (int,), "port": (str,), "baud": (int,), "variant": (str,),
    "units": (str,), "measuring_mode": (int,), "model": (str,), "started": (int, float),
}


def parse_header(line: bytes, path: str | Path = "") -> dict[str, Any]:
    """The header object of a ``scanlines-raw`` file from its JSON line; RecordingError
    (one line, naming the file) if it is no JSON object or a key has the wrong type."""
    try:
        header = json.loads(line)
    except (ValueError, UnicodeDecodeError) as exc:
        raise RecordingError(f"{path}: the scanlines-raw header is not valid JSON ({exc})") from None
    if not isinstance(header, dict):
        raise RecordingError(f"{path}: the scanlines-raw header is a JSON {type(header).__name__}, "
                             "not an object")
    for key, types in HEADER_TYPES.items():
        value = header.get(key)
        if value is not None and (not isinstance(value, types) or isinstance(value, bool)):
            names = " or ".join({int: "an integer", float: "a number", str: "a string"}[t] for t in types)
            raise RecordingError(f"{path}: header key {key!r} is {value!r}; accepted: {names}")
    return header


class RawRecords:
    """Iterates over the ``(t, bytes)`` records of an open ``scanlines-raw`` file
    (positioned after the header), closing it at the end.

    A record whose time is not a time (NaN, infinite, outside [0, MAX_TIME)) keeps its
    bytes and is timed after the one before it (counted in ``retimed``). A record
    length beyond :data:`MAX_RECORD` or the end of the file ends the read there
    (``truncated`` says why), as does a file cut inside a record.
    """

    def __init__(self, fh: BinaryIO, baud: int = 38400) -> None:
        self._fh = fh
        self._byte_time = 10 / baud
        self.records = 0
        self.retimed = 0
        self.truncated = ""

    def __iter__(self) -> Iterator[tuple[float, bytes]]:
        last_t = 0.0
        with self._fh as fh:
            while True:
                offset = fh.tell()
                head = fh.read(RECORD.size)
                if not head:
                    return
                if len(head) < RECORD.size:
                    self.truncated = f"cut inside a record header at byte {offset}"
                    return
                t, n = RECORD.unpack(head)
                if n > MAX_RECORD:
                    self.truncated = (f"corrupt record length {n} at byte {offset} "
                                      f"(at most {MAX_RECORD}); the rest is not read")
                    return
                data = fh.read(n)
                if len(data) < n:
                    self.truncated = (f"cut inside a record at byte {offset} "
                                      f"({len(data)} of {n} bytes)")
                    return
                if not (math.isfinite(t) and 0 <= t < MAX_TIME):
                    self.retimed += 1
                    t = last_t + n * self._byte_time
                last_t = t
                self.records += 1
                yield t, data


def read_raw(path: str | Path) -> tuple[dict[str, Any], RawRecords]:
    """The header and an iterator over ``(t, bytes)`` records of a ``scanlines-raw`` file.

    Raises :class:`RecordingError` for a file without the magic, a header line
    longer than :data:`MAX_HEADER`, bad JSON, or a key of the wrong type.
    """
    fh = open(path, "rb")  # noqa: SIM115 - closed by the iterator
    try:
        if fh.read(len(MAGIC)) != MAGIC:
            raise RecordingError(f"{path} is not a scanlines-raw recording")
        line = fh.readline(MAX_HEADER + 1)
        if not line.endswith(b"\n"):
            raise RecordingError(f"{path}: the scanlines-raw header line has no end within "
                                 f"{MAX_HEADER} bytes")
        header = parse_header(line, path)
        baud = header.get("baud") or 38400
        if baud <= 0:
            raise RecordingError(f"{path}: header key 'baud' is {baud!r}; accepted: an integer > 0")
    except BaseException:
        fh.close()
        raise
    return header, RawRecords(fh, baud)


def is_raw(path: str | Path) -> bool:
    with open(path, "rb") as fh:
        return fh.read(len(MAGIC)) == MAGIC


def device_header(config: Any) -> dict[str, Any]:
    """Header keys from the session's ``DeviceConfig`` (None before set-up: nothing)."""
    if config is None:
        return {}
    return {"units": str(config.units), "measuring_mode": int(config.measuring_mode),
            "model": config.model}


#: The rate a bare capture (no header) is assumed to have been taken at.
BARE_CAPTURE_BAUD = 38400
#: Bytes of a file looked at to tell its format.
SNIFF_BYTES = 256 * 1024
#: What replay reads, for the error on anything else.
ACCEPTED_FORMATS = ("a scanlines-raw recording (scanlines record), a CARMEN log (FLASER lines, "
                    "plain or .gz), a host log of the device's telegrams ('Got message' lines, "
                    "plain, .gz or .xz), or a bare LMS2xx device-to-host byte capture")
#: A telegram in a host's text log (the LMS200 logger of ``lms200-real-38400.log.xz``):
#: the host's receive time, then the telegram's length word, payload (command, data,
#: status) as a Python bytes literal, and CRC, as the logger printed them.
_HOST_LOG_LINE = re.compile(
    r"(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d[,.]\d{3}): Got message: length = (\d+), "
    r"payload = (b'.*'|b\".*\"), checksum = (\d+)\s*$")
_XZ_MAGIC = b"\xfd7zXZ\x00"
#: A line of a CARMEN log: a comment, or an upper-case message name and its fields.
_CARMEN_LINE = re.compile(rb"#|[A-Z][A-Z0-9_]*(?:[ \t]|$)")


class ReplayFormatError(ValueError):
    """A file replay cannot read (exit status 2)."""

    exit_code = 2


def _bare_records(path: str, chunk: int = 4096) -> Iterator[tuple[float, bytes]]:
    t0 = time.time()
    sent = 0
    with open(path, "rb") as fh:
        while data := fh.read(chunk):
            sent += len(data)
            yield t0 + sent * 10 / BARE_CAPTURE_BAUD, data


def _gunzip_head(data: bytes) -> bytes | None:
    """What the start of a gzip stream decompresses to (a cut stream gives what is there);
    None if it is not gzip data."""
    try:
        return zlib.decompressobj(wbits=31).decompress(data, SNIFF_BYTES)
    except zlib.error:
        return None


def _unxz_head(data: bytes) -> bytes | None:
    """What the start of an xz stream decompresses to; None if it is not xz data."""
    import lzma

    try:
        return lzma.LZMADecompressor().decompress(data, SNIFF_BYTES)
    except lzma.LZMAError:
        return None


def open_text(path: str):
    """``path`` as text lines, gzip or xz by its content."""
    import gzip
    import lzma

    with open(path, "rb") as fh:
        magic = fh.read(6)
    if magic[:2] == b"\x1f\x8b":
        return gzip.open(path, "rt", encoding="utf-8", errors="replace")
    if magic == _XZ_MAGIC:
        return lzma.open(path, "rt", encoding="utf-8", errors="replace")
    return open(path, encoding="utf-8", errors="replace")


#: Characters of a text file searched for a host log's first telegram line (loggers
#: write pages of start-up messages and tracebacks before it).
HOST_LOG_SNIFF_CHARS = 8 * 1024 * 1024


def looks_like_host_log(path: str) -> bool:
    """True if the first :data:`HOST_LOG_SNIFF_CHARS` of the text file ``path`` (plain,
    gzip or xz) hold a telegram line of a host's text log ('Got message: ...')."""
    read = 0
    try:
        with open_text(path) as fh:
            for line in fh:
                if "Got message" in line and _HOST_LOG_LINE.search(line):
                    return True
                read += len(line)
                if read > HOST_LOG_SNIFF_CHARS:
                    return False
    except (EOFError, OSError, ValueError):
        return False
    return False


def looks_like_carmen(text: bytes) -> bool:
    """True if most (80 %) of the first 50 complete lines of ``text`` are CARMEN messages
    or comments, and at least one is a message (a corrupt line is the reader's to count)."""
    lines = [ln.strip() for ln in text.split(b"\n")]
    if not text.endswith(b"\n"):
        lines = lines[:-1]  # cut mid-line
    lines = [ln for ln in lines if ln][:50]
    matching = [ln for ln in lines if _CARMEN_LINE.match(ln)]
    return (bool(lines) and len(matching) >= 0.8 * len(lines)
            and any(not ln.startswith(b"#") for ln in matching))


def looks_like_device_stream(data: bytes) -> bool:
    """True if ``data`` holds at least one CRC-valid LMS2xx device-to-host telegram."""
    from driver.framing import Telegram, TelegramDecoder

    return any(isinstance(ev, Telegram) for ev in
               TelegramDecoder(from_device=True, address=None).feed(data))


def detect_format(path: str) -> str:
    """``"raw"``, ``"carmen"``, ``"host-log"`` or ``"bare"`` from the file's first bytes; ReplayFormatError
    (one line naming the file and the accepted formats) for anything else."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(SNIFF_BYTES)
    except OSError as exc:
        raise ReplayFormatError(f"cannot read {path}: {exc.strerror}") from None
    if not head:
        raise ReplayFormatError(f"{path}: the file is empty; accepted: {ACCEPTED_FORMATS}")
    if head.startswith(MAGIC):
        return "raw"
    if head[:2] == b"\x1f\x8b" or head.startswith(_XZ_MAGIC):
        text = _gunzip_head(head) if head[:2] == b"\x1f\x8b" else _unxz_head(head)
        if text is not None and looks_like_carmen(text):
            return "carmen"
        if text is not None and looks_like_host_log(path):
            return "host-log"
    elif looks_like_carmen(head):
        return "carmen"
    elif looks_like_device_stream(head):
        return "bare"
    elif looks_like_host_log(path):
        return "host-log"
    raise ReplayFormatError(f"{path} is none of the formats replay reads; accepted: {ACCEPTED_FORMATS}")


def first_config_reply(path: str, window: int = 4 * SNIFF_BYTES) -> Any | None:
    """The first reply in the first ``window`` bytes of a device stream that says the
    measuring mode (F4h, F7h with a block, B1h), or None."""
    with open(path, "rb") as fh:
        return first_config_reply_in([fh.read(window)], window)


def first_config_reply_in(chunks: Any, window: int = 4 * SNIFF_BYTES) -> Any | None:
    """:func:`first_config_reply` of a device stream given as byte chunks (read up to
    ``window`` bytes)."""
    from driver import messages
    from driver.errors import DriverError
    from driver.framing import Telegram, TelegramDecoder

    decoder = TelegramDecoder(from_device=True, address=None)
    events: list = []
    seen = 0
    for chunk in chunks:
        events += decoder.feed(chunk)
        seen += len(chunk)
        if seen >= window or any(isinstance(ev, Telegram) and ev.command in (0xF4, 0xF7, 0xB1)
                                 for ev in events):
            break
    for ev in events:
        if isinstance(ev, Telegram) and ev.command in (0xF4, 0xF7, 0xB1):
            try:
                reply = messages.parse_reply(ev)
            except (DriverError, ValueError):
                continue
            if getattr(reply, "config", True) is not None:
                return reply
    return None


class HostLogRecords:
    """The telegrams of a host's text log as ``(receive time, telegram bytes)`` records.

    Each 'Got message' line is rebuilt into the telegram the device sent (STX, address
    80h, the logged length word, payload, logged CRC), so the driver's codec checks it
    as it would a live one. The log's times carry no time zone: they are taken as UTC,
    in seconds since the epoch. A 'Got message' line that cannot be read is counted in
    ``bad_lines``; a cut compressed file ends the records and sets ``truncated``.
    """

    def __init__(self, path: str) -> None:
        self.path = path
        self.bad_lines = 0
        self.truncated = ""
        self.retimed = 0

    def __iter__(self) -> Iterator[tuple[float, bytes]]:
        import ast
        from datetime import datetime

        try:
            with open_text(self.path) as fh:
                for line in fh:
                    if "Got message" not in line:
                        continue
                    m = _HOST_LOG_LINE.search(line)
                    try:
                        payload = ast.literal_eval(m.group(3)) if m else None
                        length, crc = (int(m.group(2)), int(m.group(4))) if m else (0, 0)
                        stamp = datetime.strptime(m.group(1).replace(",", "."), "%Y-%m-%d %H:%M:%S.%f")
                    except (ValueError, SyntaxError):
                        payload = None
                    if not isinstance(payload, bytes) or not 0 <= length < 1 << 16 or crc >= 1 << 16:
                        self.bad_lines += 1
                        continue
                    t = stamp.replace(tzinfo=UTC).timestamp()
                    yield t, (bytes([0x02, 0x80]) + length.to_bytes(2, "little") + payload
                              + crc.to_bytes(2, "little"))
        except (EOFError, OSError) as exc:
            self.truncated = f"{type(exc).__name__}: {exc}"


def infer_distance_bits(values: np.ndarray) -> int:
    """How many low bits of a B0 telegram's value words are distance (13, 14 or 15), for a
    stream that never says its measuring mode: the split under which neighbouring readings
    vary least. A flag bit read as distance jumps by 8.19 m (16.38 m) wherever the flag
    changes; a distance bit read as a flag jumps wherever a reading crosses 8.19 m
    (16.38 m). Readings at the top of a split (its no-return codes) are left out; a
    wider split must vary less by more than half such a jump, so 13 bits stays unless
    the data say otherwise."""
    v = np.asarray(values, dtype=np.int64)
    best, best_tv = 13, None
    for bits in (13, 14, 15):
        top = (1 << bits) - 1
        d = v & top
        ok = d < top - 8
        pair = ok[1:] & ok[:-1]
        tv = float(np.abs(np.diff(d))[pair].sum())
        if best_tv is None or tv < best_tv - (1 << (bits - 2)):
            best, best_tv = bits, tv
    return best


class RawRecording:
    """Iterates over the ``driver.scan.Scan`` objects of a ``scanlines-raw`` recording
    or a bare capture (``bare=True``), decoded with the driver's codec.

    The device's configuration comes from the stream itself, as the driver would
    have it: the header's ``units`` / ``measuring_mode`` / ``variant`` to begin
    with, then every 74h (F4h), 77h (F7h) and status (B1h) reply in the stream
    updates the measuring mode and units (a B1h and a BBh the variant) for the B0
    telegrams after it (a bare capture, without header, begins with the first such
    reply in its first MiB). ``variant`` / ``measuring_mode`` given here override the
    file's. Corrupt telegrams are counted by ``decoder``; B0 telegrams that do not
    fit the variant or cannot be decoded are counted in ``skipped`` and
    ``unfit`` (values per telegram -> count).
    """

    def __init__(self, path: str, variant: str | None = None, units: str | None = None,
                 measuring_mode: Any = None, bare: bool = False, host_log: bool = False) -> None:
        from driver.errors import ConfigError as DriverConfigError
        from driver.framing import TelegramDecoder
        from driver.scan import DeviceConfig

        if host_log:  # one telegram a line, timed by the host's clock
            self.header, self._records = {"baud": BARE_CAPTURE_BAUD}, HostLogRecords(path)
        elif not bare:
            self.header, self._records = read_raw(path)
        else:  # a bare capture: no timestamps, so time it by its bytes on the wire
            self.header, self._records = {"baud": BARE_CAPTURE_BAUD}, _bare_records(path)
        self.baud = int(self.header.get("baud") or 38400)
        self.variant_given = variant is not None
        self.mode_given = measuring_mode is not None
        h = self.header
        try:
            self.config = DeviceConfig(
                variant=variant or h.get("variant") or "180/0.5", units=units or h.get("units") or "mm",
                measuring_mode=measuring_mode if self.mode_given else h.get("measuring_mode") or 0,
                baud=self.baud, model=h.get("model") or "")
        except DriverConfigError as exc:
            raise RecordingError(f"{path}: header: {exc}") from None
        #: Where the measuring mode came from: "option", "header", "stream" (a set-up
        #: reply), "data" (inferred from the first scan: nothing said it), or None yet.
        self.mode_source = "option" if self.mode_given else "header" if "measuring_mode" in h else None
        self.decoder = TelegramDecoder(from_device=True, address=None)
        self.skipped: Counter[str] = Counter()
        self.unfit: Counter[int] = Counter()
        if bare or host_log:  # no header: scans before the first set-up reply get its mode
            first = first_config_reply(path) if bare else first_config_reply_in(
                data for _, data in HostLogRecords(path))
            if first is not None:
                self.learn(first)

    @property
    def truncated(self) -> str:
        return getattr(self._records, "truncated", "")

    def learn(self, reply: Any) -> None:
        """Take the device's configuration from a set-up reply (F4h, F7h, B1h, BBh)."""
        from driver import messages
        from driver.scan import MeasuringMode, Units, Variant

        changes: dict[str, Any] = {}
        if isinstance(reply, messages.ConfigReply | messages.ConfigWritten):
            block = reply.config
            if block is None or not getattr(reply, "ok", True):
                return
            changes = {"measuring_mode": block.measuring_mode, "units": block.units}
        elif isinstance(reply, messages.StatusReply):
            changes = {"measuring_mode": reply.measuring_mode, "units": reply.units,
                       "variant": (reply.angle, reply.resolution)}
        elif isinstance(reply, messages.VariantReply) and reply.ok:
            changes = {"variant": (reply.angle, reply.resolution)}
        if self.mode_given:
            changes.pop("measuring_mode", None)
        if self.variant_given:
            changes.pop("variant", None)
        typed: dict[str, Any] = {}
        for key, value in changes.items():
            try:
                typed[key] = {"measuring_mode": MeasuringMode, "units": Units,
                              "variant": lambda v: Variant(*map(int, v))}[key](value)
            except (ValueError, TypeError):
                self.skipped[f"set-up replies with an unknown {key.replace('_', ' ')}"] += 1
        if typed:
            self.config = self.config.replace(**typed)
        if "measuring_mode" in typed:
            self.mode_source = "stream"

    def __iter__(self) -> Iterator[Any]:
        from driver import messages
        from driver.errors import DriverError, ProtocolError
        from driver.framing import Telegram
        from driver.scan import MeasuringMode, decode_scan

        byte_time = 10 / self.baud
        seq = 0
        for t, data in self._records:
            events = self.decoder.feed(data)
            offset = self.decoder.offset
            for ev in events:
                if not isinstance(ev, Telegram):
                    continue
                try:
                    reply = messages.parse_reply(ev)
                except (DriverError, ValueError):
                    self.skipped["telegrams that do not parse"] += 1
                    continue
                if ev.command != 0xB0:
                    self.learn(reply)
                    continue
                if self.mode_source is None:
                    self.mode_source = "data"
                    mode = {13: MeasuringMode.FIELDS_DAZZLE_8M, 14: MeasuringMode.FIELDS_16M,
                            15: MeasuringMode.FIELD_A_32M}[infer_distance_bits(reply.values)]
                    self.config = self.config.replace(measuring_mode=mode)
                try:
                    scan = decode_scan(reply, self.config,
                                       timestamp=t - (offset - ev.end) * byte_time, sequence=seq)
                except ProtocolError:
                    self.unfit[len(reply.values)] += 1
                    continue
                except (DriverError, ValueError):  # e.g. the reflectivity mode: no distances
                    self.skipped[f"B0 telegrams in measuring mode {self.config.measuring_mode:#04x}"] += 1
                    continue
                seq += 1
                yield scan

    def counters(self) -> dict[str, int]:
        st = self.decoder.stats
        return {"crc_errors": st.crc_errors, "resyncs": st.resyncs}

    def skip_report(self) -> list[str]:
        """One phrase per kind of record skipped, with its count."""
        from driver.errors import ProtocolError
        from driver.scan import Variant

        out = []
        for n, count in sorted(self.unfit.items()):
            try:
                fits = Variant.from_n_values(n)
                hint = f"variant {fits} has {n}: try --variant {fits}"
            except ProtocolError:
                hint = f"no variant has {n}"
            out.append(f"{plural(count, 'B0 telegram')} with {n} values, which do not fit variant "
                       f"{self.config.variant} ({self.config.variant.n_values} values; {hint})")
        out += [f"{count} {what}" for what, count in self.skipped.items()]
        bad_lines = getattr(self._records, "bad_lines", 0)
        if bad_lines:
            out.append(f"{plural(bad_lines, 'Got message line')} that cannot be read")
        retimed = getattr(self._records, "retimed", 0)
        if retimed:
            out.append(f"{plural(retimed, 'record')} with a time that is no time (re-timed "
                       "after the record before)")
        return out


class CarmenReplay:
    """``driver.scan.Scan`` objects from a CARMEN log (``mapping.carmen.read_carmen``);
    ``stats`` counts what it skipped; a file that ends early (a cut ``.gz``) ends the
    iteration and sets ``truncated``. ``on_scan(sequence, pose, odometry)``, if set, is
    told each scan's FLASER pose and last ODOM record as it is yielded (``--poses``)."""

    def __init__(self, path: str,
                 on_scan: Callable[[int, tuple, tuple | None], None] | None = None) -> None:
        from mapping.carmen import CarmenStats

        self.on_scan = on_scan
        self.path = path
        self.stats = CarmenStats()
        self.truncated = ""

    def __iter__(self) -> Iterator[Any]:
        from driver.scan import DeviceConfig, Reason, Scan, Variant
        from mapping.carmen import read_carmen

        configs: dict[int, DeviceConfig] = {}
        scans = read_carmen(self.path, self.stats)
        seq = 0
        while True:
            try:
                cs = next(scans)
            except StopIteration:
                return
            except (EOFError, OSError, zlib.error) as exc:  # gzip: cut or corrupt stream
                self.truncated = f"{type(exc).__name__}: {exc}"
                return
            n = len(cs.ranges)
            if n not in configs:
                try:
                    configs[n] = DeviceConfig(variant=Variant.from_n_values(n))
                except Exception:  # noqa: BLE001 - e.g. 180 beams: not a device variant; metadata only
                    configs[n] = DeviceConfig()
            reasons = np.where(np.isnan(cs.ranges), Reason.NO_MEASUREMENT, Reason.OK).astype(np.uint16)
            if self.on_scan is not None:
                self.on_scan(seq, cs.pose, cs.odometry)
            yield Scan(np.asarray(cs.ranges, dtype=float), np.asarray(cs.angles, dtype=float), reasons,
                       np.zeros(n, np.uint8), float(cs.timestamp), seq, None, None, None, configs[n])
            seq += 1

    def has_odometry(self) -> bool:
        """Whether the log holds an ``ODOM`` record (read up to the first one)."""
        try:
            with open_text(self.path) as fh:
                return any(text.startswith("ODOM") for text in fh)
        except (EOFError, OSError, zlib.error):
            return False

    def skip_report(self) -> list[str]:
        st = self.stats
        if not st.skipped:
            return []
        detail = ", ".join(f"{why} {count}" for why, count in sorted(st.skipped_by_reason.items()))
        return [f"{plural(st.skipped, 'malformed FLASER line')} ({detail})"]
