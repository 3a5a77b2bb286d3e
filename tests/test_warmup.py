"""WSAC's compiled backend prepared in a child process while the pipeline streams on numpy.

The child is a real ``python -m service.warmup`` filling a fresh ``NUMBA_CACHE_DIR``; the
scans are the driver's own (``driver.scan.decode_scan``: read-only arrays, as live).
"""

from __future__ import annotations

import logging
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
    extractor = LineExtractor("wsac", backend="numpy")
    warmup = NumbaWarmup(extractor, child_env={"NUMBA_CACHE_DIR": str(tmp_path)})
    signatures: dict[str, int] = {}

    def count_signatures() -> dict[str, int]:
        kernels = sys.modules["mapping._wsac_numba"]
        return {name: len(getattr(kernels, name).signatures) for name in ("valid_readings", "wsac_kernel")}

    class Snapshot(BackendSink):
        def event(self, event) -> None:
            if "numba backend" in event.message:
                signatures.update(count_signatures())
            super().event(event)

    sink = Snapshot(extractor)
    pipe = Pipeline(PacedSource(warmup.done, tail=40), [sink], extract=extractor, lossless=True,
                    lost_after=float("inf"), warmup=warmup)
    run_until_done(pipe, warmup, timeout=120.0)

    assert warmup.outcome == "numba", warmup.reason
    assert extractor.backend == "numba"
    assert pipe.status()["backend"] == "numba"
    cached = {p.name.split(".")[1].rsplit("-", 1)[0] for p in tmp_path.rglob("*.nbi")}
    assert {"valid_readings", "wsac_kernel"} <= cached, cached
    assert any(p.suffix == ".nbc" for p in tmp_path.rglob("*"))
    # It kept publishing on numpy while the child compiled, then on numba; nothing lost.
    backends = [b for _, b in sink.published]
    assert backends.count("numpy") >= 100 and backends.count("numba") >= 30  # ~1000 during a compile
    assert backends == sorted(backends, key=lambda b: b == "numba")  # numpy..., then numba...
    assert [s for s, _ in sink.published] == list(range(len(sink.published)))
    switched = [e for _, e in sink.events if "numba backend" in e.message]
    assert len(switched) == 1 and switched[0].level == "info"
    # The warm-up covered every type the live path passes (the driver's read-only arrays
    # included): once switched, no scan made numba compile on the worker (a stall, drops).
    assert signatures and count_signatures() == signatures


def test_a_failing_child_keeps_numpy_and_logs_why(caplog):
    caplog.set_level(logging.INFO, logger="scanlines")
    extractor = LineExtractor("wsac", backend="numpy")
    warmup = NumbaWarmup(extractor, child_env={FAIL_ENV: "1"})
    sink = BackendSink(extractor)
    pipe = Pipeline(PacedSource(warmup.done, tail=10), [sink], extract=extractor, lossless=True,
                    lost_after=float("inf"), warmup=warmup)
    run_until_done(pipe, warmup, timeout=30.0)

    assert warmup.outcome == "numpy" and extractor.backend == "numpy"
    assert FAIL_ENV in warmup.reason and "exit status 4" in warmup.reason
    why = [r.getMessage() for r in caplog.records if "staying on the numpy path" in r.getMessage()]
    assert len(why) == 1 and FAIL_ENV in why[0], why
    assert not any("compiling the numba kernels" in r.getMessage() for r in caplog.records)
    assert [e.level for _, e in sink.events if "numpy path" in e.message] == ["warn"]
    assert len(sink.published) >= 10 and {b for _, b in sink.published} == {"numpy"}


def test_stopping_the_pipeline_kills_a_compiling_child(tmp_path):
    """A daemon stopped during a cold compile leaves no child behind and does not switch."""
    pytest.importorskip("numba")
    extractor = LineExtractor("wsac", backend="numpy")
    warmup = NumbaWarmup(extractor, child_env={"NUMBA_CACHE_DIR": str(tmp_path)})
    pipe = Pipeline(PacedSource(threading.Event()), [BackendSink(extractor)], extract=extractor,
                    warmup=warmup)
    pipe.start()
    proc = warmup._proc
    assert proc is not None and proc.poll() is None
    assert pipe.stop(sink_timeout=2.0)
    assert proc.wait(5.0) != 0
    assert warmup.done.wait(5.0) and warmup.outcome == "numpy" and extractor.backend == "numpy"


def test_a_numba_failure_on_a_live_scan_redoes_it_on_numpy_and_stays_there(monkeypatch, caplog):
    numba_kernels = pytest.importorskip("mapping._wsac_numba")

    def broken(*args):
        raise RuntimeError("no compiler here")

    monkeypatch.setattr(numba_kernels, "valid_readings", broken)
    extractor = LineExtractor("wsac", backend="numba")
    scan = device_scan(3)
    lines = extractor(scan)
    assert extractor.backend == "numpy"
    assert [ln.indices.tolist() for ln in lines] == \
        [ln.indices.tolist() for ln in LineExtractor("wsac", backend="numpy")(scan)]
    assert len(lines) >= 3  # the room's walls
    assert any("back on the numpy path" in r.getMessage() and "no compiler here" in r.getMessage()
               for r in caplog.records)
