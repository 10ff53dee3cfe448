"""Barrier values and double-integrator CBF constraint rows (paper Eq. 7 and Eq. 11).

For ellipsoid i and robot state (p, v), with rho = r + eps:

    h_i = phi_i d_i - rho^2                                             (Eq. 7)
    2 phi_i (p - y_i*)^T (u + (alpha + beta) v) >= -v^T H_i v - alpha beta h_i     (Eq. 11)

returned as rows a_i^T u >= b_i with a_i = 2 phi_i (p - y_i*) = grad_i and
b_i = -v^T H_i v - alpha beta h_i - (alpha + beta) a_i^T v.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .distance import Curvature, PointEllipsoid


class BarrierRows(NamedTuple):
    """Constraint rows a (K,3), b (K,) meaning a @ u >= b, and the barrier values h (K,), m^2."""

    a: np.ndarray
    b: np.ndarray
    h: np.ndarray


def cbf_rows(dist: Curvature | PointEllipsoid, velocity: np.ndarray, rho: float, alpha: float, beta: float,
             recover: bool = True, push_out_limit: float = np.inf, support: np.ndarray | None = None,
             ) -> BarrierRows:
    """Eq. (7) and Eq. (11) for every ellipsoid in `dist`; velocity (3,) in the same frame, m/s.

    `dist` is a `Curvature` computed for this velocity, or a full `PointEllipsoid`.
    Inside the barrier (h < 0) Eq. (11) demands a push back out, alpha beta |h| / |a| along the normal of a
    vehicle at rest (|a| = 2 d). recover=True keeps it, bounded: the h term is max(h, -2 rho push_out_limit /
    (alpha beta)), which asks push_out_limit (m/s^2) where the robot has just entered the barrier (d ~ rho)
    and at most push_out_limit rho / d deeper in. (A bound per row on its own acceleration would add up over
    a surface of splats: the rows of the splats beside the nearest one, each held to the bound along its
    own slanted normal, would together ask 1 / cos of their slant.) Rows marked in `support` (the surface
    the robot rests on) and every row with recover=False use max(h, 0): they only forbid closing in
    (a^T (u + (alpha + beta) v) >= -v^T H v). The rows are unchanged wherever h >= 0, and only ever
    looser than Eq. (11), so the pruning of filter.pruning stays certified."""
    h = dist.phi * dist.sq_distance - rho * rho
    a = dist.grad
    if isinstance(dist, Curvature):
        v_hess_v = dist.v_hess_v
    else:
        v_hess_v = np.einsum("i,kij,j->k", velocity, dist.hess, velocity)
    if recover:
        floor = -2.0 * rho * push_out_limit / (alpha * beta)
        h_term = np.maximum(h, floor if support is None else np.where(support, 0.0, floor))
    else:
        h_term = np.maximum(h, 0.0)
    b = -v_hess_v - alpha * beta * h_term - (alpha + beta) * (a @ velocity)
    return BarrierRows(a, b, h)
