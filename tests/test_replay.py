"""Replay's readers, in-process: formats, the device's measuring mode from the stream,
bad headers, corrupt and cut files, and clocks a replay must not wait on."""

from __future__ import annotations

import gzip
import lzma
import math
import tracemalloc
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from driver import messages
from driver.scan import DeviceConfig, MeasuringMode, Units, encode_values
from service.commands.replay import ReplaySource, parse_measuring_mode
from service.config import ConfigError
from service.recordings import (
    MAGIC,
    RECORD,
    CarmenReplay,
    RawRecording,
    RawWriter,
    RecordingError,
    ReplayFormatError,
    detect_format,
    read_raw,
)

REAL = "lms200-real-38400"


def drain(source: ReplaySource, max_reads: int = 100_000) -> list:
    """Every scan a source gives, reading as the pipeline does (bounded: never hangs)."""
    out = []
    for _ in range(max_reads):
        scan = source.read(0.05)
        if scan is not None:
            out.append(scan)
        elif source.exhausted:
            return out
    raise AssertionError(f"the source did not end within {max_reads} reads ({len(out)} scans)")


def logged_distances(path) -> np.ndarray:
    """The logging program's own decoding (metres, 0 for no return) of every scan."""
    with lzma.open(path, "rt") as fh:
        return np.array([line.split("[distance]")[1].split() for line in fh if "[distance]" in line],
                        dtype=float)


# ------------------------------------------------------------------ measuring mode

def test_bare_real_capture_decodes_in_the_mode_its_replies_say(shared_data):
    rec = RawRecording(str(shared_data / f"{REAL}.bin"), bare=True)
    scans = list(rec)
    assert rec.config.measuring_mode is MeasuringMode.FIELDS_16M  # its F4h / B1h replies: 04h
    ours = np.array([s.ranges for s in scans])
    device = logged_distances(shared_data / f"{REAL}.log.xz")
    assert ours.shape == device.shape == (227, 361)
    # Readings beyond 8.19 m (bit 13 set) exist and every reading is the device's own
    # decoding within 0.5 mm; its no-returns (0 in the log) are ours (NaN).
    assert (ours > 8.191).sum() == (device > 8.191).sum() > 800
    assert np.nanmax(ours) > 9.5
    assert np.array_equal(np.isnan(ours), device == 0)
    finite = ~np.isnan(ours)
    assert np.max(np.abs(ours[finite] - device[finite])) < 5e-4
    assert rec.skip_report() == []


def test_measuring_mode_option_overrides_the_stream(shared_data):
    rec = RawRecording(str(shared_data / f"{REAL}.bin"), measuring_mode=parse_measuring_mode("0"),
                       bare=True)
    ours = np.array([s.ranges for s in rec])
    assert rec.config.measuring_mode is MeasuringMode.FIELDS_DAZZLE_8M
    assert np.nanmax(ours) < 8.191  # 13-bit: what the stream's own mode prevents
    assert parse_measuring_mode("04h") is parse_measuring_mode("0x04") is MeasuringMode.FIELDS_16M
    assert parse_measuring_mode("fields_16m") is MeasuringMode.FIELDS_16M
    for bad in ("7", "0x3f", "16m", ""):
        with pytest.raises(ConfigError, match=r"--measuring-mode: invalid value .*accepted: 0x00, "):
            parse_measuring_mode(bad)


def raw_file(path, header, records):
    """A scanlines-raw file with this header and ``(t, bytes)`` records."""
    with open(path, "wb") as fh:
        w = RawWriter(fh, header)
        for t, data in records:
            w.write(t, data)
    return path


def b0(ranges, config: DeviceConfig) -> bytes:
    values = messages.MeasuredValues(encode_values(ranges, config), units=config.units)
    return values.to_telegram().encode()


def test_raw_recording_takes_the_mode_from_its_header_then_from_each_config_reply(tmp_path):
    m16 = DeviceConfig(measuring_mode=4)
    ranges = np.full(361, 9.215)
    f4_mode0 = messages.ConfigReply(messages.ConfigBlock(measuring_mode=0)).to_telegram().encode()
    path = raw_file(tmp_path / "r.raw", {"baud": 500000, "measuring_mode": 4},
                    [(100.0, b0(ranges, m16)), (100.1, f4_mode0), (100.2, b0(ranges, m16))])
    first, second = list(RawRecording(str(path)))
    assert np.allclose(first.ranges, 9.215)  # the header's 16 m mode
    assert np.allclose(second.ranges, 9.215 - 8.192)  # the F4h reply said 00h: bit 13 is a flag
    assert second.config.measuring_mode == 0


def test_a_bare_capture_begins_in_the_mode_of_its_first_config_reply(tmp_path):
    m16 = DeviceConfig(measuring_mode=4)
    status_16m = messages.ConfigReply(messages.ConfigBlock(measuring_mode=4)).to_telegram().encode()
    path = tmp_path / "mid-stream.bin"  # a capture started while the laser streamed
    path.write_bytes(b0(np.full(361, 9.215), m16) + status_16m + b0(np.full(361, 12.5), m16))
    assert [float(s.ranges[0]) for s in RawRecording(str(path), bare=True)] == [9.215, 12.5]


# --------------------------------------------------------------------- formats

def test_detect_format_names_the_file_and_the_accepted_formats(tmp_path, shared_data):
    assert detect_format(str(shared_data / f"{REAL}.bin")) == "bare"
    assert detect_format(str(shared_data / "lms2xx-b0-361-mm.bin")) == "bare"
    assert detect_format(str(shared_data / "laserazos-sm3.clf.gz")) == "carmen"
    cut = tmp_path / "cut.clf.gz"
    cut.write_bytes((shared_data / "fr079.clf.gz").read_bytes()[:50_000])
    assert detect_format(str(cut)) == "carmen"
    plain = tmp_path / "log.clf"
    plain.write_text("# a log\nPARAM robot_front_laser_max 50 h 0\n" + "ODOM 0 0 0 0 0 0 1 h 1\n" * 8
                     + "a corrupt line\n")
    assert detect_format(str(plain)) == "carmen"
    assert detect_format(str(raw_file(tmp_path / "r.raw", {}, []))) == "raw"
    bad = {
        "empty": b"",
        "passwd": b"root:x:0:0:root:/root:/bin/bash\ndaemon:x:1:1::/usr/sbin:/usr/sbin/nologin\n",
        "prose": b"Some notes\nabout a laser\n",
        "elf": Path("/proc/self/exe").read_bytes()[:200_000],
        "gz-of-prose.gz": gzip.compress(b"hello world, not a log\n" * 10),
        "not-gzip.gz": b"\x1f\x8b" + bytes(100),
    }
    for name, data in bad.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(ReplayFormatError, match="accepted: a scanlines-raw recording") as exc:
            detect_format(str(tmp_path / name))
        assert exc.value.exit_code == 2 and str(tmp_path / name) in str(exc.value)
        assert "\n" not in str(exc.value)


# --------------------------------------------------------------- raw headers

@pytest.mark.parametrize("line, message", [
    (b"{not json\n", "header is not valid JSON"),
    (b"[1, 2]\n", "header is a JSON list, not an object"),
    (b'{"baud": "fast"}\n', "header key 'baud' is 'fast'; accepted: an integer"),
    (b'{"baud": true}\n', "header key 'baud' is True"),
    (b'{"baud": -5}\n', "header key 'baud' is -5; accepted: an integer > 0"),
    (b'{"variant": 180}\n', "header key 'variant' is 180; accepted: a string"),
    (b'{"measuring_mode": "x"}\n', "header key 'measuring_mode' is 'x'"),
    (b'{"started": null, "units": ["mm"]}\n', "header key 'units' is"),
])
def test_a_bad_recording_header_is_a_one_line_error(tmp_path, line, message):
    path = tmp_path / "bad.raw"
    path.write_bytes(MAGIC + line + RECORD.pack(1.0, 1) + b"\x02")
    with pytest.raises(RecordingError, match=message) as exc:
        RawRecording(str(path))
    assert exc.value.exit_code == 2 and "\n" not in str(exc.value) and str(path) in str(exc.value)


def test_a_header_value_the_driver_rejects_is_a_one_line_error(tmp_path):
    path = raw_file(tmp_path / "v.raw", {"variant": "90/2"}, [])
    with pytest.raises(RecordingError, match="header: variant must be one of"):
        RawRecording(str(path))


def test_a_header_without_a_newline_is_not_read_into_memory(tmp_path):
    path = tmp_path / "long.raw"
    with open(path, "wb") as fh:
        fh.write(MAGIC + b'{"baud": 38400, "pad": "')
        for _ in range(32):
            fh.write(b"x" * (1 << 20))  # 32 MiB, no newline
    tracemalloc.start()
    try:
        with pytest.raises(RecordingError, match="header line has no end within 65536 bytes"):
            read_raw(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20, peak


# ------------------------------------------------ corrupt records, bad clocks

def test_bad_record_times_are_retimed_and_a_corrupt_length_ends_the_file(tmp_path, shared_data):
    stream = (shared_data / f"{REAL}.bin").read_bytes()
    chunks = [stream[i:i + 4096] for i in range(0, len(stream), 4096)]
    times = [1000.0 + i for i in range(len(chunks))]
    times[5], times[6], times[7] = math.nan, math.inf, 1e18
    path = raw_file(tmp_path / "r.raw", {"baud": 38400}, zip(times, chunks, strict=True))
    whole = list(RawRecording(str(path)))
    assert len(whole) == 227
    assert all(math.isfinite(s.timestamp) and 999 < s.timestamp < 1000 + len(chunks) for s in whole)
    with open(path, "ab") as fh:  # a record header whose length is garbage, then more bytes
        fh.write(RECORD.pack(2000.0, 0xFFFFFFF0) + stream[:4096])
    rec = RawRecording(str(path))
    source = ReplaySource(rec, speed=None)
    assert len(drain(source)) == 227
    assert "corrupt record length 4294967280" in source.problem()
    assert rec._records.retimed == 3
    assert any("3 records with a time that is no time" in p for p in source.skip_report())
    # Cut inside the last record: the complete records are replayed, the cut is reported.
    path.write_bytes(path.read_bytes()[:-5000])
    rec = RawRecording(str(path))
    assert len(list(rec)) < 227 and "cut inside a record" in rec.truncated


def test_telegrams_that_do_not_fit_the_variant_are_counted_with_the_variant_they_fit(shared_data):
    rec = RawRecording(str(shared_data / f"{REAL}.bin"), variant="180/1", bare=True)
    assert list(rec) == []
    (report,) = rec.skip_report()
    assert report.startswith("227 B0 telegrams with 361 values, which do not fit variant 180/1")
    assert "try --variant 180/0.5" in report


def fake_scan(t: float, seq: int = 0):
    return SimpleNamespace(timestamp=t, sequence=seq, ranges=np.ones(3), angles=np.zeros(3))


@pytest.mark.timeout(30)
@pytest.mark.parametrize("speed", [1.0, 0.5, None])
def test_replay_never_waits_on_a_bad_clock(speed):
    stamps = [0.0, 0.001, math.nan, 0.002, math.inf, -math.inf, 1e18, 1e18 + 0.001, 5e9, 0.003]
    source = ReplaySource([fake_scan(t, i) for i, t in enumerate(stamps)], speed=speed)
    got = drain(source, max_reads=400)  # 400 x 0.05 s: a wait of more than 20 s fails
    assert [s.sequence for s in got] == [0, 1, 3, 6, 7, 8, 9]
    assert source.bad_timestamps == 3
    assert source.time_jumps == (0 if speed is None else 3)
    assert source.problem() == ""


def test_a_read_error_ends_the_replay_and_is_its_problem(tmp_path, shared_data):
    cut = tmp_path / "cut.clf.gz"
    cut.write_bytes((shared_data / "laserazos-sm3.clf.gz").read_bytes()[:100_000])
    reader = CarmenReplay(str(cut))
    source = ReplaySource(reader, speed=None)
    got = drain(source)
    assert 0 < len(got) < 778 and [s.sequence for s in got] == list(range(len(got)))
    assert "EOFError" in source.problem()

    def broken():
        yield fake_scan(1.0)
        raise OSError("disk gone")

    source = ReplaySource(broken(), speed=None)
    assert len(drain(source)) == 1 and source.problem() == "OSError: disk gone"


def test_record_header_holds_the_devices_units_and_mode():
    from service.recordings import device_header

    cfg = DeviceConfig(units=Units.CM, measuring_mode=4, model="LMS200")
    assert device_header(cfg) == {"units": "cm", "measuring_mode": 4, "model": "LMS200"}
    assert device_header(None) == {}


# ------------------------------------------------------------ a host's text log

def test_a_host_log_replays_the_devices_telegrams_in_its_mode_and_timing(shared_data, tmp_path):
    """The real LMS200's own text log (no byte capture): every telegram rebuilt and
    CRC-checked, decoded in the mode of its F4h reply, every reading the logger's own
    decoding within 0.5 mm, timed by the host's receive times (213 ms apart at 38400 Bd)."""
    log = shared_data / f"{REAL}.log.xz"
    assert detect_format(str(log)) == "host-log"
    rec = RawRecording(str(log), host_log=True)
    scans = list(rec)
    assert rec.config.measuring_mode is MeasuringMode.FIELDS_16M
    ours = np.array([s.ranges for s in scans])
    device = logged_distances(log)
    assert ours.shape == device.shape == (227, 361)
    assert np.array_equal(np.isnan(ours), device == 0)
    finite = ~np.isnan(ours)
    assert (ours[finite] > 8.191).sum() > 800
    assert np.max(np.abs(ours[finite] - device[finite])) < 5e-4
    assert rec.counters()["crc_errors"] == 0 and rec.skip_report() == []
    period = np.median(np.diff([s.timestamp for s in scans]))
    assert 0.2 < period < 0.23
    # Plain text, a line the logger garbled (counted), and a cut .xz (a problem, not a crash).
    text = lzma.decompress(log.read_bytes()).decode()
    lines = text.splitlines(keepends=True)
    first = next(i for i, ln in enumerate(lines) if "Got message: length = 726" in ln)
    lines[first] = lines[first].replace("payload = b'", "payload = b'\\x", 1)
    plain = tmp_path / "host.log"
    plain.write_text("".join(lines))
    assert detect_format(str(plain)) == "host-log"
    rec = RawRecording(str(plain), host_log=True)
    assert len(list(rec)) == 226
    assert rec.skip_report() == ["1 Got message line that cannot be read"]
    cut = tmp_path / "cut.log.xz"
    cut.write_bytes(log.read_bytes()[:40_000])
    rec = RawRecording(str(cut), host_log=True)
    assert 0 < len(list(rec)) < 227 and "EOFError" in rec.truncated


def test_a_stream_that_never_says_its_mode_is_decoded_in_the_mode_its_readings_imply(shared_data, tmp_path):
    """The real 16 m-mode capture with its F4h/F7h/B1h replies cut out: the 14-bit split is
    inferred from the readings (said in the summary), every reading the logger's; an
    8 m-mode stream whose field flags are set keeps 13 bits."""
    from driver.framing import Telegram, TelegramDecoder

    data = (shared_data / f"{REAL}.bin").read_bytes()
    events = TelegramDecoder(from_device=True, address=None).feed(data)
    kept = []
    for ev in events:
        if isinstance(ev, Telegram):
            size = len(ev.encode())
            if ev.command not in (0xF4, 0xF7, 0xB1):
                kept.append(data[ev.end - size:ev.end])
    silent = tmp_path / "silent.bin"
    silent.write_bytes(b"".join(kept))
    rec = RawRecording(str(silent), bare=True)
    ours = np.array([s.ranges for s in rec])
    assert rec.mode_source == "data" and rec.config.measuring_mode is MeasuringMode.FIELDS_16M
    device = logged_distances(shared_data / f"{REAL}.log.xz")
    finite = ~np.isnan(ours)
    assert np.array_equal(~finite, device == 0)
    assert np.max(np.abs(ours[finite] - device[finite])) < 5e-4

    eight = DeviceConfig(variant="180/0.5", units="mm", measuring_mode=0)
    angles = np.deg2rad(np.arange(0, 180.5, 0.5))
    ranges = 2.0 + 3.0 * np.abs(np.sin(3 * angles))  # 2..5 m, under 8.19 m
    flags = np.zeros(361, dtype=np.uint16)
    flags[100:200] = 0b001  # field A over a stretch, as a configured field would
    flagged = tmp_path / "flags.bin"
    flagged.write_bytes(messages.MeasuredValues(encode_values(ranges, eight, flags=flags), units=Units.MM)
                        .to_telegram(address=0x80).encode())
    rec = RawRecording(str(flagged), bare=True)
    (scan,) = list(rec)
    assert rec.mode_source == "data" and rec.config.measuring_mode.distance_bits == 13
    np.testing.assert_allclose(scan.ranges, np.round(ranges, 3), atol=5e-4)
