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
import threading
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
            from fixtures.emulator import DeviceSettings, Emulator

            emulator = stack.enter_context(Emulator(DeviceSettings()))
            port = emulator.path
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


__all__ = ["register", "run_service"]
