"""What the commands share on the terminal: the log format and how to name a command.

Used by ``run``, ``replay``, ``record`` and ``listen`` (and :mod:`service.app`), so no
command imports another.
"""

from __future__ import annotations

import logging
import os
import shutil
import sys
from pathlib import Path


def setup_logging() -> None:
    """Log INFO and up to stderr with a time stamp, unless logging is already set up."""
    root = logging.getLogger()
    if not root.handlers:
        logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                            format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def plural(n: int, what: str) -> str:
    """``1 scan``, ``2 scans``."""
    return f"{n} {what}{'' if n == 1 else 's'}"


def command_path(name: str) -> str:
    """How to run this installation's console script ``name`` from the current directory:
    the bare name when PATH finds this very script (an activated venv), else its path,
    relative when it lies below the working directory; ``python -m service.cli`` when
    scanlines runs from a source tree without its scripts."""
    here = Path(sys.executable).parent / name
    if not here.exists():
        return f"{sys.executable} -m service.cli" if name == "scanlines" else name
    found = shutil.which(name)
    if found and Path(found).resolve() == here.resolve():
        return name
    rel = os.path.relpath(here)
    return rel if not rel.startswith("..") else str(here)


__all__ = ["command_path", "plural", "setup_logging"]
