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
import shutil
import sys
import threading
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from service.config import (
    DEFAULT_RERUN_PORT,
    ConfigError,
    ServiceConfig,
    add_arguments,
    from_sources,
)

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
    """The Zenoh sink, and the Rerun sink unless ``--rerun off``.

    Without ``--listen`` and ``--zenoh-config`` the daemon joins the local mesh
    (:func:`service.zenoh_config.local_mesh_config`): the first daemon on the machine
    holds the meeting point 7447, the others join it, so several sensors need no options."""
    from service.sinks.zenoh_sink import ZenohSink
    from service.zenoh_config import local_mesh_config, meeting_endpoint, session_config

    meeting = None
    option = "--listen"
    if cfg.zenoh_config:
        # The file as is; only flags (or file keys) the user actually gave go on top.
        listen = cfg.listen if "listen" in cfg.given else None
        connect = cfg.connect if "connect" in cfg.given else None
        zconf = session_config(listen=listen, connect=connect, config_file=cfg.zenoh_config)
        if listen is None:
            option = f"--zenoh-config {cfg.zenoh_config} (its listen endpoints)"
    elif "listen" in cfg.given:
        zconf = session_config(listen=cfg.listen, connect=cfg.connect)
    else:
        meeting = meeting_endpoint()
        zconf = local_mesh_config(cfg.connect, meeting)
    holder = local_mesh_config(cfg.connect, meeting, hold=True) if meeting else None
    sinks: list = [ZenohSink(zconf, prefix=cfg.prefix, sensor=cfg.sensor, method=cfg.method,
                             publish_scan=cfg.publish_scan, meeting=meeting, holder_config=holder,
                             listen_option=option)]
    target = cfg.rerun.resolved()
    if target.mode != "off":
        from service.sinks.rerun_sink import RerunSink

        # serve: the default port (auto, or serve without PORT) moves to a free one when
        # taken, e.g. by the daemon of another sensor; a port the user chose must be free.
        sinks.append(RerunSink(target.mode, url=target.url, path=target.path, port=target.port,
                               sensor=cfg.sensor,
                               port_fallback=target.port == DEFAULT_RERUN_PORT))
    return sinks


def command_path(name: str) -> str:
    """How to run this installation's console script ``name`` from the current directory:
    the bare name when PATH finds this very script (an activated venv), else its path,
    relative when it lies below the working directory; ``python -m service.cli`` when
    scanlines runs from a source tree without its scripts."""
    here = Path(sys.executable).parent / name
    if not here.exists():
        return f"{sys.executable} -m service.cli" if name == "scanlines" else name
    found = shutil.which(name)
    if found and Path(found).resolve() == here.resolve():
        return name
    rel = os.path.relpath(here)
    return rel if not rel.startswith("..") else str(here)


def _reachable_locally(endpoint: str) -> str:
    """``endpoint`` with a wildcard host replaced by the loopback address (for a local client)."""
    return endpoint.replace("/0.0.0.0:", "/127.0.0.1:").replace("/[::]:", "/[::1]:")


def describe_zenoh(cfg: ServiceConfig, sink: Any) -> list[str]:
    """The start lines about Zenoh: keys, what the session really listens on (and whether it
    holds or joined the local meeting point), a warning for any non-loopback listener, and
    the command that shows the lines."""
    from service.zenoh_config import is_loopback

    base = f"{cfg.prefix}/{cfg.sensor}"
    out = [f"zenoh: publishing {base}/lines (application/json), {base}/scan, {base}/status; "
           f"liveliness {base}/alive"]
    meeting = sink.meeting
    listening = list(sink.listening)
    own = [e for e in listening if e != meeting]
    if meeting is not None and sink.holds_meeting:
        out.append(f"zenoh: listening on {meeting} (the meeting point: further scanlines runs "
                   f"and listens on this machine join here) and {', '.join(own) or 'nothing else'}")
    elif meeting is not None and getattr(sink, "router_at_meeting", False):
        out.append(f"zenoh: joined the Zenoh router at {meeting} (rmw_zenohd or zenohd); "
                   f"listening on {', '.join(own) or 'nothing'}")
    elif meeting is not None and sink.holds_meeting is False:
        out.append(f"zenoh: {meeting} is held by another process (another scanlines run?): "
                   f"joined the Zenoh peers there; listening on {', '.join(own) or 'nothing'}; "
                   f"takes {meeting} over when its holder exits")
    elif meeting is not None:  # not known whether it holds the meeting point (no /proc)
        out.append(f"zenoh: listening on {', '.join(own) or 'an ephemeral loopback port'}, and "
                   f"on {meeting} (the meeting point) unless another process holds it: then "
                   "joined the Zenoh peers there")
    else:
        source = f" (from --zenoh-config {cfg.zenoh_config})" if cfg.zenoh_config else ""
        out.append(f"zenoh: listening on {', '.join(listening) or 'nothing'}{source}")
    exposed = [e for e in listening if not is_loopback(e)]
    if exposed:
        out.append(f"zenoh: WARNING: {', '.join(exposed)} can be reached from other machines; "
                   "listen on tcp/127.0.0.1:PORT only unless that is intended (then use TLS and "
                   "access control, see the README)")
    hint = f"zenoh: watch the lines with: {command_path('scanlines')} listen --sensor {cfg.sensor}"
    if cfg.prefix != "scanlines":
        hint += f" --key '{base}/lines'"
    if meeting is None and listening:
        from service.zenoh_config import meeting_endpoint

        local = [_reachable_locally(e) for e in listening]
        if meeting_endpoint() not in local:
            hint += f" --connect {local[0]}"
    out.append(hint)
    return out


def describe_outputs(cfg: ServiceConfig, sinks: list) -> list[str]:
    """The start lines; without an (opened) Zenoh sink among ``sinks``, the Zenoh lines
    describe what ``cfg`` asks for."""
    out: list[str] = []
    if not any(getattr(s, "name", "") == "zenoh" for s in sinks):
        from service.zenoh_config import meeting_endpoint

        given = "listen" in cfg.given or cfg.zenoh_config
        out += describe_zenoh(cfg, SimpleNamespace(
            meeting=None if given else meeting_endpoint(), holds_meeting=None,
            listening=[] if cfg.zenoh_config else list(cfg.listen)))
    for s in sinks:
        if getattr(s, "name", "") == "zenoh":
            out += describe_zenoh(cfg, s)
        elif getattr(s, "name", "") == "rerun":
            if s.mode == "serve":
                moved = (f" ({s.requested_port} is taken, by another scanlines run?)"
                         if s.port != s.requested_port else "")
                out.append(f"rerun: serving on 127.0.0.1:{s.port}{moved}; view with: "
                           f"{command_path('rerun')} --connect {s.serve_url}")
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
        # Stream at once on WSAC's interpreted kernel; the compiled one is prepared out of
        # process (a cold numba compile takes ~20 s) and swapped in when ready.
        extractor = LineExtractor(cfg.method, backend="interpreted")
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
