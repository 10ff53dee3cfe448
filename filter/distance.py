"""Robot-centre to ellipsoid squared distance, closest point, gradient and Hessian (paper Eq. 3-9).

Frames: the point and the ellipsoids are in the same frame (metres). Each ellipsoid is translated to
its centre, rotated into its principal frame with the semi-axes sorted descending (S1 >= S2 >= S3) and
reflected into the positive orthant (the paper's p_hat = F R^T (p - mu)). There the closest point is
y_hat_i = S_i^2 p_hat_i / (lambda + S_i^2) (Eq. 6), with lambda the unique root of

    q(lambda) = sum_i S_i^2 p_hat_i^2 / (lambda + S_i^2)^2 - 1 = 0

in (0, inf) for a point outside and in (-S3^2, 0) for a point inside (Eberly [41]). q is convex and
decreasing there, so Newton's method started left of the root (where q >= 0) stays left of it and
converges monotonically: the iteration is bracketed by construction, and clamped to an upper bound
as a second safeguard.

Two things the plain bisection on lambda gets wrong, handled here:
  * Inside, near the principal plane of the smallest axis, the root approaches -S3^2 and
    lambda + S3^2 loses all its digits. Such roots are solved in t = lambda + S3^2 instead.
  * Inside and exactly on that plane (p_hat_3 = 0), q may have no root in (-S3^2, 0) at all: the
    closest point then has lambda = -S3^2 and y_hat_3 = S3 sqrt(1 - sum_{i<3} y_hat_i^2 / S_i^2)
    (Eberly's degenerate case; the centre of the ellipsoid is one such point).

The Hessian of phi * d (Eq. 9) is 2 phi [diag(lambda / (lambda + S^2)) + g g^T / D] with
g_i = y_hat_i / (lambda + S_i^2) and D = sum_i y_hat_i^2 / (S_i^2 (lambda + S_i^2)), which is the
paper's expression with dlambda/dq dy/dlambda dq/dp written out; no coordinate of p is divided by.
Its entries are evaluated in an algebraically equal form that stays finite when lambda + S_i^2 -> 0.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .ellipsoids import quat_to_matrix, sort_axes_descending

_MAX_NEWTON_ITERS = 100

try:  # the compiled twin of point_ellipsoid_curvature; optional, see setup.py
    from . import _curvature as _compiled
except ImportError:  # pragma: no cover - depends on the build
    _compiled = None

#: True when the compiled kernel is in use for the filter's per-step evaluation.
COMPILED = _compiled is not None


class PointEllipsoid(NamedTuple):
    """Per-ellipsoid results, shapes (K,), (K,), (K,3), (K,3), (K,3,3).

    sq_distance: squared Euclidean distance from the point to the ellipsoid surface, m^2.
    phi: +1 outside, -1 inside or on the surface (Eq. 7).
    closest: closest surface point y*, m.
    grad: gradient of phi * sq_distance w.r.t. the point, 2 phi (p - y*) (Eq. 8), m.
    hess: Hessian of phi * sq_distance w.r.t. the point (Eq. 9), dimensionless.
    """

    sq_distance: np.ndarray
    phi: np.ndarray
    closest: np.ndarray
    grad: np.ndarray
    hess: np.ndarray


def point_ellipsoid(points_or_point, means, rotations, semi_axes) -> PointEllipsoid:
    """Distance data from one point (3,) to K ellipsoids, or from K points (K,3) to K ellipsoids.

    Args:
        points_or_point: (3,) or (K,3), metres.
        means: (K,3) ellipsoid centres, metres.
        rotations: (K,3,3) rotation matrices (columns = principal axes) or (K,4) quaternions w,x,y,z.
        semi_axes: (K,3) positive semi-axes in metres, in any order.
    """
    means = np.asarray(means, dtype=np.float64).reshape(-1, 3)
    rot = np.asarray(rotations, dtype=np.float64)
    if rot.ndim == 2 and rot.shape[1] == 4:
        rot = quat_to_matrix(rot / np.linalg.norm(rot, axis=1, keepdims=True))
    rot = rot.reshape(-1, 3, 3)
    axes = np.asarray(semi_axes, dtype=np.float64).reshape(-1, 3)
    rot, axes = sort_axes_descending(rot, axes)
    return point_ellipsoid_sorted(np.asarray(points_or_point, dtype=np.float64), means, rot, axes)


def point_ellipsoid_sorted(points, means, rot_sorted, axes_sorted) -> PointEllipsoid:
    """`point_ellipsoid` for ellipsoids whose semi-axes are already sorted descending per row."""
    core = _Core(points, means, rot_sorted, axes_sorted)
    diag, off = _hessian_hat(core.y_hat, core.t, axes_sorted)
    m_hat = np.empty((diag.shape[0], 3, 3))
    for i in range(3):
        m_hat[:, i, i] = diag[:, i]
    for (i, j), o in zip(_PAIRS, off.T):
        m_hat[:, i, j] = o
        m_hat[:, j, i] = o
    frame = core.frame
    hess = 2.0 * core.phi[:, None, None] * (frame @ m_hat @ frame.transpose(0, 2, 1))
    return PointEllipsoid(core.sq, core.phi, core.closest(means), core.grad(), hess)


class Curvature(NamedTuple):
    """What the CBF rows need (shapes (K,), (K,), (K,3), (K,)): squared distance, phi, gradient of
    phi d (Eq. 8), and v^T H v for one velocity v (Eq. 9 contracted, so no (K,3,3) is formed)."""

    sq_distance: np.ndarray
    phi: np.ndarray
    grad: np.ndarray
    v_hess_v: np.ndarray


def point_ellipsoid_curvature(point, velocity, means, rot_sorted, axes_sorted, idx=None) -> Curvature:
    """`point_ellipsoid_sorted` reduced to the CBF's needs, for one point and one velocity.

    With `idx` (int64 indices), the ellipsoids idx of the arrays given (the whole map), read in place.
    Runs the compiled twin (filter/_curvature.c) when it was built, else the numpy reference."""
    if _compiled is None:
        if idx is not None:
            means, rot_sorted, axes_sorted = means[idx], rot_sorted[idx], axes_sorted[idx]
        return point_ellipsoid_curvature_numpy(point, velocity, means, rot_sorted, axes_sorted)
    k = means.shape[0] if idx is None else idx.shape[0]
    out = Curvature(np.empty(k), np.empty(k), np.empty((k, 3)), np.empty(k))
    arrays = (np.ascontiguousarray(point, dtype=np.float64), np.ascontiguousarray(velocity, dtype=np.float64),
              np.ascontiguousarray(means, dtype=np.float64), np.ascontiguousarray(rot_sorted, dtype=np.float64),
              np.ascontiguousarray(axes_sorted, dtype=np.float64))
    if idx is None:
        _compiled.curvature(*arrays, *out)
    else:
        _compiled.curvature_at(*arrays, np.ascontiguousarray(idx, dtype=np.int64), *out)
    return out


def point_ellipsoid_curvature_numpy(point, velocity, means, rot_sorted, axes_sorted) -> Curvature:
    """The numpy reference of `point_ellipsoid_curvature` (the compiled twin is tested against it)."""
    core = _Core(point, means, rot_sorted, axes_sorted)
    diag, off = _hessian_hat(core.y_hat, core.t, axes_sorted)
    v_hat = (velocity @ core.frame)  # F R_s^T v for every ellipsoid, (K,3)
    quad = (diag * v_hat * v_hat).sum(1) + 2.0 * (
        off[:, 0] * v_hat[:, 0] * v_hat[:, 1] + off[:, 1] * v_hat[:, 0] * v_hat[:, 2] + off[:, 2] * v_hat[:, 1] * v_hat[:, 2]
    )
    return Curvature(core.sq, core.phi, core.grad(), 2.0 * core.phi * quad)


def point_points_curvature(point, velocity, centres) -> Curvature:
    """Curvature data for point obstacles: d = |p - c|^2, Hessian 2 I."""
    diff = np.asarray(point, dtype=np.float64) - centres
    k = centres.shape[0]
    return Curvature((diff * diff).sum(1), np.ones(k), 2.0 * diff, np.full(k, 2.0 * float(velocity @ velocity)))


_PAIRS = ((0, 1), (0, 2), (1, 2))


class _Core:
    """Closest point in the principal frame and the quantities every output is built from."""

    def __init__(self, points, means, rot_sorted, axes_sorted):
        diff = points - means
        local = (diff[:, None, :] @ rot_sorted)[:, 0, :]  # R_s^T (p - mu)
        sign = np.where(local < 0.0, -1.0, 1.0)
        p_hat = np.abs(local)
        self.y_hat, lam, self.t = _closest_point_hat(p_hat, axes_sorted)
        ratio = p_hat / axes_sorted
        self.phi = np.where((ratio * ratio).sum(1) > 1.0, 1.0, -1.0)
        # p_hat - y_hat = p_hat * lambda / (lambda + S^2): no cancellation near the surface.
        t_pos = self.t > 0.0
        self.d_hat = np.where(t_pos, p_hat * lam[:, None] / np.where(t_pos, self.t, 1.0), p_hat - self.y_hat)
        self.sq = (self.d_hat * self.d_hat).sum(1)
        self.frame = rot_sorted * sign[:, None, :]  # R_s F: principal-frame vectors -> world

    def closest(self, means):
        return means + (self.frame @ self.y_hat[:, :, None])[:, :, 0]

    def grad(self):
        return 2.0 * self.phi[:, None] * (self.frame @ self.d_hat[:, :, None])[:, :, 0]


def point_points(point, centres) -> PointEllipsoid:
    """The same data for point obstacles (the `means` variant): d = |p - c|^2, Hessian 2 I."""
    diff = np.asarray(point, dtype=np.float64) - centres
    k = centres.shape[0]
    return PointEllipsoid(
        (diff * diff).sum(1),
        np.ones(k),
        np.array(centres, dtype=np.float64),
        2.0 * diff,
        np.broadcast_to(2.0 * np.eye(3), (k, 3, 3)).copy(),
    )


def _closest_point_hat(p_hat: np.ndarray, s: np.ndarray):
    """Solve Eq. (6) in the sorted, reflected frame.

    Returns y_hat (K,3), lambda (K,), and t = lambda + S^2 (K,3) computed without cancellation.
    """
    s2 = s * s
    s3sq = s2[:, 2]
    num = s * p_hat  # S_i p_hat_i
    ratio = p_hat / s
    inside = (ratio * ratio).sum(1) <= 1.0

    # Inside: is the root in (-S3^2/2, 0) (solve in lambda) or in (-S3^2, -S3^2/2] (solve in t)?
    r_mid = num / (s2 - 0.5 * s3sq[:, None])
    use_t = inside & ((r_mid * r_mid).sum(1) <= 1.0)

    # Newton variable x with per-axis offsets: lambda + S_i^2 = x + offset_i.
    offset = s2.copy()
    if use_t.any():
        st = s[use_t]
        offset[use_t] = (st - st[:, 2:3]) * (st + st[:, 2:3])
        offset[use_t, 2] = 0.0
    shift = np.where(use_t, s3sq, 0.0)  # lambda = x - shift

    single_root = (num - offset).max(1)  # root of the largest single term: q >= 0 there
    norm_sp = np.sqrt((num * num).sum(1))
    lo = np.where(
        ~inside,
        np.maximum(0.0, single_root),
        np.where(use_t, np.maximum(0.0, single_root), np.maximum(-0.5 * s3sq, single_root)),
    )
    hi = np.where(~inside, np.maximum(lo, norm_sp - s3sq), np.where(use_t, 0.5 * s3sq, 0.0))

    # Degenerate inside case: all axes with offset 0 have p_hat = 0 and q(t -> 0) <= 0.
    degenerate = use_t & (lo == 0.0)
    if degenerate.any():
        d = np.flatnonzero(degenerate)
        with np.errstate(divide="ignore", invalid="ignore"):
            r0 = np.where(num[d] == 0.0, 0.0, num[d] / offset[d])
        degenerate[d] = (r0 * r0).sum(1) <= 1.0

    # Newton from the left on the convex, decreasing q: monotone, never past the root. Terms with
    # num = 0 are 0 whatever t is, so t is floored to keep 0/0 out; every other t is > 0 (see lo).
    x = lo
    hi = np.where(degenerate, 0.0, hi)  # degenerate rows stay at x = 0 (fmax/fmin ignore their NaN step)
    with np.errstate(divide="ignore", invalid="ignore"):
        for _ in range(_MAX_NEWTON_ITERS):
            t = np.maximum(x[:, None] + offset, 1e-300)
            r2 = num / t
            r2 *= r2
            f = r2.sum(1) - 1.0
            fp = (r2 / t).sum(1)  # -q'/2
            x_new = np.fmin(np.fmax(x + 0.5 * f / fp, x), hi)
            if np.array_equal(x_new, x):
                break
            x = x_new

    t = x[:, None] + offset
    lam = x - shift
    y_hat = np.where(num == 0.0, 0.0, s2 * p_hat / np.where(t == 0.0, 1.0, t))
    if degenerate.any():
        d = np.flatnonzero(degenerate)
        y_d = np.zeros((d.size, 3))
        wide = offset[d] > 0.0
        y_d[wide] = (s2[d] * p_hat[d] / np.where(wide, offset[d], 1.0))[wide]
        rest = 1.0 - ((y_d / s[d]) ** 2).sum(1)
        y_d[:, 2] = s[d, 2] * np.sqrt(np.maximum(rest, 0.0))
        y_hat[d] = y_d
        t[d] = offset[d]
        lam[d] = -s3sq[d]
    return y_hat, lam, t


def _hessian_hat(y_hat: np.ndarray, t: np.ndarray, s: np.ndarray):
    """M = diag(lambda/t) + g g^T / D of Eq. (9), t = lambda + S^2, in the principal frame.

    Returns the diagonal (K,3) and the off-diagonal entries (K,3) for the pairs (0,1), (0,2), (1,2).
    With c_i = y_i^2 / (S_i^2 t_i), D = sum c_i and E_i = D - c_i (summed, not subtracted):
      M_ii = 1 - S_i^2 / (t_i + y_i^2 / (S_i^2 E_i))   (= lambda/t_i + y_i^2/(t_i^2 D))
      M_ij = y_i y_j / (t_i (t_j D)),  t_j D = y_j^2 / S_j^2 + t_j E_j, for t_j <= t_i.
    Both stay finite when one t_j -> 0 (closest point at the end of the smallest axis).
    """
    s2 = s * s
    y2 = y_hat * y_hat
    with np.errstate(divide="ignore", invalid="ignore"):
        c = np.where(y_hat == 0.0, 0.0, y2 / (s2 * t))
        # E_i is summed from the other terms to avoid cancellation against a huge c_i.
        e = np.stack([c[:, 1] + c[:, 2], c[:, 0] + c[:, 2], c[:, 0] + c[:, 1]], axis=1)
        ratio = np.where(y_hat == 0.0, 0.0, y2 / (s2 * e))
        diag = 1.0 - s2 / (t + ratio)
        tjd = y2 / s2 + t * e  # t_j D
        off = np.empty_like(diag)
        for k, (i, j) in enumerate(_PAIRS):  # sorted descending axes: t_j <= t_i for j > i
            num = y_hat[:, i] * y_hat[:, j]
            off[:, k] = np.where(num == 0.0, 0.0, num / (t[:, i] * tjd[:, j]))
    # Only the centre of a sphere-like ellipsoid (two smallest axes equal, point on their axis) has
    # an unbounded Hessian; keep it finite and large there.
    diag = np.where(np.isfinite(diag), diag, np.where(diag > 0, 1e12, np.where(diag < 0, -1e12, 0.0)))
    off = np.where(np.isfinite(off), off, np.where(off > 0, 1e12, np.where(off < 0, -1e12, 0.0)))
    return diag, off
