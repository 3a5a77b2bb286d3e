"""The live pipeline: source -> newest-scan hand-off -> line extraction -> sinks.

::

    source.read() ──(pump thread)──► LatestScan ──(worker thread)──► extract_lines
                                      keeps the newest,               │
                                      counts what it drops            ├─► SinkRunner(zenoh) ─► thread
                                                                      └─► SinkRunner(rerun) ─► thread

The source (the driver session, a replay, a test's synthetic scans) has its
own reader; the pump only moves its scans into a one-slot hand-off, so a slow
extraction can never back up into the device: an unprocessed scan is replaced
by the next one and counted as dropped. A source with its own reader thread
and queue (``direct = True``: the driver session) skips the pump: the worker
reads that queue itself into a short backlog processed oldest first (a worker
held up for a few scan periods catches up; past the backlog the oldest are
dropped and counted) — one thread hop less between the
device and the sinks. Each sink runs behind its own bounded
queue and thread (:mod:`service.sinks`), so a stalled or failing sink costs
only its own messages.

:class:`Pipeline` is composed by :mod:`service.app` (for ``scanlines run`` and
``replay``) and by tests; nothing here reads configuration or the environment.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np

from service.sinks import DeviceEvent, ScanStats, Sink, SinkRunner

log = logging.getLogger("scanlines")


class ScanSource(Protocol):
    """What the pipeline reads scans from.

    ``read(timeout)`` returns the next scan (a ``driver.scan.Scan`` or anything
    with ``ranges``, ``angles``, ``timestamp``, ``sequence``) or ``None`` after
    ``timeout`` seconds without one. ``exhausted`` turns True when a finite
    source (a replay) has nothing more. ``counters()`` returns the device
    counters the status line shows (``crc_errors``, ``resyncs``,
    ``reconnects``, ...); ``poll_events()`` the device events since the last
    call. ``stop()`` stops streaming and releases the device. Optional attributes:
    ``direct`` (it has its own reader thread and queue: see :class:`Pipeline`) and
    ``lossless`` (a replay that waits for the pipeline: ``service.app.build_service``
    then builds a pipeline that never drops from it and never calls its pauses lost).
    """

    exhausted: bool

    def start(self) -> None: ...
    def read(self, timeout: float) -> Any | None: ...
    def stop(self) -> None: ...
    def counters(self) -> dict[str, int]: ...
    def poll_events(self) -> list[DeviceEvent]: ...


class LatestScan:
    """A one-slot hand-off that keeps the newest item; ``dropped`` counts the ones replaced unread."""

    def __init__(self) -> None:
        self._item: Any = None
        self._cond = threading.Condition()
        self.put_count = 0
        self.dropped = 0

    def put(self, item: Any) -> None:
        with self._cond:
            if self._item is not None:
                self.dropped += 1
            self._item = item
            self.put_count += 1
            self._cond.notify()

    def get(self, timeout: float) -> Any | None:
        with self._cond:
            if self._item is None:
                self._cond.wait(timeout)
            item, self._item = self._item, None
            self._cond.notify_all()
            return item

    def wait_empty(self, timeout: float) -> bool:
        """Wait until the slot has been taken (used by lossless replays); True if it is empty."""
        with self._cond:
            if self._item is not None:
                self._cond.wait(timeout)
            return self._item is None

    def __bool__(self) -> bool:
        return self._item is not None


class Pipeline:
    """Wires a source to sinks.

    Parameters
    ----------
    source: a :class:`ScanSource`.
    sinks: the sinks; each gets its own :class:`SinkRunner`.
    extract: ``scan -> list of lines``, the one extractor the worker calls (the service passes
        ``service.warmup.LineExtractor``; tests pass their own).
    sensor, method: reported in the status.
    lost_after: seconds without a scan after which the stream counts as lost (a "lost" event).
    sink_capacity, sink_stall_after: see :class:`SinkRunner`.
    lossless: never drop (a replay at maximum speed): the pump waits for the worker and the
        worker for the sinks' queues, so the slowest part sets the pace. Off for a live device.
    warmup: prepares a faster extractor in the background (``service.warmup.NumbaWarmup``:
        WSAC's compiled backend) while the stream runs on ``extract`` as given; it has
        ``start(on_event)`` and ``stop()``; ``on_event(level, message)`` reaches the sinks as
        an "info" event. Started first in :meth:`start`, stopped in :meth:`stop`. If it has
        ``settle(timeout)``, :meth:`start` calls it before starting the source (NumbaWarmup
        loads cached kernels there, before the first scan), waiting at most ``warmup_wait`` s.
    backlog: direct mode: scans kept waiting for the worker, processed oldest first (a worker
        held up briefly catches up); past it the oldest are dropped and counted. 8 scans are
        107 ms at 75 Hz. In direct mode each sink's queue holds at least as many.
    track: ``(scan, lines) -> step`` called right after extraction (the service passes
        ``service.tracking.ScanTracker``: the line map's step, `mapping.mapper.MapperStep`);
        its result goes to the sinks as ``ScanStats.tracking``. None: no tracking. An
        exception is counted (``tracking_errors``) and logged like an extraction error; that
        scan still goes out, without tracking. Its time is ``tracking_p50_s``/``_p99_s``.
    """

    def __init__(self, source: ScanSource, sinks: Sequence[Sink], *,
                 extract: Callable[[Any], list], sensor: str = "lms0",
                 method: str = "wsac", lost_after: float = 1.0, sink_capacity: int = 4,
                 sink_stall_after: float = 2.0, lossless: bool = False, warmup: Any = None,
                 warmup_wait: float = 15.0, backlog: int = 8,
                 track: Callable[[Any, list], Any] | None = None) -> None:
        self.source = source
        self.warmup = warmup
        self.warmup_wait = warmup_wait
        #: The source has its own reader thread and queue (the driver session): the worker
        #: reads it directly instead of through the pump thread and the one-slot hand-off.
        self.direct = bool(getattr(source, "direct", False)) and not lossless
        #: Direct mode: scans read from the source and waiting for the worker, oldest first.
        self._backlog: deque[Any] = deque(maxlen=max(1, backlog))
        if self.direct:  # a backlog caught up leaves the worker in a burst: the sinks' queues hold it
            sink_capacity = max(sink_capacity, self._backlog.maxlen)
        self.runners = [SinkRunner(s, capacity=sink_capacity, stall_after=sink_stall_after)
                        for s in sinks]
        self.extract = extract
        self.track = track
        self.tracking_errors = 0
        self.sensor = sensor
        self.method = method
        self.lost_after = lost_after
        self.lossless = lossless
        self._last_arrival = time.monotonic()
        self.lines_total = 0
        self.handoff = LatestScan()
        self.started_at = time.time()
        self.scans = 0
        self.extract_errors = 0
        self.streaming = False
        self._stop = threading.Event()
        self._pump_done = threading.Event()
        self._handled = 0  # scans taken from the hand-off and fully processed
        self._lock = threading.Lock()
        self._window_times: list[float] = []
        self._window_lines: list[int] = []
        self._window_track_times: list[float] = []
        self._window_start = time.monotonic()
        self._window_scans = 0
        self._recent_times: deque[float] = deque(maxlen=2048)
        self._last_status: dict[str, Any] = {}
        self._pump = threading.Thread(target=self._pump_loop, name="pipeline-pump", daemon=True)
        self._worker = threading.Thread(target=self._work_loop, name="pipeline-worker", daemon=True)

    # -- lifecycle -----------------------------------------------------------------

    def start(self, open_sinks_first: bool = False) -> None:
        """Start the sinks, the worker, then the source and the pump. With
        ``open_sinks_first`` every sink is opened on this thread first and an error
        raises (after closing what was opened); otherwise a failing open is retried."""
        started: list[SinkRunner] = []
        try:
            if self.warmup is not None:
                self.warmup.start(self._warmup_event)
            for r in self.runners:
                r.start(open_first=open_sinks_first)
                started.append(r)
            self._worker.start()
            settle = getattr(self.warmup, "settle", None)
            if settle is not None:
                settle(self.warmup_wait)  # a warm cache: load the kernels before any scan exists
            self.source.start()
            with self._lock:
                self._window_start = time.monotonic()  # rates count from the first scan, not set-up
        except BaseException:
            self._stop.set()
            if self.warmup is not None:
                self.warmup.stop()
            for r in started:
                r.stop(2.0)
            raise
        if not self.direct:
            self._pump.start()

    @property
    def finished(self) -> bool:
        """True once a finite source is exhausted and every scan has been processed."""
        return (self._pump_done.is_set()
                and self._handled + self.handoff.dropped >= self.handoff.put_count)

    def run(self, stop: threading.Event, status_interval: float = 5.0,
            on_status: Callable[[dict], None] | None = None) -> None:
        """Block until ``stop`` is set or the source is exhausted; emit a status every
        ``status_interval`` seconds (logged as one line, sent to every sink)."""
        next_status = time.monotonic() + status_interval
        while not stop.is_set() and not self.finished:
            stop.wait(0.2)
            for r in self.runners:
                r.check_stall()
            if time.monotonic() >= next_status:
                next_status += status_interval
                st = self.emit_status()
                if on_status:
                    on_status(st)

    def stop(self, sink_timeout: float = 3.0) -> bool:
        """Stop the pump, the source (device back to its default), the worker, then the sinks.
        Returns False if a sink had to be abandoned (its thread still blocked)."""
        self._stop.set()
        if self.warmup is not None:
            self.warmup.stop()
        # Nothing may be reading the source when it stops (a closed session is an error).
        for t in (self._pump, self._worker):
            if t.is_alive():
                t.join(2.0)
        try:
            self.source.stop()
        except Exception as exc:  # noqa: BLE001 - report and keep shutting down
            log.warning("source stop failed: %s: %s", type(exc).__name__, exc)
        self._forward_events()
        self._broadcast("event", DeviceEvent("stopped", "pipeline stopped"))
        self.emit_status(log_line=False)
        ok = True
        deadline = time.monotonic() + sink_timeout
        for r in self.runners:  # ask all first, then wait, so the sinks close in parallel
            r.request_stop()
        for r in self.runners:
            ok &= r.stop(max(0.05, deadline - time.monotonic()))
        return ok

    # -- threads --------------------------------------------------------------------

    def _read_once(self, timeout: float) -> Any | None:
        """One ``source.read``: errors become events; tracks streaming / lost; forwards events."""
        try:
            scan = self.source.read(timeout)
        except Exception as exc:  # noqa: BLE001 - a source error is an event, not a crash
            self._broadcast("event", DeviceEvent("error", f"source: {type(exc).__name__}: {exc}",
                                                 level="error"))
            log.warning("source read failed: %s: %s", type(exc).__name__, exc)
            self._stop.wait(0.2)
            scan = None
        now = time.monotonic()
        if scan is not None:
            self._last_arrival = now
            if not self.streaming:
                self.streaming = True
                self._broadcast("event", DeviceEvent("streaming", "scans are arriving"))
        elif self.streaming and now - self._last_arrival > self.lost_after:
            self.streaming = False
            self._broadcast("event", DeviceEvent(
                "lost", f"no scan for {now - self._last_arrival:.1f} s", level="warn"))
        self._forward_events()
        return scan

    def _pump_loop(self) -> None:
        try:
            while not self._stop.is_set():
                scan = self._read_once(0.1)
                if scan is not None:
                    if self.lossless:
                        while not self.handoff.wait_empty(0.1) and not self._stop.is_set():
                            pass
                    self.handoff.put(scan)
                if getattr(self.source, "exhausted", False):
                    break
        finally:
            self._pump_done.set()

    def _take_direct(self) -> Any | None:
        """Direct mode: read the source's own queue on the worker thread (one thread hop less
        from the device to the sinks). Every scan waiting there joins the backlog; the oldest
        is processed first, so a worker held up for a few scan periods (a busy host, the GIL
        taken by another thread) catches up instead of dropping; past ``backlog`` scans the
        oldest are dropped and counted."""
        if getattr(self.source, "exhausted", False) and not self._backlog:
            self._pump_done.set()
            return None
        if not self._backlog:
            scan = self._read_once(0.1)
            if scan is None:
                return None
            self._queue_direct(scan)
        while True:
            try:
                newer = self.source.read(0)
            except Exception:  # noqa: BLE001 - reported by the next _read_once
                newer = None
            if newer is None:
                break
            self._queue_direct(newer)
        return self._backlog.popleft()

    def _queue_direct(self, scan: Any) -> None:
        if len(self._backlog) == self._backlog.maxlen:
            self.handoff.dropped += 1  # the oldest waiting scan makes room
        self._backlog.append(scan)
        self.handoff.put_count += 1

    def _work_loop(self) -> None:
        while True:
            if self.direct and self._stop.is_set():
                return
            scan = self._take_direct() if self.direct else self.handoff.get(0.1)
            if scan is None:
                if self._stop.is_set():
                    return
                continue
            t0 = time.perf_counter()
            try:
                lines = self.extract(scan)
            except Exception as exc:  # noqa: BLE001 - one bad scan must not stop the stream
                self.extract_errors += 1
                self._handled += 1
                if self.extract_errors <= 3 or self.extract_errors % 100 == 0:
                    log.warning("line extraction failed on scan %s (%d so far): %s: %s",
                                getattr(scan, "sequence", "?"), self.extract_errors,
                                type(exc).__name__, exc)
                continue
            dt = time.perf_counter() - t0
            step, track_dt = self._track(scan, lines) if self.track is not None else (None, None)
            with self._lock:
                self.scans += 1
                self.lines_total += len(lines)
                self._window_scans += 1
                self._window_times.append(dt)
                self._window_lines.append(len(lines))
                self._recent_times.append(dt)
                if track_dt is not None:
                    self._window_track_times.append(track_dt)
            stats = ScanStats(processing_s=dt, received=time.time(), n_lines=len(lines),
                              dropped=self.handoff.dropped, tracking=step)
            for r in self.runners:
                r.submit("publish", scan, lines, stats, block=self.lossless)
            self._handled += 1

    def _track(self, scan: Any, lines: list) -> tuple[Any, float | None]:
        """(the tracking step of ``scan``, its time in s); (None, None) when it raised."""
        t0 = time.perf_counter()
        try:
            step = self.track(scan, lines)
            ids = getattr(step, "track_ids", None)
            if ids is not None and len(ids) != len(lines):  # would fail every sink's message
                raise ValueError(f"{len(ids)} track ids for {len(lines)} lines")
        except Exception as exc:  # noqa: BLE001 - one bad scan must not stop the stream
            self.tracking_errors += 1
            if self.tracking_errors <= 3 or self.tracking_errors % 100 == 0:
                log.warning("tracking failed on scan %s (%d so far): %s: %s",
                            getattr(scan, "sequence", "?"), self.tracking_errors,
                            type(exc).__name__, exc)
            return None, None
        return step, time.perf_counter() - t0

    # -- status ------------------------------------------------------------------------

    def _broadcast(self, kind: str, payload: Any) -> None:
        if kind == "event":
            lvl = {"warn": logging.WARNING, "error": logging.ERROR}.get(payload.level, logging.INFO)
            log.log(lvl, "device: %s", payload.message)
        for r in self.runners:
            r.submit(kind, payload)

    def _warmup_event(self, level: str, message: str) -> None:
        # Logged by the warm-up itself; the sinks get it like a device event.
        for r in self.runners:
            r.submit("event", DeviceEvent("info", message, level=level))

    def _forward_events(self) -> None:
        try:
            events = self.source.poll_events()
        except Exception:  # noqa: BLE001
            events = []
        for ev in events:
            self._broadcast("event", ev)

    def status(self, reset_window: bool = True) -> dict[str, Any]:
        """The status dict (payloads.encode_status fields); the rates cover the time since the last call."""
        now = time.monotonic()
        with self._lock:
            times = np.asarray(self._window_times, dtype=float)
            lines = np.asarray(self._window_lines, dtype=float)
            track_times = np.asarray(self._window_track_times, dtype=float)
            elapsed = max(1e-9, now - self._window_start)
            n = self._window_scans
            if reset_window:
                self._window_times, self._window_lines = [], []
                self._window_track_times = []
                self._window_start, self._window_scans = now, 0
        try:
            dev = dict(self.source.counters())
        except Exception:  # noqa: BLE001
            dev = {}
        sink_drops = sum(r.counters.dropped for r in self.runners)
        return {
            "sensor": self.sensor,
            "method": self.method,
            # WSAC's kernel ("interpreted" until the compiled one is ready, then "compiled"), if known.
            "backend": getattr(self.extract, "backend", None),
            "stamp": time.time(),
            "uptime_s": round(time.time() - self.started_at, 3),
            "streaming": self.streaming,
            "scans": self.scans,
            "scans_per_s": round(n / elapsed, 3),
            "lines_per_scan": round(float(lines.mean()), 3) if lines.size else None,
            "processing_p50_s": float(np.percentile(times, 50)) if times.size else None,
            "processing_p99_s": float(np.percentile(times, 99)) if times.size else None,
            "dropped": self.handoff.dropped + int(dev.get("dropped", 0)),
            # Sequence numbers the source skipped: scans the device sent that never arrived.
            "missed": int(dev.get("missed", 0)),
            "sink_dropped": sink_drops,
            "extract_errors": self.extract_errors,
            **(self._tracking_status(track_times) if self.track is not None else {}),
            "crc_errors": int(dev.get("crc_errors", 0)),
            "resyncs": int(dev.get("resyncs", 0)),
            "reconnects": int(dev.get("reconnects", 0)),
            "sinks": {r.name: r.snapshot() for r in self.runners},
        }

    def _tracking_status(self, times: np.ndarray) -> dict[str, Any]:
        """The status fields of tracking (only while it is on)."""
        get = getattr(self.track, "counters", None)
        try:
            extra = dict(get()) if get else {}
        except Exception:  # noqa: BLE001
            extra = {}
        return {"tracking_p50_s": float(np.percentile(times, 50)) if times.size else None,
                "tracking_p99_s": float(np.percentile(times, 99)) if times.size else None,
                "tracking_errors": self.tracking_errors, **extra}

    def emit_status(self, log_line: bool = True) -> dict[str, Any]:
        st = self.status()
        self._last_status = st
        if log_line:
            log.info("%s", format_status(st))
        for r in self.runners:
            r.submit("status", st)
        return st


def format_status(st: dict[str, Any]) -> str:
    """The one-line status: ``scans/s, lines per scan, processing p50/p99, drops, errors``,
    the sinks' states and WSAC's kernel ("interpreted" until the compiled one is ready)."""
    def ms(x: float | None) -> str:
        return "-" if x is None else f"{1e3 * x:.2f}"
    lps = "-" if st["lines_per_scan"] is None else f"{st['lines_per_scan']:.1f}"
    sinks = " ".join(f"{k}={v['state']}" + _sink_losses(v) for k, v in st["sinks"].items())
    return (f"status {st['sensor']}: {st['scans_per_s']:.1f} scans/s, {lps} lines/scan, "
            f"processing p50 {ms(st['processing_p50_s'])} ms p99 {ms(st['processing_p99_s'])} ms, "
            + (f"tracking p50 {ms(st['tracking_p50_s'])} ms, " if "tracking_p50_s" in st else "")
            + (f"tracking errors {st['tracking_errors']}, " if st.get("tracking_errors") else "")
            + (f"poses {st['poses_received']} (malformed {st['poses_malformed']}, missing "
               f"{st['poses_missing']}), " if "poses_received" in st else "") +
            f"dropped {st['dropped']}, missed {st.get('missed', 0)}, crc errors {st['crc_errors']}, "
            f"resyncs {st['resyncs']}, "
            f"reconnects {st['reconnects']}" + (f", sinks {sinks}" if sinks else "")
            + (f", WSAC {st['backend']}" if st.get("backend") else ""))


def _sink_losses(counts: dict[str, Any]) -> str:
    """``(failed 3 of 10, dropped 2)`` for a sink that lost scans, else ``""``."""
    parts = []
    if counts.get("failed"):
        parts.append(f"failed {counts['failed']} of {counts['failed'] + counts['published']}")
    if counts.get("dropped"):
        parts.append(f"dropped {counts['dropped']}")
    return f"({', '.join(parts)})" if parts else ""


class ShutdownSignals:
    """SIGINT/SIGTERM set ``stop``; a second signal exits at once (status 128 + signal number).

    Use as a context manager around the run loop, on the main thread; the previous
    handlers are restored on exit.
    """

    def __init__(self, stop: threading.Event, on_force: Callable[[], None] | None = None) -> None:
        self.stop = stop
        self.on_force = on_force
        self.received: int | None = None
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, _frame: Any) -> None:
        if self.stop.is_set():
            if self.on_force:
                with contextlib.suppress(Exception):  # nothing may delay a forced exit
                    self.on_force()
            os._exit(128 + signum)
        self.received = signum
        log.info("received %s: shutting down (send it again to force exit)", signal.Signals(signum).name)
        self.stop.set()

    def __enter__(self) -> ShutdownSignals:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: Any) -> None:
        for sig, prev in self._previous.items():
            signal.signal(sig, prev)


class DeviceSource:
    """A :class:`ScanSource` over a :class:`driver.session.LMS2xx` (which has its own reader
    thread and reconnects by itself). ``session_kwargs`` go to ``LMS2xx`` unchanged."""

    #: The pipeline's worker reads the session's queue directly (see Pipeline.direct).
    direct = True

    #: LMS2xx session events -> (pipeline event kind, level).
    EVENT_KINDS = {"connected": ("info", "info"), "reconnected": ("reconnect", "info"),
                   "disconnected": ("lost", "warn"), "power_cycle": ("lost", "warn"),
                   "stalled": ("lost", "warn"), "reconnect_failed": ("error", "warn"),
                   "gave_up": ("error", "error"), "reset": ("reconnect", "info"),
                   "reset_failed": ("lost", "warn")}

    def __init__(self, port: str, baud: int = 38400, variant: str = "180/0.5", units: str = "mm",
                 **session_kwargs: Any) -> None:
        self.port, self.baud, self.variant, self.units = port, baud, variant, units
        self.session_kwargs = session_kwargs
        self.session = None
        self.exhausted = False
        #: The error that ended the session (it gave up reconnecting), if any.
        self.failure: BaseException | None = None
        self._events: deque[DeviceEvent] = deque(maxlen=256)
        self._final_stats = None  # the session's counters once it is closed

    def _on_event(self, ev: Any) -> None:
        kind, level = self.EVENT_KINDS.get(ev.kind, ("info", "info"))
        self._events.append(DeviceEvent(kind, ev.message, ev.time, level))

    def start(self) -> None:
        from driver.session import LMS2xx

        kwargs = {"queue_size": 8} | self.session_kwargs
        self.session = LMS2xx(self.port, baud=self.baud, variant=self.variant, units=self.units,
                              on_event=self._on_event, **kwargs)
        self.session.open()

    def read(self, timeout: float) -> Any | None:
        from driver.errors import DeviceTimeout, DriverError

        if self.session is None or self.exhausted:
            return None
        try:
            return self.session.read_scan(timeout)
        except DeviceTimeout:
            return None
        except DriverError as exc:  # closed, or gave up reconnecting
            self.failure = exc
            self.exhausted = True
            return None

    def stop(self) -> None:
        session = self.session
        if session is not None:
            session.close()  # stops streaming and returns the device to 9600 Bd
            self._final_stats = session.stats  # the last status still counts what it dropped
        self.session = None

    def counters(self) -> dict[str, int]:
        s = self.session
        st = s.stats if s is not None else self._final_stats
        if st is None:
            return {}
        return {"crc_errors": st.crc_errors, "resyncs": st.resyncs, "reconnects": st.reconnects,
                "dropped": st.dropped, "naks": st.naks, "timeouts": st.timeouts, "missed": st.missed}

    def poll_events(self) -> list[DeviceEvent]:
        out = []
        while self._events:
            out.append(self._events.popleft())
        return out
