"""Sinks: where the lines of every scan go (Zenoh, Rerun, a test's list, ...).

A sink implements :class:`Sink` — ``open()``, ``publish(scan, lines, stats)``,
``close()`` — and optionally ``status(status)`` and ``event(event)``. It
never runs on the reader's or the worker's thread: the pipeline puts each
sink behind a :class:`SinkRunner`, a thread fed by a small bounded queue that
drops its oldest item when full. So a sink that is slow or stalls loses
messages (counted) but never delays the others or the device.

Two kinds of failure, told apart by what the sink raises:

- a message that cannot be delivered (any exception from ``publish``,
  ``status`` or ``event``): that message is counted as failed, the sink stays
  open and gets the next one;
- a broken connection (:class:`SinkBroken`, or an :class:`OSError` such as
  a reset socket or a broken pipe, from a call; any exception from ``open``):
  the sink is closed and reopened after a backoff; what arrives meanwhile is
  counted as dropped.

Per sink the runner counts ``published`` (delivered), ``failed``, ``dropped``;
:func:`undelivered` names a sink that delivered nothing of a stream, which
``run`` and ``replay`` report as an error and exit status.
"""

from __future__ import annotations

import contextlib
import logging
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger("scanlines.sinks")


@dataclass(frozen=True)
class ScanStats:
    """Per-scan facts the worker measured. Seconds; ``received`` is time.time() of the hand-off.

    ``tracking``: the line map's step for this scan (`mapping.mapper.MapperStep`: each line's
    ``track_ids`` and the sensor's ``pose``), None when tracking is off.
    """

    processing_s: float
    received: float
    n_lines: int
    dropped: int = 0
    tracking: Any = None


@dataclass(frozen=True)
class DeviceEvent:
    """Something that happened to the device or the pipeline (reconnect, error, stream lost)."""

    kind: str          # "streaming", "lost", "reconnect", "error", "info", "stopped"
    message: str
    stamp: float = field(default_factory=time.time)
    level: str = "info"  # "info" | "warn" | "error"


class Sink:
    """Base class of sinks; ``name`` appears in logs and in the status message."""

    name = "sink"

    def open(self) -> None:
        """Acquire resources (sessions, files). May raise; the runner retries."""

    def publish(self, scan: Any, lines: list, stats: ScanStats) -> None:
        raise NotImplementedError

    def status(self, status: dict[str, Any]) -> None:
        """The periodic status (payloads.encode_status fields). Optional."""

    def event(self, event: DeviceEvent) -> None:
        """A device event. Optional."""

    def close(self) -> None:
        """Release everything; must not raise and should return promptly."""


class SinkBroken(RuntimeError):
    """Raised by a sink's ``publish`` / ``status`` / ``event`` when its connection is gone,
    not just the message: the runner closes the sink and reopens it with backoff."""


#: Exceptions from a call that mean the sink's connection (socket, pipe, file) is broken and
#: a reopen may help; anything else (ValueError, TypeError, a library's own error) is about
#: the one message and is only counted.
BROKEN = (SinkBroken, OSError)


class SinkOpenError(RuntimeError):
    """A sink could not be opened at start-up (exit status 2); names the sink."""

    exit_code = 2


@dataclass
class SinkCounters:
    """What one sink did with the scans it was given.

    ``published``: publish calls that returned (delivered); ``failed``: publish calls that
    raised (that scan is lost, the sink stays open); ``dropped``: scans it never got to
    (its queue was full, or it was closed waiting to reopen); ``errors``: every failed call
    (open, publish, status, event); ``reopens``: reopens after a broken connection.
    ``state``: new | open | failing (its last publish raised) | failed (broken, waiting to
    reopen) | stalled | closed | abandoned.
    """

    published: int = 0
    failed: int = 0
    dropped: int = 0
    errors: int = 0
    reopens: int = 0
    stalls: int = 0
    state: str = "new"
    last_error: str | None = None


def delivery_summary(sinks: dict[str, dict[str, Any]]) -> str:
    """Per sink what it delivered: ``zenoh delivered 227, failed 0, dropped 0; rerun ...``
    (``sinks`` as in the status: name -> :meth:`SinkRunner.snapshot`)."""
    return "; ".join(f"{name} delivered {c['published']}, failed {c['failed']}, dropped {c['dropped']}"
                     for name, c in sinks.items())


def undelivered(status: dict[str, Any]) -> list[str]:
    """One message per sink that delivered none of the scans the pipeline processed
    (``status`` as from ``Pipeline.status``: ``scans`` and ``sinks``). Empty when no scan
    was processed or every sink delivered at least one: a stream that reached nobody is
    an error, never a quiet "dropped 0"."""
    scans = int(status.get("scans") or 0)
    if scans == 0:
        return []
    out = []
    for name, c in status.get("sinks", {}).items():
        if c["published"] == 0:
            why = f"; last error: {c['last_error']}" if c.get("last_error") else ""
            out.append(f"sink {name} delivered none of {scans} scans ({c['failed']} failed, "
                       f"{c['dropped']} dropped{why})")
    return out


def report_delivery(prog: str, status: dict[str, Any]) -> int:
    """Print what each sink delivered (``prog: 227 scans processed; zenoh delivered 227, ...``)
    on stdout and an error line per sink that delivered none of them on stderr; return the
    exit status that follows: 1 if such a sink exists, else 0. ``status`` as from
    ``Pipeline.status``."""
    print(f"{prog}: {status['scans']} scans processed; {delivery_summary(status['sinks'])}",
          flush=True)
    failures = undelivered(status)
    for message in failures:
        print(f"{prog}: error: {message}", file=sys.stderr, flush=True)
    return 1 if failures else 0


class SinkRunner:
    """One sink on its own thread behind a bounded, oldest-dropping queue.

    Parameters
    ----------
    sink: the sink to drive.
    capacity: queued items at most; when full the oldest is dropped and counted.
    stall_after: seconds a single call may take before it is reported as a stall.
    retry_min, retry_max: backoff in seconds between reopen attempts after a failure.
    """

    def __init__(self, sink: Sink, *, capacity: int = 4, stall_after: float = 2.0,
                 retry_min: float = 0.2, retry_max: float = 5.0) -> None:
        self.sink = sink
        self.name = getattr(sink, "name", type(sink).__name__)
        self.capacity = capacity
        self.stall_after = stall_after
        self.retry_min = retry_min
        self.retry_max = retry_max
        self.counters = SinkCounters()
        self._queue: deque = deque()
        self._cond = threading.Condition()
        self._stopping = False
        self._busy_since: float | None = None
        self._busy_what = ""
        self._stall_reported = False
        self._opened = False
        self._thread = threading.Thread(target=self._run, name=f"sink-{self.name}", daemon=True)

    # -- producer side (the worker; never blocks) ----------------------------------

    def start(self, open_first: bool = False) -> None:
        """Start the thread; with ``open_first`` open the sink here first and let its error
        propagate (a misconfiguration at start-up is an error; later failures are retried)."""
        if open_first:
            try:
                self.sink.open()
            except Exception as exc:
                with contextlib.suppress(Exception):
                    self.sink.close()
                raise SinkOpenError(f"{self.name}: cannot open: {type(exc).__name__}: {exc}") from exc
            self._opened = True
            self.counters.state = "open"
        self._thread.start()

    def submit(self, kind: str, *payload: Any, block: bool = False) -> None:
        """Queue an item for the sink. ``block`` (lossless replays only): wait for room
        instead of dropping the oldest scan."""
        with self._cond:
            if self._stopping:
                return
            if kind == "publish":
                # Only publish items count against the capacity; status and events are few.
                pending = sum(1 for k, _ in self._queue if k == "publish")
                while block and pending >= self.capacity and not self._stopping:
                    self._cond.wait(0.1)
                    pending = sum(1 for k, _ in self._queue if k == "publish")
                if pending >= self.capacity:
                    for i, (k, _) in enumerate(self._queue):
                        if k == "publish":
                            del self._queue[i]
                            break
                    self.counters.dropped += 1
            elif len(self._queue) >= 4 * self.capacity + 16:
                self._queue.popleft()
            self._queue.append((kind, payload))
            self._cond.notify_all()

    def check_stall(self, now: float | None = None) -> float | None:
        """Seconds the current call has been running if it is over ``stall_after``, else None.
        Logs a warning the first time a given call is seen stalled."""
        since = self._busy_since
        if since is None:
            return None
        busy = (time.monotonic() if now is None else now) - since
        if busy < self.stall_after:
            return None
        if not self._stall_reported:
            self._stall_reported = True
            self.counters.stalls += 1
            self.counters.state = "stalled"
            log.warning("sink %s: %s stalled for %.1f s; its queue drops the oldest until it returns",
                        self.name, self._busy_what, busy)
        return busy

    def snapshot(self) -> dict[str, Any]:
        c = self.counters
        return {"published": c.published, "failed": c.failed, "dropped": c.dropped,
                "errors": c.errors, "reopens": c.reopens, "stalls": c.stalls, "state": c.state,
                "last_error": c.last_error}

    @property
    def stopping(self) -> bool:
        """True once :meth:`request_stop` (or :meth:`stop`) was called: nothing more is queued."""
        return self._stopping

    def request_stop(self) -> None:
        """Ask the thread to deliver what is queued (at most ``capacity`` scans), close the sink
        and finish, without waiting for it; later submits are ignored. Lets several runners
        close in parallel: ask them all, then :meth:`stop` each."""
        with self._cond:
            self._stopping = True
            self._cond.notify()

    def stop(self, timeout: float = 3.0) -> bool:
        """:meth:`request_stop`, then wait for the thread; True if it finished (the sink closed)
        within ``timeout``, else the sink is abandoned (its thread still blocked in a call)."""
        self.request_stop()
        if self._thread.is_alive():
            self._thread.join(timeout)
        if self._thread.is_alive():
            self.counters.state = "abandoned"
            log.warning("sink %s did not close within %.1f s; abandoned", self.name, timeout)
            return False
        return True

    # -- the sink's thread ----------------------------------------------------------

    def _call(self, what: str, fn, *args) -> None:
        self._busy_what = what
        self._stall_reported = False
        self._busy_since = time.monotonic()
        try:
            fn(*args)
        finally:
            self._busy_since = None

    def _message_failed(self, kind: str, exc: BaseException) -> None:
        """A call raised for this message only: count it, keep the sink open."""
        c = self.counters
        c.errors += 1
        c.last_error = f"{type(exc).__name__}: {exc}"
        if kind == "publish":
            c.failed += 1
            c.state = "failing"
            n = c.failed
        else:
            n = c.errors
        if n <= 3 or n % 100 == 0:
            log.warning("sink %s: %s failed (%s); %d so far, the sink stays open",
                        self.name, kind, c.last_error, n)

    def _broken(self, what: str, exc: BaseException) -> None:
        """The sink cannot go on (its open failed or its connection broke): close it; it is
        reopened after a backoff."""
        c = self.counters
        c.errors += 1
        c.state = "failed"
        c.last_error = f"{type(exc).__name__}: {exc}"
        log.warning("sink %s: %s failed (%s); retrying", self.name, what, c.last_error)
        self._opened = False
        try:
            self._call("close", self.sink.close)
        except Exception as close_exc:  # noqa: BLE001 - reported, the sink is being reset anyway
            log.debug("sink %s: close after failure raised %r", self.name, close_exc)

    def _open_joinable(self) -> None:
        """``sink.open()`` on a short-lived non-daemon thread, waited for here.

        Why: Zenoh (pyo3) starts its callback thread with the daemon flag of the thread that
        opens the session. Opened on this (daemon) runner thread, that callback thread is
        not waited for at interpreter exit; woken by the session's close while the
        interpreter finalises, it dies inside Rust and the process aborts ("FATAL:
        exception not rethrown", exit status 134). Opened on a non-daemon thread, it is
        one the interpreter joins at exit, as after the first open on the main thread."""
        failure: list[BaseException] = []

        def target() -> None:
            try:
                self.sink.open()
            except BaseException as exc:  # noqa: BLE001 - re-raised on the runner thread
                failure.append(exc)

        opener = threading.Thread(target=target, name=f"sink-{self.name}-open", daemon=False)
        opener.start()
        opener.join()
        if failure:
            raise failure[0]

    def _ensure_open(self, backoff: list[float]) -> bool:
        if self._opened:
            return True
        if self._stopping:
            return False  # never (re)open while shutting down: a reopen would race the exit
        now = time.monotonic()
        if now < backoff[1]:
            return False
        try:
            self._call("open", self._open_joinable)
        except Exception as exc:  # noqa: BLE001 - any sink error is reported and retried
            self._broken("open", exc)
            backoff[0] = min(self.retry_max, max(self.retry_min, backoff[0] * 2))
            backoff[1] = time.monotonic() + backoff[0]
            return False
        if self.counters.state != "new":
            self.counters.reopens += 1
            log.info("sink %s: reopened", self.name)
        self._opened = True
        self.counters.state = "open"
        backoff[0] = self.retry_min / 2
        return True

    def _run(self) -> None:
        backoff = [self.retry_min / 2, 0.0]  # [current delay, next attempt monotonic]
        while True:
            with self._cond:
                while not self._queue and not self._stopping:
                    wait = None if self._opened else max(0.01, backoff[1] - time.monotonic())
                    self._cond.wait(wait if wait is not None else 1.0)
                    if not self._opened and time.monotonic() >= backoff[1]:
                        break
                if self._stopping and not self._queue:
                    break
                item = self._queue.popleft() if self._queue else None
                self._cond.notify_all()  # room for a blocked (lossless) producer
            if not self._ensure_open(backoff):
                if item is not None and item[0] == "publish":
                    self.counters.dropped += 1  # a closed sink keeps only the newest data
                continue
            if item is None:
                continue
            kind, payload = item
            try:
                if kind == "publish":
                    self._call("publish", self.sink.publish, *payload)
                    self.counters.published += 1
                elif kind == "status":
                    self._call("status", self.sink.status, *payload)
                elif kind == "event":
                    self._call("event", self.sink.event, *payload)
                state = self.counters.state
                if state == "stalled" or (state == "failing" and kind == "publish"):
                    self.counters.state = "open"
            except BROKEN as exc:
                self._broken(kind, exc)
                backoff[1] = time.monotonic() + max(self.retry_min, backoff[0])
            except Exception as exc:  # noqa: BLE001 - one message, not the sink
                self._message_failed(kind, exc)
        if self._opened:
            try:
                self._call("close", self.sink.close)
            except Exception as exc:  # noqa: BLE001
                log.warning("sink %s: close raised %s: %s", self.name, type(exc).__name__, exc)
        self._opened = False
        self.counters.state = "closed"
