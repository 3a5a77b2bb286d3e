"""``scanlines listen``: the reference Zenoh client; prints each lines message as one JSON line.

By default it connects to the local daemons' meeting point
(``tcp/127.0.0.1:7447``) as a peer that listens nowhere and learns there every
daemon on this machine, subscribes to ``scanlines/<sensor>/lines`` (every
sensor without ``--sensor``) and writes every message to stdout, one per line,
as received (see the README, "Payload schema"). ``--count N`` exits after N.
On stderr it says what it waits for, which publishers come and go (their
liveliness tokens ``<prefix>/<sensor>/alive``) and, when none shows up within
``--hint-after`` seconds, how to check.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import queue
import sys
import threading
import time
from typing import Any

from service import validators
from service.config import DEFAULT_ENDPOINT, ConfigError

#: Default seconds without any publisher before listen says how to check.
HINT_AFTER = 5.0


def _count(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid value {text!r}; accepted: an integer >= 1") \
            from None
    return n


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not value >= 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"invalid value {text!r}; accepted: seconds >= 0")
    return value


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("listen", help="print the lines a running service publishes "
                              "(one JSON object per line)", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sensor", metavar="NAME", default=None,
                   help="only this sensor (default: every sensor, '*')")
    p.add_argument("--prefix", metavar="KEY", default="scanlines",
                   help="key prefix the service publishes under (default: scanlines)")
    p.add_argument("--key", metavar="KEYEXPR", default=None,
                   help="subscribe to this key expression instead (default: "
                        "<prefix>/<sensor or *>/lines)")
    p.add_argument("--connect", metavar="ENDPOINT", action="append", default=None,
                   help=f"endpoint of the service or a router; repeatable (default: {DEFAULT_ENDPOINT})")
    p.add_argument("--zenoh-config", metavar="FILE", default=None,
                   help="Zenoh JSON5 config file, used as is (default: the safe built-in config)")
    p.add_argument("--count", metavar="N", type=_count, default=None,
                   help="exit after N messages (default: run until Ctrl-C)")
    p.add_argument("--hint-after", metavar="S", type=_seconds, default=HINT_AFTER,
                   help="seconds without any publisher before saying how to check "
                        f"(default: {HINT_AFTER:g})")
    p.set_defaults(func=main)


def key_for(args: argparse.Namespace) -> str:
    if args.key:
        return args.key
    prefix = validators.key_chunks("prefix", False)(args.prefix)
    sensor = "*" if args.sensor is None else validators.key_chunks("sensor", True)(args.sensor)
    return f"{prefix}/{sensor}/lines"


def alive_key_for(args: argparse.Namespace, key: str) -> str:
    """The liveliness tokens of the publishers ``key`` listens to: ``<prefix>/<sensor>/alive``,
    or for a custom ``--key`` ending in ``/lines``, the same path ending in ``/alive``."""
    if args.key:
        base = key[:-len("/lines")] if key.endswith("/lines") else f"{key}/*"
        return f"{base}/alive" if base else "**/alive"
    return key[:-len("/lines")] + "/alive"


def _note(text: str) -> None:
    print(f"scanlines listen: {text}", file=sys.stderr, flush=True)


def no_publisher_hint(alive_key: str, via: str, seconds: float) -> str:
    """What to check when no publisher showed up within ``seconds``."""
    from service.console import command_path

    return (f"no publisher yet after {seconds:g} s (no liveliness token on {alive_key} via {via}); "
            f"is a service running? start one with: {command_path('scanlines')} run; one on "
            "another machine or port needs --connect tcp/HOST:PORT (its start line says where it "
            "listens); check one directly with: " + command_path("scanlines")
            + " listen --connect tcp/127.0.0.1:PORT")


def main(args: argparse.Namespace) -> int:
    import zenoh

    from service.zenoh_config import client_config, meeting_endpoint

    key = key_for(args)
    try:
        zenoh.KeyExpr(key)
    except Exception:  # noqa: BLE001 - zenoh raises its own error type
        raise ConfigError(f"--key: invalid key expression {key!r}; accepted: chunks separated by "
                          "/, with * and ** as whole chunks (e.g. scanlines/*/lines)") from None
    connect = validators.endpoints("connect")(args.connect or [meeting_endpoint()])
    if args.count is not None and args.count < 1:
        raise ConfigError(f"--count: invalid value {args.count}; accepted: an integer >= 1")
    conf = client_config(connect, config_file=args.zenoh_config)
    received = 0
    # A ring of samples: the printing thread can never hold up Zenoh's network thread.
    samples: queue.Queue = queue.Queue(maxsize=1024)
    done = threading.Event()

    alive_key = alive_key_for(args, key)
    via = ", ".join(connect) if not args.zenoh_config else f"the endpoints in {args.zenoh_config}"
    # Publishers seen (their liveliness token keys), fed from Zenoh's thread.
    events: queue.Queue = queue.Queue()

    def on_sample(sample: zenoh.Sample) -> None:
        with contextlib.suppress(queue.Full):
            samples.put_nowait(sample.payload.to_bytes())

    def on_alive(sample: zenoh.Sample) -> None:
        events.put((sample.kind == zenoh.SampleKind.PUT, str(sample.key_expr)))

    with zenoh.open(conf) as session:
        sub = session.declare_subscriber(key, on_sample)
        alive_sub = session.liveliness().declare_subscriber(alive_key, on_alive, history=True)
        _note(f"subscribed to {key} via {via}; waiting for publishers (liveliness {alive_key}); "
              "Ctrl-C to stop")
        alive: set[str] = set()
        hint_at = time.monotonic() + args.hint_after
        try:
            while not done.is_set():
                while not events.empty():
                    up, token = events.get_nowait()
                    if up and token not in alive:
                        _note(f"publisher {token[:-len('/alive')]} is up")
                        alive.add(token)
                    elif not up and token in alive:
                        _note(f"publisher {token[:-len('/alive')]} is gone")
                        alive.discard(token)
                if hint_at is not None and (alive or received):
                    hint_at = None
                elif hint_at is not None and time.monotonic() >= hint_at:
                    _note(no_publisher_hint(alive_key, via, args.hint_after))
                    hint_at = None
                try:
                    body = samples.get(timeout=0.1)
                except queue.Empty:
                    continue
                try:
                    msg = json.loads(body)
                except ValueError:
                    print(f"scanlines listen: skipped a message that is not JSON ({len(body)} bytes)",
                          file=sys.stderr)
                    continue
                sys.stdout.write(json.dumps(msg, separators=(",", ":")) + "\n")
                sys.stdout.flush()
                received += 1
                if args.count is not None and received >= args.count:
                    break
        except (KeyboardInterrupt, BrokenPipeError):
            pass
        finally:
            alive_sub.undeclare()
            sub.undeclare()
    return 0
