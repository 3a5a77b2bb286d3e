"""What the daemon benchmarks share: the status and delivery lines they read, a free
loopback port, waiting for the daemon to stream on the compiled kernel, and stopping it."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import time
from collections.abc import Callable

#: The daemon's status line: scans/s, dropped, missed and WSAC's backend.
STATUS = re.compile(r"status \S+: ([\d.]+) scans/s.*dropped (\d+), missed (\d+).*WSAC (\w+)")
#: Its delivery lines at exit: sink, delivered, failed, dropped.
DELIVERY = re.compile(r"(\w+) delivered (\d+), failed (\d+), dropped (\d+)")


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_compiled(daemon: subprocess.Popen, log_text: Callable[[], str], timeout: float = 120.0) -> None:
    """Wait until the daemon's status lines say it streams on the compiled kernel (a cold
    numba cache compiles for ~20 s); RuntimeError with its log's end if it exits or the
    ``timeout`` (s) passes first, then one second to settle."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        st = STATUS.findall(log_text())
        if st and st[-1][3] != "interpreted":
            break
        if daemon.poll() is not None:
            raise RuntimeError("the daemon exited:\n" + log_text()[-3000:])
        time.sleep(0.2)
    else:
        raise RuntimeError("the daemon never streamed on the compiled kernel:\n" + log_text()[-3000:])
    time.sleep(1.0)  # settle


def stop_daemon(daemon: subprocess.Popen, timeout: float = 20.0) -> int | None:
    """SIGTERM the daemon (started with ``start_new_session=True``) and wait ``timeout``
    seconds for it; past that, SIGKILL its process group. Its exit status, or None when
    it had to be killed."""
    daemon.send_signal(signal.SIGTERM)
    try:
        return daemon.wait(timeout)
    except subprocess.TimeoutExpired:
        os.killpg(daemon.pid, signal.SIGKILL)
        return None
