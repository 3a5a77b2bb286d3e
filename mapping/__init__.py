"""Line extraction from 2D laser scans: WSAC, with SMSM and IEPF baselines.

    from mapping import extract_lines
    lines = extract_lines(ranges, angles, method="wsac", seed=None, params=None)

``ranges`` metres (NaN = no return), ``angles`` radians, same length, scan order.
Each result is a `Line` in Hesse normal form ``x cos(alpha) + y sin(alpha) = r`` in
the scan's frame, with its readings, end points, covariance and segments. Every method's
segments obey the free-space rule (`mapping.freespace`): no segment spans a ray whose
reading lies clearly beyond or in front of it (a segment is what was observed).

Lines that keep their identity across scans, the sensor's motion from them, and a line
map of the whole run: `LineMapper` (`mapping.mapper`)::

    mapper = LineMapper()
    step = mapper.update(lines, ranges, angles, stamp=t, sequence=n)  # odometry= / pose=
    step.track_ids, step.pose, mapper.map_lines()
"""

from __future__ import annotations

import importlib

import numpy as np

from mapping.breakpoints import BreakpointParams
from mapping.cost import LineSetCost, params_cost
from mapping.freespace import cut_lines
from mapping.line import Line, Segment
from mapping.linemap import LineMap, MapLine
from mapping.lineset import LineSet
from mapping.mapper import POSE_SOURCES, LineMapper, MapperParams, MapperStep, Pose
from mapping.registration import Motion, RegistrationParams, register
from mapping.scanmatch import ScanMatchParams
from mapping.tracking import LineTracker, Track, TrackerParams, transform_line
from mapping.wsac import WSACParams, extract_wsac

__all__ = [
    "METHODS", "POSE_SOURCES", "BreakpointParams", "IEPFParams", "Line", "LineMap", "LineMapper",
    "LineSet", "LineSetCost", "LineTracker", "MapLine", "MapperParams", "MapperStep", "Motion",
    "Pose", "RegistrationParams", "SMSMParams", "ScanMatchParams", "Segment", "Track", "TrackerParams", "WSACParams",
    "extract_lines", "params_class", "register", "transform_line",
]

_DEFAULT_WSAC = WSACParams()

# method -> (module, extractor function, parameter class); smsm/iepf are imported on first use.
_BASELINES = {
    "smsm": ("mapping.smsm", "extract_smsm", "SMSMParams"),
    "iepf": ("mapping.iepf", "extract_iepf", "IEPFParams"),
}
#: The line extraction methods, the default first: the one list the CLI, the config and the
#: benchmark offer.
METHODS = ("wsac", *_BASELINES)


def __getattr__(name: str):
    # SMSMParams / IEPFParams without importing the baselines at package import.
    for module_name, _, params_name in _BASELINES.values():
        if name == params_name:
            return getattr(importlib.import_module(module_name), name)
    raise AttributeError(f"module 'mapping' has no attribute {name!r}")


def params_class(method: str) -> type:
    """The frozen parameter dataclass of ``method`` (one of :data:`METHODS`): `WSACParams`,
    ``SMSMParams`` or ``IEPFParams``. Raises ValueError naming the methods."""
    if method == "wsac":
        return WSACParams
    if method not in _BASELINES:
        raise ValueError(f"method must be one of {', '.join(METHODS)}; got {method!r}")
    module_name, _, params_name = _BASELINES[method]
    return getattr(importlib.import_module(module_name), params_name)


def _validate_scan(ranges, angles) -> tuple[np.ndarray, np.ndarray]:
    try:
        r = np.ascontiguousarray(ranges, dtype=float)
        a = np.ascontiguousarray(angles, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"ranges and angles must be numeric arrays: {exc}") from None
    if r.ndim != 1 or a.ndim != 1:
        raise ValueError(f"ranges and angles must be 1-D arrays, got shapes {r.shape} and {a.shape}")
    if r.size != a.size:
        raise ValueError(f"ranges and angles must have the same length, got {r.size} ranges and {a.size} angles")
    if r.size == 0:
        raise ValueError("empty scan: ranges and angles have no readings")
    if not np.isfinite(a).all():
        bad = np.flatnonzero(~np.isfinite(a))
        raise ValueError(f"angles must all be finite, {bad.size} are not (first at index {bad[0]})")
    if (r < 0).any():
        bad = np.flatnonzero(r < 0)
        raise ValueError(f"ranges must be >= 0 metres or NaN, {bad.size} are negative (first at index {bad[0]})")
    if np.isinf(r).any():
        raise ValueError("ranges must be finite or NaN (no return); got inf")
    return r, a


def extract_lines(ranges, angles, method: str = "wsac", seed=None, params=None, compiled: bool | None = None,
                  return_cost: bool = False):
    """The lines of one scan, as a list of `Line` sorted by their first reading (WSAC's: an
    `mapping.lineset.ExtractedLines`, a list that also carries them as a `LineSet`, which
    `LineMapper.update` then reads instead of the `Line` objects).

    ranges: metres, NaN where there is no return. angles: radians, same length, scan order.
    method: "wsac" (default), "smsm" or "iepf".
    seed: seed (int, or a numpy Generator) of the random search; None = fresh entropy.
    params: the method's parameter dataclass (`WSACParams`, ``SMSMParams``, ``IEPFParams``);
        None = its defaults.
    compiled: WSAC only: run its numba-compiled kernel (True; the first call compiles it or
        loads it from numba's cache), the same kernel interpreted (False; the same lines,
        20-50 ms per scan), or compiled when numba is importable (None).
    return_cost: True returns ``(lines, cost)``, ``cost`` the `mapping.cost.LineSetCost` of
        the lines (nats, total and per term) under the params' ``sigma``,
        ``free_space_sigmas`` and ``min_range`` (:func:`mapping.cost.params_cost`).

    A segment is what was observed (:mod:`mapping.freespace`): no returned segment is met by
    a ray whose finite range differs from the segment's range along it by more than the
    params' ``free_space_sigmas`` times ``sigma`` (the range noise, metres), beyond (the
    laser saw through) or in front (something else was seen there): segments are cut there,
    each piece keeps only the readings on its side, a line keeps its fit and readings and
    lists its pieces in ``segments``; a line left without a piece is dropped.

    Raises ValueError for mismatched lengths, non-finite angles, negative or infinite
    ranges, an empty scan, an unknown method or params of the wrong type. An all-NaN scan
    gives [].
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}; got {method!r}")
    r, a = _validate_scan(ranges, angles)
    if method == "wsac":
        params_cls, extract = WSACParams, extract_wsac
    else:
        module_name, func_name, params_name = _BASELINES[method]
        module = importlib.import_module(module_name)
        extract = getattr(module, func_name)
        params_cls = getattr(module, params_name, None)
    if params is None and params_cls is not None:
        params = _DEFAULT_WSAC if params_cls is WSACParams else params_cls()
    elif params_cls is not None and not isinstance(params, params_cls):
        raise ValueError(
            f"params for method {method!r} must be a {params_cls.__name__}, got {type(params).__name__}"
        )
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    lines = []
    if np.any(np.isfinite(r)):
        lines = extract_wsac(r, a, params, rng, compiled) if method == "wsac" else extract(r, a, params, rng)
    if method != "wsac":  # WSAC's kernel ends its segments by the same rule (mapping.wsac)
        with np.errstate(invalid="ignore"):
            returns = np.where(r > params.min_range, r, np.nan)  # at or below min_range: no return
        lines = cut_lines(lines, returns, a, params.sigma, params.free_space_sigmas)
    if return_cost:
        return lines, params_cost(r, a, lines, params)
    return lines
