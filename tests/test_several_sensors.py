"""Several sensors on one machine with no options: three `scanlines run --sensor NAME` and
one `scanlines listen`, all subprocesses, meeting on a free loopback port that the test
moves the default meeting point to ($SCANLINES_ZENOH_PORT; the real default is 7447)."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from collections import Counter

import pytest

from service.zenoh_config import MEETING_PORT_ENV
from tests._helpers import Collector, daemon, free_port, terminate, wait_until

pytestmark = [pytest.mark.slow, pytest.mark.timeout(120)]


class Listener:
    """`scanlines listen` (no options) in a subprocess; counts the sensors it receives."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "service.cli", "listen", *args],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.sensors: Counter = Counter()
        self.stderr: list[str] = []
        self._threads = [threading.Thread(target=self._read_out, daemon=True),
                         threading.Thread(target=lambda: self.stderr.extend(self.proc.stderr),
                                          daemon=True)]
        for t in self._threads:
            t.start()

    def _read_out(self) -> None:
        for row in self.proc.stdout:
            self.sensors[json.loads(row)["sensor"]] += 1

    def has(self, names, n: int = 3) -> bool:
        return all(self.sensors[name] >= n for name in names)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)
        for t in self._threads:
            t.join(5)


@pytest.fixture
def meeting_port(monkeypatch) -> int:
    port = free_port()
    monkeypatch.setenv(MEETING_PORT_ENV, str(port))  # inherited by every subprocess below
    return port


def start_lines(proc) -> str:
    return "".join(line for line in proc.output if "zenoh:" in line)


def test_three_daemons_without_options_and_one_listen_receive_every_sensor(meeting_port):
    """... and the quickstart case on the same daemons: a Zenoh peer with gossip off (it
    learns no other endpoint) connecting to the meeting point gets the lines of the daemon
    that holds it."""
    import zenoh

    from service.zenoh_config import session_config

    names = ("front", "left", "rear")
    with daemon("--sensor", "front", "--rerun", "off") as a, \
            daemon("--sensor", "left", "--rerun", "off") as b, \
            daemon("--sensor", "rear", "--rerun", "off") as c:
        listener = Listener()
        try:
            assert wait_until(lambda: listener.has(names), 60), (
                dict(listener.sensors), "".join(listener.stderr),
                [start_lines(p) + f"rc={p.poll()}" for p in (a, b, c)])
        finally:
            listener.stop()
        starts = [start_lines(p) for p in (a, b, c)]
        meeting = f"tcp/127.0.0.1:{meeting_port}"
        # Exactly one daemon holds the meeting point; the others say they joined it.
        assert sum(f"listening on {meeting} (the meeting point" in s for s in starts) == 1, starts
        assert sum(f"{meeting} is held by another process" in s and "joined" in s
                   for s in starts) == 2, starts
        holder = next(name for name, s in zip(names, starts, strict=True) if "(the meeting point" in s)
        with zenoh.open(session_config(listen=[], connect=[meeting])) as session:
            lines = Collector(session, "scanlines/*/lines")
            assert wait_until(lambda: lines.count(sensor=holder) >= 3, 60), holder
            lines.sub.undeclare()
        assert all(terminate(p) == 0 for p in (a, b, c))
    assert "Traceback" not in "".join(listener.stderr)


def test_when_the_meeting_point_holder_exits_the_others_keep_serving_old_and_new_listeners(
        meeting_port):
    meeting = f"tcp/127.0.0.1:{meeting_port}"
    with daemon("--sensor", "first", "--rerun", "off") as first:
        assert wait_until(lambda: "(the meeting point" in start_lines(first), 30), first.output
        with daemon("--sensor", "second", "--rerun", "off") as second, \
                daemon("--sensor", "third", "--rerun", "off") as third:
            early = Listener()
            try:
                assert wait_until(lambda: early.has(("first", "second", "third")), 60), \
                    dict(early.sensors)
                assert terminate(first) == 0
                # The listener that was there keeps receiving the other two ...
                before = early.sensors.copy()
                assert wait_until(lambda: all(early.sensors[n] >= before[n] + 3
                                              for n in ("second", "third")), 30)
                # ... and a new one, started after the holder left, finds them at the same
                # default endpoint: one of them has taken the meeting point over.
                late = Listener()
                try:
                    assert wait_until(lambda: late.has(("second", "third")), 60), (
                        dict(late.sensors), "".join(late.stderr))
                finally:
                    late.stop()
            finally:
                early.stop()
            assert "via " + meeting in "".join(late.stderr)
            assert all(terminate(p) == 0 for p in (second, third))


def test_daemons_join_a_zenoh_router_that_holds_the_meeting_point(meeting_port):
    """As next to ROS 2, where rmw_zenohd holds 7447: the daemons join it as peers and do
    not compete for its port."""
    import zenoh

    from service.zenoh_config import session_config

    meeting = f"tcp/127.0.0.1:{meeting_port}"
    router = session_config(listen=[meeting], mode="router")
    router.insert_json5("scouting/gossip/enabled", "true")  # as rmw_zenohd's and zenohd's default
    with zenoh.open(router), daemon("--sensor", "front", "--rerun", "off") as a, \
                daemon("--sensor", "rear", "--rerun", "off") as b:
        listener = Listener()
        try:
            assert wait_until(lambda: listener.has(("front", "rear")), 60), \
                    dict(listener.sensors)
        finally:
            listener.stop()
        for p in (a, b):
            assert f"joined the Zenoh router at {meeting}" in start_lines(p), p.output
            assert "takes" not in start_lines(p)
        assert all(terminate(p) == 0 for p in (a, b))
