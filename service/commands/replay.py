"""``scanlines replay FILE``: run a recording through the live pipeline.

FILE is a ``scanlines record`` file (the raw device bytes, decoded again by
the driver's codec), a CARMEN log (``FLASER`` lines, plain or ``.gz``, as in
``../shared/data``), a host's text log of the device's telegrams ('Got message'
lines with the host's receive time, plain, ``.gz`` or ``.xz``, such as
``lms200-real-38400.log.xz``; timed by that clock), or a bare device-to-host
byte capture without header (such as ``lms200-real-38400.bin``; timed by its
wire time at 38400 Bd). Scans
go through the same hand-off, line extraction and sinks as ``scanlines run``,
so the same subscribers and viewer work. Speed: ``recorded`` (the file's own
timing), ``max`` (as fast as extraction allows), or a factor such as ``2``
(twice as fast). Nothing is dropped at any speed: a replay that cannot keep
up falls behind.

Device streams are decoded in the measuring mode the stream itself gives (the
header, then each 74h/77h/B1h reply; ``--measuring-mode`` overrides). What is
skipped is counted in the summary (malformed FLASER lines, B0 telegrams that do
not fit the variant, records re-timed, time jumps not waited out). Exit status:
0; 2 for a file of no known format or a bad recording header; 1 for a file that
ends early or is corrupt (after replaying the scans before that point).
"""

from __future__ import annotations

import argparse
import math
import re
import threading
import time
import zlib
from collections import Counter
from collections.abc import Iterator
from datetime import UTC
from typing import Any

import numpy as np

from service import validators
from service.config import ConfigError, add_arguments, from_sources
from service.console import setup_logging
from service.sinks import DeviceEvent

DESCRIPTION = __doc__


def parse_speed(text: str) -> float | None:
    """``recorded`` -> 1.0, ``max`` -> None (no waiting), a number > 0 -> that factor."""
    t = str(text).lower()
    if t == "recorded":
        return 1.0
    if t == "max":
        return None
    try:
        factor = float(t)
    except ValueError:
        factor = 0.0
    if not factor > 0:
        raise ConfigError(f"--speed: invalid value {text!r}; accepted: recorded, max, or a factor > 0")
    return factor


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
    from service.commands.record import MAGIC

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


def _plural(n: int, what: str) -> str:
    return f"{n} {what}{'' if n == 1 else 's'}"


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
        from service.commands.record import RecordingError, read_raw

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
            out.append(f"{_plural(count, 'B0 telegram')} with {n} values, which do not fit variant "
                       f"{self.config.variant} ({self.config.variant.n_values} values; {hint})")
        out += [f"{count} {what}" for what, count in self.skipped.items()]
        bad_lines = getattr(self._records, "bad_lines", 0)
        if bad_lines:
            out.append(f"{_plural(bad_lines, 'Got message line')} that cannot be read")
        retimed = getattr(self._records, "retimed", 0)
        if retimed:
            out.append(f"{_plural(retimed, 'record')} with a time that is no time (re-timed "
                       "after the record before)")
        return out


class CarmenReplay:
    """``driver.scan.Scan`` objects from a CARMEN log (``mapping.carmen.read_carmen``);
    ``stats`` counts what it skipped; a file that ends early (a cut ``.gz``) ends the
    iteration and sets ``truncated``."""

    def __init__(self, path: str) -> None:
        from mapping.carmen import CarmenStats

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
            yield Scan(np.asarray(cs.ranges, dtype=float), np.asarray(cs.angles, dtype=float), reasons,
                       np.zeros(n, np.uint8), float(cs.timestamp), seq, None, None, None, configs[n])
            seq += 1

    def skip_report(self) -> list[str]:
        st = self.stats
        if not st.skipped:
            return []
        detail = ", ".join(f"{why} {count}" for why, count in sorted(st.skipped_by_reason.items()))
        return [f"{_plural(st.skipped, 'malformed FLASER line')} ({detail})"]


#: A jump between two scans' timestamps longer than this (s, file time, either way) is
#: not waited out: the replay's clock restarts at the later scan (counted as a time jump).
MAX_GAP = 10.0


class ReplaySource:
    """A finite :class:`service.pipeline.ScanSource` over an iterator of scans.

    ``speed``: None = as fast as the pipeline takes them; a factor = the recorded
    gaps divided by it. A replay is ``lossless`` either way (the pump waits for the
    worker and the worker for the sinks), so its result never depends on the load
    of the machine: a replay that cannot keep up falls behind instead of dropping.
    ``limit`` stops after that many scans.

    A replay never waits on a bad clock: a scan whose timestamp is not finite is
    skipped (``bad_timestamps``), and a jump of more than ``max_gap`` seconds
    between consecutive scans restarts the replay's clock there (``time_jumps``).
    An error while reading the file ends the replay (``failure`` says what).
    """

    def __init__(self, scans: Any, speed: float | None = 1.0, limit: int | None = None,
                 name: str = "", max_gap: float = MAX_GAP) -> None:
        self._counters = getattr(scans, "counters", None)
        self.reader = scans
        self._scans = iter(scans)
        self.speed = speed
        self.limit = limit
        self.name = name
        self.max_gap = max_gap
        self.lossless = True
        self.exhausted = False
        self.sent = 0
        self.bad_timestamps = 0
        self.time_jumps = 0
        self.failure = ""
        self._t0_file: float | None = None
        self._t0_wall = 0.0
        self._last_stamp: float | None = None
        self._pending: Any = None
        self._stop = threading.Event()
        self._events: list[DeviceEvent] = []

    def start(self) -> None:
        self._events.append(DeviceEvent("info", f"replaying {self.name}"))

    def _next_scan(self) -> Any | None:
        """The next scan with a finite timestamp, or None at the end (or on a read error)."""
        while True:
            try:
                scan = next(self._scans, None)
            except Exception as exc:  # noqa: BLE001 - a file that cannot be read further
                self.failure = f"{type(exc).__name__}: {exc}"
                return None
            if scan is None or math.isfinite(scan.timestamp):
                return scan
            self.bad_timestamps += 1

    def read(self, timeout: float) -> Any | None:
        if self.exhausted:
            return None
        if self._pending is None:
            if self.limit is not None and self.sent >= self.limit:
                self.exhausted = True
                return None
            self._pending = self._next_scan()
            if self._pending is None:
                self.exhausted = True
                return None
        scan = self._pending
        if self.speed is not None:
            now = time.monotonic()
            if self._t0_file is None:
                self._t0_file, self._t0_wall = scan.timestamp, now
            elif abs(scan.timestamp - self._last_stamp) > self.max_gap:
                self.time_jumps += 1
                self._t0_file, self._t0_wall = scan.timestamp, now
            self._last_stamp = scan.timestamp
            due = self._t0_wall + (scan.timestamp - self._t0_file) / self.speed
            wait = due - time.monotonic()
            if wait > timeout:
                self._stop.wait(timeout)
                return None
            if wait > 0:
                self._stop.wait(wait)
        self._pending = None
        self.sent += 1
        return scan

    def skip_report(self) -> list[str]:
        """One phrase per kind of record the replay skipped or treated, with its count."""
        report = getattr(self.reader, "skip_report", None)
        out = list(report()) if report else []
        if self.bad_timestamps:
            out.append(f"{_plural(self.bad_timestamps, 'scan')} with a non-finite timestamp")
        if self.time_jumps:
            out.append(f"{_plural(self.time_jumps, 'time jump')} over {self.max_gap:g} s "
                       "not waited out")
        return out

    def problem(self) -> str:
        """Why the file could not be read to its end ("" if it could)."""
        return getattr(self.reader, "truncated", "") or self.failure

    def stop(self) -> None:
        self._stop.set()

    def counters(self) -> dict[str, int]:
        return self._counters() if self._counters else {}

    def poll_events(self) -> list[DeviceEvent]:
        ev, self._events = self._events, []
        return ev


#: Exit status of a replay that could not read its file to the end (cut or corrupt).
EXIT_TRUNCATED = 1


#: ``--measuring-mode``: a 77h mode code (``4``, ``0x04``, ``04h``) or name, with distances.
parse_measuring_mode = validators.measuring_mode("measuring-mode", distances_only=True)


def describe_mode(config: Any) -> str:
    """E.g. ``measuring mode 0x04 (14-bit distances, up to 16.37 m), units mm``."""
    mode = config.measuring_mode
    return (f"measuring mode {mode.value:#04x} ({mode.distance_bits}-bit distances, up to "
            f"{mode.max_range(config.units):.2f} m), units {config.units}")


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("replay", help="run a recording (scanlines record or CARMEN log) "
                              "through the pipeline", description=DESCRIPTION,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", metavar="FILE", help="a scanlines record file, a bare device capture "
                   "or a CARMEN log (.clf[.gz])")
    p.add_argument("--speed", default="recorded", metavar="S",
                   help="recorded, max, or a factor such as 2 (default: recorded)")
    p.add_argument("--limit", type=int, default=None, metavar="N",
                   help="stop after N scans (default: the whole file)")
    p.add_argument("--measuring-mode", default=None, metavar="M",
                   help="decode device streams in this 77h measuring mode (0x00-0x06, 0x0f), "
                        "whatever the stream says (default: the mode the stream's own "
                        "74h/77h/B1h replies and header say, else 0x00)")
    add_arguments(p, exclude=("port", "baud"))
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    import os
    import sys

    from service.app import build_service, serve

    speed = parse_speed(args.speed)
    if args.limit is not None and args.limit < 1:
        raise ConfigError(f"--limit: invalid value {args.limit}; accepted: an integer >= 1")
    mode = None if args.measuring_mode is None else parse_measuring_mode(args.measuring_mode)
    if not os.path.isfile(args.file):
        raise ConfigError(f"replay: file not found: {args.file}")
    cfg = from_sources(args)
    fmt = detect_format(args.file)
    setup_logging()
    if fmt == "carmen":
        scans: Any = CarmenReplay(args.file)
        kind = "CARMEN log"
    else:
        scans = RawRecording(args.file, cfg.variant if "variant" in cfg.given else None,
                             cfg.units if "units" in cfg.given else None, measuring_mode=mode,
                             bare=fmt == "bare", host_log=fmt == "host-log")
        kind = {"raw": "scanlines-raw recording", "bare": "bare device capture",
                "host-log": "host log of the device's telegrams"}[fmt]
    source = ReplaySource(scans, speed=speed, limit=args.limit, name=f"{kind} {args.file}")

    def finish(service: Any, st: dict) -> int:
        """The replay's summary; EXIT_TRUNCATED when the file could not be read to its end."""
        pipeline = service.pipeline
        per_scan = pipeline.lines_total / max(1, pipeline.scans)
        print(f"scanlines replay: {pipeline.scans} scans, {per_scan:.2f} lines/scan, dropped "
              f"{st['dropped']}, extraction errors {pipeline.extract_errors}, crc errors "
              f"{st['crc_errors']}", flush=True)
        if isinstance(scans, RawRecording):
            given = {"option": " (--measuring-mode)", "data": " (inferred from the readings: "
                     "nothing in the stream says the mode; --measuring-mode sets it)"}.get(
                         scans.mode_source, "")
            print(f"scanlines replay: decoded in {describe_mode(scans.config)}{given}", flush=True)
        skipped = source.skip_report()
        if skipped:
            print(f"scanlines replay: skipped {'; '.join(skipped)}", flush=True)
        problem = source.problem()
        if problem:
            print(f"scanlines replay: error: {args.file} ends early or is corrupt ({problem}); "
                  f"replayed the {pipeline.scans} scans before", file=sys.stderr, flush=True)
            return EXIT_TRUNCATED
        return 0

    at = "maximum" if speed is None else f"{speed:g}x recorded"
    return serve(build_service("scanlines replay", cfg, source),
                 started=lambda: [f"{kind} {args.file} at {at} speed"], finish=finish)
