"""ZenohSink through real sessions on tcp/127.0.0.1 (a free port per test, no scouting)."""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest
import zenoh

from service import payloads
from service.sinks import DeviceEvent, ScanStats
from service.sinks.zenoh_sink import ZenohSink
from service.zenoh_config import client_config, session_config
from tests._helpers import free_port, loopback_endpoint, wait_until

pytestmark = pytest.mark.timeout(30)


@dataclass
class FakeScan:
    sequence: int
    timestamp: float
    ranges: np.ndarray
    angles: np.ndarray
    reasons: np.ndarray
    partial: bool = False


@dataclass
class FakeLine:
    r: float
    alpha: float
    start: np.ndarray
    end: np.ndarray
    covariance: np.ndarray
    n_points: int
    segments: tuple = ()


def scan(seq: int = 7) -> FakeScan:
    angles = np.linspace(0, np.pi, 361)
    ranges = np.full(361, 2.5)
    ranges[10] = np.nan
    reasons = np.zeros(361, np.uint16)
    reasons[10] = 0x1FFF
    return FakeScan(seq, 1765630000.25 + seq, ranges, angles, reasons)


LINE = FakeLine(2.0, np.pi / 2, np.array([-1.0, 2.0]), np.array([1.0, 2.0]),
                np.array([[1e-5, 1e-7], [1e-7, 4e-6]]), 120,
                segments=((np.array([-1.0, 2.0]), np.array([-0.2, 2.0])),
                          (np.array([0.3, 2.0]), np.array([1.0, 2.0]))))
STATS = ScanStats(processing_s=0.0004, received=time.time(), n_lines=1)


@pytest.fixture
def endpoint():
    return loopback_endpoint()


def open_sink(endpoint: str, sensor: str = "lms0", **kw) -> ZenohSink:
    sink = ZenohSink(session_config(listen=[endpoint]), sensor=sensor, **kw)
    sink.open()
    return sink


def test_session_config_is_loopback_only_without_scouting(endpoint, tmp_path):
    conf = session_config(listen=[endpoint])
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("listen/endpoints")) == [endpoint]
    assert json.loads(conf.get_json("connect/endpoints")) == []
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False
    assert json.loads(session_config().get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    # A user file is used untouched (here: client mode, its own endpoints) unless flags are given.
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:1"] } }')
    own = session_config(listen=None, connect=None, config_file=str(f))
    assert json.loads(own.get_json("mode")) == "client"
    assert json.loads(own.get_json("connect/endpoints")) == ["tcp/127.0.0.1:1"]
    over = session_config(listen=None, connect=[endpoint], config_file=str(f))
    assert json.loads(over.get_json("connect/endpoints")) == [endpoint]


def test_subscriber_receives_lines_as_json_and_the_scan_in_binary(endpoint):
    sink = open_sink(endpoint)
    got: dict[str, list] = {"lines": [], "scan": []}
    done = threading.Event()
    try:
        with zenoh.open(client_config([endpoint])) as sub_session:
            def on_sample(sample: zenoh.Sample) -> None:
                name = str(sample.key_expr).rsplit("/", 1)[-1]
                got[name].append((sample.payload.to_bytes(), sample.encoding,
                                  sample.attachment.to_bytes() if sample.attachment else None))
                if got["lines"] and got["scan"]:
                    done.set()

            sub = sub_session.declare_subscriber("scanlines/lms0/*", on_sample)
            # Publish until the subscriber is matched (the sessions connect asynchronously).
            seq = 0
            while not done.is_set() and seq < 500:
                sink.publish(scan(seq), [LINE], STATS)
                seq += 1
                done.wait(0.02)
            assert done.is_set()
            sub.undeclare()
    finally:
        sink.close()
    body, enc, att = got["lines"][0]
    assert enc == zenoh.Encoding.APPLICATION_JSON
    msg = json.loads(body)
    assert msg["schema"] == "scanlines/lines/v1" and msg["sensor"] == "lms0"
    assert msg["method"] == "wsac" and msg["n_readings"] == 361
    assert json.loads(att) == {"sequence": msg["sequence"], "stamp": msg["stamp"]}
    ln = msg["lines"][0]
    assert ln["id"] == 0 and ln["r"] == 2.0 and ln["alpha"] == pytest.approx(np.pi / 2)
    assert ln["start"] == [-1.0, 2.0] and ln["end"] == [1.0, 2.0] and ln["n_points"] == 120
    assert ln["segments"] == [[[-1.0, 2.0], [-0.2, 2.0]], [[0.3, 2.0], [1.0, 2.0]]]
    assert ln["covariance"][0][0] == 1e-5
    raw, enc, _ = got["scan"][0]
    assert str(enc) == "application/octet-stream;scanlines/scan/v1"
    dec = payloads.decode_scan(raw)
    ref = scan(dec.sequence)
    assert dec.timestamp == ref.timestamp and len(dec.ranges) == 361
    assert np.isnan(dec.ranges[10]) and dec.reasons[10] == 0x1FFF
    np.testing.assert_allclose(dec.ranges[11:], 2.5)
    np.testing.assert_allclose(dec.angles, ref.angles, atol=1e-6)


def test_queryable_answers_with_the_latest_on_each_concrete_key(endpoint):
    sink = open_sink(endpoint)
    try:
        sink.publish(scan(1), [LINE], STATS)
        sink.publish(scan(2), [LINE, LINE], STATS)
        sink.status({"sensor": "lms0", "scans": 2})
        with zenoh.open(client_config([endpoint])) as s:
            def get(key: str) -> dict[str, tuple]:
                deadline = time.monotonic() + 5
                while time.monotonic() < deadline:
                    out = {str(r.ok.key_expr): (r.ok.payload.to_bytes(), r.ok.encoding)
                           for r in s.get(key, timeout=2.0) if r.ok is not None}
                    if out:
                        return out
                    time.sleep(0.05)
                return {}

            every = get("scanlines/lms0/**")
            assert set(every) == {"scanlines/lms0/lines", "scanlines/lms0/scan", "scanlines/lms0/status"}
            lines_body, enc = every["scanlines/lms0/lines"]
            assert enc == zenoh.Encoding.APPLICATION_JSON
            assert json.loads(lines_body)["sequence"] == 2 and len(json.loads(lines_body)["lines"]) == 2
            assert payloads.decode_scan(every["scanlines/lms0/scan"][0]).sequence == 2
            assert json.loads(every["scanlines/lms0/status"][0])["scans"] == 2
            only = get("scanlines/lms0/status")
            assert set(only) == {"scanlines/lms0/status"}
    finally:
        sink.close()


def test_liveliness_token_follows_the_stream(endpoint):
    sink = open_sink(endpoint)
    alive: list[str] = []
    try:
        with zenoh.open(client_config([endpoint])) as s:
            def on_live(sample: zenoh.Sample) -> None:
                alive.append(f"{str(sample.kind).rsplit('.', 1)[-1]}:{sample.key_expr}")

            watch = s.liveliness().declare_subscriber("scanlines/**", on_live, history=True)
            time.sleep(0)  # the subscriber is declared; the connection may still be settling
            assert not wait_until(lambda: alive, 0.3)  # nothing streams yet: no token
            sink.publish(scan(1), [], STATS)
            assert wait_until(lambda: "PUT:scanlines/lms0/alive" in alive)
            sink.event(DeviceEvent("lost", "no scan for 1.0 s"))
            assert wait_until(lambda: "DELETE:scanlines/lms0/alive" in alive)
            sink.event(DeviceEvent("streaming", "scans are arriving"))
            assert wait_until(lambda: alive.count("PUT:scanlines/lms0/alive") == 2)
            sink.close()
            assert wait_until(lambda: alive.count("DELETE:scanlines/lms0/alive") == 2)
            watch.undeclare()
    finally:
        sink.close()


def test_two_sensors_one_wildcard_subscriber(endpoint):
    port2 = f"tcp/127.0.0.1:{free_port()}"
    front, rear = open_sink(endpoint, "front"), open_sink(port2, "rear")
    seen: set[str] = set()
    try:
        with zenoh.open(client_config([endpoint, port2])) as s:
            def on_lines(sample: zenoh.Sample) -> None:
                seen.add(json.loads(sample.payload.to_bytes())["sensor"])

            sub = s.declare_subscriber("scanlines/*/lines", on_lines)
            for i in range(300):
                front.publish(scan(i), [LINE], STATS)
                rear.publish(scan(i), [], STATS)
                if seen == {"front", "rear"}:
                    break
                time.sleep(0.02)
            sub.undeclare()
    finally:
        front.close()
        rear.close()
    assert seen == {"front", "rear"}


def test_a_taken_port_fails_open_with_a_clear_error(endpoint):
    first = open_sink(endpoint)
    try:
        second = ZenohSink(session_config(listen=[endpoint]))
        with pytest.raises(Exception, match="(?i)address already in use|bind"):
            second.open()
        second.close()
    finally:
        first.close()


def test_a_malformed_zenoh_config_file_is_a_config_error(tmp_path):
    from service.config import ConfigError

    bad = tmp_path / "bad.json5"
    bad.write_text("{ listen: { endpoints: [ } }")
    with pytest.raises(ConfigError, match=r"--zenoh-config: .*bad.json5 is not a valid Zenoh config") as err:
        session_config(config_file=str(bad))
    assert err.value.exit_code == 2
    with pytest.raises(ConfigError, match="--zenoh-config: file not found"):
        session_config(config_file=str(tmp_path / "missing.json5"))


# -- non-finite values and failing sinks (issue 7, item 7) -------------------------------

def strict_json(data: bytes):
    """json.loads that refuses NaN / Infinity, as a non-Python consumer would."""
    def refuse(name):
        raise ValueError(f"not JSON: {name}")
    return json.loads(data, parse_constant=refuse)


def test_non_finite_numbers_are_json_null():
    bad = scan(3)
    bad.timestamp = float("nan")
    line = FakeLine(float("nan"), np.inf, np.array([np.nan, 2.0]), np.array([1.0, np.inf]),
                    np.array([[np.nan, 0.0], [0.0, np.inf]]), 3)
    msg = strict_json(payloads.encode_lines(bad, [line], sensor="s", method="wsac",
                                            processing_s=float("inf")))
    assert msg["stamp"] is None and msg["processing_s"] is None and msg["sequence"] == 3
    ln = msg["lines"][0]
    assert ln["r"] is None and ln["alpha"] is None and ln["start"] == [None, 2.0]
    assert ln["covariance"] == [[None, 0.0], [0.0, None]]
    assert strict_json(payloads.attachment(bad)) == {"sequence": 3, "stamp": None}
    status = strict_json(payloads.encode_status({"scans_per_s": float("nan"), "n": np.int64(2),
                                                 "sinks": {"z": {"p99": np.float64(np.inf)}}}))
    assert status["scans_per_s"] is None and status["n"] == 2 and status["sinks"]["z"]["p99"] is None
    assert np.isnan(payloads.decode_scan(payloads.encode_scan(bad)).timestamp)  # binary: IEEE as is


def test_a_nan_stamp_scan_reaches_a_subscriber_and_the_sink_is_not_reopened(endpoint):
    from service.sinks import SinkRunner

    runner = SinkRunner(ZenohSink(session_config(listen=[endpoint])))
    runner.start(open_first=True)
    got: list[tuple[bytes, bytes]] = []
    done = threading.Event()
    try:
        with zenoh.open(client_config([endpoint])) as sub_session:
            def on_lines(sample: zenoh.Sample) -> None:
                got.append((sample.payload.to_bytes(), sample.attachment.to_bytes()))
                done.set()

            sub = sub_session.declare_subscriber("scanlines/lms0/lines", on_lines)
            seq = 0
            while not done.is_set() and seq < 500:  # until the subscriber is matched
                bad = scan(seq)
                bad.timestamp = float("nan") if seq % 2 else float("inf")
                bad.ranges[:5] = np.nan
                runner.submit("publish", bad, [LINE], STATS, block=True)
                seq += 1
                done.wait(0.02)
            assert done.is_set()
            assert wait_until(lambda: runner.counters.published == seq)
            sub.undeclare()
    finally:
        assert runner.stop(5.0)
    c = runner.counters
    assert (c.published, c.failed, c.errors, c.reopens) == (seq, 0, 0, 0)
    body, att = got[0]
    assert strict_json(body)["stamp"] is None and strict_json(att)["stamp"] is None


class BreakingZenohSink(ZenohSink):
    """A real Zenoh sink whose connection 'breaks' on every ``every``-th publish."""

    def __init__(self, *args, every: int = 1, **kw) -> None:
        super().__init__(*args, **kw)
        self.every, self.calls, self.opens = every, 0, 0

    def open(self) -> None:
        self.opens += 1
        super().open()

    def publish(self, scan, lines, stats) -> None:
        self.calls += 1
        if self.calls % self.every == 0:
            raise ConnectionError("connection reset")
        super().publish(scan, lines, stats)


def test_a_reopened_session_leaves_no_daemon_callback_thread(endpoint):
    """Zenoh's callback thread takes the daemon flag of the thread that opens the session;
    a daemon one is not waited for at exit and aborted the process (rc 134) when the
    session's close woke it during the interpreter's teardown."""
    from service.sinks import SinkRunner

    sink = BreakingZenohSink(session_config(listen=[endpoint]), every=1)
    runner = SinkRunner(sink, retry_min=0.01, retry_max=0.02)
    runner.start(open_first=True)
    try:
        runner.submit("publish", scan(1), [LINE], STATS)
        assert wait_until(lambda: runner.counters.reopens == 1)
        callback_threads = [t for t in threading.enumerate() if "pyo3-closure" in t.name]
        assert callback_threads  # the queryable's callback thread of the reopened session
        assert [t.name for t in callback_threads if t.daemon] == []
    finally:
        assert runner.stop(5.0)


REPLAY_WITH_REOPENS = """
import sys
sys.path.insert(0, {repo!r})
from service.commands.replay import ReplaySource
from service.pipeline import Pipeline
from service.zenoh_config import session_config
from tests.test_zenoh_sink import BreakingZenohSink, scan

scans = []
for i in range(120):
    s = scan(i)
    s.timestamp = float("nan")
    scans.append(s)
sink = BreakingZenohSink(session_config(listen=[{endpoint!r}]), every=3)
source = ReplaySource(scans, speed=None)
pipe = Pipeline(source, [sink], extract=lambda s: [], lossless=True, lost_after=float("inf"))
for r in pipe.runners:
    r.retry_min = r.retry_max = 0.0  # reopen at once: sessions opened up to the shutdown
import threading
pipe.start(open_sinks_first=True)
pipe.run(threading.Event(), 5.0)
assert pipe.stop()
print("opens", sink.opens, pipe.runners[0].snapshot(), flush=True)
"""


@pytest.mark.timeout(200)
def test_replay_with_sessions_reopened_until_shutdown_exits_cleanly(endpoint, tmp_path):
    """The condition of the rc 134 aborts: Zenoh sessions reopened on the sink's thread during
    a replay and right up to its end; every run must exit 0 (bounded: 5 runs)."""
    import subprocess
    import sys
    from pathlib import Path

    repo = str(Path(__file__).resolve().parent.parent)
    script = tmp_path / "replay_reopens.py"
    script.write_text(REPLAY_WITH_REOPENS.format(repo=repo, endpoint=endpoint))
    for _ in range(5):
        proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                              timeout=35, cwd=repo)
        assert proc.returncode == 0, proc.stderr[-2000:]
        assert "opens" in proc.stdout and "FATAL" not in proc.stderr
