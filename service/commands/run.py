"""``scanlines run``: the live service.

Serial laser (or, without ``--port``, the built-in emulator) -> driver session
-> newest-scan hand-off -> WSAC on every scan -> Zenoh (lines, scan, status,
liveliness, queryable) and Rerun. SIGINT / SIGTERM stop it cleanly (device
back to 9600 Bd, sinks flushed and closed, exit 0); a second signal exits at once.
This module only picks the source; the rest is assembled by :mod:`service.app`,
the composition root ``replay`` shares.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import subprocess
import sys
import threading
from collections.abc import Iterator
from typing import Any

from service.config import ServiceConfig, add_arguments, from_sources
from service.console import setup_logging

DESCRIPTION = """\
Run the live service: read scans from a SICK LMS2xx, extract lines from every
scan, publish them over Zenoh under <prefix>/<sensor>/{lines,scan,status} and
stream them to the Rerun viewer. Tracking (on unless --no-tracking) gives each
line a stable track id, publishes each scan's pose on .../pose and the line map
on .../map (--map-rate); --pose-key KEY takes odometry poses from Zenoh. Without --port the built-in emulator runs, so
this works with no laser attached. Stop with Ctrl-C (or SIGTERM).
"""


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("run", help="run the live service (serial laser or emulator -> "
                              "lines over Zenoh and Rerun)", description=DESCRIPTION,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from service.tracking import check_pose_options

    cfg = from_sources(args)
    check_pose_options(cfg, stream="a live device")
    setup_logging()
    return run_service(cfg)


def run_service(cfg: ServiceConfig, stop: threading.Event | None = None) -> int:
    """Run until ``stop`` is set or SIGINT/SIGTERM; returns the exit status. The source is
    the laser at ``--port`` (or the built-in emulator); the rest is :mod:`service.app`."""
    from service.app import build_service, serve
    from service.pipeline import DeviceSource

    with contextlib.ExitStack() as stack:
        if cfg.port is None:
            port = stack.enter_context(emulator_process())
            print(f"scanlines run: no --port given: using the built-in LMS2xx emulator at {port} "
                  f"({cfg.effective_baud} Bd)", flush=True)
        else:
            port = cfg.port
        source = DeviceSource(port, baud=cfg.effective_baud, variant=cfg.variant, units=cfg.units)

        def finish(service: Any, status: dict) -> int:
            if source.failure is not None:  # the session gave up: its error, its exit code
                raise source.failure
            return 0

        # A sink that cannot open raises SinkOpenError and the driver its DriverError
        # (PortError, NoDeviceError, ...); both carry an exit code for the CLI.
        return serve(build_service("scanlines run", cfg, source), stop,
                     started=lambda: [f"streaming from {port} ({source.session!r}); Ctrl-C to stop"],
                     finish=finish, resources=stack)


class EmulatorStartError(RuntimeError):
    """The built-in emulator's process gave no device path."""

    exit_code = 1


@contextlib.contextmanager
def emulator_process(timeout: float = 60.0) -> Iterator[str]:
    """The built-in emulator (``scanlines emulate``'s defaults, the same device as
    ``fixtures.emulator.Emulator(DeviceSettings())``) in a process of its own; yields its
    device path. A laser does not wait for its host: in this process the emulator's threads
    would, behind the GIL (loading the compiled kernels while scans stream made it send late,
    which the driver counts as missed scans and resyncs). Its own session, so the terminal's
    Ctrl-C stops the service first, which then puts the device back to 9600 Bd; SIGTERM
    stops the emulator after; ``--parent`` stops it if this process dies without doing so.
    Raises :class:`EmulatorStartError` (exit status 1, the emulator's last stderr line) if it
    gives no path within ``timeout`` s."""
    cmd = [sys.executable, "-m", "service.cli", "emulate", "--parent", str(os.getpid())]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
                            start_new_session=True)
    stderr: list[bytes] = []
    drain = threading.Thread(target=lambda: stderr.extend(proc.stderr), name="emulator-stderr", daemon=True)
    drain.start()
    try:
        path = _first_line(proc, timeout)
        if not path:
            proc.kill()
            proc.wait()
            drain.join(1.0)
            last = next((line.decode(errors="replace").strip() for line in reversed(stderr) if line.strip()),
                        f"exit status {proc.returncode}")
            raise EmulatorStartError(f"the built-in emulator did not start: {last}")
        yield path
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _first_line(proc: subprocess.Popen, timeout: float) -> str:
    """The first line ``proc`` writes to its stdout, stripped; "" if it ends or ``timeout`` s
    pass first."""
    line: list[bytes] = []
    reader = threading.Thread(target=lambda: line.append(proc.stdout.readline()), daemon=True)
    reader.start()
    reader.join(timeout)
    return line[0].decode(errors="replace").strip() if line else ""


__all__ = ["EmulatorStartError", "emulator_process", "register", "run_service"]
