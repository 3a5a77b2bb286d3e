"""How fast the sans-I/O codec decodes 732-byte measured-value telegrams.

    python benchmarks/bench_codec.py [--seconds S] [--data DIR]

Three measurements, each repeated in short trials and reported as the median
with the 1st / 99th percentile over trials:

(a) codec alone: bytes in 4 KiB chunks -> TelegramDecoder -> parse_reply ->
    decode_scan, on the 227 real scans of an LMS200 (lms200-real-38400.bin),
    pinned to one CPU; also each layer on its own, and the whole codec with the
    literal reference CRC as the baseline;
(b) through a real pty at full speed: a writer thread writes the telegrams to
    the pty master as fast as the kernel takes them, the main thread reads the
    slave with pyserial (raw mode, as the driver opens it) and decodes;
(c) CRC throughput of sick_crc16 against sick_crc16_reference.

Rates are given per second of wall time and per second of the process's CPU
time (the machine may be shared; CPU time is what "on one core" means). The
bar: the codec decodes >= 5,000 telegrams/s on one core; the device sends at
most 75.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import serial  # noqa: E402

import driver.framing as framing  # noqa: E402
from driver.framing import Telegram, TelegramDecoder, sick_crc16, sick_crc16_reference  # noqa: E402
from driver.messages import parse_reply  # noqa: E402
from driver.scan import DeviceConfig, decode_scan  # noqa: E402

BAR = 5000.0          # telegrams/s the codec must reach on one core
DEVICE_MAX = 75.0     # telegrams/s the device can send at most (75 Hz mirror, 500 kBd)
CHUNK = 4096          # bytes per feed(), about what one serial read returns
# The LMS200 in the recording was in measuring mode 04h (16 m, 14 distance bits).
CONFIG = DeviceConfig(measuring_mode=0x04, baud=38400)


def default_data_dir() -> Path:
    shared = Path(os.environ.get("SCANLINES_SHARED", REPO.parent / "shared"))
    return shared / "data"


def load_scans(data_dir: Path) -> list[bytes]:
    stream = (data_dir / "lms200-real-38400.bin").read_bytes()
    scans = [t.encode() for t in TelegramDecoder().feed(stream) if t.command == 0xB0]
    assert len(scans) == 227 and all(len(s) == 732 for s in scans), "unexpected recording"
    return scans


def stats(rates: list[float]) -> tuple[float, float, float]:
    a = np.asarray(rates)
    return float(np.median(a)), float(np.percentile(a, 1)), float(np.percentile(a, 99))


def fmt(rates: list[float], unit: str, digits: int = 0) -> str:
    med, p1, p99 = stats(rates)
    return (f"median {med:12,.{digits}f} {unit}   p1 {p1:12,.{digits}f}   "
            f"p99 {p99:12,.{digits}f}   ({len(rates)} trials)")


# ------------------------------------------------------------------ (a) codec

def pass_framing(blob: bytes) -> int:
    dec, n = TelegramDecoder(), 0
    for i in range(0, len(blob), CHUNK):
        n += len(dec.feed(blob[i:i + CHUNK]))
    return n


def pass_messages(blob: bytes) -> int:
    dec, n = TelegramDecoder(), 0
    for i in range(0, len(blob), CHUNK):
        for ev in dec.feed(blob[i:i + CHUNK]):
            parse_reply(ev)
            n += 1
    return n


def pass_codec(blob: bytes) -> int:
    dec, n = TelegramDecoder(), 0
    for i in range(0, len(blob), CHUNK):
        for ev in dec.feed(blob[i:i + CHUNK]):
            if type(ev) is Telegram and ev.command == 0xB0:
                decode_scan(parse_reply(ev), CONFIG, 0.0, n)
                n += 1
    return n


def pass_scan_only(values: list) -> int:
    for i, mv in enumerate(values):
        decode_scan(mv, CONFIG, 0.0, i)
    return len(values)


def trials(fn, arg, expected: int, seconds: float) -> tuple[list[float], list[float]]:
    fn(arg)  # warm up (lookup tables, caches)
    wall, cpu = [], []
    end = time.perf_counter() + seconds
    while time.perf_counter() < end or len(wall) < 5:
        t0, c0 = time.perf_counter(), time.process_time()
        n = fn(arg)
        t1, c1 = time.perf_counter(), time.process_time()
        assert n == expected, (n, expected)
        wall.append(n / (t1 - t0))
        cpu.append(n / max(c1 - c0, 1e-9))
    return wall, cpu


def bench_codec(scans: list[bytes], seconds: float) -> dict[str, tuple[list[float], list[float]]]:
    blob = b"".join(scans)
    values = [parse_reply(t) for t in TelegramDecoder().feed(blob)]
    n = len(scans)
    share = seconds / 5
    out = {
        "framing only": trials(pass_framing, blob, n, share),
        "framing + messages": trials(pass_messages, blob, n, share),
        "decode_scan only": trials(pass_scan_only, values, n, share),
        "codec (framing + messages + decode_scan)": trials(pass_codec, blob, n, share),
    }
    framing.sick_crc16 = sick_crc16_reference  # the baseline: the literal CRC loop
    try:
        out["baseline: codec with reference CRC"] = trials(pass_codec, blob, n, share)
    finally:
        framing.sick_crc16 = sick_crc16
    return out


# -------------------------------------------------------------------- (b) pty

def bench_pty(scans: list[bytes], seconds: float, window: float = 0.2) -> dict:
    blob = b"".join(scans)
    master, slave = os.openpty()
    path = os.ttyname(slave)
    # pyserial puts the slave in raw mode (no echo, no line editing) on open,
    # before the writer starts, so no byte is cooked or echoed back.
    port = serial.Serial(path, baudrate=500000, timeout=0.05)
    stop = threading.Event()
    written = [0]

    def writer() -> None:
        view = memoryview(blob)
        while not stop.is_set():
            for i in range(0, len(view), CHUNK):
                if stop.is_set():
                    return
                try:
                    written[0] += os.write(master, view[i:i + CHUNK])
                except OSError:
                    return

    dec = TelegramDecoder()
    thread = threading.Thread(target=writer, name="pty-writer", daemon=True)
    wall_rates, cpu_rates = [], []
    total = 0
    try:
        thread.start()
        end = time.perf_counter() + seconds
        while time.perf_counter() < end or len(wall_rates) < 5:
            n = 0
            t0, c0 = time.perf_counter(), time.thread_time()
            t_stop = t0 + window
            while time.perf_counter() < t_stop:
                data = port.read(port.in_waiting or 1)
                for ev in dec.feed(data):
                    if type(ev) is Telegram and ev.command == 0xB0:
                        decode_scan(parse_reply(ev), CONFIG, 0.0, total)
                        n += 1
                        total += 1
            t1, c1 = time.perf_counter(), time.thread_time()
            wall_rates.append(n / (t1 - t0))
            cpu_rates.append(n / max(c1 - c0, 1e-9))
    finally:
        stop.set()
        # Drain until the writer notices (it may be blocked on a full pty buffer).
        deadline = time.monotonic() + 2.0
        while thread.is_alive() and time.monotonic() < deadline:
            port.read(port.in_waiting or 1)
            thread.join(0.01)
        port.close()
        os.close(master)
        os.close(slave)
    return {"wall": wall_rates, "reader_cpu": cpu_rates, "telegrams": total,
            "errors": dec.stats.errors, "bytes": written[0], "writer_stopped": not thread.is_alive()}


# -------------------------------------------------------------------- (c) CRC

def bench_crc(scans: list[bytes], seconds: float) -> dict[str, list[float]]:
    frames = [s[:-2] for s in scans[:50]]  # what the CRC covers: 730 bytes each
    nbytes = sum(map(len, frames))
    for f, s in zip(frames, scans, strict=False):
        assert sick_crc16(f) == sick_crc16_reference(f) == s[-2] | s[-1] << 8
    out = {}
    for name, fn in (("sick_crc16", sick_crc16), ("sick_crc16_reference", sick_crc16_reference)):
        rates = []
        end = time.perf_counter() + seconds / 2
        while time.perf_counter() < end or len(rates) < 5:
            c0 = time.process_time()
            for f in frames:
                fn(f)
            rates.append(nbytes / max(time.process_time() - c0, 1e-9) / 1e6)
        out[name] = rates
    return out


# ----------------------------------------------------------------------- main

def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0,
                    help="total measuring time, split over the benchmarks (default 10)")
    ap.add_argument("--data", type=Path, default=default_data_dir(),
                    help="directory with lms200-real-38400.bin (default ../shared/data)")
    args = ap.parse_args(argv)
    if args.seconds <= 0:
        ap.error(f"--seconds must be > 0 (got {args.seconds})")
    if not (args.data / "lms200-real-38400.bin").is_file():
        ap.error(f"--data: {args.data / 'lms200-real-38400.bin'} not found")

    scans = load_scans(args.data)
    print(f"scanlines codec benchmark: {len(scans)} real 732-byte B0 scans "
          f"(LMS200, 180/0.5, mm, mode 04h), {CHUNK}-byte chunks, Python "
          f"{sys.version.split()[0]}, numpy {np.__version__}, {os.cpu_count()} CPUs, "
          f"load {os.getloadavg()[0]:.2f}")

    all_cpus = os.sched_getaffinity(0)
    cpu = min(all_cpus)
    os.sched_setaffinity(0, {cpu})
    try:
        print(f"\n(a) codec alone, pinned to CPU {cpu}: telegrams/s")
        codec = bench_codec(scans, args.seconds * 0.5)
        for name, (wall, cpu_rates) in codec.items():
            print(f"  {name}")
            print(f"      per CPU second : {fmt(cpu_rates, 'tg/s')}")
            print(f"      per wall second: {fmt(wall, 'tg/s')}")
        print("\n(c) CRC throughput over 730-byte frames, pinned: MB/s per CPU second")
        crc = bench_crc(scans, args.seconds * 0.2)
        for name, rates in crc.items():
            print(f"  {name:22s} {fmt(rates, 'MB/s', 2)}")
    finally:
        os.sched_setaffinity(0, all_cpus)

    print("\n(b) through a pty at full speed (writer thread -> master, pyserial reads the slave):")
    pty = bench_pty(scans, args.seconds * 0.3)
    print(f"  per wall second        : {fmt(pty['wall'], 'tg/s')}")
    print(f"  per reader CPU second  : {fmt(pty['reader_cpu'], 'tg/s')}")
    print(f"  {pty['telegrams']:,} telegrams decoded, {pty['bytes'] / 1e6:.1f} MB written, "
          f"decoder errors {pty['errors']}, writer stopped: {pty['writer_stopped']}")

    codec_cpu = stats(codec["codec (framing + messages + decode_scan)"][1])[0]
    codec_wall = stats(codec["codec (framing + messages + decode_scan)"][0])[0]
    base_cpu = stats(codec["baseline: codec with reference CRC"][1])[0]
    crc_fast = stats(crc["sick_crc16"])[0]
    crc_ref = stats(crc["sick_crc16_reference"])[0]
    pty_wall = stats(pty["wall"])[0]
    print("\nratios (medians):")
    print(f"  codec / codec with reference CRC : {codec_cpu / base_cpu:8.1f} x")
    print(f"  codec / device maximum (75/s)    : {codec_cpu / DEVICE_MAX:8.1f} x")
    print(f"  pty   / device maximum (75/s)    : {pty_wall / DEVICE_MAX:8.1f} x")
    print(f"  sick_crc16 / reference CRC       : {crc_fast / crc_ref:8.1f} x")
    met = codec_cpu >= BAR
    print(f"\nbar: >= {BAR:,.0f} telegrams/s on one core: "
          f"{'MET' if met else 'NOT MET'} ({codec_cpu:,.0f}/s per CPU second, "
          f"{codec_wall:,.0f}/s per wall second)")
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main())
