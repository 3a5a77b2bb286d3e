"""An LMS2xx host written from the protocol sheet alone, run against ``scanlines emulate``.

It imports nothing of scanlines: pyserial and its own framing and CRC, written from
../shared/protocol/lms2xx.md (section 1: telegram framing and the CRC procedure; section
3: 20h, 3Bh, B0h). One run is what a host that only wants scans does at 500 kBd:

1. at the device's rate (9600 after power-on): 20h 48h -> ACK, A0 00 (at the old rate);
   the host port to 500000;
2. 3Bh 180/50 -> ACK, BB 01 (variant 180 deg / 0.5 deg);
3. 20h 24h -> ACK, A0 00; read ``scans`` B0 telegrams (732 bytes, 361 values, CRC valid);
4. 20h 25h while the device streams -> an A0 00 within the reply timeout (a telegram cut
   off or finished before it is skipped, whatever it looks like);
5. 20h 42h -> A0 00 at 500 kBd; the host port back to 9600, ready for the next run.

A run fails at the first step that does not get its answer; the failure names the step
and why (no ACK, no A0, refused, bad scan). The report counts failures by reason and
gives the measured scan period at 500 kBd (37.5 Hz, 26.6 ms, for 180/0.5 when every
second mirror revolution goes out) and how fast the scans' bytes arrived.

    .venv/bin/scanlines emulate &            # prints its pty path
    .venv/bin/python benchmarks/independent_host.py --port /tmp/scanlines-emu-.../ttyLMS
    .venv/bin/python benchmarks/independent_host.py --emulate finish   # starts its own
"""

from __future__ import annotations

import argparse
import collections
import subprocess
import sys
import time
from dataclasses import dataclass, field

import serial

STX, ACK, NAK = 0x02, 0x06, 0x15
HOST_ADDRESS = 0x00


def crc16(data: bytes) -> int:
    """The sheet's CRC: shift left (xor 8005h on carry), xor the word (previous byte, byte)."""
    crc = prev = 0
    for byte in data:
        crc = ((crc << 1) & 0xFFFF) ^ (0x8005 if crc & 0x8000 else 0)
        crc ^= (prev << 8) | byte
        prev = byte
    return crc


def telegram(command: bytes) -> bytes:
    """A host telegram: STX, address 0, length (LE) of command + data, the bytes, CRC (LE)."""
    head = bytes((STX, HOST_ADDRESS)) + len(command).to_bytes(2, "little") + command
    return head + crc16(head).to_bytes(2, "little")


def find_reply(buf: bytes | bytearray, code: int, start: int = 0) -> tuple[bytes, int] | None:
    """The first complete, CRC-valid device telegram with response ``code`` at or after
    ``start``: (its payload from the code to the status byte, the index just past it).

    Every ``02 80`` is tried, so bytes of a telegram cut off in the middle never hide a
    reply that follows them."""
    i = buf.find(b"\x02\x80", start)
    while i >= 0:
        if len(buf) >= i + 5:
            length = int.from_bytes(buf[i + 2:i + 4], "little")
            end = i + 4 + length + 2
            if buf[i + 4] == code and 2 <= length <= 812 and len(buf) >= end:
                body = bytes(buf[i:end - 2])
                if crc16(body) == int.from_bytes(buf[end - 2:end], "little"):
                    return body[4:], end
        i = buf.find(b"\x02\x80", i + 1)
    return None


class StepFailed(Exception):
    """A step of a run did not get its answer; the message is the reason."""


@dataclass
class Host:
    port: serial.Serial
    reply_timeout: float = 1.0
    #: Bytes received and not yet consumed.
    buf: bytearray = field(default_factory=bytearray)

    def _read(self) -> None:
        waiting = self.port.in_waiting
        chunk = self.port.read(max(1, waiting))
        self.buf += chunk

    def request(self, command: bytes, code: int, step: str, timeout: float | None = None) -> bytes:
        """Send ``command``, wait for an ACK and the reply ``code``; its payload."""
        self.buf.clear()
        self.port.reset_input_buffer()
        self.port.write(telegram(command))
        self.port.flush()
        deadline = time.monotonic() + (timeout or self.reply_timeout)
        while time.monotonic() < deadline:
            self._read()
            found = find_reply(self.buf, code)
            if found is not None:
                payload, end = found
                head = self.buf[:end - len(payload) - 6]
                del self.buf[:end]
                if ACK not in head:
                    raise StepFailed(f"{step}: reply {code:02X}h without an ACK before it")
                return payload
        if not self.buf:
            raise StepFailed(f"{step}: nothing received (no ACK)")
        if NAK in self.buf and ACK not in self.buf:
            raise StepFailed(f"{step}: NAK")
        raise StepFailed(f"{step}: no {code:02X}h reply within {timeout or self.reply_timeout:g} s "
                         f"({len(self.buf)} bytes received)")

    def scans(self, n: int, timeout: float, spans: list[float] | None = None) -> list[float]:
        """Read ``n`` consecutive B0 telegrams of 361 values; their arrival times (s).
        ``spans`` gets, for each telegram, the time from the read that brought its header to
        the read that completed it (its wire time at the device's pace, 14.6 ms at 500 kBd)."""
        times: list[float] = []
        deadline = time.monotonic() + timeout
        start = 0
        header_seen = None
        while len(times) < n:
            if time.monotonic() > deadline:
                raise StepFailed(f"stream: {len(times)} of {n} scans within {timeout:g} s")
            self._read()
            if header_seen is None and b"\x02\x80\xd6\x02\xb0" in self.buf:
                header_seen = time.monotonic()
            found = find_reply(self.buf, 0xB0, start)
            if found is None:
                continue
            if spans is not None and header_seen is not None:
                spans.append(time.monotonic() - header_seen)
            header_seen = None
            payload, end = found
            count = int.from_bytes(payload[1:3], "little") & 0x3FF
            if count != 361 or len(payload) != 1 + 2 + 2 * 361 + 1:
                raise StepFailed(f"stream: a B0 with {count} values ({len(payload)} bytes)")
            times.append(time.monotonic())
            del self.buf[:end]
            start = 0
        return times


def switch_ok(payload: bytes, step: str) -> None:
    if payload[1] != 0x00:
        raise StepFailed(f"{step}: refused (A0 {payload[1]:02X})")


def one_run(path: str, scans: int, start_baud: int = 9600,
            spans: list[float] | None = None) -> list[float]:
    """One start/stream/stop run; the scans' arrival times. Raises StepFailed."""
    with serial.Serial(path, start_baud, timeout=0.005) as port:
        host = Host(port)
        switch_ok(host.request(b"\x20\x48", 0xA0, "20 48 (500 kBd)", timeout=3.0), "20 48")
        port.baudrate = 500000
        variant = host.request(b"\x3B" + (180).to_bytes(2, "little") + (50).to_bytes(2, "little"),
                               0xBB, "3B 180/50")
        if variant[1] != 0x01 or variant[2:6] != b"\xb4\x00\x32\x00":
            raise StepFailed(f"3B 180/50: refused ({variant[1:6].hex(' ')})")
        switch_ok(host.request(b"\x20\x24", 0xA0, "20 24 (stream)", timeout=3.0), "20 24")
        times = host.scans(scans, timeout=2.0 + scans * 0.1, spans=spans)
        switch_ok(host.request(b"\x20\x25", 0xA0, "20 25 (stop)", timeout=3.0), "20 25")
        switch_ok(host.request(b"\x20\x42", 0xA0, "20 42 (9600)", timeout=3.0), "20 42")
        port.baudrate = start_baud
        time.sleep(0.01)  # the A0 left at 500 kBd; the device is at 9600 from now on
    return times


@dataclass
class Report:
    runs: int = 0
    failures: collections.Counter = field(default_factory=collections.Counter)
    periods: list[float] = field(default_factory=list)
    spans: list[float] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def failed(self) -> int:
        return sum(self.failures.values())

    def text(self) -> str:
        lines = [f"{self.runs} runs, {self.failed} failed, {self.seconds:.1f} s"]
        for reason, n in self.failures.most_common():
            lines.append(f"  {n} x {reason}")
        if self.periods:
            p = sorted(self.periods)
            lines.append(f"scan period at 500 kBd: median {1e3 * p[len(p) // 2]:.1f} ms, "
                         f"mean {1e3 * sum(p) / len(p):.1f} ms over {len(p)} intervals "
                         f"(26.6 ms = every second revolution)")
        if self.spans:
            q = sorted(self.spans)
            lines.append(f"a 732-byte B0 arrives over {1e3 * q[len(q) // 2]:.1f} ms (median; "
                         f"14.6 ms of wire time at 500 kBd)")
        return "\n".join(lines)


def wait_power_on(path: str, timeout: float = 10.0) -> bool:
    """Wait at 9600 Bd for the device's power-on message (90h), as a host that has just
    powered the device does (it ignores requests until it has sent it)."""
    with serial.Serial(path, 9600, timeout=0.05) as port:
        buf = bytearray()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            buf += port.read(64)
            if find_reply(buf, 0x90) is not None:
                return True
    return False


def run_host(path: str, runs: int = 20, scans: int = 20, log=None) -> Report:
    """``runs`` start/stream/stop runs against the device at ``path`` (at 9600 Bd, in
    request mode, powered up)."""
    report = Report()
    t0 = time.monotonic()
    for i in range(runs):
        report.runs += 1
        try:
            times = one_run(path, scans, spans=report.spans)
            report.periods += [b - a for a, b in zip(times, times[1:], strict=False)]
            if log:
                log(f"run {i + 1}: ok")
        except (StepFailed, serial.SerialException, OSError) as exc:
            report.failures[str(exc)] += 1
            if log:
                log(f"run {i + 1}: FAILED: {exc}")
            recover(path)
    report.seconds = time.monotonic() - t0
    return report


def recover(path: str) -> None:
    """After a failure, put the device back to 9600 and request mode, whatever its rate."""
    for baud in (500000, 38400, 19200, 9600):
        with serial.Serial(path, baud, timeout=0.005) as port:
            host = Host(port, reply_timeout=0.5)
            for command in (b"\x20\x25", b"\x20\x42"):
                try:
                    host.request(command, 0xA0, "recover")
                except StepFailed:
                    break
            else:
                return


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--port", help="the emulator's device path (as `scanlines emulate` prints)")
    p.add_argument("--emulate", choices=("cut", "finish"),
                   help="start `scanlines emulate` with this request_in_flight instead of --port")
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--scans", type=int, default=20, help="scans read per run")
    p.add_argument("-v", "--verbose", action="store_true")
    args = p.parse_args(argv)
    if (args.port is None) == (args.emulate is None):
        p.error("give --port PATH or --emulate cut|finish")
    log = (lambda s: print(s, file=sys.stderr, flush=True)) if args.verbose else None
    if args.port:
        print(run_host(args.port, args.runs, args.scans, log).text())
        return 0
    # A boot delay long enough for this host to be listening when the 90h goes out.
    emu = subprocess.Popen([sys.executable, "-m", "service.cli", "emulate", "--boot-delay", "1",
                            "--request-in-flight", args.emulate],
                           stdout=subprocess.PIPE, text=True)
    try:
        path = emu.stdout.readline().strip()
        if not wait_power_on(path):
            print("no power-on message (90h) seen; going on", file=sys.stderr)
        report = run_host(path, args.runs, args.scans, log)
        print(f"request_in_flight={args.emulate}: {report.text()}")
    finally:
        emu.terminate()
        emu.wait(10)
    return 0 if report.failed == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
