"""What the device conversation (:mod:`driver.conversation`) tells its caller.

Actions (:class:`Action`) are for the caller to carry out on the port and
confirm with :meth:`Conversation.action_done`: :class:`OpenPort`,
:class:`ClosePort`, :class:`SetBaud`, :class:`FlushInput`, :class:`Write`.
Notices need no answer: :class:`ScanReceived`, :class:`SessionEvent`,
:class:`RequestStarted`, :class:`RequestDone`. :class:`SessionStats` are the
conversation's counters; :class:`PortLost` and :class:`Aborted` the errors a
request can end with besides those of :mod:`driver.errors`.
"""

from __future__ import annotations

from dataclasses import dataclass

from driver.errors import DriverError
from driver.scan import Scan
from driver.timing import byte_gap


class Action:
    """Something the caller does to the port, then confirms with
    :meth:`Conversation.action_done`."""

    __slots__ = ()


@dataclass(frozen=True, eq=False, slots=True)
class OpenPort(Action):
    """Open the port (8N1, no flow control) at ``rate`` bit/s and start reading it.
    A failure is confirmed with the :class:`~driver.errors.PortError` that says why."""

    rate: int


@dataclass(frozen=True, eq=False, slots=True)
class ClosePort(Action):
    """Stop reading and close the port (never fails)."""


@dataclass(frozen=True, eq=False, slots=True)
class SetBaud(Action):
    """Set the host UART to ``rate`` bit/s; drop what was read at the old rate."""

    rate: int


@dataclass(frozen=True, eq=False, slots=True)
class FlushInput(Action):
    """Discard bytes received but not yet read."""


@dataclass(frozen=True, eq=False, slots=True)
class Write(Action):
    """Write ``data`` (a request, or the rate probe) at ``rate``: back to back when
    ``byte_gap`` is 0, else each byte at least ``byte_gap`` seconds after the previous
    one (500 kBd). Confirm with ``took``, the seconds the write lasted (a late write
    may have broken the 6 ms rule)."""

    data: bytes
    rate: int

    @property
    def byte_gap(self) -> float:
        return byte_gap(self.rate)


@dataclass(frozen=True, slots=True)
class ScanReceived:
    """A streamed scan, decoded, numbered and timestamped."""

    scan: Scan


@dataclass(frozen=True, slots=True)
class RequestStarted:
    """A request/reply exchange begins: ``request`` (a :mod:`driver.messages` request)
    answered by one of ``codes`` within ``timeout`` s per try (``tries``, ``ack_wait``:
    None for the defaults). A notice for logs and spies; the bytes follow as :class:`Write`."""

    request: object
    codes: frozenset[int]
    timeout: float
    tries: int | None = None
    ack_wait: float | None = None


@dataclass(frozen=True, slots=True)
class RequestDone:
    """The outcome of the intention that returned ``handle``: ``value`` or ``error``."""

    handle: int
    value: object = None
    error: BaseException | None = None


@dataclass(frozen=True, slots=True)
class SessionEvent:
    """Something that happened to the session, for the ``on_event`` hook.

    ``kind``: "connected", "disconnected", "power_cycle", "stalled",
    "reconnect_failed", "reconnected", "gave_up", "reset" (a 10h reset done and
    the configuration re-applied), "reset_failed"; ``time`` seconds since the
    epoch; ``error`` the exception behind it, if any; ``attempt`` the reconnect
    attempt number; ``delay`` the wait before the next attempt (seconds).
    """

    #: Every ``kind`` the session emits.
    KINDS = ("connected", "disconnected", "power_cycle", "stalled", "reconnect_failed",
             "reconnected", "gave_up", "reset", "reset_failed")

    kind: str
    message: str
    time: float
    error: BaseException | None = None
    attempt: int = 0
    delay: float = 0.0


@dataclass(slots=True)
class SessionStats:
    """Counters since the session was created.

    ``telegrams`` valid telegrams received; ``scans`` scans decoded;
    ``crc_errors`` / ``resyncs`` frames rejected by CRC / candidate frames
    abandoned (any reason) by the decoder; ``naks`` NAKs the device answered a
    request with; ``timeouts`` request attempts that got no reply in time;
    ``reconnects`` successful reconnections (``reconnect_attempts`` tries);
    ``dropped`` scans pushed out of the queue unread; ``protocol_errors``
    telegrams whose data did not fit their code; ``unrelated`` valid telegrams
    that matched no request (e.g. a late reply); ``late_writes`` requests
    whose 500 kBd write was held up long enough to break the 6 ms rule
    (``resends`` of them were resent because the device stayed silent);
    ``resets`` device resets done by :meth:`LMS2xx.reset_device`; ``missed`` sequence
    numbers skipped (scans the device sent that never became a scan here: lost on the line,
    rejected by CRC, abandoned, or the time across a reconnect).
    """

    telegrams: int = 0
    scans: int = 0
    crc_errors: int = 0
    resyncs: int = 0
    naks: int = 0
    timeouts: int = 0
    reconnects: int = 0
    dropped: int = 0
    reconnect_attempts: int = 0
    protocol_errors: int = 0
    unrelated: int = 0
    bytes_in: int = 0
    late_writes: int = 0
    resends: int = 0
    resets: int = 0
    missed: int = 0


class PortLost(DriverError):
    """The port failed under the session (a reconnect follows when enabled)."""


class Aborted(DriverError):
    """A request was interrupted because the session is closing."""


__all__ = ["Aborted", "Action", "ClosePort", "FlushInput", "OpenPort", "PortLost", "RequestDone",
           "RequestStarted", "ScanReceived", "SessionEvent", "SessionStats", "SetBaud", "Write"]
