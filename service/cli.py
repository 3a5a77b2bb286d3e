"""The ``scanlines`` command line.

Sub-commands live in :mod:`service.commands`, one module each, discovered at
start-up. An exception that carries an ``exit_code`` attribute (bad arguments,
a port that does not exist, a device that does not answer) is printed as one
line, without a traceback, and becomes the exit status.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import re
import sys

import service.commands as _commands

#: The order sub-commands are listed in ``--help``; any other module follows.
ORDER = ("run", "listen", "scan", "emulate", "record", "replay", "bench")


class UsageError(Exception):
    """A bad command-line argument or configuration value (exit status 2)."""

    exit_code = 2


def _command_modules() -> list[str]:
    found = [m.name for m in pkgutil.iter_modules(_commands.__path__) if not m.name.startswith("_")]
    return sorted(found, key=lambda n: (ORDER.index(n) if n in ORDER else len(ORDER), n))


_ROLE = re.compile(r":(?:mod|class|func|meth|attr|data|obj):`~?([^`]+)`")


def plain(text: str | None) -> str | None:
    """Docstring text as a terminal shows it: reST roles and double back-quotes removed."""
    if not text:
        return text
    return _ROLE.sub(r"\1", text).replace("``", "")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="scanlines",
        description="Live line maps from SICK LMS2xx laser scanners.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in _command_modules():
        importlib.import_module(f"service.commands.{name}").register(sub)
    for command in sub.choices.values():  # help texts come from docstrings
        command.description = plain(command.description)
        for action in command._actions:
            action.help = plain(action.help)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        status = args.func(args)
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # noqa: BLE001 - user-facing errors carry an exit code
        code = getattr(exc, "exit_code", None)
        if code is None:
            raise
        print(f"scanlines {args.command}: error: {exc}", file=sys.stderr)
        return int(code)
    return int(status or 0)


if __name__ == "__main__":
    sys.exit(main())
