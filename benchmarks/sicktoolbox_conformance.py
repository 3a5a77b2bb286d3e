"""sicktoolbox's LMS2xx example programs against ``scanlines emulate``: a table of results.

The reference C++ host (ros-drivers/sicktoolbox, built outside the project as
docs/emulator-conformance.md says) is run program by program, at each rate, each
against a fresh emulator (``scanlines emulate --boot-delay 0``: powered up, at 9600 Bd,
in request mode, as a unit that has been on for a while). A program passes when it exits
0, prints what it exists to print (the number of values of each scan it reads, the
right number of times and with the right count) and none of its error lines. Printed:
program, rate, result, seconds.

    .venv/bin/python benchmarks/sicktoolbox_conformance.py /tmp/sicktoolbox/bin
    .venv/bin/python benchmarks/sicktoolbox_conformance.py BIN --rates 38400 --only lms2xx_simple_app

sicktoolbox sets 500 kBd with ``ioctl(TIOCGSERIAL/TIOCSSERIAL)`` and a custom divisor,
which a pty refuses (ENOTTY): at 500000 every program stops with
"_setTerminalBaud: ioctl() failed!" after the emulator has switched. That is reported
as "host cannot set rate", not as an emulator failure.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import selectors
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import serial

RATES = (9600, 19200, 38400, 500000)
#: The lines a host error makes the examples print (they still exit 0 after some).
ERROR_LINES = ("An error occurred", "Initialize failed", "Uninitialize failed",
               "A Sick exception occurred", "An unknown exception occurred")
#: What lms2xx_config is told: show the config, set units to cm, then back to mm (two
#: EEPROM writes), turn real-time indices on, show the config again.
CONFIG_INPUT = "5\n1\n1\ny\n2\ny\n3\n3\n6\ny\n9\n5\n"


@dataclass(frozen=True)
class Program:
    """One example: the emulator options it needs and the output lines that show it worked."""

    name: str
    pattern: str            # regex of one result line
    count: int              # how many such lines
    values: tuple = ()      # the value counts those lines must show, in order (empty: any)
    emulate: tuple = ()     # extra `scanlines emulate` options
    stdin: str | None = None
    not_applicable: str | None = None  # output that says the program does not apply to the model


PROGRAMS = (
    Program("lms2xx_simple_app", r"Num\. Values: (\d+)", 10, (361,) * 10),
    Program("lms2xx_mean_values", r"Num\. Values: (\d+)", 10, (361,) * 10),
    Program("lms2xx_subrange", r"Num\. Values: (\d+)", 10, (10,) * 10),
    Program("lms2xx_set_variant", r"Num\. Values: (\d+)", 20, (401,) * 10 + (361,) * 10),
    Program("lms2xx_real_time_indices", r"Num\. Values: (\d+), Msg Idx: \d+, Real-time Idx: \d+",
            10, (361,) * 10, emulate=("--realtime-indices",)),
    Program("lms2xx_partial_scan", r"Start angle: +[\d.]+, Num\. Values: (\d+)", 12,
            emulate=("--realtime-indices",)),
    Program("lms2xx_config", r"Done!", 3, stdin=CONFIG_INPUT),
    Program("lms2xx_stream_range_and_reflect", r"Num\. Range Vals: (\d+)", 10,
            not_applicable="NOT an LMS Fast"),
)


@dataclass
class Result:
    program: str
    rate: int
    result: str
    seconds: float
    detail: str = ""
    output: str = ""  # what the program and the emulator printed


def judge(program: Program, rc: int, out: str) -> tuple[str, str]:
    """(result, detail) of one run from its exit status and output."""
    if program.not_applicable and program.not_applicable in out:
        return "n/a", program.not_applicable
    if "_setTerminalBaud: ioctl() failed!" in out:
        return "host cannot set rate", "TIOCGSERIAL/TIOCSSERIAL (custom divisor) refused by the pty"
    errors = [line.strip() for line in out.splitlines() if any(e in line for e in ERROR_LINES)]
    found = re.findall(program.pattern, out)
    if rc != 0 or errors:
        return "FAIL", f"exit {rc}; " + "; ".join(errors[:2])
    if len(found) != program.count:
        return "FAIL", f"{len(found)} of {program.count} result lines"
    if program.values:
        got = tuple(int(v) for v in found)
        if got != program.values:
            return "FAIL", f"value counts {sorted(set(got))}, expected {sorted(set(program.values))}"
    return "ok", f"{len(found)} result lines"


def _device_priority() -> None:
    """A real LMS2xx has its own processor: run the emulator ahead of the host's other load
    where the system lets us (root may raise priority; otherwise it stays as it is)."""
    with contextlib.suppress(OSError):
        os.nice(-10)


def run_one(binary: Path, program: Program, rate: int, timeout: float) -> Result:
    with tempfile.TemporaryFile(mode="w+") as log:
        return _run_one(binary, program, rate, timeout, log)


def _run_one(binary: Path, program: Program, rate: int, timeout: float, log) -> Result:
    emu = subprocess.Popen([sys.executable, "-m", "service.cli", "emulate", "--boot-delay", "0",
                            *program.emulate],
                           stdout=subprocess.PIPE, stderr=log, text=True,
                           cwd=Path(__file__).resolve().parent.parent,
                           preexec_fn=_device_priority)
    result = None
    t0 = time.monotonic()
    try:
        path = emu.stdout.readline().strip()
        _take_power_on_message(path)
        host = subprocess.Popen([str(binary), path, str(rate)], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        t0 = time.monotonic()
        try:
            if program.stdin is None:
                out, _ = host.communicate(timeout=timeout)
            else:
                out = _drive_config(host, program.stdin, timeout)
            rc = host.returncode
        except subprocess.TimeoutExpired:
            host.kill()
            out, _ = host.communicate()
            result = Result(program.name, rate, "TIMEOUT", time.monotonic() - t0,
                            out.strip().splitlines()[-1] if out.strip() else "", out)
        else:
            seconds = time.monotonic() - t0
            verdict, detail = judge(program, rc, out)
            result = Result(program.name, rate, verdict, seconds, detail, out)
    finally:
        emu.send_signal(signal.SIGINT)
        try:
            emu.wait(10)
        except subprocess.TimeoutExpired:
            emu.kill()
    log.seek(0)
    emulator_log = log.read()
    result.output += "\n--- scanlines emulate ---\n" + emulator_log
    # What a pass can hide: sicktoolbox's retries after a timeout, and why the emulator
    # ignored or dropped a request.
    retries = result.output.count("tries remaining")
    if retries:
        result.detail += f"; {retries} retries"
    dropped = re.search(r"(\d+) dropped \(last: ([^)]*)\)", emulator_log)
    if dropped:
        result.detail += f"; emulator dropped {dropped.group(1)} ({dropped.group(2)})"
    ignored = re.search(r"(\d+) ignored while busy", emulator_log)
    if ignored and int(ignored.group(1)):
        result.detail += f"; emulator ignored {ignored.group(1)} while busy"
    late = re.search(r"(\d+) late", emulator_log)
    if late and int(late.group(1)):
        result.detail += f"; {late.group(1)} telegrams late (the emulator was held up)"
    return result


def _take_power_on_message(path: str, timeout: float = 3.0) -> None:
    """Read the emulator's power-on message (90h, 29 bytes at 9600 Bd) off its pty, so the
    program meets a unit that has been on for a while, not one still sending its 90h (whose
    stale bytes sicktoolbox would read as the start of its first reply)."""
    with serial.Serial(path, 9600, timeout=0.05) as port:
        buf = b""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            buf += port.read(64)
            i = buf.find(b"\x02\x80\x17\x00\x90")
            if i >= 0 and len(buf) >= i + 29:
                return


def _drive_config(host: subprocess.Popen, commands: str, timeout: float) -> str:
    """Feed lms2xx_config its menu choices, wait until it has done them, quit with SIGINT
    (its only way out) and return what it printed."""
    out = ""
    deadline = time.monotonic() + timeout
    host.stdin.write(commands)
    host.stdin.flush()
    sel = selectors.DefaultSelector()
    sel.register(host.stdout, selectors.EVENT_READ)
    expected_prompts = commands.count("\n") + 1  # one prompt per answer, then the main menu
    fd = host.stdout.fileno()
    while time.monotonic() < deadline and host.poll() is None:
        if sel.select(0.1):
            chunk = os.read(fd, 65536).decode(errors="replace")
            if not chunk:
                break
            out += chunk
            if out.count("lms2xx?> ") + out.count("Continue [y/n]?") >= expected_prompts:
                break
    if host.poll() is None:
        host.send_signal(signal.SIGINT)
    try:
        rest, _ = host.communicate(timeout=max(1.0, deadline - time.monotonic()))
    except subprocess.TimeoutExpired:
        host.kill()
        rest, _ = host.communicate()
        raise
    out += rest
    if "Bye Bye" not in out:
        out += "\nAn error occurred! (no clean exit)"
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("bin", type=Path, help="directory holding the built example programs")
    p.add_argument("--rates", default=",".join(map(str, RATES)),
                   help="comma-separated rates (default all four)")
    p.add_argument("--only", default="", help="comma-separated program names")
    p.add_argument("--timeout", type=float, default=120.0, help="seconds per run")
    p.add_argument("--keep", type=Path, help="write the output of every failed run into this "
                                             "directory (<program>-<rate>.txt)")
    args = p.parse_args(argv)
    rates = [int(r) for r in args.rates.split(",")]
    only = set(filter(None, args.only.split(",")))
    results = []
    print("| program | rate | result | seconds | detail |\n|---|---|---|---|---|", flush=True)
    for program in PROGRAMS:
        if only and program.name not in only:
            continue
        binary = args.bin / program.name
        if not binary.exists():
            print(f"| {program.name} | - | not built | - | {binary} missing |", flush=True)
            continue
        for rate in rates:
            r = run_one(binary, program, rate, args.timeout)
            results.append(r)
            if args.keep and r.result in ("FAIL", "TIMEOUT"):
                args.keep.mkdir(parents=True, exist_ok=True)
                (args.keep / f"{r.program}-{r.rate}.txt").write_text(r.output)
            print(f"| {r.program} | {r.rate} | {r.result} | {r.seconds:.1f} | {r.detail} |",
                  flush=True)
    failed = [r for r in results if r.result in ("FAIL", "TIMEOUT")]
    print(f"\n{len(results)} runs, {len(failed)} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
