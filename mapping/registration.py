"""Rigid motion from lines: register a scan's lines to reference lines (the map's tracks).

    motion = register(scan, reference, prior=(x, y, theta), prior_covariance=cov3, params=None)

``scan`` and ``reference`` are `mapping.lineset.LineSet`; the result is the pose of the
scan's frame in the reference's frame (a point p of the scan is R(theta) p + (x, y) there),
with its covariance and a flag where the geometry does not constrain it.

How: the reference is moved into the prior's frame (so a rotation error turns lines about
the sensor, not about a far world origin), then

1. fast path: starting at the prior, each scan line is matched to the reference line whose
   (r, alpha) lies within a gate (widened by the prior's uncertainty on the first
   iterations) and whose extent its segments overlap; the pose is refined point-to-line
   (below). When enough of the scan's line length agrees, that is the answer;
2. global path, otherwise (a poor prior, a big step): every scan x reference line pair
   votes theta = alpha_ref - alpha_scan (mod pi, weighted by length); at each of the top
   rotations, two non-parallel correspondences of the longest scan lines fix (x, y)
   (linear: r_ref = +-r_scan + n_ref . t); every hypothesis is scored by the scan line
   length that agrees with the reference (r/alpha gate AND extent overlap), the best are
   refined, and the prior breaks near-ties. The prior counts as a mixture whose rare part is
   a turn on the spot of any angle: a fit two lines fix that turned but hardly moved costs
   its translation's distance plus ``turn_cost``, so a sudden turn is not dropped by the
   prior's gate while a jump of the same Mahalanobis distance still is.

Refinement: Gauss-Newton on the squared distances of the scan's readings (or, without
readings, of its segments taken as uniformly filled) to their matched reference lines,
fused with the prior as a MAP estimate. The sums over a line's readings reduce to its
first and second moments, so an iteration costs O(lines), not O(readings). Each line is
weighted robustly (Cauchy on its RMS distance) and by the reference line's own r variance.
The covariance is the inverse of the final information (prior + lines, readings' sigma
pooled from their scatter about their own lines); ``degenerate`` where the lines alone
leave a direction unconstrained (a corridor along its axis, one wall, no match).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mapping.line import frozen_instance
from mapping.lineset import LineSet, compose, wrap_angle

__all__ = ["Motion", "RegistrationParams", "compiled_loaded", "load_compiled", "register"]

#: The compiled fast path (`mapping._registration_numba`) once :func:`load_compiled` made it
#: ready in this process; None: the numpy path.
_KERNELS = None


@dataclass(frozen=True)
class RegistrationParams:
    """Parameters of :func:`register`.

    alpha_gate: rad; a scan line (moved by the pose) matches a reference line whose normal
        is within this angle (mod pi).
    r_gate: metres; ... and whose distance from the sensor is within this much.
    extent_margin: metres; ... and whose extent its segments overlap, or come this close to.
    prior_sigmas: gates are widened by this many standard deviations of the prior on the
        first iterations of the fast path.
    robust_scale: a line whose RMS distance to its reference line is this many reading
        sigmas weighs half (Cauchy weight).
    sigma_floor: metres; the least readings' sigma used for the information.
    iterations: Gauss-Newton iterations of one refinement.
    accept_support: the fast path's answer stands when at least this fraction of the scan's
        line length agrees with the reference; otherwise the global search runs.
    max_step: metres; the global search considers translations up to this far from the prior.
    rotation_bin: rad; width of the rotation vote's bins.
    rotations: rotation peaks the global search tries.
    anchors: longest scan lines whose correspondences propose translations.
    min_pair_angle: rad; two correspondences fix a translation when their reference normals
        differ by at least this much.
    refine_best: hypotheses of the global search refined.
    prior_gate: hypotheses farther from the prior than this (squared Mahalanobis distance,
        3 dof; 16.27 passes 99.9 %) are dropped, unless none is nearer.
    tie_fraction: hypotheses whose support is within this fraction of the best are ranked
        by their distance from the prior (Mahalanobis).
    turn_cost: a fit that matched at least two lines and moved at most
        ``turn_translation_d2`` (squared Mahalanobis distance of its translation alone) from
        the prior costs at most that translation's distance plus this (squared Mahalanobis,
        as ``prior_gate``): the prior as a mixture whose rare part is a turn on the spot of
        any angle, so a sudden turn that explains the scan is not dropped by ``prior_gate``.
    turn_translation_d2: see ``turn_cost``.
    jump_d2: when the fast path's answer stands on its support but on at most two lines and
        its translation alone is farther than this from the prior (squared Mahalanobis
        distance, 2 dof: a jump), the global search runs too, and a turn on the spot (see
        ``turn_cost``) that costs less and explains at least the fast path's support minus
        ``turn_tie`` replaces it.
    turn_tie: see ``jump_d2``; a fraction of the scan's line length.
    degenerate_std: metres (rotation in metres at ``lever``); the lines alone leave a
        direction unconstrained when its standard deviation exceeds this.
    lever: metres; rotation is compared with translation at this distance.
    default_prior_std: (metres, rad) standard deviations of the prior when no
        ``prior_covariance`` is given.
    """

    alpha_gate: float = math.radians(3.0)
    r_gate: float = 0.15
    extent_margin: float = 0.5
    prior_sigmas: float = 3.0
    robust_scale: float = 3.0
    sigma_floor: float = 0.005
    iterations: int = 8
    accept_support: float = 0.6
    max_step: float = 2.5
    rotation_bin: float = math.radians(2.0)
    rotations: int = 6
    anchors: int = 4
    min_pair_angle: float = math.radians(25.0)
    refine_best: int = 4
    prior_gate: float = 16.27
    tie_fraction: float = 0.05
    turn_cost: float = 4.0
    turn_translation_d2: float = 0.04
    jump_d2: float = 4.0
    turn_tie: float = 0.1
    degenerate_std: float = 0.1
    lever: float = 1.0
    default_prior_std: tuple[float, float] = (1.0, 1.0)

    def __post_init__(self) -> None:
        for name in ("alpha_gate", "r_gate", "robust_scale", "prior_gate", "sigma_floor", "max_step", "rotation_bin",
                     "min_pair_angle", "degenerate_std", "lever"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"RegistrationParams.{name} must be a finite number > 0, got {value!r}")
        for name in ("extent_margin", "prior_sigmas", "tie_fraction"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"RegistrationParams.{name} must be a finite number >= 0, got {value!r}")
        for name in ("turn_cost", "turn_translation_d2", "jump_d2", "turn_tie"):
            value = getattr(self, name)
            if math.isnan(value) or value < 0:
                raise ValueError(f"RegistrationParams.{name} must be a number >= 0 (inf: off), got {value!r}")
        if not 0.0 <= self.accept_support <= 1.0:
            raise ValueError(f"RegistrationParams.accept_support must be a fraction in [0, 1], got {self.accept_support!r}")
        for name in ("iterations", "rotations", "anchors", "refine_best"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"RegistrationParams.{name} must be an integer >= 1, got {value!r}")
        if len(self.default_prior_std) != 2 or not all(math.isfinite(v) and v > 0 for v in self.default_prior_std):
            raise ValueError("RegistrationParams.default_prior_std must be (metres, rad), both finite and > 0, "
                             f"got {self.default_prior_std!r}")


@dataclass(frozen=True, eq=False)
class Motion:
    """A registration's result.

    x, y: metres; theta: rad: the scan frame's pose in the reference frame.
    covariance: 3x3 of (x, y, theta) (m^2, m rad, rad^2).
    degenerate: True where the lines do not constrain the pose in some direction (a
        corridor along its axis, one wall, no lines): there the prior fills in.
    matched: scan lines associated to reference lines.
    support: the fraction (0..1) of the scan's line length that agrees with the reference
        at the pose.
    """

    x: float
    y: float
    theta: float
    covariance: np.ndarray
    degenerate: bool
    matched: int
    support: float = 0.0

    @property
    def pose(self) -> np.ndarray:
        return np.array([self.x, self.y, self.theta])


# --------------------------------------------------------------------------- the pieces


@dataclass(frozen=True, eq=False)
class _Scan:
    """The scan's lines, in the scan frame, as registration uses them."""

    alpha: np.ndarray      # (n,)
    r: np.ndarray          # (n,)
    ends: np.ndarray       # (n, 2, 2) the line's extreme end points
    length: np.ndarray     # (n,) metres, observed length (gaps excluded)
    count: np.ndarray      # (n,) readings
    m1: np.ndarray         # (n, 2) sum of readings
    m2: np.ndarray         # (n, 2, 2) sum of p p^T
    sigma2: float          # m^2, readings' variance about their own lines (pooled)


@dataclass(frozen=True, eq=False)
class _Reference:
    """The reference lines in the prior's frame."""

    alpha: np.ndarray      # (m,)
    r: np.ndarray          # (m,)
    normal: np.ndarray     # (m, 2)
    lo: np.ndarray         # (m,) extent along (-sin a, cos a), metres
    hi: np.ndarray
    var_r: np.ndarray      # (m,) m^2
    length: np.ndarray     # (m,)


def _line_ends(segments: np.ndarray, segment_line: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """(n, 2, 2): each line's two extreme segment end points along its direction, as offsets
    along the direction from the line's foot point (add r * normal for the points)."""
    n = len(alpha)
    d = np.column_stack([-np.sin(alpha), np.cos(alpha)])
    pts = segments.reshape(-1, 2)
    owner = np.repeat(segment_line, 2)
    u = np.einsum("ij,ij->i", pts, d[owner])
    lo = np.full(n, np.inf)
    hi = np.full(n, -np.inf)
    np.minimum.at(lo, owner, u)
    np.maximum.at(hi, owner, u)
    seen = np.isfinite(lo)
    return np.stack([d * np.where(seen, lo, 0.0)[:, None], d * np.where(seen, hi, 0.0)[:, None]], axis=1)


def _prepare_scan(scan: LineSet, sigma_floor: float) -> _Scan:
    n = len(scan)
    alpha, r = np.asarray(scan.alpha, float), np.asarray(scan.r, float)
    normal = np.column_stack([np.cos(alpha), np.sin(alpha)])
    ends = _line_ends(scan.segments, scan.segment_line, alpha)
    ends += (normal * r[:, None])[:, None, :]
    seg_len = np.hypot(*(scan.segments[:, 1] - scan.segments[:, 0]).T) if len(scan.segments) else np.zeros(0)
    length = np.bincount(scan.segment_line, weights=seg_len, minlength=n) if len(seg_len) else np.zeros(n)
    if len(scan.points):
        pts, owner = scan.points, scan.point_line
        count = np.bincount(owner, minlength=n).astype(float)
        m1 = np.column_stack([np.bincount(owner, pts[:, 0], n), np.bincount(owner, pts[:, 1], n)])
        outer = pts[:, :, None] * pts[:, None, :]
        m2 = np.stack([np.bincount(owner, outer[:, a, b], n) for a in range(2) for b in range(2)], axis=1).reshape(n, 2, 2)
        mean = m1 / np.maximum(count, 1.0)[:, None]
        scatter = m2 - count[:, None, None] * mean[:, :, None] * mean[:, None, :]
        # scatter along the line's own normal: the readings' noise
        across = np.einsum("ni,nij,nj->n", normal, scatter, normal)
        dof = np.maximum(count - 2.0, 0.0).sum()
        sigma2 = float(np.maximum(across, 0.0).sum() / dof) if dof > 0 else sigma_floor ** 2
    else:
        # no readings: each line's segments taken as uniformly filled with its n_points readings
        count = np.maximum(np.asarray(scan.n_points, float), 2.0)
        mid = ends.mean(axis=1)
        d = ends[:, 1] - ends[:, 0]
        m1 = count[:, None] * mid
        m2 = count[:, None, None] * (mid[:, :, None] * mid[:, None, :] + d[:, :, None] * d[:, None, :] / 12.0)
        sigma2 = sigma_floor ** 2
    return _Scan(alpha, r, ends, np.maximum(length, 1e-3), count, m1, m2, max(sigma2, sigma_floor ** 2))


def _prepare_reference(reference: LineSet, prior: np.ndarray) -> _Reference:
    c, s = math.cos(prior[2]), math.sin(prior[2])
    # the prior's frame: p_local = R^T (p - t)
    alpha = wrap_angle(reference.alpha - prior[2])
    r = reference.r - (prior[0] * np.cos(reference.alpha) + prior[1] * np.sin(reference.alpha))
    # d r / d alpha of the world line at the prior: -t . (-sin a, cos a)
    lever = prior[0] * np.sin(reference.alpha) - prior[1] * np.cos(reference.alpha)
    cov = reference.covariance
    var_r = cov[:, 0, 0] + 2 * lever * cov[:, 0, 1] + lever ** 2 * cov[:, 1, 1]
    normal = np.column_stack([np.cos(alpha), np.sin(alpha)])
    d = np.column_stack([-normal[:, 1], normal[:, 0]])
    rot = np.array([[c, s], [-s, c]])
    segs = (reference.segments.reshape(-1, 2) - prior[:2]) @ rot.T
    owner = np.repeat(reference.segment_line, 2)
    u = np.einsum("ij,ij->i", segs, d[owner])
    m = len(alpha)
    lo, hi = np.full(m, np.inf), np.full(m, -np.inf)
    np.minimum.at(lo, owner, u)
    np.maximum.at(hi, owner, u)
    unseen = ~np.isfinite(lo)  # a line without extent matches anywhere along it
    lo[unseen], hi[unseen] = -np.inf, np.inf
    length = np.where(unseen, 1.0, hi - lo)
    return _Reference(alpha, r, normal, lo, hi, np.maximum(var_r, 0.0), np.maximum(length, 1e-3))


def _rotation(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _match(scan: _Scan, ref: _Reference, pose: np.ndarray, alpha_gate: float, r_gate: float,
           margin: float) -> np.ndarray:
    """(n,) the reference line each scan line matches at ``pose`` (prior frame), -1 none."""
    a = scan.alpha + pose[2]
    r = scan.r + pose[0] * np.cos(a) + pose[1] * np.sin(a)
    da = wrap_angle(a[:, None] - ref.alpha[None, :])
    flip = np.abs(da) > math.pi / 2
    da = np.where(flip, wrap_angle(da - math.pi), da)
    dr = np.where(flip, -r[:, None], r[:, None]) - ref.r[None, :]
    ends = scan.ends @ _rotation(pose[2]).T + pose[:2]                     # (n, 2, 2)
    d = np.column_stack([-ref.normal[:, 1], ref.normal[:, 0]])             # (m, 2)
    u = np.einsum("nkc,mc->nmk", ends, d)                                  # (n, m, 2)
    u0, u1 = u.min(axis=2), u.max(axis=2)
    overlap = (u1 >= ref.lo[None, :] - margin) & (u0 <= ref.hi[None, :] + margin)
    cost = (da / alpha_gate) ** 2 + (dr / r_gate) ** 2
    ok = (np.abs(da) <= alpha_gate) & (np.abs(dr) <= r_gate) & overlap
    cost = np.where(ok, cost, np.inf)
    best = np.argmin(cost, axis=1) if cost.shape[1] else np.zeros(len(cost), dtype=np.intp)
    found = np.isfinite(cost[np.arange(len(cost)), best]) if cost.shape[1] else np.zeros(len(cost), bool)
    return np.where(found, best, -1)


def _normal_equations(scan: _Scan, ref: _Reference, pose: np.ndarray, match: np.ndarray, robust_scale: float):
    """Information (3x3), gradient (3,) of the matched lines' readings at ``pose``, per-line
    weights and RMS distances (m)."""
    i = np.flatnonzero(match >= 0)
    j = match[i]
    rot = _rotation(pose[2])
    n = ref.normal[j]                                           # (k, 2)
    u = np.column_stack([n[:, 1], -n[:, 0]])                    # J^T n: d e / d theta = u . R p
    q1 = scan.m1[i] @ rot.T                                     # sum R p
    q2 = rot @ scan.m2[i] @ rot.T                               # sum R p p^T R^T
    count = scan.count[i]
    c = n @ pose[:2] - ref.r[j]                                 # e = n . R p + c
    nq1 = np.einsum("kc,kc->k", n, q1)
    uq1 = np.einsum("kc,kc->k", u, q1)
    nq2n = np.einsum("ka,kab,kb->k", n, q2, n)
    uq2u = np.einsum("ka,kab,kb->k", u, q2, u)
    uq2n = np.einsum("ka,kab,kb->k", u, q2, n)
    sse = nq2n + 2 * c * nq1 + count * c ** 2
    rms = np.sqrt(np.maximum(sse, 0.0) / count)
    sigma = math.sqrt(scan.sigma2)
    w = 1.0 / (1.0 + (rms / (robust_scale * sigma)) ** 2)
    # a reference line's own r error is shared by all the readings on it
    w = w * scan.sigma2 / (scan.sigma2 + count * ref.var_r[j])
    h = np.zeros((len(i), 3, 3))
    h[:, :2, :2] = count[:, None, None] * n[:, :, None] * n[:, None, :]
    h[:, :2, 2] = n * uq1[:, None]
    h[:, 2, :2] = h[:, :2, 2]
    h[:, 2, 2] = uq2u
    g = np.zeros((len(i), 3))
    g[:, :2] = n * (nq1 + count * c)[:, None]
    g[:, 2] = uq2n + c * uq1
    info = np.einsum("k,kab->ab", w, h) / scan.sigma2
    grad = np.einsum("k,ka->a", w, g) / scan.sigma2
    return info, grad, i, w, rms


@dataclass(frozen=True, eq=False)
class _Fit:
    pose: np.ndarray       # prior frame
    info: np.ndarray       # lines' information at the pose (without the prior)
    support: float         # fraction of the scan's line length that agrees
    matched: int
    prior_d2: float


def _refine(scan: _Scan, ref: _Reference, start: np.ndarray, prior_info: np.ndarray, p: RegistrationParams,
            widen: tuple[float, float] = (0.0, 0.0)) -> _Fit:
    """Gauss-Newton from ``start`` (prior frame, prior at 0) with gates ``widen`` (rad, m)
    wider on the first iterations, halving each iteration."""
    pose = np.array(start, dtype=float)
    info = np.zeros((3, 3))
    match = np.full(len(scan.alpha), -1)
    for it in range(p.iterations):
        shrink = 0.5 ** it
        ga, gr = p.alpha_gate + widen[0] * shrink, p.r_gate + widen[1] * shrink
        match = _match(scan, ref, pose, ga, gr, p.extent_margin + widen[1] * shrink)
        if not np.any(match >= 0):
            break
        info, grad, _, _, _ = _normal_equations(scan, ref, pose, match, p.robust_scale)
        step = -np.linalg.solve(info + prior_info + 1e-9 * np.eye(3), grad + prior_info @ pose)
        pose = pose + step
        pose[2] = float(wrap_angle(pose[2]))
        if it >= 2 and abs(step[0]) + abs(step[1]) < 1e-6 and abs(step[2]) < 1e-7:
            break
    match = _match(scan, ref, pose, p.alpha_gate, p.r_gate, p.extent_margin)
    matched = match >= 0
    if np.any(matched):
        info, _, i, w, rms = _normal_equations(scan, ref, pose, match, p.robust_scale)
        agree = np.zeros(len(match), dtype=bool)
        agree[i] = rms <= p.robust_scale * math.sqrt(scan.sigma2)
    else:
        info, agree = np.zeros((3, 3)), matched
    support = float(scan.length[agree].sum() / scan.length.sum())
    return _Fit(pose, info, support, int(np.count_nonzero(matched)), float(pose @ prior_info @ pose))


def _score(scan: _Scan, ref: _Reference, poses: np.ndarray, p: RegistrationParams) -> np.ndarray:
    """(h,) the scan line length that agrees with the reference at each pose (prior frame)."""
    a = scan.alpha[None, :] + poses[:, 2:3]                                          # (h, n)
    r = scan.r[None, :] + poses[:, 0:1] * np.cos(a) + poses[:, 1:2] * np.sin(a)
    da = wrap_angle(a[:, :, None] - ref.alpha[None, None, :])                        # (h, n, m)
    flip = np.abs(da) > math.pi / 2
    da = np.where(flip, wrap_angle(da - math.pi), da)
    dr = np.where(flip, -r[:, :, None], r[:, :, None]) - ref.r[None, None, :]
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    ex = scan.ends[None, :, :, 0] * c[:, None, None] - scan.ends[None, :, :, 1] * s[:, None, None] + poses[:, None, None, 0]
    ey = scan.ends[None, :, :, 0] * s[:, None, None] + scan.ends[None, :, :, 1] * c[:, None, None] + poses[:, None, None, 1]
    dx, dy = -ref.normal[:, 1], ref.normal[:, 0]
    u0 = ex[:, :, None, 0] * dx + ey[:, :, None, 0] * dy                             # (h, n, m)
    u1 = ex[:, :, None, 1] * dx + ey[:, :, None, 1] * dy
    lo, hi = np.minimum(u0, u1), np.maximum(u0, u1)
    ok = ((np.abs(da) <= p.alpha_gate) & (np.abs(dr) <= p.r_gate)
          & (hi >= ref.lo - p.extent_margin) & (lo <= ref.hi + p.extent_margin))
    return ok.any(axis=2) @ scan.length


def _hypotheses(scan: _Scan, ref: _Reference, p: RegistrationParams) -> np.ndarray:
    """(h, 3) candidate poses (prior frame) from rotation votes and line correspondences."""
    votes = wrap_angle(ref.alpha[None, :] - scan.alpha[:, None]).ravel()
    weight = np.minimum(scan.length[:, None], ref.length[None, :]).ravel()
    votes = np.concatenate([votes, wrap_angle(votes + math.pi)])
    weight = np.concatenate([weight, weight])
    bins = int(math.ceil(2 * math.pi / p.rotation_bin))
    index = np.floor((votes + math.pi) / (2 * math.pi) * bins).astype(int) % bins
    hist = np.bincount(index, weights=weight, minlength=bins)
    smooth = hist + 0.5 * (np.roll(hist, 1) + np.roll(hist, -1))
    peaks = np.flatnonzero((smooth >= np.roll(smooth, 1)) & (smooth > np.roll(smooth, -1)) & (smooth > 0))
    peaks = peaks[np.argsort(-smooth[peaks], kind="stable")][: p.rotations]
    anchors = np.argsort(-scan.length, kind="stable")[: p.anchors]
    out = [np.zeros((1, 3))]
    near = p.alpha_gate + p.rotation_bin
    for b in peaks:
        centre = -math.pi + (b + 0.5) * 2 * math.pi / bins
        close = np.abs(wrap_angle(votes - centre)) <= p.rotation_bin * 1.5
        theta = float(centre + np.average(wrap_angle(votes[close] - centre), weights=weight[close] + 1e-12))
        a = scan.alpha[anchors] + theta
        da = wrap_angle(a[:, None] - ref.alpha[None, :])
        sign = np.where(np.abs(da) > math.pi / 2, -1.0, 1.0)
        da = np.where(sign < 0, wrap_angle(da - math.pi), da)
        rhs = ref.r[None, :] - sign * scan.r[anchors][:, None]                       # n_ref . t = rhs
        ok = (np.abs(da) <= near) & (np.abs(rhs) <= p.max_step)
        corr = [np.flatnonzero(ok[k]) for k in range(len(anchors))]
        pairs = 0
        for k1 in range(len(anchors)):
            for k2 in range(k1 + 1, len(anchors)):
                if abs(math.sin(scan.alpha[anchors[k1]] - scan.alpha[anchors[k2]])) < math.sin(p.min_pair_angle):
                    continue
                j1, j2 = np.meshgrid(corr[k1], corr[k2], indexing="ij")
                j1, j2 = j1.ravel(), j2.ravel()
                if not len(j1):
                    continue
                n1, n2 = ref.normal[j1], ref.normal[j2]
                det = n1[:, 0] * n2[:, 1] - n1[:, 1] * n2[:, 0]
                good = np.abs(det) >= math.sin(p.min_pair_angle)
                b1, b2 = rhs[k1, j1][good], rhs[k2, j2][good]
                n1, n2, det = n1[good], n2[good], det[good]
                tx = (b1 * n2[:, 1] - b2 * n1[:, 1]) / det
                ty = (n1[:, 0] * b2 - n2[:, 0] * b1) / det
                keep = np.hypot(tx, ty) <= p.max_step
                out.append(np.column_stack([tx[keep], ty[keep], np.full(int(keep.sum()), theta)]))
                pairs += 1
        if pairs == 0:  # parallel lines only: each correspondence fixes the offset along its normal
            for k in range(len(anchors)):
                js = corr[k]
                t = ref.normal[js] * rhs[k, js][:, None]
                out.append(np.column_stack([t, np.full(len(js), theta)]))
    return np.concatenate(out)


def _prior_covariance(prior_covariance, p: RegistrationParams) -> np.ndarray:
    """The prior's 3x3 covariance of (x, y, theta) in the reference frame: the one given,
    checked, or :attr:`RegistrationParams.default_prior_std`'s."""
    if prior_covariance is None:
        sx, st = p.default_prior_std
        return np.diag([sx * sx, sx * sx, st * st])
    cov = np.asarray(prior_covariance, dtype=float)
    if cov.shape != (3, 3) or not np.all(np.isfinite(cov)):
        raise ValueError(f"prior_covariance must be a finite 3x3 matrix of (x, y, theta), got shape {cov.shape}")
    return cov


def _prior_information(prior: np.ndarray, prior_covariance, p: RegistrationParams) -> tuple[np.ndarray, np.ndarray]:
    """The prior's covariance and information (3x3 each) in the prior's frame."""
    cov = _prior_covariance(prior_covariance, p)
    if prior_covariance is not None:  # the default is isotropic in (x, y): the same in any frame
        rot = np.eye(3)
        rot[:2, :2] = _rotation(prior[2])
        cov = rot.T @ cov @ rot
    cov = 0.5 * (cov + cov.T) + np.diag([1e-12, 1e-12, 1e-14])
    return cov, np.linalg.inv(cov)


def register(scan: LineSet, reference: LineSet, prior=(0.0, 0.0, 0.0), prior_covariance=None,
             params: RegistrationParams | None = None, compiled: bool | None = None) -> Motion:
    """The pose of ``scan``'s frame in ``reference``'s frame (see the module docstring).

    prior: (x m, y m, theta rad), the expected pose; prior_covariance: its 3x3 covariance
    (reference frame), None for :attr:`RegistrationParams.default_prior_std`.
    compiled: the fast path compiled by numba (True: loads or compiles it now, seconds the
    first time), numpy (False), or compiled once :func:`load_compiled` has made it ready in
    this process (None: never stalls a caller on a compile). Both give the same motion.
    """
    p = params if params is not None else RegistrationParams()
    prior = np.asarray(prior, dtype=float).reshape(3)
    kernels = _KERNELS if compiled is None else (_load() if compiled else None)
    if kernels is not None and len(scan) and len(reference):
        return _register_compiled(kernels, scan, reference, prior, prior_covariance, p)
    prior_cov_local, prior_info = _prior_information(prior, prior_covariance, p)
    rot = np.eye(3)
    rot[:2, :2] = _rotation(prior[2])
    if len(scan) == 0 or len(reference) == 0:
        cov = rot @ prior_cov_local @ rot.T
        return Motion(float(prior[0]), float(prior[1]), float(prior[2]), cov, True, 0)
    lines = _prepare_scan(scan, p.sigma_floor)
    ref = _prepare_reference(reference, prior)
    widen = (p.prior_sigmas * math.sqrt(prior_cov_local[2, 2]),
             p.prior_sigmas * math.sqrt(max(prior_cov_local[0, 0], prior_cov_local[1, 1])))
    best = _refine(lines, ref, np.zeros(3), prior_info, p, widen)
    jumped = _jumped(best, prior_cov_local, p)
    if best.support < p.accept_support or jumped:
        best = _global_search(lines, ref, best, prior_info, prior_cov_local, p, jumped)
    info_lines = best.info
    cov_local = np.linalg.inv(info_lines + prior_info)
    cov_local = 0.5 * (cov_local + cov_local.T)
    # the lines' information with rotation in metres at the lever arm
    unscale = np.array([1.0, 1.0, 1.0 / p.lever])
    weakest = np.linalg.eigvalsh(info_lines * unscale[:, None] * unscale[None, :])[0]
    degenerate = bool(best.matched == 0 or weakest < 1.0 / p.degenerate_std ** 2)
    pose = compose(prior, best.pose)
    return Motion(float(pose[0]), float(pose[1]), float(pose[2]), rot @ cov_local @ rot.T, degenerate, best.matched,
                  best.support)


def _global_search(lines: _Scan, ref: _Reference, best: _Fit, prior_info: np.ndarray, prior_cov_local: np.ndarray,
                   p: RegistrationParams, jumped: bool = False) -> _Fit:
    """The best of the fast path's fit ``best`` and the refined hypotheses of the rotation
    votes (see the module docstring); after a jump (``jumped``) a turn on the spot or ``best``."""
    hyps = _hypotheses(lines, ref, p)
    scores = _score(lines, ref, hyps, p)
    order = np.argsort(-scores, kind="stable")[: p.refine_best]
    candidates = [_refine(lines, ref, hyps[k], prior_info, p) for k in order]
    return (_turn_instead if jumped else _choose)(best, candidates, prior_cov_local, p)


def _choose(best: _Fit, candidates: list[_Fit], prior_cov_local: np.ndarray, p: RegistrationParams) -> _Fit:
    """The fit kept of the fast path's ``best`` and the global search's ``candidates``
    (``prior_cov_local``: the prior's covariance in its own frame): the best supported of
    those within ``prior_gate`` of the prior (all, when none is), the cheapest breaking
    near-ties; distances from the prior as :func:`_prior_cost` gives them."""
    fits = [best, *candidates]
    cost = [_prior_cost(f, prior_cov_local, p) for f in fits]
    plausible = [k for k in range(len(fits)) if cost[k] <= p.prior_gate] or list(range(len(fits)))
    top = max(fits[k].support for k in plausible)
    near = [k for k in plausible if fits[k].support >= top - p.tie_fraction]
    return fits[min(near, key=lambda k: cost[k])]


def _translation_d2(pose, cov) -> float:
    """The squared Mahalanobis distance of ``pose``'s translation (prior frame) under the xy
    block of ``cov`` (the prior's covariance in its own frame), in scalar arithmetic."""
    a, b, d = float(cov[0, 0]), float(cov[0, 1]), float(cov[1, 1])
    x, y = float(pose[0]), float(pose[1])
    return (d * x * x - 2 * b * x * y + a * y * y) / (a * d - b * b)


def _jumped(best: _Fit, prior_cov_local: np.ndarray, p: RegistrationParams) -> bool:
    """Whether the fast path's fit ``best`` stands on its support but only by a jump: at
    most two lines (no third to confirm it) and its translation farther than ``jump_d2``
    from the prior."""
    return best.support >= p.accept_support and best.matched <= 2 and math.isfinite(p.jump_d2) and \
        _translation_d2(best.pose, prior_cov_local) > p.jump_d2


def _turn_instead(best: _Fit, candidates: list[_Fit], prior_cov_local: np.ndarray, p: RegistrationParams) -> _Fit:
    """After a jump of the fast path (``best``): the best supported turn on the spot among the
    global search's ``candidates`` that costs less (:func:`_prior_cost`) and explains at least
    ``best``'s support minus ``turn_tie``; ``best`` when there is none."""
    limit = _prior_cost(best, prior_cov_local, p)
    turns = []
    for fit in candidates:
        cost = _prior_cost(fit, prior_cov_local, p)
        if cost < fit.prior_d2 and cost < limit and fit.support >= best.support - p.turn_tie:
            turns.append(fit)
    return max(turns, key=lambda f: f.support) if turns else best


def _prior_cost(fit: _Fit, prior_cov_local: np.ndarray, p: RegistrationParams) -> float:
    """A fit's squared Mahalanobis distance from the prior; for a turn on the spot (at
    least two lines matched, the translation alone within ``turn_translation_d2``) at most
    the translation's plus ``turn_cost``."""
    if fit.matched < 2 or not math.isfinite(p.turn_cost):
        return fit.prior_d2
    translation = _translation_d2(fit.pose, prior_cov_local)
    if translation > p.turn_translation_d2:
        return fit.prior_d2
    return min(fit.prior_d2, translation + p.turn_cost)


# --------------------------------------------------------------------------- compiled path


def _load():
    """The compiled kernels, compiled or loaded from numba's cache on the first call."""
    global _KERNELS
    if _KERNELS is None:
        from mapping import _registration_numba

        # one small registration makes numba compile (or load) every specialisation used
        square = np.array([[(0, 0), (4, 0)], [(4, 0), (4, 3)], [(4, 3), (0, 3)]], float)
        lines = LineSet(np.array([0.0, 4.0, 3.0]), np.array([-math.pi / 2, 0.0, math.pi / 2]),
                        np.tile(np.eye(2) * 1e-4, (3, 1, 1)), square, np.arange(3), square.reshape(-1, 2),
                        np.repeat(np.arange(3), 2), np.full(3, 2))
        for points in (lines.points, np.zeros((0, 2))):
            probe = LineSet(lines.r, lines.alpha, lines.covariance, lines.segments, lines.segment_line, points,
                            lines.point_line[: len(points)], lines.n_points)
            prepared = _prepare_scan_compiled(_registration_numba, probe, 0.005)
            ref = _prepare_reference_compiled(_registration_numba, lines, np.array([0.1, 0.1, 0.05]))
            _global_candidates_compiled(_registration_numba, prepared, ref, np.eye(3), RegistrationParams())
            _register_compiled(_registration_numba, probe, lines, np.array([0.1, 0.1, 0.05]), np.eye(3) * 0.01,
                               RegistrationParams())
            _register_lines(_registration_numba, probe, lines, 0.1, 0.1, 0.05, np.eye(3) * 0.01, RegistrationParams())
        _finish(_registration_numba, np.zeros(3), _Fit(np.zeros(3), np.eye(3), 1.0, 3, 0.0), np.eye(3),
                RegistrationParams())
        _KERNELS = _registration_numba
    return _KERNELS


def load_compiled() -> bool:
    """Make the compiled fast path ready in this process (compiles it, 10-30 s, or loads it
    from numba's cache, well under a second) so that ``register(compiled=None)`` uses it.
    False when numba is not importable (the numpy path stays)."""
    try:
        _load()
    except ImportError:
        return False
    return True


def compiled_loaded() -> bool:
    """Whether :func:`register` runs the compiled fast path by default in this process."""
    return _KERNELS is not None


def _prepare_scan_compiled(kernels, scan: LineSet, sigma_floor: float) -> _Scan:
    alpha = np.ascontiguousarray(scan.alpha, dtype=float)
    r = np.ascontiguousarray(scan.r, dtype=float)
    ends, length, count, m1, m2, sigma2 = kernels.prepare_scan(
        alpha, r, np.ascontiguousarray(scan.segments, dtype=float), np.ascontiguousarray(scan.segment_line, dtype=np.int64),
        np.ascontiguousarray(scan.points, dtype=float), np.ascontiguousarray(scan.point_line, dtype=np.int64),
        np.ascontiguousarray(scan.n_points, dtype=np.int64), float(sigma_floor))
    return _Scan(alpha, r, ends, length, count, m1, m2, float(sigma2))


def _prepare_reference_compiled(kernels, reference: LineSet, prior: np.ndarray) -> _Reference:
    alpha, r, normal, lo, hi, var_r, length = kernels.prepare_reference(
        np.ascontiguousarray(reference.alpha, dtype=float), np.ascontiguousarray(reference.r, dtype=float),
        np.ascontiguousarray(reference.covariance, dtype=float), np.ascontiguousarray(reference.segments, dtype=float),
        np.ascontiguousarray(reference.segment_line, dtype=np.int64), float(prior[0]), float(prior[1]), float(prior[2]))
    return _Reference(alpha, r, normal, lo, hi, var_r, length)


def _register_compiled(kernels, scan: LineSet, reference: LineSet, prior: np.ndarray, prior_covariance,
                       p: RegistrationParams) -> Motion:
    """:func:`register` on the compiled path: the fast path in one kernel call (prior,
    preparation, refinement, covariance, degeneracy); the global search, when the fast
    path's answer does not stand, in another (`_registration_numba.global_candidates`), the
    choice among the fits as on the numpy path (:func:`_choose`)."""
    cov = _prior_covariance(prior_covariance, p)
    pose, covariance, local, info, support, matched, prior_d2, weakest, prepared = kernels.fast_path(
        _f64(scan.alpha), _f64(scan.r), _f64(scan.segments), _i64(scan.segment_line), _f64(scan.points),
        _i64(scan.point_line), _i64(scan.n_points), _f64(reference.alpha), _f64(reference.r),
        _f64(reference.covariance), _f64(reference.segments), _i64(reference.segment_line), float(prior[0]),
        float(prior[1]), float(prior[2]), np.ascontiguousarray(cov), p.sigma_floor, p.alpha_gate, p.r_gate,
        p.extent_margin, p.prior_sigmas, p.robust_scale, p.iterations, p.lever)
    best = _Fit(local, info, float(support), int(matched), float(prior_d2))
    jumped = _jumped(best, prepared[13], p)
    if support < p.accept_support or jumped:
        ends, length, count, m1, m2, sigma2, alpha, r, normal, lo, hi, var_r, ref_length, prior_cov_local, prior_info \
            = prepared
        lines = _Scan(_f64(scan.alpha), _f64(scan.r), ends, length, count, m1, m2, float(sigma2))
        ref = _Reference(alpha, r, normal, lo, hi, var_r, ref_length)
        candidates = _global_candidates_compiled(kernels, lines, ref, prior_info, p)
        chosen = _turn_instead(best, candidates, prior_cov_local, p) if jumped else \
            _choose(best, candidates, prior_cov_local, p)
        if chosen is not best:
            pose, covariance, weakest = _finish(kernels, prior, chosen, prior_info, p)
        support, matched = chosen.support, chosen.matched
    degenerate = bool(matched == 0 or weakest < 1.0 / p.degenerate_std ** 2)
    return Motion(float(pose[0]), float(pose[1]), float(pose[2]), covariance, degenerate, int(matched), float(support))


def register_own(scan: LineSet, reference: LineSet, prior: np.ndarray, prior_covariance: np.ndarray,
                 p: RegistrationParams) -> tuple[Motion, np.ndarray]:
    """:func:`register` (``compiled=None``) of a `mapping.mapper.LineMapper`'s own arguments,
    and the motion's pose as a float64 (3,) array (the same floats as ``Motion.pose``):
    ``prior`` a float64 (3,) array, ``prior_covariance`` a float64 C-contiguous (3, 3), both
    sets made by `LineSet.from_lines` / `LineSet.transformed` / the map. Without the compiled
    path, with an empty set or a non-finite prior or covariance it is :func:`register`'s
    (which raises where that does)."""
    kernels = _KERNELS
    px, py, ptheta = prior.tolist()
    if kernels is None or not len(scan) or not len(reference) or \
            not all(map(math.isfinite, (px, py, ptheta, *prior_covariance.ravel().tolist()))):
        motion = register(scan, reference, prior, prior_covariance, p)
        return motion, motion.pose
    (pose, covariance, support, matched, weakest, search, local, info, prior_d2, prior_cov_local, prior_info,
     *found) = _register_lines(kernels, scan, reference, px, py, ptheta, prior_covariance, p)
    if search:
        best = frozen_instance(_Fit, pose=local, info=info, support=support, matched=matched, prior_d2=prior_d2)
        candidates = _candidates(found, prior_info)
        chosen = _turn_instead(best, candidates, prior_cov_local, p) if search == 2 else \
            _choose(best, candidates, prior_cov_local, p)
        if chosen is not best:
            pose, covariance, weakest = _finish(kernels, prior, chosen, prior_info, p)
        support, matched = chosen.support, chosen.matched
    x, y, theta = pose.tolist()
    motion = frozen_instance(Motion, x=x, y=y, theta=theta, covariance=covariance,
                             degenerate=matched == 0 or weakest < 1.0 / p.degenerate_std ** 2, matched=matched,
                             support=support)
    return motion, pose


def _register_lines(kernels, scan: LineSet, reference: LineSet, px: float, py: float, ptheta: float,
                    prior_covariance: np.ndarray, p: RegistrationParams):
    """`_registration_numba.register_lines` of the sets' arrays as they are (C-contiguous
    float64 / int64, as `LineSet.from_lines`, `LineSet.transformed` and the map make them)."""
    return kernels.register_lines(
        scan.alpha, scan.r, scan.segments, scan.segment_line, scan.points, scan.point_line, scan.n_points,
        reference.alpha, reference.r, reference.covariance, reference.segments, reference.segment_line, px, py,
        ptheta, prior_covariance, p.sigma_floor, p.alpha_gate, p.r_gate, p.extent_margin, p.prior_sigmas,
        p.robust_scale, p.iterations, p.lever, p.accept_support, p.jump_d2, p.rotation_bin, p.rotations, p.anchors,
        p.min_pair_angle, p.max_step, p.refine_best)


def _candidates(found, prior_info: np.ndarray) -> list[_Fit]:
    """The global search's fits of `_registration_numba.global_candidates`' arrays (as
    :func:`_global_candidates_compiled` makes them)."""
    poses, infos, supports, matched = found
    # tolist(): Python floats and ints at once, as float() / int() of each element
    return [frozen_instance(_Fit, pose=pose, info=info, support=support, matched=hits,
                            prior_d2=float(pose @ prior_info @ pose))
            for pose, info, support, hits in zip(poses, infos, supports.tolist(), matched.tolist(), strict=True)]


def _global_candidates_compiled(kernels, scan: _Scan, ref: _Reference, prior_info: np.ndarray,
                                p: RegistrationParams) -> list[_Fit]:
    """The global search's refined hypotheses in one kernel call (`_registration_numba.global_candidates`)."""
    poses, infos, supports, matched = kernels.global_candidates(
        scan.alpha, scan.r, scan.ends, scan.length, scan.count, scan.m1, scan.m2, scan.sigma2, ref.alpha, ref.r,
        ref.normal, ref.lo, ref.hi, ref.var_r, ref.length, np.ascontiguousarray(prior_info), p.alpha_gate, p.r_gate,
        p.extent_margin, p.robust_scale, p.iterations, p.rotation_bin, p.rotations, p.anchors, p.min_pair_angle,
        p.max_step, p.refine_best)
    return [_Fit(pose, info, float(support), int(hits), float(pose @ prior_info @ pose))
            for pose, info, support, hits in zip(poses, infos, supports, matched, strict=True)]


def _finish(kernels, prior: np.ndarray, fit: _Fit, prior_info: np.ndarray, p: RegistrationParams):
    """(pose, covariance (both reference frame), weakest) of a global search's fit."""
    return kernels.finish(float(prior[0]), float(prior[1]), float(prior[2]), np.ascontiguousarray(fit.pose),
                          np.ascontiguousarray(fit.info), np.ascontiguousarray(prior_info), p.lever)


def _f64(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def _i64(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.int64)
