"""ZenohSink through real sessions on tcp/127.0.0.1 (a free port per test, no scouting)."""

from __future__ import annotations

import json
import socket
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

pytestmark = pytest.mark.timeout(30)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
    return f"tcp/127.0.0.1:{free_port()}"


def wait_until(cond, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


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
