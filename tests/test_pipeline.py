"""The pipeline with a synthetic source and test sinks (no device, no network)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest

from service.pipeline import LatestScan, Pipeline, format_status
from service.sinks import DeviceEvent, Sink, SinkRunner
from tests._helpers import wait_until

pytestmark = pytest.mark.timeout(30)


@dataclass
class FakeScan:
    """Scan-like (the fields the pipeline and sinks read)."""

    sequence: int
    timestamp: float
    ranges: np.ndarray
    angles: np.ndarray
    reasons: np.ndarray | None = None
    partial: bool = False


def make_scan(seq: int) -> FakeScan:
    angles = np.linspace(0, np.pi, 181)
    return FakeScan(seq, time.time(), np.full(181, 2.0), angles, np.zeros(181, np.uint16))


class ListSource:
    """Emits ``n`` scans, ``interval`` seconds apart, then is exhausted.

    ``ready(k)``, if given, holds scan ``k`` back until it is true (e.g. "the sink has scan
    k - 1"): a source paced by what the pipeline has consumed, so that a test of what
    arrives does not depend on how fast a loaded machine runs the pipeline's threads.
    """

    def __init__(self, n: int, interval: float = 0.0, events=(),
                 ready: Callable[[int], bool] | None = None) -> None:
        self.n, self.interval = n, interval
        self.ready = ready
        self.sent = 0
        self.exhausted = False
        self.stopped = threading.Event()
        self._events = list(events)
        self._next = 0.0

    def start(self) -> None:
        self._next = time.monotonic()

    def read(self, timeout: float):
        if self.sent >= self.n:
            self.exhausted = True
            return None
        if self.ready is not None and not wait_until(lambda: self.ready(self.sent), timeout):
            return None
        delay = self._next - time.monotonic()
        if delay > timeout:
            time.sleep(timeout)
            return None
        if delay > 0:
            time.sleep(delay)
        self._next += self.interval
        self.sent += 1
        return make_scan(self.sent - 1)

    def stop(self) -> None:
        self.stopped.set()

    def counters(self) -> dict[str, int]:
        return {"crc_errors": 3, "resyncs": 2, "reconnects": 1}

    def poll_events(self) -> list[DeviceEvent]:
        ev, self._events = self._events, []
        return ev


def received(sink: RecordingSink) -> Callable[[int], bool]:
    """``ready`` for a :class:`ListSource` paced by ``sink``: scan k once the sink has k - 1."""
    return lambda k: len(sink.seqs) >= k


class RecordingSink(Sink):
    def __init__(self, name: str = "rec") -> None:
        self.name = name
        self.seqs: list[int] = []
        self.events: list[DeviceEvent] = []
        self.statuses: list[dict] = []
        self.opened = 0
        self.closed = 0
        self.got = threading.Event()

    def open(self) -> None:
        self.opened += 1

    def publish(self, scan, lines, stats) -> None:
        self.seqs.append(scan.sequence)
        self.got.set()

    def status(self, status) -> None:
        self.statuses.append(status)

    def event(self, event) -> None:
        self.events.append(event)

    def close(self) -> None:
        self.closed += 1


class StallingSink(RecordingSink):
    """Blocks in publish until released."""

    def __init__(self) -> None:
        super().__init__("stall")
        self.release = threading.Event()
        self.entered = threading.Event()

    def publish(self, scan, lines, stats) -> None:
        self.entered.set()
        self.release.wait(20)
        super().publish(scan, lines, stats)


class FlakySink(RecordingSink):
    """Raises on the first ``fail_publishes`` publishes and on the first ``fail_opens`` opens."""

    def __init__(self, fail_opens: int = 0, fail_publishes: int = 0) -> None:
        super().__init__("flaky")
        self.fail_opens, self.fail_publishes = fail_opens, fail_publishes

    def open(self) -> None:
        super().open()
        if self.opened <= self.fail_opens:
            raise ConnectionError("peer not there yet")

    def publish(self, scan, lines, stats) -> None:
        if self.fail_publishes > 0:
            self.fail_publishes -= 1
            raise OSError("broken pipe")
        super().publish(scan, lines, stats)


def lines_of(scan):
    return [scan.sequence]  # a stand-in "line list": one item per scan


def run_to_end(pipe: Pipeline, timeout: float = 10.0) -> None:
    stop = threading.Event()
    t = threading.Thread(target=pipe.run, args=(stop, 0.3), daemon=True)
    pipe.start()
    t.start()
    t.join(timeout)
    stop.set()
    t.join(1)
    assert pipe.stop(sink_timeout=2.0)


def test_latest_scan_keeps_newest_and_counts_drops():
    slot = LatestScan()
    for i in range(5):
        slot.put(i)
    assert slot.get(0.01) == 4
    assert slot.dropped == 4
    assert slot.get(0.01) is None


def test_every_scan_reaches_the_sink_when_nothing_is_slow():
    sink = RecordingSink()
    src = ListSource(30, ready=received(sink))
    pipe = Pipeline(src, [sink], extract=lines_of)
    run_to_end(pipe)
    assert sink.seqs == list(range(30))
    assert pipe.handoff.dropped == 0
    assert src.stopped.is_set()
    assert sink.opened == 1 and sink.closed == 1
    assert [e.kind for e in sink.events][:1] == ["streaming"]
    assert sink.events[-1].kind == "stopped"
    assert sink.statuses[-1]["scans"] == 30


def test_slow_extraction_drops_old_scans_and_counts_them():
    busy = threading.Event()
    # The rest come in while the worker is busy with the first; it is busy until the last.
    src = ListSource(40, ready=lambda k: k == 0 or busy.is_set())

    def slow(scan):
        busy.set()
        assert wait_until(lambda: src.exhausted, 10)
        return [scan.sequence]

    sink = RecordingSink()
    pipe = Pipeline(src, [sink], extract=slow)
    run_to_end(pipe)
    st = pipe.status()
    assert pipe.handoff.dropped > 0
    assert len(sink.seqs) + pipe.handoff.dropped == 40
    assert st["dropped"] == pipe.handoff.dropped
    assert sink.seqs == [0, 39]  # the newest waiting replaces the others; the last is processed


def test_a_stalling_sink_blocks_neither_the_others_nor_the_reader():
    good, stall = RecordingSink("good"), StallingSink()
    src = ListSource(60, ready=received(good))  # paced by the good sink, never the stalled one
    pipe = Pipeline(src, [good, stall], extract=lines_of, sink_capacity=4, sink_stall_after=0.1)
    stop = threading.Event()
    pipe.start()
    runner = threading.Thread(target=pipe.run, args=(stop, 10.0), daemon=True)
    runner.start()
    assert wait_until(lambda: len(good.seqs) == 60, 20)
    assert stall.entered.is_set()
    stalled_runner = pipe.runners[1]
    assert wait_until(lambda: stalled_runner.counters.stalls == 1, 10)
    assert stalled_runner.counters.state == "stalled"
    assert pipe.handoff.dropped == 0
    # bounded: 1 in the stalled call + at most `capacity` queued, the rest dropped
    assert stalled_runner.counters.dropped >= 60 - 1 - 4
    stall.release.set()
    assert wait_until(lambda: len(stall.seqs) >= 2)
    stop.set()
    runner.join(2)
    assert pipe.stop(sink_timeout=2.0)
    assert stall.seqs[-1] == 59  # after the stall it catches up with the newest data


def test_an_abandoned_sink_does_not_hold_up_shutdown():
    src = ListSource(5)
    stall = StallingSink()
    pipe = Pipeline(src, [stall], extract=lines_of)
    pipe.start()
    assert stall.entered.wait(5)
    t0 = time.monotonic()
    assert pipe.stop(sink_timeout=0.3) is False
    assert time.monotonic() - t0 < 15.0  # did not wait for the sink (it blocks for 20 s)
    assert pipe.runners[0].counters.state == "abandoned"
    stall.release.set()


def test_a_raising_sink_is_reported_and_retried(caplog):
    flaky, good = FlakySink(fail_opens=2, fail_publishes=2), RecordingSink("good")
    # Paced by the good sink; after the first 10 (which meet the flaky one failing to open)
    # each scan waits for the flaky sink to be open again, so its publishes fail and recover.
    src = ListSource(30, ready=lambda k: received(good)(k) and (k < 10 or flaky_state() == "open"))
    pipe = Pipeline(src, [flaky, good], extract=lines_of)

    def flaky_state() -> str:
        return pipe.runners[0].counters.state

    for r in pipe.runners:
        r.retry_min, r.retry_max = 0.01, 0.05
    with caplog.at_level("WARNING", logger="scanlines.sinks"):
        run_to_end(pipe)
    c = pipe.runners[0].counters
    assert c.errors == 4                       # 2 failed opens + 2 failed publishes
    assert flaky.opened >= 4                   # reopened after each failure
    assert flaky.seqs and flaky.seqs[-1] == 29  # recovered and got the newest scans
    assert good.seqs == list(range(30))        # the other sink never noticed
    assert "sink flaky: open failed (ConnectionError: peer not there yet); retrying" in caplog.text
    assert "publish failed (OSError: broken pipe)" in caplog.text


def test_source_events_and_lost_stream_reach_the_sinks():
    sink = RecordingSink()
    src = ListSource(3, events=[DeviceEvent("reconnect", "port reopened", level="warn")],
                     ready=received(sink))
    src.read_orig = src.read

    def read_forever(timeout):  # a device that goes quiet but is not finished
        scan = src.read_orig(timeout)
        src.exhausted = False
        if scan is None:
            time.sleep(timeout)
        return scan

    src.read = read_forever
    pipe = Pipeline(src, [sink], extract=lines_of, lost_after=0.05)
    pipe.start()
    assert wait_until(lambda: any(e.kind == "lost" for e in sink.events))
    pipe.stop()
    kinds = [e.kind for e in sink.events]
    assert kinds.index("streaming") < kinds.index("lost")
    assert "reconnect" in kinds and kinds[-1] == "stopped"
    assert sink.seqs == [0, 1, 2]


def test_status_line_has_every_figure():
    sink = RecordingSink()
    src = ListSource(20, ready=received(sink))  # nothing to drop: dropped 0 is what it shows
    pipe = Pipeline(src, [sink], extract=lines_of, sensor="front")
    run_to_end(pipe)
    text = format_status(sink.statuses[-1] | {"scans_per_s": 37.5, "lines_per_scan": 4.0})
    for part in ("status front:", "37.5 scans/s", "4.0 lines/scan", "processing p50", "p99",
                 "dropped 0", "crc errors 3", "resyncs 2", "reconnects 1"):
        assert part in text
    assert "WSAC" not in text  # an extractor without a kernel to report
    assert format_status(sink.statuses[-1] | {"backend": "interpreted"}).endswith(", WSAC interpreted")


def test_extraction_errors_are_counted_not_fatal():
    sink = RecordingSink()
    # Scan k once scan k - 1 is through: published, or counted as an extraction error.
    src = ListSource(10, ready=lambda k: len(sink.seqs) + pipe.extract_errors >= k)

    def sometimes(scan):
        if scan.sequence % 2:
            raise ValueError("bad scan")
        return []

    pipe = Pipeline(src, [sink], extract=sometimes)
    run_to_end(pipe)
    assert pipe.extract_errors == 5
    assert sink.seqs == [0, 2, 4, 6, 8]


def test_runner_submit_never_blocks_and_bounds_the_queue():
    stall = StallingSink()
    r = SinkRunner(stall, capacity=3)
    r.start()
    t0 = time.perf_counter()
    for i in range(1000):
        r.submit("publish", make_scan(i), [], None)
    assert time.perf_counter() - t0 < 10  # a blocking submit would wait out the 20 s stall
    assert sum(1 for k, _ in r._queue if k == "publish") <= 3
    stall.release.set()
    assert r.stop(2.0)


def test_replay_source_keeps_the_recorded_timing_or_runs_lossless_at_max_speed():
    from service.commands.replay import ReplaySource, parse_speed

    def scans():
        return [FakeScan(i, 100.0 + 0.1 * i, np.full(181, 2.0), np.linspace(0, np.pi, 181))
                for i in range(6)]

    timed = RecordingSink("timed")
    t0 = time.monotonic()
    run_to_end(Pipeline(ReplaySource(scans(), speed=parse_speed("recorded")), [timed],
                        extract=lines_of, lost_after=float("inf")))
    assert time.monotonic() - t0 >= 0.45  # 5 gaps of 0.1 s
    assert timed.seqs == list(range(6))

    def slow(scan):
        time.sleep(0.01)
        return [scan.sequence]

    fast = RecordingSink("fast")
    src = ReplaySource(scans() * 10, speed=parse_speed("max"), limit=40)
    pipe = Pipeline(src, [fast], extract=slow, lossless=src.lossless, lost_after=float("inf"))
    run_to_end(pipe)
    assert len(fast.seqs) == 40 and pipe.handoff.dropped == 0  # nothing dropped though slow
    assert pipe.runners[0].counters.dropped == 0
    with pytest.raises(ValueError, match="--speed: invalid value 'fast'; accepted: recorded, max"):
        parse_speed("fast")
    assert parse_speed("2") == 2.0


SIGNAL_SCRIPT = r"""
import threading, time
from service.pipeline import ShutdownSignals
stop = threading.Event()
with ShutdownSignals(stop):
    print("ready", flush=True)
    stop.wait(30)
    print("stopping", flush=True)
    time.sleep(30)  # a shutdown that hangs
"""


def test_first_signal_stops_cleanly_second_forces_exit():
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-c", SIGNAL_SCRIPT], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        proc.send_signal(signal.SIGTERM)
        assert proc.stdout.readline().strip() == "stopping"  # the first one only asked to stop
        proc.send_signal(signal.SIGINT)
        assert proc.wait(15) == 128 + signal.SIGINT  # not after the hung shutdown's 30 s
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_direct_source_keeps_the_newest_and_counts_what_it_skips():
    src = ListSource(40, interval=0.0)
    src.direct = True  # as the driver session: the worker reads the source's own queue

    def slow(scan):
        time.sleep(0.01)
        return [scan.sequence]

    sink = RecordingSink()
    pipe = Pipeline(src, [sink], extract=slow)
    assert pipe.direct
    run_to_end(pipe)
    assert not pipe._pump.is_alive() and pipe._pump.ident is None  # no pump thread
    assert pipe.handoff.dropped > 0
    assert len(sink.seqs) + pipe.handoff.dropped == 40
    assert sink.seqs == sorted(sink.seqs)
    assert src.stopped.is_set()


def test_every_session_event_kind_has_a_pipeline_meaning():
    import re
    from pathlib import Path

    from driver.session import SessionEvent
    from service.pipeline import DeviceSource

    source = Path(__file__).resolve().parent.parent.joinpath("driver", "session.py").read_text()
    emitted = set(re.findall(r'(?:_emit|_signal_lost)\("([a-z_]+)"', source))
    assert emitted <= set(SessionEvent.KINDS)
    assert set(SessionEvent.KINDS) <= set(DeviceSource.EVENT_KINDS)
