"""What a device session is asked to do and how long it waits: plain, validated values.

:class:`SessionSettings` is everything :class:`driver.session.LMS2xx` takes
about the device (rate, variant, units, modes, reconnecting), checked once
here; :class:`Timeouts` and :class:`Backoff` are the conversation's timing.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from driver import messages as msg
from driver.errors import ConfigError
from driver.scan import MeasuringMode, Units, Variant
from driver.timing import BAUD_RATES

#: The variant asked for unless told otherwise (180 deg, 0.5 deg).
DEFAULT_VARIANT = Variant(180, 50)


@dataclass(frozen=True, slots=True)
class Timeouts:
    """Timing of the session, seconds (defaults are the device's own rules).

    ``reply`` / ``mode_switch`` / ``configure``: how long to wait for the reply
    to a normal request, a 20h mode switch and a 77h configuration write;
    ``tries``: attempts before :class:`DeviceTimeout`; ``nak_wait``: pause
    before resending a request the device NAKed (>= 30 ms) and ``nak_retries``
    how many NAKs in a row are tolerated; ``baud_settle``: pause after the host
    changes its rate before the first request at the new rate; ``idle``: line
    idle time after which a partial frame is abandoned (the device pauses at
    most 14 ms inside a telegram); ``detect_listen`` / ``detect_probe``: passive
    listening and probe-answer window per rate during rate detection;
    ``stall``: streaming with no scan for this long means the device is gone
    (None: five scan intervals, at least 1.5 s); ``write_gap``: at 500 kBd, a
    request whose paced write took this much longer than its pacing may have
    had a byte gap beyond the device's 6 ms limit (the writing thread was descheduled,
    e.g. by the GIL), so unless the device answers within ``nak_wait`` it is
    resent at once instead of after the reply timeout; ``ack_wait``: on close,
    a request not even ACKed within this time (the device ACKs within 60 ms) was
    missed by the device and is resent, up to ``tries`` times; ``reset`` /
    ``power_on``: how long a device reset waits for the 91h that
    acknowledges a 10h reset and then for the 90h the restarted device sends.
    """

    reply: float = 1.0
    mode_switch: float = 3.0
    configure: float = 15.0
    tries: int = 3
    nak_wait: float = 0.03
    nak_retries: int = 10
    baud_settle: float = 0.25
    idle: float = 0.04
    detect_listen: float = 0.06
    detect_probe: float = 0.25
    stall: float | None = None
    write_gap: float = 0.004
    ack_wait: float = 0.25
    reset: float = 60.0
    power_on: float = 30.0


@dataclass(frozen=True, slots=True)
class Backoff:
    """Reconnect delays, seconds: ``initial`` doubling up to ``maximum``;
    ``attempts`` None retries until the session is closed."""

    initial: float = 0.1
    maximum: float = 2.0
    attempts: int | None = None

    def delay(self, attempt: int) -> float:
        return min(self.maximum, self.initial * 2 ** max(0, attempt - 1))


@dataclass(frozen=True, slots=True)
class SessionSettings:
    """The session's options, normalised and checked (:class:`ConfigError` names the
    option and what it accepts). Field meanings: :class:`driver.session.LMS2xx`;
    ``port`` only names the device in messages here."""

    port: str = "lms2xx"
    baud: int = 38400
    variant: Variant = DEFAULT_VARIANT
    units: Units = Units.MM
    measuring_mode: MeasuringMode | None = None
    realtime_indices: bool = False
    address: int = 0
    reconnect: bool = True
    streaming: bool = True
    interlaced: bool = False
    means: int = 1
    subrange: tuple[int, int] | None = None
    timeouts: Timeouts = field(default_factory=Timeouts)
    backoff: Backoff = field(default_factory=Backoff)
    restore_on_close: bool = True

    def __post_init__(self) -> None:
        if self.baud not in BAUD_RATES:
            raise ConfigError(f"baud must be one of {', '.join(map(str, BAUD_RATES))} "
                              f"(got {self.baud!r})")
        if not 0 <= int(self.address) <= 0x7F:
            raise ConfigError(f"address must be 0..127 (got {self.address!r})")
        put = object.__setattr__
        put(self, "port", str(self.port))
        put(self, "baud", int(self.baud))
        put(self, "address", int(self.address))
        put(self, "variant", Variant.parse(self.variant))
        put(self, "means", 1 if self.means == 1 else msg.check_means(self.means))
        put(self, "subrange", None if self.subrange is None else msg.check_subrange(*self.subrange))
        if (self.means > 1 or self.subrange) and (self.interlaced or not self.streaming):
            raise ConfigError("mean values and sub-ranges are streamed scans: they do not go "
                              "with interlaced or polled scans")
        if self.subrange and self.subrange[1] > self.variant.n_values:
            raise ConfigError(f"sub-range {self.subrange[0]}:{self.subrange[1]} is beyond the "
                              f"{self.variant.n_values} values of variant {self.variant}")
        put(self, "units", Units.parse(self.units))
        if self.measuring_mode is not None:
            put(self, "measuring_mode", MeasuringMode.parse(self.measuring_mode))
        put(self, "realtime_indices", bool(self.realtime_indices))
        put(self, "interlaced", bool(self.interlaced))


__all__ = ["DEFAULT_VARIANT", "Backoff", "SessionSettings", "Timeouts"]
