"""SinkRunner: a message that fails is counted and the sink stays open; a broken sink is
reopened with backoff, never while shutting down; a sink that delivers nothing is an error."""

from __future__ import annotations

import dataclasses
import threading

import pytest

from service.pipeline import Pipeline, format_status
from service.sinks import SinkBroken, SinkRunner, delivery_summary, undelivered
from tests._helpers import wait_until
from tests.test_pipeline import (
    ListSource,
    RecordingSink,
    lines_of,
    make_scan,
    run_to_end,
)
from tests.test_zenoh_sink import STATS

pytestmark = pytest.mark.timeout(30)


class RefusingSink(RecordingSink):
    """Every publish raises ``error`` (a message its encoder cannot take, by default)."""

    def __init__(self, error: Exception | None = None) -> None:
        super().__init__("refusing")
        self.error = error or ValueError("Out of range float values are not JSON compliant")

    def publish(self, scan, lines, stats) -> None:
        raise self.error


def test_a_message_that_fails_is_counted_and_the_sink_stays_open():
    src = ListSource(25, interval=0.002)
    refusing, good = RefusingSink(), RecordingSink("good")
    pipe = Pipeline(src, [refusing, good], extract=lines_of, lossless=True)
    run_to_end(pipe)
    c = pipe.runners[0].counters
    assert refusing.opened == 1 and refusing.closed == 1  # never torn down, never reopened
    assert (c.published, c.failed, c.dropped, c.reopens) == (0, 25, 0, 0)
    assert c.last_error == "ValueError: Out of range float values are not JSON compliant"
    assert good.seqs == list(range(25))
    st = pipe.status(reset_window=False)
    assert st["sinks"]["refusing"]["failed"] == 25
    assert undelivered(st) == ["sink refusing delivered none of 25 scans (25 failed, 0 dropped; "
                               "last error: ValueError: Out of range float values are not JSON "
                               "compliant)"]
    assert "refusing delivered 0, failed 25, dropped 0; good delivered 25" in delivery_summary(st["sinks"])


def test_the_status_line_shows_a_failing_sink():
    src = ListSource(10, interval=0.002)
    refusing = RefusingSink()
    pipe = Pipeline(src, [refusing, RecordingSink("good")], extract=lines_of, lossless=True)
    run_to_end(pipe)
    st = pipe.status(reset_window=False)
    st["sinks"]["refusing"]["state"] = "failing"  # as it was while running (now closed)
    text = format_status(st)
    assert "refusing=failing(failed 10 of 10)" in text
    assert "good=closed" in text and "good=closed(" not in text


def test_a_sink_that_delivers_some_is_not_an_error_and_no_scans_is_no_error():
    assert undelivered({"scans": 0, "sinks": {"z": {"published": 0, "failed": 0, "dropped": 0}}}) == []
    assert undelivered({"scans": 5, "sinks": {"z": {"published": 1, "failed": 4, "dropped": 0}}}) == []
    assert undelivered({"scans": 5, "sinks": {"z": {"published": 0, "failed": 0, "dropped": 5}}}) == [
        "sink z delivered none of 5 scans (0 failed, 5 dropped)"]


def test_a_broken_connection_is_reopened_with_backoff():
    sink = RefusingSink(SinkBroken("session gone"))
    runner = SinkRunner(sink, retry_min=0.01, retry_max=0.02)
    runner.start(open_first=True)
    try:
        for i in range(3):
            runner.submit("publish", make_scan(i), [], STATS)
            assert wait_until(lambda i=i: sink.opened >= i + 2)  # closed and opened again
    finally:
        assert runner.stop(3.0)
    assert runner.counters.reopens >= 2 and runner.counters.failed == 0


def test_no_reopen_once_stopping():
    """A sink that breaks while the runner is being stopped stays closed: a reopen racing the
    exit is what left Zenoh's callback thread running into the interpreter's teardown."""

    class BreaksWhenReleased(RecordingSink):
        def __init__(self) -> None:
            super().__init__("breaks")
            self.entered, self.release = threading.Event(), threading.Event()

        def publish(self, scan, lines, stats) -> None:
            if not self.entered.is_set():
                self.entered.set()
                self.release.wait(10)
                raise SinkBroken("connection reset")
            super().publish(scan, lines, stats)

    sink = BreaksWhenReleased()
    runner = SinkRunner(sink, retry_min=0.0, retry_max=0.0)  # a reopen would be due at once
    runner.start(open_first=True)
    runner.submit("publish", make_scan(0), [], STATS)
    assert sink.entered.wait(5)
    runner.submit("publish", make_scan(1), [], STATS)  # waits in the queue
    stopper = threading.Thread(target=runner.stop, args=(5.0,))
    stopper.start()
    assert wait_until(lambda: runner.stopping)
    sink.release.set()
    stopper.join(6)
    assert not stopper.is_alive()
    assert sink.opened == 1 and sink.seqs == []
    assert runner.counters.dropped == 1 and runner.counters.state == "closed"


# -- the end summary and exit status of replay and run -------------------------------------

def write_carmen(path, n_scans: int) -> None:
    """A CARMEN log of ``n_scans`` 181-beam scans of a wall 2 m ahead, 0.1 s apart."""
    import numpy as np

    angles = np.linspace(0.0, np.pi, 181)
    ranges = np.minimum(2.0 / np.maximum(np.sin(angles), 1e-3), 7.5)
    text = " ".join(f"{r:.3f}" for r in ranges)
    with open(path, "w") as fh:
        for i in range(n_scans):
            t = 1000.0 + 0.1 * i
            fh.write(f"FLASER 181 {text} 0 0 0 0 0 0 {t:.6f} host {t:.6f}\n")


@pytest.mark.parametrize("refusing", [True, False])
def test_replay_summary_and_exit_status_show_a_sink_that_delivered_nothing(
        refusing, tmp_path, monkeypatch, capsys):
    import service.app as app
    from service.cli import main
    from service.sinks.zenoh_sink import ZenohSink
    from service.warmup import FAIL_ENV
    from service.zenoh_config import session_config
    from tests.test_zenoh_sink import free_port

    class RefusingZenohSink(ZenohSink):
        def publish(self, scan, lines, stats) -> None:
            raise ValueError("Out of range float values are not JSON compliant")

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sink_class = RefusingZenohSink if refusing else ZenohSink
    monkeypatch.setattr(app, "build_sinks",
                        lambda cfg, **_: [sink_class(session_config(listen=[endpoint]))])
    monkeypatch.setenv(FAIL_ENV, "1")  # no numba warm-up child: the numpy path is enough here
    log = tmp_path / "wall.clf"
    write_carmen(log, 12)
    status = main(["replay", str(log), "--speed", "max", "--rerun", "off", "--listen", endpoint])
    out, err = capsys.readouterr()
    if refusing:
        assert status == 1
        assert "scanlines replay: 12 scans" in out and "zenoh delivered 0, failed 12, dropped 0" in out
        assert ("scanlines replay: error: sink zenoh delivered none of 12 scans (12 failed, 0 dropped; "
                "last error: ValueError: Out of range float values are not JSON compliant)") in err
    else:
        assert status == 0
        assert "zenoh delivered 12, failed 0, dropped 0" in out and "error:" not in err


def test_the_delivery_report_fails_when_a_sink_got_nothing(capsys):
    """What run and replay print at the end, and the exit status that follows."""
    from service.sinks import report_delivery

    sinks = {"zenoh": {"published": 0, "failed": 40, "dropped": 2, "last_error": "ZError: x"},
             "rerun": {"published": 42, "failed": 0, "dropped": 0, "last_error": None}}
    assert report_delivery("scanlines run", {"scans": 42, "sinks": sinks}) == 1
    out, err = capsys.readouterr()
    assert out == ("scanlines run: 42 scans processed; zenoh delivered 0, failed 40, dropped 2; "
                   "rerun delivered 42, failed 0, dropped 0\n")
    assert err == ("scanlines run: error: sink zenoh delivered none of 42 scans (40 failed, "
                   "2 dropped; last error: ZError: x)\n")
    sinks["zenoh"]["published"] = 1
    assert report_delivery("scanlines run", {"scans": 42, "sinks": sinks}) == 0
    assert report_delivery("scanlines run", {"scans": 0, "sinks": {
        "zenoh": {"published": 0, "failed": 0, "dropped": 0}}}) == 0


def test_rerun_logs_a_scan_whose_stamp_it_cannot_take_on_the_scan_timeline(tmp_path):
    """NaN, inf and 1e18 s stamps: Rerun's set_time refuses them; the scan is still logged
    (on the ``scan`` timeline, without ``sensor_time``) instead of failing the sink."""
    from service.sinks.rerun_sink import RerunSink
    from tests.test_rerun_sink import column, read_chunks, world_scans

    path = tmp_path / "odd-stamps.rrd"
    sink = RerunSink("save", path=str(path))
    stamps = (1765630000.0, float("nan"), float("inf"), 1e18)
    scans = [dataclasses.replace(sc, timestamp=t) for sc, t in zip(world_scans(4), stamps, strict=True)]
    sink.open()
    for sc in scans:
        sink.publish(sc, [], STATS)
    sink.close()
    rows, _, batches = read_chunks(path)
    assert rows["/map/laser/points"] == 4
    assert sorted(column(batches["/map/laser/points"], "scan")) == [0, 1, 2, 3]
