"""The sockets this process listens on, as the kernel reports them (Linux ``/proc``).

Zenoh's Python API has no call that lists the locators a session listens on,
and Rerun's gRPC server reports a failed bind only in its log. Both are checked
here against the kernel's own table: the listening TCP sockets (and bound UDP
sockets) whose inode is one of this process's file descriptors. On systems
without ``/proc`` :func:`own_listening` returns ``None`` and callers fall back
to what they asked for.
"""

from __future__ import annotations

import ipaddress
import os
import socket
from typing import NamedTuple

_TCP_LISTEN = "0A"
_UDP_UNCONNECTED = "07"


class Bound(NamedTuple):
    """One listening socket: ``transport`` "tcp" or "udp", ``host`` an IP address, ``port``."""

    transport: str
    host: str
    port: int

    @property
    def is_loopback(self) -> bool:
        return ipaddress.ip_address(self.host).is_loopback

    def address(self) -> str:
        """``host:port``, IPv6 in brackets (Zenoh's locator syntax)."""
        return f"[{self.host}]:{self.port}" if ":" in self.host else f"{self.host}:{self.port}"


def _decode_address(hex_addr: str) -> tuple[str, int]:
    """``/proc/net/tcp``'s ``0100007F:1D27`` (or the 32-digit IPv6 form) -> ("127.0.0.1", 7463)."""
    ip_hex, port_hex = hex_addr.split(":")
    raw = bytes.fromhex(ip_hex)
    # The kernel prints each 32-bit word in host (little-endian on Linux x86/arm) order.
    words = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))
    family = socket.AF_INET if len(words) == 4 else socket.AF_INET6
    host = socket.inet_ntop(family, words)
    if family == socket.AF_INET6 and ipaddress.ip_address(host).ipv4_mapped:
        host = str(ipaddress.ip_address(host).ipv4_mapped)
    return host, int(port_hex, 16)


def _own_socket_inodes() -> set[str]:
    inodes = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue  # closed meanwhile
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    return inodes


def own_listening() -> set[Bound] | None:
    """Every TCP socket this process has in LISTEN and every unconnected bound UDP socket;
    ``None`` where ``/proc`` is not available."""
    if not os.path.isdir("/proc/self/fd"):
        return None
    try:
        inodes = _own_socket_inodes()
        found: set[Bound] = set()
        for table, transport, state in (("tcp", "tcp", _TCP_LISTEN), ("tcp6", "tcp", _TCP_LISTEN),
                                        ("udp", "udp", _UDP_UNCONNECTED),
                                        ("udp6", "udp", _UDP_UNCONNECTED)):
            path = f"/proc/self/net/{table}"
            if not os.path.exists(path):
                continue
            with open(path, encoding="ascii") as fh:
                next(fh)  # header
                for row in fh:
                    cols = row.split()
                    if len(cols) > 9 and cols[3] == state and cols[9] in inodes:
                        host, port = _decode_address(cols[1])
                        found.add(Bound(transport, host, port))
        return found
    except (OSError, ValueError):
        return None


def listens_here(host: str, port: int) -> bool | None:
    """Whether this process has a TCP socket listening on ``host:port``; ``None`` if unknown."""
    own = own_listening()
    if own is None:
        return None
    return any(b.transport == "tcp" and b.port == port and b.host == host for b in own)


def tcp_port_free(host: str, port: int) -> bool:
    """Whether a TCP listener could bind ``host:port`` now (SO_REUSEADDR, as servers set it,
    so a port in TIME_WAIT counts as free and only a live listener as taken)."""
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True
