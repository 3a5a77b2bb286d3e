"""`scanlines listen` as the reference client, in a subprocess, against a real ZenohSink."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from service.sinks import ScanStats
from service.sinks.zenoh_sink import ZenohSink
from service.zenoh_config import session_config
from tests._helpers import cli, free_port
from tests.test_zenoh_sink import LINE, scan

pytestmark = pytest.mark.timeout(60)


def listen_proc(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "service.cli", "listen", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def publish_until_exit(proc: subprocess.Popen, sinks: list[tuple[ZenohSink, list]], timeout=30.0):
    seq = 0
    deadline = time.monotonic() + timeout
    while proc.poll() is None and time.monotonic() < deadline:
        for sink, lines in sinks:
            sink.publish(scan(seq), lines, ScanStats(0.0005, time.time(), len(lines)))
        seq += 1
        time.sleep(0.02)
    if proc.poll() is None:
        proc.kill()
    out, err = proc.communicate(timeout=10)
    return proc.returncode, out, err


def test_listen_prints_each_lines_message_as_one_json_line():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sink = ZenohSink(session_config(listen=[endpoint]), sensor="lms0")
    sink.open()
    try:
        proc = listen_proc("--connect", endpoint, "--count", "3")
        rc, out, err = publish_until_exit(proc, [(sink, [LINE])])
    finally:
        sink.close()
    assert rc == 0, err
    rows = out.splitlines()
    assert len(rows) == 3
    msgs = [json.loads(r) for r in rows]
    assert all(m["schema"] == "scanlines/lines/v1" and m["sensor"] == "lms0" for m in msgs)
    seqs = [m["sequence"] for m in msgs]
    assert seqs == sorted(seqs) and len(set(seqs)) == 3
    assert msgs[0]["lines"][0]["r"] == 2.0
    assert msgs[0]["lines"][0]["alpha"] == pytest.approx(np.pi / 2)
    assert "subscribed to scanlines/*/lines" in err
    assert "Traceback" not in err


def test_listen_sensor_filter_with_two_daemons():
    e1, e2 = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    front = ZenohSink(session_config(listen=[e1]), sensor="front")
    rear = ZenohSink(session_config(listen=[e2]), sensor="rear")
    front.open()
    rear.open()
    try:
        proc = listen_proc("--connect", e1, "--connect", e2, "--sensor", "rear", "--count", "5")
        rc, out, err = publish_until_exit(proc, [(front, [LINE]), (rear, [])])
    finally:
        front.close()
        rear.close()
    assert rc == 0, err
    assert [json.loads(r)["sensor"] for r in out.splitlines()] == ["rear"] * 5


@pytest.mark.parametrize(("args", "needle"), [
    (["--sensor", "a/b"], "--sensor: invalid value 'a/b'"),
    (["--connect", "localhost"], "--connect: invalid endpoint 'localhost'"),
    (["--key", "a/**/b*"], "--key: invalid key expression"),
    (["--count", "0"], "--count: invalid value 0"),
    (["--count", "x"], "--count: invalid value 'x'; accepted: an integer >= 1"),
    (["--connect", "tcp/127.0.0.1:notaport"], "--connect: invalid endpoint"),
    (["--zenoh-config", "/no/such/zenoh.json5"], "--zenoh-config: file not found"),
])
def test_listen_bad_arguments_exit_2_without_traceback(args, needle):
    proc = cli("listen", *args, timeout=30)
    assert proc.returncode == 2
    assert needle in proc.stderr
    assert "Traceback" not in proc.stderr


def test_listen_with_a_malformed_zenoh_config_exits_2_without_traceback(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    proc = cli("listen", "--zenoh-config", str(bad), timeout=30)
    assert proc.returncode == 2, proc.stderr
    assert f"--zenoh-config: {bad} is not a valid Zenoh config" in proc.stderr
    assert "Traceback" not in proc.stderr


def read_stderr_until(proc: subprocess.Popen, needle: str, timeout: float = 30.0) -> str:
    """stderr of ``proc`` up to the first line containing ``needle`` (or all of it on timeout)."""
    import threading

    seen: list[str] = []
    found = threading.Event()

    def reader() -> None:
        for row in proc.stderr:
            seen.append(row)
            if needle in row:
                found.set()
                return

    threading.Thread(target=reader, daemon=True).start()
    found.wait(timeout)
    return "".join(seen)


def listen_stderr_until(needle: str, *args: str) -> str:
    """The stderr of ``scanlines listen ARGS`` up to the first line holding ``needle``
    (or its timeout); the process is killed after."""
    proc = listen_proc(*args)
    try:
        return read_stderr_until(proc, needle)
    finally:
        proc.kill()
        proc.wait(10)

def test_listen_says_what_it_waits_for_and_how_to_check_when_nobody_publishes():
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nobody there
    err = listen_stderr_until("no publisher yet", "--connect", endpoint, "--hint-after", "0.5")
    assert f"subscribed to scanlines/*/lines via {endpoint}; waiting for publishers (liveliness " \
           "scanlines/*/alive)" in err, err
    assert "no publisher yet after 0.5 s (no liveliness token on scanlines/*/alive via " \
           f"{endpoint}); is a service running? start one with: " in err, err
    assert "--connect tcp/HOST:PORT" in err


def test_listen_reports_a_publisher_that_comes_up():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sink = ZenohSink(session_config(listen=[endpoint]), sensor="front")
    sink.open()
    try:
        sink.publish(scan(1), [LINE], ScanStats(0.0005, time.time(), 1))  # declares the token
        err = listen_stderr_until("publisher scanlines/front is up", "--connect", endpoint,
                                  "--hint-after", "60")
    finally:
        sink.close()
    assert "publisher scanlines/front is up" in err, err
    assert "no publisher yet" not in err
