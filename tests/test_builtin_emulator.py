"""`scanlines run`'s built-in emulator: a process of its own (as a laser is), stopped after the
service, and gone when the process that started it is."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest
import serial

from driver.session import LMS2xx
from service.commands.run import EmulatorStartError, emulator_process
from tests._helpers import wait_until

pytestmark = pytest.mark.timeout(60)


def _alive(pid: int) -> bool:
    """Whether ``pid`` is a live process (not gone, not a zombie waiting to be reaped)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _emulators_of(parent: int) -> list[int]:
    """The pids of ``scanlines emulate`` processes whose parent is ``parent``."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                cmd = f.read().split(b"\0")
            with open(f"/proc/{entry}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
        except (FileNotFoundError, ProcessLookupError):
            continue
        if ppid == parent and b"emulate" in cmd and b"service.cli" in cmd:
            found.append(int(entry))
    return found


def test_the_builtin_emulator_is_a_device_in_its_own_process_and_session():
    with emulator_process() as path:
        (pid,) = _emulators_of(os.getpid())
        assert os.getsid(pid) != os.getsid(0)  # the terminal's Ctrl-C reaches the service, not it
        with LMS2xx(path, baud=500000, variant="180/0.5") as laser:  # a device behind the path
            assert laser.config.model == "LMS200"
            assert laser.found_baud == 9600  # it powered up as the real one does
    assert wait_until(lambda: not _alive(pid), timeout=10.0)  # stopped on leaving


def test_the_emulator_stops_when_the_process_that_started_it_is_gone():
    # A shell starts the emulator with --parent (its own pid), prints the emulator's pid and
    # exits: the emulator is adopted by another process and must stop by itself.
    shell = subprocess.run(
        ["sh", "-c", '"$0" -m service.cli emulate --parent $$ >/dev/null 2>&1 & echo $!', sys.executable],
        capture_output=True, text=True, timeout=30, check=True)
    pid = int(shell.stdout.strip())
    stopped = wait_until(lambda: not _alive(pid), timeout=15.0)
    if not stopped:
        os.kill(pid, signal.SIGKILL)  # leave no emulator behind a failing test
    assert stopped


def test_an_emulator_that_cannot_start_is_one_error_with_its_exit_status(monkeypatch):
    monkeypatch.setattr(sys, "executable", "/bin/false")
    with pytest.raises(EmulatorStartError, match="did not start: exit status 1") as info, emulator_process():
        pass
    assert info.value.exit_code == 1


def test_a_port_the_emulator_left_is_gone():
    with emulator_process() as path:
        pass
    assert wait_until(lambda: not os.path.exists(path), timeout=10.0)
    with pytest.raises(serial.SerialException):
        serial.Serial(path, 9600)
