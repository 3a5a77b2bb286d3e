"""``scanlines emulate``: run an emulated LMS2xx on a pseudo-terminal.

The first line of standard output is the device path to open (with
``scanlines scan --port PATH`` or any serial program); the emulator then runs
until SIGINT or SIGTERM (or, with ``--parent``, until the process that started it
is gone) and exits 0. The device behaves like a real LMS2xx: it
powers up at 9600 Bd (or ``--baud``) and sends its 90h message, answers the
driver's commands with the device's timing, and streams scans of a simulated
floor plan at the rate the real device manages at the current baud rate.
Faults can be injected for testing a driver's recovery.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import threading

from driver.scan import MeasuringMode, Units, Variant
from fixtures.emulator import DeviceSettings, Emulator, Faults
from fixtures.world import NoiseModel
from service import arguments as _args

MODELS = ("LMS200", "LMS211", "LMS220", "LMS221", "LMS291")
#: Units the model ships with ([TL] tables 4-7, 6-9).
_DEFAULT_UNITS = {"LMS200": Units.MM, "LMS220": Units.MM}


def _model(text: str) -> str:
    model = text.strip().upper()
    if model not in MODELS:
        raise argparse.ArgumentTypeError(f"{text!r} is not a model the emulator knows; "
                                         f"choose from {', '.join(MODELS)}")
    return model


def _number(kind: str, low: float, high: float = math.inf, integer: bool = False):
    def parse(text: str):
        try:
            value = int(text) if integer else float(text)
        except ValueError:
            value = math.nan
        if not (low <= value <= high and math.isfinite(value)):
            bounds = f"from {low:g} to {high:g}" if math.isfinite(high) else f"{low:g} or more"
            raise argparse.ArgumentTypeError(f"{text!r} is not {kind} ({bounds})")
        return value
    return parse


_SECONDS = _number("a time in seconds", 0.0)
_RATE = _number("a probability", 0.0, 1.0)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "emulate", help="run an emulated LMS2xx on a pseudo-terminal",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--baud", type=_args.baud, default=9600, metavar="B",
                   help=f"rate the device is at when it starts: {_args.RATES_TEXT} (default 9600, "
                        "the power-on rate)")
    p.add_argument("--variant", type=_args.variant, default=Variant(180, 50), metavar="FOV/RES",
                   help="power-on field of view / resolution in degrees: "
                        f"{_args.VARIANTS_TEXT} (default 180/0.5)")
    p.add_argument("--units", type=_args.units, default=None, metavar="U",
                   help="distance units: mm or cm (default: the model's, mm for LMS200/220, "
                        "cm for the others)")
    p.add_argument("--measuring-mode", type=_args.measuring_mode, default=MeasuringMode.DEFAULT,
                   metavar="CODE", help="77h measuring mode code, e.g. 0 (8 m, default), "
                                        "4 (16 m), 6 (32 m)")
    p.add_argument("--realtime-indices", action="store_true",
                   help="send the scan and telegram counters in every B0 telegram")
    p.add_argument("--model", type=_model, default="LMS200",
                   help=f"device model: {', '.join(MODELS)} (default LMS200)")
    p.add_argument("--seed", type=_number("an integer seed", 0, integer=True), default=0,
                   help="seed of the simulated noise and faults (default 0)")
    p.add_argument("--robot-speed", type=_number("a speed in m/s", 0.0), default=0.5,
                   metavar="M_S", help="speed of the robot along the path, m/s (default 0.5)")
    p.add_argument("--sigma", type=_number("a distance in metres", 0.0), default=0.03,
                   metavar="M", help="standard deviation of the range noise, m (default 0.03)")
    p.add_argument("--spurious-fraction", type=_RATE, default=0.2, metavar="P",
                   help="fraction of readings replaced by spurious uniform values (default 0.2)")
    p.add_argument("--max-range", type=_number("a distance in metres", 0.1), default=32.0,
                   metavar="M", help="walls beyond this are not seen (no return), m (default 32)")
    p.add_argument("--mode-switch-delay", type=_SECONDS,
                   default=DeviceSettings.mode_switch_delay, metavar="S",
                   help="time a mode switch (20h) takes before its reply, s (default "
                        f"{DeviceSettings.mode_switch_delay:g}, as the real LMS200's rate "
                        "switch; the sheet allows up to 3)")
    p.add_argument("--request-in-flight", choices=("cut", "finish"), default="cut",
                   help="what a request arriving while a telegram is on the line does to it: "
                        "cut (cut off at once, then answered; default) or finish (sent whole "
                        "first)")
    p.add_argument("--boot-delay", type=_SECONDS, default=0.2, metavar="S",
                   help="time from power-on to the 90h message, s (default 0.2)")
    faults = p.add_argument_group("fault injection")
    faults.add_argument("--bit-flip-rate", type=_RATE, default=0.0, metavar="P",
                        help="probability a byte sent has one bit flipped")
    faults.add_argument("--drop-rate", type=_RATE, default=0.0, metavar="P",
                        help="probability a byte sent is lost")
    faults.add_argument("--false-header-rate", type=_RATE, default=0.0, metavar="P",
                        help="probability a streamed telegram is preceded by a false 02 80 header")
    faults.add_argument("--stall-rate", type=_RATE, default=0.0, metavar="P",
                        help="probability a telegram pauses in its middle")
    faults.add_argument("--stall-seconds", type=_SECONDS, default=0.05, metavar="S",
                        help="length of such a pause, s (default 0.05)")
    faults.add_argument("--nak-storm", type=_number("a number of requests", 0, integer=True),
                        default=0, metavar="N", help="answer the first N valid requests with NAK")
    faults.add_argument("--missed-requests", type=_number("a number of requests", 0, integer=True),
                        default=0, metavar="N",
                        help="miss the first N valid requests (no ACK, no reply), as the real "
                             "device sometimes does while scanning")
    p.add_argument("--parent", type=_number("a process id", 1, integer=True), default=None, metavar="PID",
                   help="stop when process PID (the one that started this emulator) is gone")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    units = args.units if args.units is not None else _DEFAULT_UNITS.get(args.model, Units.CM)
    settings = DeviceSettings(
        model=args.model, initial_baud=args.baud, variant=args.variant, units=units,
        measuring_mode=args.measuring_mode, realtime_indices=args.realtime_indices,
        seed=args.seed, robot_speed=args.robot_speed,
        noise=NoiseModel(sigma=args.sigma, spurious_fraction=args.spurious_fraction,
                         max_range=args.max_range),
        mode_switch_delay=args.mode_switch_delay, boot_delay=args.boot_delay,
        request_in_flight=args.request_in_flight)
    faults = Faults(bit_flip_rate=args.bit_flip_rate, drop_rate=args.drop_rate,
                    false_header_rate=args.false_header_rate, stall_rate=args.stall_rate,
                    stall_seconds=args.stall_seconds, nak_storm=args.nak_storm,
                    missed_requests=args.missed_requests)
    stop = threading.Event()

    def on_signal(signum, frame) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    if args.parent is not None:
        threading.Thread(target=_stop_without_parent, args=(args.parent, stop), name="emulate-parent",
                         daemon=True).start()
    try:
        with Emulator(settings, faults) as emu:
            print(emu.path, flush=True)
            print(f"scanlines emulate: {args.model} at {args.baud} Bd, variant {args.variant}, "
                  f"units {units}; stop with Ctrl-C", file=sys.stderr, flush=True)
            while not stop.wait(0.5):
                if emu.error is not None:
                    print(f"scanlines emulate: error: the emulator failed: {emu.error!r}",
                          file=sys.stderr, flush=True)
                    return 1
            stats = emu.stats
            late = sum("late" in sent.faults for sent in emu.history)
            dropped = (f", {stats.dropped_requests} dropped (last: {stats.last_drop_reason})"
                       if stats.dropped_requests else "")
            print(f"scanlines emulate: stopped; {stats.requests} requests, "
                  f"{stats.ignored_requests} ignored while busy{dropped}, "
                  f"{stats.scans_sent} scans sent, {late} late (paused past 14 ms inside "
                  f"a telegram because this machine held the emulator up)",
                  file=sys.stderr, flush=True)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


def _stop_without_parent(parent: int, stop: threading.Event) -> None:
    """Sets ``stop`` once this process's parent is no longer ``parent`` (it exited or was
    killed: the orphan is adopted by another), checked every 0.5 s."""
    while not stop.wait(0.5):
        if os.getppid() != parent:
            stop.set()
