"""WSAC's compiled backend prepared in a child process while the pipeline streams on the interpreted kernel.

The child is a real ``python -m service.warmup`` filling a fresh ``NUMBA_CACHE_DIR``; the
scans are the driver's own (``driver.scan.decode_scan``: read-only arrays, as live).
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time

import numpy as np
import pytest

from driver.messages import MeasuredValues
from driver.scan import DeviceConfig, decode_scan, encode_values
from service.pipeline import Pipeline
from service.sinks import Sink
from service.warmup import FAIL_ENV, LineExtractor, NumbaWarmup
from tests._helpers import REPO, wait_until

pytestmark = pytest.mark.timeout(60)

CONFIG = DeviceConfig(variant="180/0.5")


def device_scan(seq: int):
    """A scan as the driver decodes it: a 4 m x 3 m room, 1 cm noise, read-only arrays."""
    angles = CONFIG.variant.angles()
    with np.errstate(divide="ignore"):
        ranges = np.minimum(np.abs(2.0 / np.cos(angles)), np.abs(3.0 / np.sin(angles)))
    ranges = ranges + np.random.default_rng(seq).normal(0.0, 0.01, angles.size)
    return decode_scan(MeasuredValues(encode_values(ranges, CONFIG)), CONFIG, time.time(), seq)


class PacedSource:
    """Driver-like scans every ``interval`` s until ``until`` is set, then ``tail`` more."""

    def __init__(self, until: threading.Event, interval: float = 0.02, tail: int = 30) -> None:
        self.until, self.interval, self.tail = until, interval, tail
        self.sent = 0
        self.exhausted = False
        self._last = 0.0
        self._stop = threading.Event()

    def start(self) -> None:
        self._last = time.monotonic()

    def read(self, timeout: float):
        if self.until.is_set():
            self.tail -= 1
            if self.tail < 0:
                self.exhausted = True
                return None
        if self._stop.wait(max(0.0, min(timeout, self._last + self.interval - time.monotonic()))):
            return None
        self._last = time.monotonic()
        self.sent += 1
        return device_scan(self.sent - 1)

    def stop(self) -> None:
        self._stop.set()

    def counters(self) -> dict[str, int]:
        return {}

    def poll_events(self) -> list:
        return []


class BackendSink(Sink):
    """Records, per published scan, the extractor's backend at that moment, and the events."""

    name = "rec"

    def __init__(self, extractor: LineExtractor) -> None:
        self.extractor = extractor
        self.published: list[tuple[int, str]] = []
        self.events: list = []

    def publish(self, scan, lines, stats) -> None:
        self.published.append((scan.sequence, self.extractor.backend))

    def event(self, event) -> None:
        self.events.append((len(self.published), event))


def run_until_done(pipe: Pipeline, warmup: NumbaWarmup, timeout: float) -> None:
    stop = threading.Event()
    runner = threading.Thread(target=pipe.run, args=(stop, 0.5), daemon=True)
    pipe.start()
    runner.start()
    try:
        assert warmup.done.wait(timeout), "the warm-up decided nothing in time"
        runner.join(10.0)  # the source ends a few scans after the decision
        assert not runner.is_alive()
    finally:
        stop.set()
        assert pipe.stop(sink_timeout=2.0)


@pytest.fixture(scope="module")
def numba_cache(tmp_path_factory):
    pytest.importorskip("numba")
    return tmp_path_factory.mktemp("numba-cache")


@pytest.mark.slow
@pytest.mark.timeout(150)  # a cold compile: ~25 s alone on 2 cores, more when they are shared
def test_warmup_fills_a_fresh_cache_and_the_pipeline_switches_to_numba(tmp_path, monkeypatch):
    pytest.importorskip("numba")
    # For this process too: if numba is not imported yet, its kernels load from this cache.
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    extractor = LineExtractor("wsac", backend="interpreted")
    warmup = NumbaWarmup(extractor, child_env={"NUMBA_CACHE_DIR": str(tmp_path)})
    signatures: dict[str, int] = {}

    def count_signatures() -> dict[str, int]:
        kernels = sys.modules["mapping._wsac_numba"]
        return {name: len(getattr(kernels, name).signatures) for name in ("valid_readings", "wsac_kernel")}

    class Snapshot(BackendSink):
        def event(self, event) -> None:
            if "compiled kernel" in event.message:
                signatures.update(count_signatures())
            super().event(event)

    sink = Snapshot(extractor)
    pipe = Pipeline(PacedSource(warmup.done, tail=40), [sink], extract=extractor, lossless=True,
                    lost_after=float("inf"), warmup=warmup)
    run_until_done(pipe, warmup, timeout=120.0)

    assert warmup.outcome == "compiled", warmup.reason
    assert extractor.backend == "compiled"
    assert pipe.status()["backend"] == "compiled"
    cached = {p.name.split(".")[1].rsplit("-", 1)[0] for p in tmp_path.rglob("*.nbi")}
    assert {"valid_readings", "wsac_kernel"} <= cached, cached
    assert any(p.suffix == ".nbc" for p in tmp_path.rglob("*"))
    # It kept publishing on numpy while the child compiled, then on numba; nothing lost.
    backends = [b for _, b in sink.published]
    assert backends.count("interpreted") >= 100 and backends.count("compiled") >= 30  # ~1000 during a compile
    assert backends == sorted(backends, key=lambda b: b == "compiled")  # numpy..., then numba...
    assert [s for s, _ in sink.published] == list(range(len(sink.published)))
    switched = [e for _, e in sink.events if "compiled kernel" in e.message]
    assert len(switched) == 1 and switched[0].level == "info"
    # The warm-up covered every type the live path passes (the driver's read-only arrays
    # included): once switched, no scan made numba compile on the worker (a stall, drops).
    assert signatures and count_signatures() == signatures


def test_a_failing_child_keeps_numpy_and_logs_why(caplog):
    caplog.set_level(logging.INFO, logger="scanlines")
    extractor = LineExtractor("wsac", backend="interpreted")
    warmup = NumbaWarmup(extractor, child_env={FAIL_ENV: "1"})
    sink = BackendSink(extractor)
    pipe = Pipeline(PacedSource(warmup.done, tail=10), [sink], extract=extractor, lossless=True,
                    lost_after=float("inf"), warmup=warmup)
    run_until_done(pipe, warmup, timeout=30.0)

    assert warmup.outcome == "interpreted" and extractor.backend == "interpreted"
    assert FAIL_ENV in warmup.reason and "exit status 4" in warmup.reason
    why = [r.getMessage() for r in caplog.records if "staying on the interpreted kernel" in r.getMessage()]
    assert len(why) == 1 and FAIL_ENV in why[0], why
    assert not any("compiling the numba kernels" in r.getMessage() for r in caplog.records)
    assert [e.level for _, e in sink.events if "interpreted kernel" in e.message] == ["warn"]
    assert len(sink.published) >= 10 and {b for _, b in sink.published} == {"interpreted"}


def test_stopping_the_pipeline_kills_a_compiling_child(tmp_path):
    """A daemon stopped during a cold compile leaves no child behind and does not switch."""
    pytest.importorskip("numba")
    extractor = LineExtractor("wsac", backend="interpreted")
    warmup = NumbaWarmup(extractor, child_env={"NUMBA_CACHE_DIR": str(tmp_path)})
    pipe = Pipeline(PacedSource(threading.Event()), [BackendSink(extractor)], extract=extractor,
                    warmup=warmup)
    pipe.start()
    proc = warmup._proc
    assert proc is not None and proc.poll() is None
    assert pipe.stop(sink_timeout=2.0)
    assert proc.wait(5.0) != 0
    assert warmup.done.wait(5.0) and warmup.outcome == "interpreted" and extractor.backend == "interpreted"


def test_a_numba_failure_on_a_live_scan_redoes_it_on_numpy_and_stays_there(monkeypatch, caplog):
    numba_kernels = pytest.importorskip("mapping._wsac_numba")

    def broken(*args):
        raise RuntimeError("no compiler here")

    monkeypatch.setattr(numba_kernels, "valid_readings", broken)
    extractor = LineExtractor("wsac", backend="compiled")
    scan = device_scan(3)
    lines = extractor(scan)
    assert extractor.backend == "interpreted"
    assert [ln.indices.tolist() for ln in lines] == \
        [ln.indices.tolist() for ln in LineExtractor("wsac", backend="interpreted")(scan)]
    assert len(lines) >= 3  # the room's walls
    assert any("back to the interpreted one" in r.getMessage() and "no compiler here" in r.getMessage()
               for r in caplog.records)


class QueueSource(PacedSource):
    """A source with its own queue, as the driver session (``direct``): the test puts scans in."""

    direct = True

    def __init__(self) -> None:
        super().__init__(threading.Event())
        self.queue: list = []
        self.backend_at_start: str | None = None
        self.on_start = None

    def start(self) -> None:
        if self.on_start is not None:
            self.on_start()

    def read(self, timeout: float):
        if self.queue:
            return self.queue.pop(0)
        self._stop.wait(min(timeout, 0.01))
        return None


def held_at_scan_0():
    """An extractor that holds the worker on scan 0 until ``release`` is set (``held`` says
    it is waiting there); every scan has no lines."""
    held, release = threading.Event(), threading.Event()

    def extract(scan):
        if scan.sequence == 0:
            held.set()
            assert release.wait(10.0)
        return []

    return extract, held, release

def test_a_worker_held_up_for_a_few_scans_catches_up_without_dropping():
    """Loading kernels (or any busy moment) holds the worker for a few scan periods: the scans
    waiting in the source's queue meanwhile are all processed, in order, none dropped."""
    extract, held, release = held_at_scan_0()

    src = QueueSource()
    sink = BackendSink(LineExtractor("wsac"))
    pipe = Pipeline(src, [sink], extract=extract, lost_after=float("inf"))
    assert pipe.direct
    src.queue.append(device_scan(0))
    pipe.start()
    try:
        assert held.wait(10.0)
        src.queue.extend(device_scan(i) for i in range(1, 6))  # five arrive while it is held
        release.set()
        assert wait_until(lambda: len(sink.published) == 6, 10.0), sink.published
    finally:
        release.set()
        assert pipe.stop(sink_timeout=2.0)
    assert [s for s, _ in sink.published] == list(range(6))
    assert pipe.handoff.dropped == 0 and pipe.status()["dropped"] == 0


def test_a_backlog_beyond_its_bound_drops_the_oldest_and_counts_them():
    extract, held, release = held_at_scan_0()

    src = QueueSource()
    sink = BackendSink(LineExtractor("wsac"))
    pipe = Pipeline(src, [sink], extract=extract, lost_after=float("inf"), backlog=3)
    src.queue.append(device_scan(0))
    pipe.start()
    try:
        assert held.wait(10.0)
        src.queue.extend(device_scan(i) for i in range(1, 8))
        release.set()
        assert wait_until(lambda: sink.published and sink.published[-1][0] == 7, 10.0), sink.published
    finally:
        release.set()
        assert pipe.stop(sink_timeout=2.0)
    assert [s for s, _ in sink.published] == [0, 5, 6, 7]
    assert pipe.handoff.dropped == 4 and pipe.status()["dropped"] == 4


@pytest.fixture(scope="module")
def warm_cache() -> dict[str, str]:
    """numba's cache, as this process uses it, filled by a real ``python -m service.warmup``
    (a cold compile the first time: tens of seconds). Returns the child environment to use."""
    pytest.importorskip("numba")
    import subprocess

    from numba.core import config as numba_config

    env = {"NUMBA_CACHE_DIR": numba_config.CACHE_DIR} if numba_config.CACHE_DIR else {}
    proc = subprocess.run([sys.executable, "-m", "service.warmup"], env=os.environ | env,
                          cwd=REPO, capture_output=True, text=True, timeout=280)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return env


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_with_a_warm_cache_the_kernels_are_loaded_before_the_source_starts(warm_cache, caplog):
    caplog.set_level(logging.INFO, logger="scanlines")
    extractor = LineExtractor("wsac", backend="interpreted")
    warmup = NumbaWarmup(extractor, child_env=warm_cache)
    src = QueueSource()
    at_start: list = []
    src.on_start = lambda: at_start.append((extractor.backend, getattr(warmup, "cached", None)))
    sink = BackendSink(extractor)
    pipe = Pipeline(src, [sink], extract=extractor, lost_after=float("inf"), warmup=warmup,
                    warmup_wait=120.0)
    pipe.start()
    try:
        src.queue.extend(device_scan(i) for i in range(3))
        assert wait_until(lambda: len(sink.published) == 3, 20.0)
    finally:
        assert pipe.stop(sink_timeout=2.0)
    assert at_start == [("compiled", True)]  # before the device streams, not during
    assert {b for _, b in sink.published} == {"compiled"}
    messages = [r.getMessage() for r in caplog.records]
    assert any("loading the cached numba kernels before streaming" in m for m in messages), messages
    assert not any("compiling" in m for m in messages)


def test_with_an_empty_cache_the_source_starts_at_once_on_numpy(tmp_path):
    """A first run must not wait for a compile: the source starts while the child compiles."""
    pytest.importorskip("numba")
    extractor = LineExtractor("wsac", backend="interpreted")
    warmup = NumbaWarmup(extractor, child_env={"NUMBA_CACHE_DIR": str(tmp_path)})
    src = QueueSource()
    at_start: list = []
    src.on_start = lambda: at_start.append((extractor.backend, getattr(warmup, "cached", None), warmup.done.is_set()))
    pipe = Pipeline(src, [BackendSink(extractor)], extract=extractor, lost_after=float("inf"),
                    warmup=warmup, warmup_wait=120.0)
    pipe.start()
    proc = warmup._proc
    try:
        assert at_start == [("interpreted", False, False)]
        assert proc is not None and proc.poll() is None  # still compiling
    finally:
        assert pipe.stop(sink_timeout=2.0)
    assert proc.wait(5.0) != 0
