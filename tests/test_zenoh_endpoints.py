"""What `scanlines run` says it listens on is what Zenoh really listens on; an endpoint in
use is one short line."""

from __future__ import annotations

import json
import socket
import sys

import pytest
import zenoh

from service.app import describe_zenoh
from service.config import ServiceConfig
from service.console import command_path
from service.sinks.zenoh_sink import ZenohSink
from service.sockets import Bound
from service.zenoh_config import client_config, real_endpoints, session_config
from tests._helpers import Collector, cli, daemon, terminate, wait_until

pytestmark = pytest.mark.timeout(90)


def test_run_with_a_zenoh_config_prints_the_endpoint_zenoh_really_listens_on(tmp_path):
    conf = tmp_path / "robot.json5"
    conf.write_text(json.dumps({"mode": "peer", "listen": {"endpoints": ["tcp/127.0.0.1:0"]},
                                "scouting": {"multicast": {"enabled": False},
                                             "gossip": {"enabled": False}}}))
    with daemon("--zenoh-config", str(conf), "--sensor", "cfg", "--rerun", "off") as proc:
        assert wait_until(lambda: any("watch the lines" in line for line in proc.output), 30), \
            proc.output
        start = "".join(proc.output)
        listening = next(line for line in proc.output if "zenoh: listening on" in line)
        endpoint = listening.split("listening on ")[1].split()[0]
        host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
        assert host == "127.0.0.1" and int(port) > 0, listening
        assert f"(from --zenoh-config {conf})" in listening
        assert "WARNING" not in start
        hint = next(line for line in proc.output if "watch the lines" in line)
        assert f"--connect {endpoint}" in hint
        # The printed endpoint is the real one: a client connecting there gets the lines.
        with zenoh.open(client_config([endpoint])) as session:
            lines = Collector(session, "scanlines/cfg/lines")
            assert wait_until(lambda: lines.count(sensor="cfg") >= 3, 30)
        assert terminate(proc) == 0


def test_real_endpoints_name_each_socket_with_the_configured_protocol():
    bound = {Bound("tcp", "::", 40001), Bound("tcp", "127.0.0.1", 7447)}
    assert real_endpoints(["tls/[::]:0", "tcp/127.0.0.1:7447"], bound) == [
        "tcp/127.0.0.1:7447", "tls/[::]:40001"]


def test_a_listener_on_all_interfaces_is_a_loud_warning_and_the_hint_uses_loopback():
    sink = ZenohSink(session_config(listen=["tcp/127.0.0.1:0"]))  # never opened
    sink.listening = ["tcp/[::]:40001"]
    lines = describe_zenoh(ServiceConfig(zenoh_config="robot.json5"), sink)
    assert "zenoh: listening on tcp/[::]:40001 (from --zenoh-config robot.json5)" in lines
    assert any(line.startswith("zenoh: WARNING: tcp/[::]:40001 can be reached from other "
                               "machines") for line in lines), lines
    assert lines[-1].endswith("listen --sensor lms0 --connect tcp/[::1]:40001")


def test_an_endpoint_in_use_is_one_short_line_naming_it_and_the_option():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        endpoint = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
        proc = cli("run", "--listen", endpoint, "--rerun", "off")
    assert proc.returncode == 2, proc.stdout + proc.stderr
    errors = [line for line in proc.stderr.splitlines() if "error" in line.lower()]
    assert len(errors) == 1, proc.stderr
    assert f"--listen: {endpoint}: address already in use (by another scanlines run?" in errors[0]
    assert ".cargo" not in errors[0] and " at /" not in errors[0] and len(errors[0]) < 400
    assert "Traceback" not in proc.stderr


def test_hints_name_the_script_path_when_the_venv_is_not_on_path(monkeypatch, tmp_path):
    from pathlib import Path

    bindir = Path(sys.executable).parent
    if not (bindir / "scanlines").exists():
        pytest.skip("scanlines is not installed as a console script next to this python")
    monkeypatch.setenv("PATH", "/usr/bin:/bin")
    monkeypatch.chdir(tmp_path)
    assert command_path("scanlines") == str(bindir / "scanlines")
    monkeypatch.chdir(bindir.parent)
    assert command_path("rerun") == "bin/rerun"
    monkeypatch.setenv("PATH", f"{bindir}:/usr/bin:/bin")
    assert command_path("scanlines") == "scanlines"


@pytest.mark.parametrize("command", ["run", "listen"])
def test_a_bad_meeting_port_in_the_environment_is_one_line_exit_2(command):
    import os

    env = dict(os.environ, SCANLINES_ZENOH_PORT="74x7")
    proc = cli(command, *(["--rerun", "off"] if command == "run" else []), env=env)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "SCANLINES_ZENOH_PORT: invalid port '74x7'; accepted: 1..65535" in proc.stderr
    assert "Traceback" not in proc.stderr
