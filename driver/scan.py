"""Measured values (B0h) to scans and back, without any I/O.

Scan frame (see docs/DESIGN.md): the LMS numbers its beams counter-clockwise
from its right-hand side, so beam angle 0 points to the device's right and
pi/2 straight ahead; a reading (r, angle) is the point x = r cos(angle),
y = r sin(angle). A 180 deg scan spans 0..pi, a 100 deg one 40..140 deg.

A value word of a B0 telegram holds a distance in its low bits and flag bits
above it; how many bits are distance depends on the measuring mode set with
77h (13 for the 8/80 m modes, 14 for 16 m, 15 for 32 m). The top few distance
codes are not distances but reasons for no return (0x1FFF no measurement,
0x1FFE dazzle, ... in 13 bits; 0x3FFx in 14, 0x7FFx in 15). They become NaN
ranges, with the reason kept per reading.

:func:`decode_scan` is two table look-ups per telegram (a distance word
indexes a precomputed table of ranges and one of reasons), so a scan costs a
few numpy calls whatever its size; :func:`encode_values` is its inverse, used
by the emulator.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass
from enum import IntEnum
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np

from driver.errors import ConfigError, ProtocolError

if TYPE_CHECKING:
    from driver.messages import MeasuredValues


# ------------------------------------------------------------------------ units

class Units(IntEnum):
    """Distance unit of the value words (77h block E, B0 count word bits 14-15)."""

    CM = 0
    MM = 1

    @property
    def metres(self) -> float:
        """Metres per count."""
        return 0.01 if self is Units.CM else 0.001

    @classmethod
    def parse(cls, value: str | int | Units) -> Units:
        """``"mm"`` / ``"cm"`` (any case), 0 / 1 or a :class:`Units`."""
        if isinstance(value, str):
            try:
                return cls[value.strip().upper()]
            except KeyError:
                pass
        elif isinstance(value, int) and not isinstance(value, bool):
            try:
                return cls(value)
            except ValueError:
                pass
        raise ConfigError(f"units must be one of: mm, cm (got {value!r})")

    def __str__(self) -> str:
        return self.name.lower()


# ------------------------------------------------------------- measuring modes

class MeasuringMode(IntEnum):
    """The 77h measuring modes (block D): how a value word splits into distance
    and flag bits, and the range that gives.

    ========================  ====  ==========  ==============  =========================
    member                    code  range       distance bits   flag bits (bit 0 first)
    ========================  ====  ==========  ==============  =========================
    FIELDS_DAZZLE_8M          00h   8 / 80 m    0-12            field A, field B, dazzle
    REFLECTOR_8M              01h   8 / 80 m    0-12            reflector level (3 bits)
    FIELDS_ABC_8M             02h   8 / 80 m    0-12            field A, B, C
    REFLECTOR_16M             03h   16 m        0-13            reflector level (2 bits)
    FIELDS_16M                04h   16 m        0-13            field A, field B
    REFLECTOR_32M             05h   32 m        0-14            reflector
    FIELD_A_32M               06h   32 m        0-14            field A
    IMMEDIATE_32M             0Fh   32 m        0-15            none
    REFLECTIVITY              3Fh   -           (energy values, not distances)
    ========================  ====  ==========  ==============  =========================

    "8 / 80 m" is 8 m in mm units and 80 m in cm units.
    """

    FIELDS_DAZZLE_8M = 0x00
    REFLECTOR_8M = 0x01
    FIELDS_ABC_8M = 0x02
    REFLECTOR_16M = 0x03
    FIELDS_16M = 0x04
    REFLECTOR_32M = 0x05
    FIELD_A_32M = 0x06
    IMMEDIATE_32M = 0x0F
    REFLECTIVITY = 0x3F

    DEFAULT = 0x00

    @property
    def distance_bits(self) -> int:
        return _MODE_SPECS[self][0]

    @property
    def distance_mask(self) -> int:
        return (1 << self.distance_bits) - 1

    @property
    def flag_names(self) -> tuple[str, ...]:
        """Names of the flag bits above the distance, lowest first."""
        return _MODE_SPECS[self][1]

    @property
    def flag_bits(self) -> int:
        return 16 - self.distance_bits

    @property
    def code_base(self) -> int:
        """Distance word of the no-return codes with the low nibble cleared
        (0x1FF0, 0x3FF0 or 0x7FF0)."""
        return _MODE_SPECS[self][2]

    @property
    def too_far_code(self) -> int:
        """The code for a distance beyond the maximum; every distance word from it
        up is a code, not a distance."""
        return self.code_base | 0x7

    @property
    def max_value(self) -> int:
        """Largest distance word that is a distance."""
        return self.too_far_code - 1

    def max_range(self, units: Units | int) -> float:
        """Largest representable range in metres in ``units``."""
        return self.max_value * Units(units).metres

    @property
    def has_distances(self) -> bool:
        return self is not MeasuringMode.REFLECTIVITY

    @classmethod
    def parse(cls, value: str | int) -> MeasuringMode:
        """A mode code (int, or ``"0x04"`` / ``"4"``) or a member name."""
        try:
            if isinstance(value, str):
                text = value.strip()
                if text.upper() in cls.__members__:
                    return cls[text.upper()]
                value = int(text, 0)
            return cls(value)
        except (ValueError, TypeError):
            accepted = ", ".join(f"{m.value:#04x} ({m.name})" for m in cls if m.name != "DEFAULT")
            raise ConfigError(f"measuring mode must be one of: {accepted} (got {value!r})") from None


# (distance bits, flag names, code base)
_MODE_SPECS: dict[int, tuple[int, tuple[str, ...], int]] = {
    0x00: (13, ("field_a", "field_b", "dazzle"), 0x1FF0),
    0x01: (13, ("reflector_0", "reflector_1", "reflector_2"), 0x1FF0),
    0x02: (13, ("field_a", "field_b", "field_c"), 0x1FF0),
    0x03: (14, ("reflector_0", "reflector_1"), 0x3FF0),
    0x04: (14, ("field_a", "field_b"), 0x3FF0),
    0x05: (15, ("reflector",), 0x7FF0),
    0x06: (15, ("field_a",), 0x7FF0),
    # Immediate mode has 16 distance bits and no flags; its codes are taken to be
    # the 32 m ones (its range is 32 m), and any word above them is "too far".
    0x0F: (16, (), 0x7FF0),
    0x3F: (16, (), 0xFFF0),
}


# --------------------------------------------------------------------- reasons

class Reason(IntEnum):
    """Why a reading has no range. Values are the 8/80 m codes; a mode's own code
    (0x3FFx for 16 m, 0x7FFx for 32 m) is :meth:`code`."""

    OK = 0
    NO_MEASUREMENT = 0x1FFF
    DAZZLE = 0x1FFE
    OPERATION_OVERFLOW = 0x1FFD
    SNR_TOO_LOW = 0x1FFB
    READ_ERROR = 0x1FFA
    TOO_FAR = 0x1FF7

    def code(self, mode: MeasuringMode | int = MeasuringMode.DEFAULT) -> int:
        """The distance word that means this reason in ``mode``."""
        if self is Reason.OK:
            raise ValueError("Reason.OK has no code")
        return MeasuringMode(mode).code_base | (self & 0xF)


def _reason_by_nibble() -> np.ndarray:
    # Words in the code band whose nibble names no documented reason (8, 9, C)
    # are above the largest distance too, so they count as TOO_FAR.
    table = np.full(16, Reason.TOO_FAR, dtype=np.uint16)
    for reason in Reason:
        if reason is not Reason.OK:
            table[reason & 0xF] = reason
    return table


_REASON_BY_NIBBLE = _reason_by_nibble()


@lru_cache(maxsize=32)
def _lookup_tables(mode: MeasuringMode, units: Units) -> tuple[np.ndarray, np.ndarray]:
    """Range (metres, NaN for codes) and reason of every distance word of ``mode``."""
    words = np.arange(1 << mode.distance_bits, dtype=np.uint32)
    is_code = words >= mode.too_far_code
    in_band = words <= (mode.code_base | 0xF)
    reasons = np.where(is_code, np.where(in_band, _REASON_BY_NIBBLE[words & 0xF], Reason.TOO_FAR),
                       Reason.OK).astype(np.uint16)
    ranges = np.where(is_code, np.nan, words * units.metres)
    ranges.flags.writeable = False
    reasons.flags.writeable = False
    return ranges, reasons


# --------------------------------------------------------------------- variant

#: The variants 3Bh accepts: (field of view in degrees, resolution in 1/100 deg).
VARIANTS = ((180, 100), (180, 50), (100, 100), (100, 50), (100, 25))
_VARIANT_TEXT = ", ".join(f"{a}/{r / 100:g}" for a, r in VARIANTS)


@dataclass(frozen=True, slots=True)
class Variant:
    """Field of view and angular resolution of a scan.

    ``angle`` is the field of view in degrees (180 or 100); ``resolution`` the
    angular step in 1/100 degree (100, 50 or 25), as the 3Bh command takes them.
    """

    angle: int = 180
    resolution: int = 50

    def __post_init__(self) -> None:
        if (self.angle, self.resolution) not in VARIANTS:
            raise ConfigError(
                f"variant must be one of {_VARIANT_TEXT} (angle/resolution in degrees; "
                f"got {self.angle}/{self.resolution / 100:g})")

    @classmethod
    def parse(cls, text: str | Variant) -> Variant:
        """``"180/0.5"`` (field of view / resolution, both in degrees)."""
        if isinstance(text, Variant):
            return text
        m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d*\.?\d+)\s*(?:deg)?\s*", str(text))
        if m:
            angle, res = int(m.group(1)), round(float(m.group(2)) * 100)
            if (angle, res) in VARIANTS:
                return cls(angle, res)
        raise ConfigError(
            f"variant must be one of {_VARIANT_TEXT} (field of view/resolution in degrees; "
            f"got {text!r})")

    @classmethod
    def from_n_values(cls, n: int) -> Variant:
        """The variant whose complete scan has ``n`` values."""
        for angle, res in VARIANTS:
            if angle * 100 // res + 1 == n:
                return cls(angle, res)
        raise ProtocolError(f"no variant has {n} values per scan")

    @property
    def n_values(self) -> int:
        """Readings in a complete scan (181, 361, 101, 201 or 401)."""
        return self.angle * 100 // self.resolution + 1

    @property
    def start_angle(self) -> float:
        """Angle of the first reading, radians (0 for 180 deg, 40 deg for 100 deg)."""
        return math.radians((180 - self.angle) / 2)

    @property
    def step(self) -> float:
        """Angle between readings, radians."""
        return math.radians(self.resolution / 100)

    def angles(self) -> np.ndarray:
        """Beam angles of a complete scan in radians (read-only, ascending)."""
        return _angles((180 - self.angle) * 50, self.resolution, self.n_values)

    def __str__(self) -> str:
        return f"{self.angle}/{self.resolution / 100:g}"


@lru_cache(maxsize=64)
def _angles(start_centideg: int, step_centideg: int, n: int) -> np.ndarray:
    a = np.deg2rad((start_centideg + step_centideg * np.arange(n)) / 100.0)
    a.flags.writeable = False
    return a


def partial_angles(partial: int, n: int) -> np.ndarray:
    """Beam angles (radians) of interlaced partial scan ``partial`` (0..3) with ``n``
    values: a 180 deg field in 1 deg steps starting at ``partial`` x 0.25 deg."""
    return _angles(25 * partial, 100, n)


# ---------------------------------------------------------------- config, scan

@dataclass(frozen=True, slots=True)
class DeviceConfig:
    """What the device was set to when a scan was taken.

    ``baud`` in bit/s; ``realtime_indices`` whether B0 telegrams carry the scan /
    telegram counters (77h block C bit 1); ``model`` and ``firmware`` as the
    device reports them (BAh / B1h), empty when unknown.
    """

    variant: Variant = Variant()
    units: Units = Units.MM
    measuring_mode: MeasuringMode = MeasuringMode.DEFAULT
    baud: int = 9600
    realtime_indices: bool = False
    model: str = ""
    firmware: str = ""

    def __post_init__(self) -> None:
        # Accept the plain forms ("180/0.5", "mm", 4) and store the typed ones.
        object.__setattr__(self, "variant", Variant.parse(self.variant))
        object.__setattr__(self, "units", Units.parse(self.units))
        object.__setattr__(self, "measuring_mode", MeasuringMode.parse(self.measuring_mode))

    def replace(self, **changes) -> DeviceConfig:
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True, eq=False, slots=True)
class Scan:
    """One decoded scan (or one interlaced partial scan).

    ``ranges`` metres (float64, NaN for no return); ``angles`` radians (the scan
    frame above; read-only, shared between scans); ``reasons`` per reading
    (uint16 :class:`Reason` values, 0 for a range); ``flags`` per reading
    (uint8: the bits above the distance shifted down, named by
    ``config.measuring_mode.flag_names``); ``timestamp`` seconds since the epoch
    (the host's estimate of when the telegram's last byte left the device);
    ``sequence`` the host's count of scans; ``scan_counter`` / ``telegram_counter``
    the device's real-time indices (None unless enabled); ``partial`` the
    interlaced partial number 0..3 (None for a complete scan); ``first`` the
    0-based number, in the variant's values, of the first reading (0 unless the
    device sent a sub-range, B7h/BFh) and ``means`` the number of scans each
    reading is the mean of (1 unless B6h/BFh).
    """

    ranges: np.ndarray
    angles: np.ndarray
    reasons: np.ndarray
    flags: np.ndarray
    timestamp: float
    sequence: int
    scan_counter: int | None
    telegram_counter: int | None
    partial: int | None
    config: DeviceConfig
    first: int = 0
    means: int = 1

    def __len__(self) -> int:
        return len(self.ranges)

    @property
    def valid(self) -> np.ndarray:
        """Mask of readings with a range."""
        return self.reasons == Reason.OK

    def points(self) -> np.ndarray:
        """(N, 2) points x, y in metres in the scan frame (NaN rows for no return)."""
        return np.column_stack((self.ranges * np.cos(self.angles),
                                self.ranges * np.sin(self.angles)))


# -------------------------------------------------------------------- decoding

def decode_scan(values: MeasuredValues, config: DeviceConfig, timestamp: float = 0.0,
                sequence: int = 0) -> Scan:
    """Turn a B0 reply into a :class:`Scan`.

    The distance/flag split comes from ``config.measuring_mode`` (the telegram does
    not say); the units come from the telegram's count word (``config.units`` is
    replaced in the scan's config if they differ). A complete scan must have the
    variant's number of values, else :class:`ProtocolError`; an interlaced partial
    scan gets the angles of its partial. ``timestamp`` (seconds since the epoch)
    and ``sequence`` are the caller's.
    """
    mode = config.measuring_mode
    if not mode.has_distances:
        raise ConfigError("measuring mode 3Fh (REFLECTIVITY) sends energy values, not "
                          "distances; use one of the distance modes 00h-06h, 0Fh")
    raw = values.values
    n = len(raw)
    first = values.first_index
    if values.interlaced:
        angles = partial_angles(values.partial, n)
        partial: int | None = values.partial
    elif getattr(values, "last", None) is not None:  # a sub-range (B7h, BFh)
        if first + n > config.variant.n_values:
            raise ProtocolError(f"measured values: sub-range {first + 1}..{first + n}, but "
                                f"variant {config.variant} has {config.variant.n_values} values")
        angles = config.variant.angles()[first:first + n]
        partial = None
    else:
        if n != config.variant.n_values:
            raise ProtocolError(f"measured values: {n} values, but variant {config.variant} "
                                f"has {config.variant.n_values}")
        angles = config.variant.angles()
        partial = None
    units = values.units
    if units != config.units:
        config = dataclasses.replace(config, units=units)
    range_table, reason_table = _lookup_tables(mode, units)
    distance = raw & mode.distance_mask
    return Scan(
        ranges=range_table[distance],
        angles=angles,
        reasons=reason_table[distance],
        flags=(raw >> mode.distance_bits).astype(np.uint8),
        timestamp=timestamp,
        sequence=sequence,
        scan_counter=values.scan_counter,
        telegram_counter=values.telegram_counter,
        partial=partial,
        config=config,
        first=first,
        means=values.means,
    )


def encode_values(ranges_m, config: DeviceConfig, reasons=None, flags=None) -> np.ndarray:
    """Value words (uint16) for ranges in metres: the inverse of :func:`decode_scan`.

    Ranges are rounded to the nearest count in ``config.units``; a range at or
    beyond the mode's maximum (inf included) becomes the TOO_FAR code, a negative
    one 0. Where ``reasons`` (array of :class:`Reason`) is not OK its code is sent
    whatever the range; a NaN range without a reason is sent as NO_MEASUREMENT.
    ``flags`` (per reading, lowest flag bit first) fill the bits above the distance.
    """
    mode = MeasuringMode(config.measuring_mode)
    scale = Units(config.units).metres
    r = np.asarray(ranges_m, dtype=np.float64)
    counts = np.rint(r / scale)
    missing = np.isnan(counts)
    words = np.clip(np.where(missing, 0.0, counts), 0, mode.too_far_code).astype(np.uint32)
    codes = np.where(missing, np.uint32(Reason.NO_MEASUREMENT.code(mode)), np.uint32(0))
    if reasons is not None:
        reasons = np.asarray(reasons, dtype=np.uint32)
        codes = np.where(reasons != 0, mode.code_base | (reasons & 0xF), codes)
    words = np.where(codes != 0, codes, words)
    if flags is not None and mode.flag_bits:
        flag_mask = (1 << mode.flag_bits) - 1
        words |= (np.asarray(flags, dtype=np.uint32) & flag_mask) << mode.distance_bits
    return words.astype(np.uint16)


__all__ = [
    "VARIANTS", "DeviceConfig", "MeasuringMode", "Reason", "Scan", "Units", "Variant",
    "decode_scan", "encode_values", "partial_angles",
]
