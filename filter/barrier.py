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
             recover: bool = True) -> BarrierRows:
    """Eq. (7) and Eq. (11) for every ellipsoid in `dist`; velocity (3,) in the same frame, m/s.

    `dist` is a `Curvature` computed for this velocity, or a full `PointEllipsoid`.
    recover=False uses max(h, 0) in the alpha beta h term: inside the barrier (h < 0) the row then only
    forbids closing in (a^T (u + (alpha + beta) v) >= -v^T H v) instead of demanding the push back out
    that Eq. (11) asks for. The rows are unchanged wherever h >= 0, and only ever looser."""
    h = dist.phi * dist.sq_distance - rho * rho
    a = dist.grad
    if isinstance(dist, Curvature):
        v_hess_v = dist.v_hess_v
    else:
        v_hess_v = np.einsum("i,kij,j->k", velocity, dist.hess, velocity)
    h_term = h if recover else np.maximum(h, 0.0)
    b = -v_hess_v - alpha * beta * h_term - (alpha + beta) * (a @ velocity)
    return BarrierRows(a, b, h)
