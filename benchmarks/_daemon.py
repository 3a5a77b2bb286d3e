"""What the daemon benchmarks share: stopping the ``scanlines run`` they started."""

from __future__ import annotations

import os
import signal
import subprocess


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
