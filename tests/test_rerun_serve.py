"""Rerun serve on a port that is really taken, and the write_footer warning of `save`."""

from __future__ import annotations

import socket
import subprocess
import sys
import textwrap

import pytest

from service import sockets
from service.app import describe_outputs
from service.config import ServiceConfig
from service.sinks.rerun_sink import RerunPortInUse, RerunSink
from tests._helpers import cli, free_port

pytestmark = [pytest.mark.timeout(60),
              pytest.mark.filterwarnings("ignore:RRD file has no footer")]


@pytest.fixture
def taken_port():
    """A port on 127.0.0.1 with a live listener of this test on it."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield s.getsockname()[1]


def test_a_taken_default_port_moves_to_a_free_one_that_really_serves(taken_port):
    sink = RerunSink("serve", port=taken_port, port_fallback=True, sensor="b")
    sink.open()
    try:
        assert sink.port != taken_port
        assert sockets.listens_here("127.0.0.1", sink.port) is True
        assert sink.serve_url == f"rerun+http://127.0.0.1:{sink.port}/proxy"
        lines = describe_outputs(ServiceConfig(sensor="b"), [sink])
        served = [line for line in lines if line.startswith("rerun:")]
        assert served == [f"rerun: serving on 127.0.0.1:{sink.port} ({taken_port} is taken, by "
                          f"another scanlines run?); view with: " + served[0].split("with: ")[1]]
        assert served[0].endswith(f"--connect rerun+http://127.0.0.1:{sink.port}/proxy")
    finally:
        sink.close()


def test_a_taken_port_the_user_chose_is_an_error(taken_port):
    sink = RerunSink("serve", port=taken_port, port_fallback=False)
    with pytest.raises(RerunPortInUse, match=rf"--rerun serve: 127.0.0.1:{taken_port} is "
                                             "already in use"):
        sink.open()
    sink.close()


def test_run_with_a_taken_rerun_port_exits_2_with_one_line(taken_port, tmp_path):
    robot = tmp_path / "robot.toml"  # the TOML form of --rerun reads the same in every grammar
    robot.write_text(f'listen = ["tcp/127.0.0.1:{free_port()}"]\nrerun = "serve {taken_port}"\n')
    proc = cli("run", "--config", str(robot))
    assert proc.returncode == 2, proc.stdout + proc.stderr
    errors = [line for line in proc.stderr.splitlines() if "error" in line.lower()]
    assert errors == [errors[0]] and f"--rerun serve: 127.0.0.1:{taken_port} is already in use" \
        in errors[0], proc.stderr
    assert "rerun: serving" not in proc.stdout
    assert "Traceback" not in proc.stderr


def test_save_does_not_print_the_write_footer_warning_and_keeps_the_environment(tmp_path):
    rrd = tmp_path / "out.rrd"
    code = textwrap.dedent(f"""
        import os, time
        from service.sinks import ScanStats
        from service.sinks.rerun_sink import RerunSink
        from tests.test_zenoh_sink import LINE, scan
        sink = RerunSink("save", path={str(rrd)!r})
        sink.open()
        sink.publish(scan(1), [LINE], ScanStats(0.0005, time.time(), 1))
        sink.close()
        assert "RUST_LOG" not in os.environ, os.environ["RUST_LOG"]
        print("saved")
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60, env={k: v for k, v in __import__("os").environ.items()
                                           if k != "RUST_LOG"})
    assert proc.returncode == 0, proc.stderr
    assert "saved" in proc.stdout
    assert "write_footer" not in proc.stderr, proc.stderr
    from rerun.chunk import RrdReader

    paths = {c.entity_path for c in RrdReader(str(rrd)).stream()}
    assert "/map/laser/points" in paths
