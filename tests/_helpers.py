"""What the tests share, once: waiting on a condition, a free loopback port, the CLI in a
subprocess, a daemon in its own process group, a Zenoh subscriber that collects, quick
device timing for the emulator.

Imported as ``from tests._helpers import ...``; the fixtures built on these are in
``tests/conftest.py``.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

#: The checkout (the folder holding ``tests/``).
REPO = Path(__file__).resolve().parent.parent

#: Emulator timing cut down so tests are quick (the real device: 3 s to switch modes, up to
#: 60 s to boot): seconds, as ``fixtures.emulator.DeviceSettings`` keywords.
FAST_DEVICE = dict(mode_switch_delay=0.01, boot_delay=0.05)


def emulate(faults=None, **settings):
    """An :class:`fixtures.emulator.Emulator` (a device on a pty; use it as a context
    manager) with :data:`FAST_DEVICE` timing and ``settings`` (``DeviceSettings`` keywords,
    which win), under ``faults`` (``fixtures.emulator.Faults``; none by default)."""
    from fixtures.emulator import DeviceSettings, Emulator, Faults

    return Emulator(DeviceSettings(**{**FAST_DEVICE, **settings}), faults or Faults())


@contextmanager
def benchmark_script(name: str):
    """``benchmarks/<name>.py`` imported as a module (the scripts are not a package), for
    the tests that check a benchmark's own functions; removed from sys.modules after."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, REPO / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        sys.modules.pop(spec.name, None)


def wait_until(cond: Callable[[], object], timeout: float = 10.0, step: float = 0.01) -> bool:
    """True as soon as ``cond()`` is true, polled every ``step`` s; after ``timeout`` s, the
    last ``cond()``. The timeout is how long a loaded machine may take, not an expectation."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(step)
    return bool(cond())


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on (the kernel's pick)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback_endpoint() -> str:
    """A Zenoh endpoint on a free loopback port: ``tcp/127.0.0.1:PORT``."""
    return f"tcp/127.0.0.1:{free_port()}"


def cli(command: str, *args: str, timeout: float = 60.0, **kw) -> subprocess.CompletedProcess:
    """``scanlines COMMAND ARGS`` (as ``python -m service.cli``) run to its end from the
    checkout, output captured as text; ``kw`` go to :func:`subprocess.run`."""
    return subprocess.run([sys.executable, "-m", "service.cli", command, *args],
                          capture_output=True, text=True, timeout=timeout,
                          **{"cwd": REPO, **kw})


@contextmanager
def daemon(*args: str, command: str = "run"):
    """``scanlines run ARGS`` (or ``command``) in its own process group, stdout and stderr
    read into ``proc.output`` (a list of lines) as they come; killed if still running at
    the end."""
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", command, *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True, cwd=REPO)
    output: list[str] = []
    reader = threading.Thread(target=lambda: output.extend(proc.stdout), daemon=True)
    reader.start()
    proc.output = output  # type: ignore[attr-defined]
    try:
        yield proc
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
        reader.join(5)


def terminate(proc: subprocess.Popen, timeout: float = 15.0) -> int:
    """SIGTERM, then the exit status (within ``timeout`` s)."""
    proc.send_signal(signal.SIGTERM)
    return proc.wait(timeout)


class Collector:
    """JSON messages received on a Zenoh key expression (``msgs``; each with its encoding
    under ``_encoding``), gathered by a subscriber on ``session``."""

    def __init__(self, session, key: str) -> None:
        self.msgs: list[dict] = []
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample) -> None:
        msg = json.loads(sample.payload.to_bytes())
        msg["_encoding"] = str(sample.encoding)
        with self.lock:
            self.msgs.append(msg)

    def count(self, **match) -> int:
        """How many messages have every ``key=value`` of ``match``."""
        with self.lock:
            return sum(all(m.get(k) == v for k, v in match.items()) for m in self.msgs)


def two_wall_scan():
    """(ranges m, angles rad, wall_ids): wall 1 is y = 2 for beams 0..59, wall 2 is x = -3
    for beams 60..99 (100 beams from 0.3 to 2.8 rad, noiseless)."""
    import numpy as np

    angles = np.linspace(0.3, 2.8, 100)
    wall_ids = np.where(np.arange(100) < 60, 1, 2)
    ranges = np.where(wall_ids == 1, 2.0 / np.sin(angles), -3.0 / np.cos(angles))
    return ranges, angles, wall_ids


def line_of_beams(ranges, angles, idx):
    """The TLS `Line` of the readings ``idx`` of a scan (metres, radians)."""
    import numpy as np

    from mapping.fit import fit_tls, make_line

    idx = np.asarray(idx)
    x, y = ranges[idx] * np.cos(angles[idx]), ranges[idx] * np.sin(angles[idx])
    return make_line(x, y, idx, fit_tls(x, y))
