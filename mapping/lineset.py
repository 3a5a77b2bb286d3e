"""A scan's lines as arrays (`LineSet`): what registration and tracking vectorise over.

    lines_xy = LineSet.from_lines(lines, ranges, angles)   # the scan frame
    in_world = lines_xy.transformed(pose)                  # pose = the scan frame's (x, y, theta)

Every array is in one frame; :meth:`LineSet.transformed` moves all of them at once with
the covariances propagated (the pose itself taken as exact).

WSAC's lines come as an :class:`ExtractedLines`: a list of `Line` that also carries the same
lines as arrays, so :meth:`LineSet.from_lines` reads no `Line` attribute for them.
"""

from __future__ import annotations

import contextlib
import importlib
import math
import threading
from dataclasses import dataclass

import numpy as np

from mapping import _lineset_kernel as _plain_kernels
from mapping.line import Line, frozen_instance

__all__ = ["ExtractedLines", "LineSet", "compose", "invert", "wrap_angle"]

_TWO_PI = 2.0 * math.pi


def wrap_angle(angle):
    """Angles (rad, scalar or array) wrapped into (-pi, pi], as `Line.alpha`."""
    return math.pi - np.mod(math.pi - np.asarray(angle, dtype=float), _TWO_PI)


def compose(a, b) -> np.ndarray:
    """The pose ``a ∘ b`` (x m, y m, theta rad): ``b`` given in the frame whose pose is ``a``."""
    ax, ay, at = (float(v) for v in a)
    bx, by, bt = (float(v) for v in b)
    c, s = math.cos(at), math.sin(at)
    return np.array([ax + c * bx - s * by, ay + s * bx + c * by, float(wrap_angle(at + bt))])


def invert(a) -> np.ndarray:
    """The inverse pose of ``a`` (x m, y m, theta rad): ``compose(a, invert(a)) == 0``."""
    ax, ay, at = (float(v) for v in a)
    c, s = math.cos(at), math.sin(at)
    return np.array([-c * ax - s * ay, s * ax - c * ay, float(wrap_angle(-at))])


@dataclass(frozen=True, eq=False)
class LineSet:
    """n lines, their k segments and their m readings, as arrays in one frame.

    r: (n,) metres >= 0; alpha: (n,) rad, the Hesse normal form x cos(alpha) + y sin(alpha) = r.
    covariance: (n, 2, 2) of (r, alpha) (m^2, m rad, rad^2).
    segments: (k, 2, 2) end points (metres) of the observed pieces: segments[i, 0] the start,
        segments[i, 1] the end. segment_line: (k,) the line each piece belongs to.
    points: (m, 2) metres, the readings the lines explain; point_line: (m,) their line.
    n_points: (n,) readings per line.
    """

    r: np.ndarray
    alpha: np.ndarray
    covariance: np.ndarray
    segments: np.ndarray
    segment_line: np.ndarray
    points: np.ndarray
    point_line: np.ndarray
    n_points: np.ndarray

    def __len__(self) -> int:
        return len(self.r)

    @classmethod
    def empty(cls) -> LineSet:
        return cls(np.zeros(0), np.zeros(0), np.zeros((0, 2, 2)), np.zeros((0, 2, 2)),
                   np.zeros(0, dtype=np.intp), np.zeros((0, 2)), np.zeros(0, dtype=np.intp),
                   np.zeros(0, dtype=np.intp))

    @classmethod
    def from_lines(cls, lines: list[Line], ranges=None, angles=None) -> LineSet:
        """The lines of one scan; with ``ranges`` and ``angles`` (metres, radians: the scan
        the lines were found in) also their readings, else ``points`` is empty."""
        if not lines:
            return cls.empty()
        carried = lines.carried() if isinstance(lines, ExtractedLines) else None
        if carried is not None:
            arrays, indices = carried
            if ranges is None or angles is None:
                return arrays
            points, point_line = _scan_points(ranges, angles, indices, arrays.n_points)
            return frozen_instance(cls, r=arrays.r, alpha=arrays.alpha, covariance=arrays.covariance,
                                   segments=arrays.segments, segment_line=arrays.segment_line, points=points,
                                   point_line=point_line, n_points=arrays.n_points)
        # One pass over the lines' attributes (the cost here is Python's, per attribute read).
        r, alpha, covariance, ends, segment_line, n_points, indices, counts = [], [], [], [], [], [], [], []
        for i, ln in enumerate(lines):
            r.append(ln.r)
            alpha.append(ln.alpha)
            covariance.append(ln.covariance)
            n_points.append(ln.n_points)
            indices.append(ln.indices)
            counts.append(len(ln.indices))
            for piece in ln.segments:
                ends.append(piece.start)
                ends.append(piece.end)
                segment_line.append(i)
        if ranges is not None and angles is not None:
            points, point_line = _scan_points(ranges, angles, np.concatenate(indices).astype(np.intp, copy=False),
                                              np.array(counts, dtype=np.intp))
        else:
            points, point_line = np.zeros((0, 2)), np.zeros(0, dtype=np.intp)
        return cls(np.array(r, dtype=float), np.array(alpha, dtype=float),
                   np.array(covariance, dtype=float).reshape(-1, 2, 2), np.array(ends, dtype=float).reshape(-1, 2, 2),
                   np.array(segment_line, dtype=np.intp), points, point_line, np.array(n_points, dtype=np.intp))

    def transformed(self, pose) -> LineSet:
        """The same lines in the parent frame, where this frame's pose is ``pose`` (x m, y m,
        theta rad): a point p becomes R(theta) p + (x, y). Covariances are propagated with
        the pose taken as exact; a line whose r turns negative is written with the opposite
        normal (r >= 0 always)."""
        return self._moved(pose, np.ascontiguousarray(self.points, dtype=float), self.point_line)

    def transformed_lines(self, pose) -> LineSet:
        """:meth:`transformed` of the lines, their covariances and segments only: ``points`` and
        ``point_line`` empty (the mapper's world-frame set: neither the map nor the next scan's
        registration, which takes it as the reference, reads a reference's readings)."""
        return self._moved(pose, _NO_POINTS, _NO_POINT_LINE)

    def _moved(self, pose, points: np.ndarray, point_line: np.ndarray) -> LineSet:
        """The lines moved by ``pose`` (:meth:`transformed`), with ``points`` (C-contiguous
        float64 (m, 2), this frame's) moved and ``point_line`` their lines."""
        if type(pose) is np.ndarray and pose.dtype is _FLOAT and pose.shape == (3,):
            x, y, theta = pose.tolist()  # a mapper's pose: floats at once
        else:
            x, y, theta = (float(v) for v in pose)
        r, alpha, cov, segments, points = _kernels().transform(
            np.ascontiguousarray(self.r, dtype=float), np.ascontiguousarray(self.alpha, dtype=float),
            np.ascontiguousarray(self.covariance, dtype=float), np.ascontiguousarray(self.segments, dtype=float),
            points, x, y, theta)
        return frozen_instance(LineSet, r=r, alpha=alpha, covariance=cov, segments=segments,
                               segment_line=self.segment_line, points=points, point_line=point_line,
                               n_points=self.n_points)


class ExtractedLines(list):
    """A scan's lines as WSAC returns them (`mapping.extract_lines`): a list of `Line`, and
    the same lines as a `LineSet` in the scan frame (no ``points``) with ``indices``, their
    readings' scan indices line after line, made from the extraction's arrays at once.

    The `Line` objects share those arrays (a line's ``covariance`` is a row of
    ``arrays.covariance``, a segment's ``start``/``end`` rows of ``arrays.segments``, its
    ``indices`` a slice of ``indices``). :meth:`carried` gives them only while the list
    holds the very lines it was made with, in order: changed in any way, it is a list like
    any other (`LineSet.from_lines` then reads the `Line` objects). A copy or a pickle of
    it is a plain list of (copies of) its lines.
    """

    def __init__(self, lines: list[Line], arrays: LineSet, indices: np.ndarray) -> None:
        super().__init__(lines)
        self._members = list(lines)
        self._arrays, self._indices = arrays, indices

    def __reduce_ex__(self, protocol):
        # a copy's Line arrays would no longer be views of the carried arrays
        return list, (list(self),)

    def carried(self) -> tuple[LineSet, np.ndarray] | None:
        """(arrays, indices) of the lines as made, or None once the list has changed."""
        # list equality of Lines (eq=False) is identity, element by element, in C
        if not list.__eq__(self, self._members):
            return None
        return self._arrays, self._indices


def _scan_points(ranges, angles, indices: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(m, 2) the readings ``indices`` (m,) of the scan (``ranges`` metres, ``angles`` rad)
    as points, and (m,) the line of each (``counts[i]`` readings for line i, in order)."""
    cos_a, sin_a = _beam_directions(angles)
    return _kernels().scan_points(kernel_array(ranges), cos_a, sin_a, indices, counts)


def _beam_directions(angles) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin of the scan's beam ``angles`` (rad), kept for the next scan with the same
    angles (a scanner's are the same every scan)."""
    cached = _DIRECTIONS  # one tuple, replaced whole: safe to read from any thread
    angles = np.asarray(angles, dtype=float)
    # the same bytes, the same angles to the bit (a fraction of np.array_equal's cost)
    if cached is not None and cached[0].shape == angles.shape and cached[3] == angles.tobytes():
        return cached[1], cached[2]
    return _remember_directions(angles)


def kernel_array(values) -> np.ndarray:
    """``values`` as a C-contiguous, writable float64 array (a copy only when needed): numba
    compiles a separate specialisation for read-only arrays, and a driver scan's arrays are
    read-only while the warm-up's are not, so a kernel given one would compile on a scan."""
    # an array already so, returned at once: np.require's own checks cost ~1.5 us a call,
    # several calls a scan
    if type(values) is np.ndarray and values.dtype == _FLOAT and values.flags.carray:
        return values
    return np.require(values, dtype=float, requirements=("C", "W"))


_FLOAT = np.dtype(float)
#: No readings: what `LineSet.transformed_lines` moves (the same specialisation of `transform`
#: as any scan's points, C-contiguous writable float64).
_NO_POINTS = np.zeros((0, 2))
_NO_POINT_LINE = np.zeros(0, dtype=np.intp)


def _remember_directions(angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    global _DIRECTIONS
    flat = np.ascontiguousarray(angles, dtype=float)
    remembered = (flat.copy(), np.cos(flat), np.sin(flat), flat.tobytes())
    _DIRECTIONS = remembered
    return remembered[1], remembered[2]


#: (angles, their cos, their sin, the angles' bytes) of the last scan's beams
_DIRECTIONS: tuple[np.ndarray, np.ndarray, np.ndarray, bytes] | None = None


class KernelSwitch:
    """Which kernel module a module of `mapping` runs: ``plain`` (the interpreted kernels:
    the same results, slower) until the compiled one (``compiled``, a module name under
    `mapping`) has been loaded and every kernel run once (:meth:`ready` after
    `mapping.linemap.compile_kernels`), so no scan ever waits for numba to compile; inside
    :meth:`compiling`, in that thread only, the compiled one (the warm-up runs it there)."""

    def __init__(self, plain, compiled: str) -> None:
        self.plain, self.compiled_name = plain, compiled
        self.compiled = None
        self.is_ready = False
        self._local = threading.local()

    def current(self):
        if self.compiled is not None and (self.is_ready or getattr(self._local, "on", False)):
            return self.compiled
        return self.plain

    def load(self) -> bool:
        """Import the compiled module (numba compiles on first call); False without numba."""
        try:
            self.compiled = importlib.import_module(f"mapping.{self.compiled_name}")
        except ImportError:  # pragma: no cover - numba is a dependency
            return False
        return True

    @contextlib.contextmanager
    def compiling(self):
        self._local.on = True
        try:
            yield
        finally:
            self._local.on = False

    def ready(self) -> None:
        self.is_ready = True


def _kernels():
    """The kernels to run (:class:`KernelSwitch`); ``_KERNELS`` when set (a test's choice)."""
    return _KERNELS if _KERNELS is not None else SWITCH.current()


_KERNELS = None
SWITCH = KernelSwitch(_plain_kernels, "_lineset_numba")
