"""``scanlines listen``: the reference Zenoh client; prints each lines message as one JSON line.

By default it connects to the local daemon (``tcp/127.0.0.1:7447``) as a peer
that listens nowhere, subscribes to ``scanlines/<sensor>/lines`` (every sensor
without ``--sensor``) and writes every message to stdout, one per line, as
received (see the README, "Payload schema"). ``--count N`` exits after N.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import queue
import sys
import threading
from typing import Any

from service.config import DEFAULT_ENDPOINT, ConfigError, _endpoints, _key_chunks


def _count(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid value {text!r}; accepted: an integer >= 1") \
            from None
    return n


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
    p.set_defaults(func=main)


def key_for(args: argparse.Namespace) -> str:
    if args.key:
        return args.key
    prefix = _key_chunks("prefix", False)(args.prefix)
    sensor = "*" if args.sensor is None else _key_chunks("sensor", True)(args.sensor)
    return f"{prefix}/{sensor}/lines"


def main(args: argparse.Namespace) -> int:
    import zenoh

    from service.zenoh_config import client_config

    key = key_for(args)
    try:
        zenoh.KeyExpr(key)
    except Exception:  # noqa: BLE001 - zenoh raises its own error type
        raise ConfigError(f"--key: invalid key expression {key!r}; accepted: chunks separated by "
                          "/, with * and ** as whole chunks (e.g. scanlines/*/lines)") from None
    connect = _endpoints("connect")(args.connect or [DEFAULT_ENDPOINT])
    if args.count is not None and args.count < 1:
        raise ConfigError(f"--count: invalid value {args.count}; accepted: an integer >= 1")
    conf = client_config(connect, config_file=args.zenoh_config)
    received = 0
    # A ring of samples: the printing thread can never hold up Zenoh's network thread.
    samples: queue.Queue = queue.Queue(maxsize=1024)
    done = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        with contextlib.suppress(queue.Full):
            samples.put_nowait(sample.payload.to_bytes())

    with zenoh.open(conf) as session:
        sub = session.declare_subscriber(key, on_sample)
        print(f"scanlines listen: subscribed to {key} via {', '.join(connect)}", file=sys.stderr,
              flush=True)
        try:
            while not done.is_set():
                try:
                    body = samples.get(timeout=0.2)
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
            sub.undeclare()
    return 0
