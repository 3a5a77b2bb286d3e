"""``scanlines run``: the live service (the composition root).

Serial laser (or, without ``--port``, the built-in emulator) -> driver session
-> newest-scan hand-off -> WSAC on every scan -> Zenoh (lines, scan, status,
liveliness, queryable) and Rerun. SIGINT / SIGTERM stop it cleanly (device
back to 9600 Bd, sinks flushed and closed, exit 0); a second signal exits at once.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import sys
import threading
from typing import Any

from service.config import DEFAULT_ENDPOINT, ConfigError, ServiceConfig, add_arguments, from_sources

log = logging.getLogger("scanlines")

DESCRIPTION = """\
Run the live service: read scans from a SICK LMS2xx, extract lines from every
scan, publish them over Zenoh under <prefix>/<sensor>/{lines,scan,status} and
stream them to the Rerun viewer. Without --port the built-in emulator runs, so
this works with no laser attached. Stop with Ctrl-C (or SIGTERM).
"""


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("run", help="run the live service (serial laser or emulator -> "
                              "lines over Zenoh and Rerun)", description=DESCRIPTION,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    p.set_defaults(func=main)


def setup_logging() -> None:
    root = logging.getLogger()
    if not root.handlers:
        logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                            format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def main(args: argparse.Namespace) -> int:
    cfg = from_sources(args)
    setup_logging()
    return run_service(cfg)


def build_sinks(cfg: ServiceConfig) -> list:
    """The Zenoh sink, and the Rerun sink unless ``--rerun off``."""
    from service.sinks.zenoh_sink import ZenohSink
    from service.zenoh_config import session_config

    if cfg.zenoh_config:
        # The file as is; only flags (or file keys) the user actually gave go on top.
        listen = cfg.listen if "listen" in cfg.given else None
        connect = cfg.connect if "connect" in cfg.given else None
    else:
        listen, connect = cfg.listen, cfg.connect
    zconf = session_config(listen=listen, connect=connect, config_file=cfg.zenoh_config)
    sinks: list = [ZenohSink(zconf, prefix=cfg.prefix, sensor=cfg.sensor, method=cfg.method,
                             publish_scan=cfg.publish_scan)]
    target = cfg.rerun.resolved()
    if target.mode != "off":
        from service.sinks.rerun_sink import RerunSink

        sinks.append(RerunSink(target.mode, url=target.url, path=target.path, port=target.port,
                               sensor=cfg.sensor))
    return sinks


def _listen_hint(cfg: ServiceConfig) -> str:
    """The ``--connect`` a local ``scanlines listen`` needs when the service is not on the default."""
    if cfg.zenoh_config or not cfg.listen or tuple(cfg.listen) == (DEFAULT_ENDPOINT,):
        return ""
    endpoint = cfg.listen[0]
    for wildcard in ("0.0.0.0", "[::]"):
        endpoint = endpoint.replace(f"/{wildcard}:", "/127.0.0.1:")
    return f" --connect {endpoint}"


def describe_outputs(cfg: ServiceConfig, sinks: list) -> list[str]:
    base = f"{cfg.prefix}/{cfg.sensor}"
    endpoints = ", ".join(cfg.listen) if not cfg.zenoh_config else f"as in {cfg.zenoh_config}"
    out = [f"zenoh: publishing {base}/lines (application/json), {base}/scan, {base}/status; "
           f"liveliness {base}/alive; listening on {endpoints}",
           f"zenoh: watch the lines with: scanlines listen --sensor {cfg.sensor}"
           + ("" if cfg.prefix == "scanlines" else f" --key '{base}/lines'")
           + _listen_hint(cfg)]
    for s in sinks:
        if getattr(s, "name", "") == "rerun":
            if s.mode == "serve":
                out.append(f"rerun: serving on 127.0.0.1:{s.port}; view with: "
                           f"rerun --connect {s.serve_url}")
            elif s.mode == "save":
                out.append(f"rerun: saving to {s.path}")
            elif s.mode == "connect":
                out.append(f"rerun: streaming to {s.url}")
            else:
                out.append("rerun: spawned the viewer")
    return out


def run_service(cfg: ServiceConfig, stop: threading.Event | None = None) -> int:
    """Run until ``stop`` is set or SIGINT/SIGTERM; returns the exit status."""
    from service.pipeline import DeviceSource, Pipeline, ShutdownSignals
    from service.sinks import report_delivery
    from service.warmup import LineExtractor, NumbaWarmup

    stop = stop or threading.Event()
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
        sinks = build_sinks(cfg)
        # Stream at once on WSAC's numpy path; the compiled one is prepared out of process
        # (a cold numba compile takes ~20 s) and swapped in when ready.
        extractor = LineExtractor(cfg.method, backend="numpy")
        pipeline = Pipeline(source, sinks, extract=extractor, sensor=cfg.sensor, method=cfg.method,
                            warmup=NumbaWarmup(extractor))
        with ShutdownSignals(stop):
            # A sink that cannot open raises SinkOpenError and the driver its DriverError
            # (PortError, NoDeviceError, ...); both carry an exit code for the CLI.
            pipeline.start(open_sinks_first=True)
            for line in describe_outputs(cfg, sinks):
                print(f"scanlines run: {line}", flush=True)
            print(f"scanlines run: streaming from {port} ({source.session!r}); Ctrl-C to stop",
                  flush=True)
            try:
                pipeline.run(stop, cfg.status_interval)
            finally:
                clean = pipeline.stop()
        if source.failure is not None:
            raise source.failure
    status = report_delivery("scanlines run", pipeline.status(reset_window=False))
    if not clean or any(getattr(s, "needs_hard_exit", False) for s in sinks):
        # A sink is stuck inside a call, or holds data it cannot flush (Rerun with its viewer
        # gone); everything that matters is closed, so do not let the interpreter's teardown
        # wait for them.
        if not clean:
            log.warning("exiting without waiting for stuck sinks")
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
    return status


__all__ = ["ConfigError", "register", "run_service"]
