"""``scanlines scan`` in a subprocess: output against the emulator, and every bad input
as exit status 2 with one clear line and no traceback."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from tests._helpers import REPO, cli, emulate

pytestmark = pytest.mark.timeout(60)


def scan_cli(*args: str, timeout: float = 30.0, preexec=None, code=None):
    """``scanlines scan ARGS``; with ``code``, that Python code run as the CLI instead."""
    if code is None:
        return cli("scan", *args, timeout=timeout, preexec_fn=preexec)
    return subprocess.run([sys.executable, "-c", code, "scan", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=REPO, preexec_fn=preexec)


def assert_usage_error(proc, *words: str) -> None:
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = [line for line in proc.stderr.splitlines() if "error" in line]
    assert len(lines) == 1, proc.stderr
    for word in words:
        assert word in lines[0], f"{word!r} not in {lines[0]!r}"


@pytest.fixture
def emu():
    with emulate(initial_baud=9600) as e:
        yield e


def test_json_lines_match_the_emulator(emu):
    proc = scan_cli("--port", emu.path, "--baud", "500000", "--count", "5")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) == 5
    objs = [json.loads(line) for line in lines]
    history = list(emu.history)
    for obj in objs:
        assert set(obj) >= {"sequence", "timestamp", "ranges", "angles"}
        assert len(obj["ranges"]) == len(obj["angles"]) == 361
        assert obj["angles"][0] == 0.0 and math.isclose(obj["angles"][-1], math.pi, rel_tol=1e-6)
        entry = min(history, key=lambda e: abs(e.t_end - obj["timestamp"]))
        expected = [None if math.isnan(r) else round(float(r), 4) for r in entry.ranges]
        assert obj["ranges"] == expected
    assert [o["sequence"] for o in objs] == sorted(o["sequence"] for o in objs)
    assert emu.wait_for(lambda e: e.baud == 9600 and e.mode == 0x25, timeout=2.0)


def test_no_returns_are_null(emu):
    proc = scan_cli("--port", emu.path, "--baud", "500000", "--count", "3")
    assert proc.returncode == 0, proc.stderr
    ranges = [r for line in proc.stdout.splitlines() for r in json.loads(line)["ranges"]]
    assert None in ranges  # the 8 m mode: far walls and spurious readings are no-returns
    assert all(r is None or 0 <= r <= 8.2 for r in ranges)


def test_text_format(emu):
    proc = scan_cli("--port", emu.path, "--baud", "500000", "--count", "3", "--format", "text",
                    "--variant", "100/1", "--units", "cm")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) == 3
    assert all("/101 returns" in line and "median" in line for line in lines)


def test_without_a_port_the_built_in_emulator_is_used():
    pytest.importorskip("fixtures.emulator")
    proc = scan_cli("--count", "2", "--variant", "180/1")
    assert proc.returncode == 0, proc.stderr
    assert "built-in emulator" in proc.stderr
    objs = [json.loads(line) for line in proc.stdout.splitlines()]
    assert len(objs) == 2 and all(len(o["ranges"]) == 181 for o in objs)


@pytest.mark.parametrize("args, words", [
    (["--baud", "115200"], ["--baud", "115200", "9600", "19200", "38400", "500000"]),
    (["--baud", "fast"], ["--baud", "9600", "500000"]),
    (["--variant", "180/0.25"], ["--variant", "180/1", "180/0.5", "100/0.25"]),
    (["--variant", "wide"], ["--variant", "180/0.5"]),
    (["--units", "inch"], ["--units", "mm", "cm"]),
    (["--count", "-3"], ["--count"]),
    (["--format", "xml"], ["--format", "json", "text"]),
])
def test_bad_options_exit_2_naming_the_option_and_accepted_values(args, words):
    assert_usage_error(scan_cli("--port", "/dev/null", *args), *words)


def test_unknown_port(tmp_path):
    path = str(tmp_path / "ttyUSB9")
    assert_usage_error(scan_cli("--port", path), path, "does not exist")


def test_not_a_serial_port(tmp_path):
    path = tmp_path / "plain-file"
    path.write_text("")
    assert_usage_error(scan_cli("--port", str(path)), str(path), "not a serial port")


def test_a_directory_is_not_a_serial_port(tmp_path):
    proc = scan_cli("--port", str(tmp_path))
    assert_usage_error(proc, str(tmp_path), "is a directory, not a serial port")
    assert "Errno" not in proc.stderr


def test_port_with_nothing_on_it():
    master, slave = os.openpty()
    try:
        path = os.ttyname(slave)
        proc = scan_cli("--port", path, timeout=20)
        assert_usage_error(proc, path, "no LMS2xx answers", "9600", "19200", "38400", "500000")
    finally:
        os.close(master)
        os.close(slave)


# Run the CLI as an unprivileged user: root opens any file whatever its mode. The
# imports happen before dropping privileges (the interpreter lives under /root).
_AS_NOBODY = ("import gettext, locale, os, sys\n"
              "import service.cli as cli\n"
              "cli.build_parser()\n"
              "os.setgroups([]); os.setgid(65534); os.setuid(65534)\n"
              "sys.exit(cli.main(sys.argv[1:]))\n")


def test_permission_denied():
    master, slave = os.openpty()
    try:
        path = os.ttyname(slave)
        os.chmod(path, 0)
        if os.geteuid() == 0:
            proc = scan_cli("--port", path, code=_AS_NOBODY)
        else:
            proc = scan_cli("--port", path)
        assert_usage_error(proc, path, "permission denied", "dialout")
    finally:
        os.close(master)
        os.close(slave)


def test_scan_to_json_is_valid_json_with_nulls():
    from driver.scan import DeviceConfig, Scan, Variant
    from service.commands.scan import scan_to_json

    variant = Variant(100, 100)
    ranges = np.linspace(1.0, 2.0, variant.n_values)
    ranges[[0, 50]] = np.nan
    scan = Scan(ranges, variant.angles(), np.zeros(101, np.uint16), np.zeros(101, np.uint8),
                1.5e9, 7, None, None, None, DeviceConfig(variant=variant))
    obj = json.loads(scan_to_json(scan))
    assert obj["sequence"] == 7 and obj["timestamp"] == 1.5e9
    assert obj["ranges"][0] is None and obj["ranges"][50] is None
    assert obj["ranges"][1] == round(1.0 + 1 / 100, 4)


@pytest.mark.parametrize("signame", ["SIGTERM", "SIGINT"])
def test_a_signal_stops_streaming_and_returns_the_device_to_9600(emu, signame):
    # `timeout 60 scanlines scan --count 0`, a supervisor, Ctrl-C: the device must be
    # left at its power-on state (25h, 9600 Bd), not streaming at the session's rate.
    import signal

    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "scan", "--port", emu.path,
                             "--baud", "38400", "--count", "0", "--format", "text"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    try:
        first = proc.stdout.readline()  # a scan has been printed: the device is streaming
        assert first.startswith("#"), proc.stderr.read() if proc.poll() is not None else first
        assert emu.baud == 38400 and emu.mode == 0x24
        proc.send_signal(getattr(signal, signame))
        _out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == {"SIGTERM": 0, "SIGINT": 130}[signame], err
    assert "Traceback" not in err
    assert emu.wait_for(lambda e: e.baud == 9600 and e.mode == 0x25, timeout=2.0)
