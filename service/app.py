"""The composition root: source -> line extractor -> sinks, built and run in one place.

``scanlines run`` (a device) and ``scanlines replay`` (a file) differ only in their
source and in what they say about it; both go through here::

    source ─┐
            ├─ build_service(prog, cfg, source) ─► Service(source, extractor, sinks, pipeline)
    cfg ────┘        │ extractor: service.warmup.LineExtractor (interpreted at once) and its
                     │   NumbaWarmup (compiled kernel swapped in when ready)
                     │ tracker: build_tracker(cfg): one LineMapper per sensor (unless
                     │   --no-tracking), called by the worker after extraction, its
                     │   pose hints from --poses (a CARMEN replay) or --pose-key
                     │ sinks: build_sinks(cfg), one per entry of OUTPUTS that cfg turns on
                     ▼
               serve(service, stop, started=..., finish=...) ─► exit status
                     signals (SIGINT/SIGTERM stop, a second one exits at once), sinks opened
                     first (a sink that cannot open: exit 2), the start lines, the status
                     line every --status-interval, the delivery report (exit 1 when a sink
                     delivered none of the scans), a hard exit past sinks that cannot close.

An output is an :class:`Output`: its name, ``build(cfg) -> Sink | None`` (None: ``cfg``
turns it off; ``build(cfg, built)`` with the sinks built before it when the output
``uses_built``, as ``--ros2`` does to publish on the Zenoh sink's session) and
``describe(cfg, sink) -> start lines``. A new one (a ROS 2 publisher, an MCAP writer) is one more entry of :data:`OUTPUTS` and its options in
``service.config.OPTIONS``; ``run`` and ``replay`` do not change.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import threading
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any

from service.config import DEFAULT_RERUN_PORT, ServiceConfig
from service.console import command_path

if TYPE_CHECKING:
    from service.pipeline import Pipeline, ScanSource
    from service.sinks import Sink
    from service.sinks.mcap_sink import McapSink
    from service.sinks.rerun_sink import RerunSink
    from service.sinks.ros2_sink import Ros2Sink
    from service.sinks.zenoh_sink import ZenohSink
    from service.tracking import ScanTracker
    from service.warmup import LineExtractor

log = logging.getLogger("scanlines")


# ------------------------------------------------------------------------ outputs

def zenoh_sink(cfg: ServiceConfig, tracker: ScanTracker | None = None) -> ZenohSink:
    """The Zenoh sink (always on); with a ``tracker`` it publishes the pose and the map too
    and subscribes to ``--pose-key`` (feeding the tracker's pose buffer).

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
    feed = getattr(getattr(tracker, "pose_hint", None), "feed", None)
    return ZenohSink(zconf, prefix=cfg.prefix, sensor=cfg.sensor, method=cfg.method,
                     publish_scan=cfg.publish_scan, meeting=meeting, holder_config=holder,
                     listen_option=option,
                     map_source=None if tracker is None else tracker.map_snapshot,
                     map_rate=cfg.map_rate, pose_key=cfg.pose_key if feed else None,
                     on_pose=feed)


def rerun_map_options(sink_class: type, tracker: ScanTracker | None, map_rate: float) -> dict:
    """``map_lines``/``map_interval`` for the Rerun sink's world view (the tracker's map, at
    ``--map-rate``; 1 s when that is 0, "only on query", which Rerun has not), if its
    constructor takes them."""
    import inspect

    if tracker is None:
        return {}
    accepted = inspect.signature(sink_class.__init__).parameters
    if "map_lines" not in accepted:
        return {}
    out: dict[str, Any] = {"map_lines": tracker.map_lines}
    if "map_interval" in accepted:
        out["map_interval"] = 1.0 / map_rate if map_rate > 0 else 1.0
    return out


def rerun_sink(cfg: ServiceConfig, tracker: ScanTracker | None = None) -> RerunSink | None:
    """The Rerun sink, or None with ``--rerun off``."""
    target = cfg.rerun.resolved()
    if target.mode == "off":
        return None
    from service.sinks.rerun_sink import RerunSink

    # serve: the default port (auto, or serve without PORT) moves to a free one when
    # taken, e.g. by the daemon of another sensor; a port the user chose must be free.
    return RerunSink(target.mode, url=target.url, path=target.path, port=target.port,
                     sensor=cfg.sensor, port_fallback=target.port == DEFAULT_RERUN_PORT,
                     **rerun_map_options(RerunSink, tracker, cfg.map_rate))


def mcap_sink(cfg: ServiceConfig) -> McapSink | None:
    """The MCAP recorder, or None without ``--mcap``."""
    if cfg.mcap is None:
        return None
    from service.sinks.mcap_sink import McapSink

    return McapSink(cfg.mcap, prefix=cfg.prefix, sensor=cfg.sensor, method=cfg.method,
                    frame_id=cfg.frame_id)


def describe_mcap(cfg: ServiceConfig, sink: Any) -> list[str]:
    """The start line about the MCAP recording (none without a sink)."""
    if sink is None:
        return []
    return [f"mcap: recording /scan (sensor_msgs/msg/LaserScan), /lines "
            f"(visualization_msgs/msg/MarkerArray) and {sink.lines_topic} (JSON) in frame "
            f"{sink.frame_id!r} to {sink.path} ({sink.compression.name.lower()} chunks)"]


def ros2_sink(cfg: ServiceConfig, built: Sequence[Sink] = ()) -> Ros2Sink | None:
    """The ROS 2 publisher (rmw_zenoh's conventions) on the Zenoh sink's session among
    ``built``, or None without ``--ros2``."""
    if not cfg.ros2:
        return None
    from service.sinks.ros2_sink import Ros2Sink

    zenoh_out = next((s for s in built if getattr(s, "name", "") == "zenoh"), None)
    if zenoh_out is None:
        raise RuntimeError("--ros2 publishes on the Zenoh sink's session: build it first")
    return Ros2Sink(lambda: zenoh_out.session, domain_id=cfg.ros2_domain,
                    node_name=cfg.ros2_node, namespace=cfg.ros2_namespace,
                    scan_topic=cfg.ros2_scan_topic, lines_topic=cfg.ros2_lines_topic,
                    frame_id=cfg.frame_id)


def describe_ros2(cfg: ServiceConfig, sink: Any) -> list[str]:
    """The start line about the ROS 2 node (none without a sink)."""
    if sink is None:
        return []
    return [f"ros2: node {sink.namespace.rstrip('/')}/{sink.node_name} (domain {sink.domain_id}, "
            f"rmw_zenoh) publishing {sink.scan_topic} (sensor_msgs/msg/LaserScan) and "
            f"{sink.lines_topic} (visualization_msgs/msg/MarkerArray) in frame {sink.frame_id!r}"]


def _reachable_locally(endpoint: str) -> str:
    """``endpoint`` with a wildcard host replaced by the loopback address (for a local client)."""
    return endpoint.replace("/0.0.0.0:", "/127.0.0.1:").replace("/[::]:", "/[::1]:")


def describe_zenoh(cfg: ServiceConfig, sink: Any) -> list[str]:
    """The start lines about Zenoh: keys, what the session really listens on (and whether it
    holds or joined the local meeting point), a warning for any non-loopback listener, and
    the command that shows the lines. ``sink`` None (no opened Zenoh sink): what ``cfg``
    asks for."""
    from service.zenoh_config import is_loopback, meeting_endpoint

    if sink is None:
        given = "listen" in cfg.given or cfg.zenoh_config
        sink = SimpleNamespace(meeting=None if given else meeting_endpoint(), holds_meeting=None,
                               listening=[] if cfg.zenoh_config else list(cfg.listen))
    base = f"{cfg.prefix}/{cfg.sensor}"
    out = [f"zenoh: publishing {base}/lines (application/json), {base}/scan, {base}/status; "
           f"liveliness {base}/alive"]
    if cfg.tracking:
        rate = f"at {cfg.map_rate:g} Hz and on query" if cfg.map_rate > 0 else "on query only"
        odom = f"; odometry from {cfg.pose_key}" if cfg.pose_key else ""
        out.append(f"zenoh: tracking: publishing {base}/pose (every scan) and {base}/map "
                   f"({rate}){odom}")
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
        local = [_reachable_locally(e) for e in listening]
        if meeting_endpoint() not in local:
            hint += f" --connect {local[0]}"
    out.append(hint)
    return out


def describe_rerun(cfg: ServiceConfig, sink: Any) -> list[str]:
    """The start line about Rerun: where it serves, saves or streams to (none without a sink)."""
    if sink is None:
        return []
    if sink.mode == "serve":
        moved = (f" ({sink.requested_port} is taken, by another scanlines run?)"
                 if sink.port != sink.requested_port else "")
        return [f"rerun: serving on 127.0.0.1:{sink.port}{moved}; view with: "
                f"{command_path('rerun')} --connect {sink.serve_url}"]
    if sink.mode == "save":
        return [f"rerun: saving to {sink.path}"]
    if sink.mode == "connect":
        return [f"rerun: streaming to {sink.url}"]
    return ["rerun: spawned the viewer"]


@dataclass(frozen=True)
class Output:
    """One kind of sink the service feeds. ``build(cfg)``: the sink, or None when ``cfg``
    turns it off; ``describe(cfg, sink)``: its start lines (``sink`` None when there is
    none of this name among the sinks); ``name``: the sink's ``name``."""

    name: str
    build: Callable[..., Sink | None]
    describe: Callable[[ServiceConfig, Any], list[str]]
    #: True: ``build(cfg, built)``, ``built`` the sinks built before this one (in order).
    uses_built: bool = False
    #: True: ``build(..., tracker=tracker)``, the sensor's ScanTracker (None: tracking off).
    uses_tracker: bool = False


#: Every output of the service, in the order they are built and described.
OUTPUTS: tuple[Output, ...] = (
    Output("zenoh", zenoh_sink, describe_zenoh, uses_tracker=True),
    Output("rerun", rerun_sink, describe_rerun, uses_tracker=True),
    Output("mcap", mcap_sink, describe_mcap),
    Output("ros2", ros2_sink, describe_ros2, uses_built=True),
)


def build_sinks(cfg: ServiceConfig, outputs: Sequence[Output] | None = None,
                tracker: ScanTracker | None = None) -> list[Sink]:
    """The sinks ``cfg`` asks for, one per output that is on, in ``outputs`` order
    (default: :data:`OUTPUTS`); ``tracker`` goes to the outputs that use it."""
    sinks: list[Sink] = []
    for out in OUTPUTS if outputs is None else outputs:
        kw = {"tracker": tracker} if out.uses_tracker else {}
        sink = out.build(cfg, tuple(sinks), **kw) if out.uses_built else out.build(cfg, **kw)
        if sink is not None:
            sinks.append(sink)
    return sinks


def describe_outputs(cfg: ServiceConfig, sinks: Sequence[Any],
                     outputs: Sequence[Output] | None = None) -> list[str]:
    """The start lines about every output; an output without a sink among ``sinks`` is
    described from what ``cfg`` asks for (Zenoh), or not at all (Rerun)."""
    by_name = {getattr(s, "name", ""): s for s in sinks}
    return [line for out in (OUTPUTS if outputs is None else outputs) for line in out.describe(cfg, by_name.get(out.name))]


# ------------------------------------------------------------------------ service

@dataclass
class Service:
    """The assembled pipeline of one command (``prog``, e.g. ``"scanlines run"``), not yet
    started: its ``source``, the one ``extractor`` the worker calls, the ``sinks`` and the
    ``pipeline`` joining them."""

    prog: str
    config: ServiceConfig
    source: ScanSource
    extractor: LineExtractor
    sinks: list[Sink]
    pipeline: Pipeline
    #: The line map's tracker (None with --no-tracking).
    tracker: ScanTracker | None = None


def build_tracker(cfg: ServiceConfig, pose_hint: Callable[[Any], Any] | None = None) -> ScanTracker | None:
    """The sensor's :class:`service.tracking.ScanTracker` (one LineMapper), None with
    ``--no-tracking``. Its pose hints: ``pose_hint`` (a CARMEN replay's ``--poses``), else
    with ``--pose-key`` a :class:`service.tracking.PoseBuffer` the Zenoh sink feeds."""
    if not cfg.tracking:
        return None
    from service.tracking import PoseBuffer, ScanTracker

    if pose_hint is None and cfg.pose_key is not None:
        pose_hint = PoseBuffer(cfg.pose_key)
    return ScanTracker(pose_hint=pose_hint)


def build_service(prog: str, cfg: ServiceConfig, source: ScanSource,
                  pose_hint: Callable[[Any], Any] | None = None) -> Service:
    """Source -> extractor -> tracker -> sinks for ``cfg``; ``pose_hint(scan)`` gives the
    tracker a pose per scan (see :func:`build_tracker`).

    The extractor streams on WSAC's interpreted kernel at once; the compiled one is
    prepared out of process (a cold numba compile takes ~20 s) and swapped in when ready:
    the same kernel on the same draws, so the switch does not change the lines. A
    ``lossless`` source (a replay) paces itself by the pipeline: nothing is dropped, and a
    pause in it is the file's, never a lost stream."""
    from service.pipeline import Pipeline
    from service.warmup import LineExtractor, NumbaWarmup

    tracker = build_tracker(cfg, pose_hint)
    sinks = build_sinks(cfg, tracker=tracker)
    extractor = LineExtractor(cfg.method, backend="interpreted")
    lossless = bool(getattr(source, "lossless", False))
    pipeline = Pipeline(source, sinks, extract=extractor, sensor=cfg.sensor, method=cfg.method,
                        lossless=lossless, lost_after=float("inf") if lossless else 1.0,
                        warmup=NumbaWarmup(extractor, tracking=tracker is not None), track=tracker)
    return Service(prog, cfg, source, extractor, sinks, pipeline, tracker)


def serve(service: Service, stop: threading.Event | None = None, *,
          started: Callable[[], Iterable[str]] | None = None,
          finish: Callable[[Service, dict], int] | None = None,
          resources: contextlib.ExitStack | None = None) -> int:
    """Run ``service`` until ``stop`` is set, SIGINT/SIGTERM, or a finite source ends;
    returns the exit status.

    Every sink is opened first (one that cannot: :class:`service.sinks.SinkOpenError`,
    exit 2; the source's own errors carry their exit code too). Then the start lines,
    each prefixed with ``prog``: the outputs', then ``started()``'s (called once the
    source runs). After the stop, ``finish(service, status)`` (the command's summary)
    returns its exit status, or raises; ``resources`` (what the source needed, such as
    the built-in emulator) are closed; then the delivery report, which makes the status
    1 when a sink delivered none of the scans. A sink still stuck in a call, or holding
    data it cannot flush, is not waited for: the process exits at once (``os._exit``)."""
    from service.pipeline import ShutdownSignals
    from service.sinks import report_delivery

    stop = stop or threading.Event()
    pipeline = service.pipeline
    with ShutdownSignals(stop):
        pipeline.start(open_sinks_first=True)
        for line in [*describe_outputs(service.config, service.sinks), *(started() if started else ())]:
            print(f"{service.prog}: {line}", flush=True)
        try:
            pipeline.run(stop, service.config.status_interval)
        finally:
            clean = pipeline.stop()
    status = pipeline.status(reset_window=False)
    code = finish(service, status) if finish else 0
    if resources is not None:
        resources.close()
    code = report_delivery(service.prog, status) or code
    if not clean or any(getattr(s, "needs_hard_exit", False) for s in service.sinks):
        # A sink is stuck inside a call, or holds data it cannot flush (Rerun with its viewer
        # gone); everything that matters is closed, so do not let the interpreter's teardown
        # wait for them.
        if not clean:
            log.warning("exiting without waiting for stuck sinks")
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


__all__ = ["OUTPUTS", "Output", "Service", "build_service", "build_sinks", "build_tracker", "describe_mcap",
           "describe_outputs", "describe_rerun", "describe_ros2", "describe_zenoh", "mcap_sink",
           "rerun_map_options", "rerun_sink", "ros2_sink", "serve", "zenoh_sink"]
