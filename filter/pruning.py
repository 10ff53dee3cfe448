"""Provably safe constraint pruning: which ellipsoids can constrain a command, and an index to find them.

Derivation. Write w = u + (alpha + beta) v, k = alpha beta and rho = r + eps. For an ellipsoid the
robot centre is outside of (phi = 1) the Hessian H is positive semi-definite (proof of Theorem 1), so
-v^T H v <= 0 and constraint (11) holds whenever

    2 (p - y*)^T w + k (|p - y*|^2 - rho^2) >= 0.

Completing the square, |p - y*|^2 + 2 (p - y*)^T w / k = |y* - q|^2 - |w / k|^2 with q = p + w / k,
so the condition is |y* - q| >= rho' = sqrt(|w / k|^2 + rho^2). Since y* lies on the ellipsoid, it
holds whenever the ellipsoid does not meet the open ball B(q, rho'). An ellipsoid that contains p
(phi = -1) always meets that ball, because |p - q| = |w| / k < rho'. Hence:

    constraint i can be violated at u  =>  ellipsoid i meets B(q(u), rho'(u)),           (P1)

and via bounding spheres of radius R_i (the largest semi-axis), |mu_i - q| < rho' + R_i.

Certificate. If u satisfies the rows of every ellipsoid that meets B(q(u), rho'(u)), then by (P1) it
satisfies every row of the map. If u is moreover the minimiser of ||u - u_des||^2 over a subset of
the rows (a relaxation of the full QP), it is the minimiser of the full QP: every dropped
constraint is certified, not guessed.

Static bound. Over all commands with |u| <= U, q lies within U / k of c0 = p + (alpha + beta) v / k
and rho' <= sqrt(((alpha + beta) |v| + U)^2 / k^2 + rho^2), so every such ball lies inside

    D(p, v) = B(c0, U / k + sqrt(((alpha + beta) |v| + U)^2 / k^2 + rho^2)),           (P2)

the set of ellipsoids that can ever be active at this state. Its radius grows like
(alpha + beta) |v| / (alpha beta): small gains make the filter look far ahead.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree


def query_ball(position: np.ndarray, velocity: np.ndarray, u: np.ndarray, rho: float, alpha: float, beta: float):
    """Centre q and radius rho' of the ball of (P1) for command u (all in the filter frame)."""
    k = alpha * beta
    w_over_k = (u + (alpha + beta) * velocity) / k
    return position + w_over_k, math.sqrt(float(w_over_k @ w_over_k) + rho * rho)


def static_ball(position: np.ndarray, velocity: np.ndarray, u_max: float, rho: float, alpha: float, beta: float):
    """Centre and radius of D(p, v) of (P2): contains the ball of (P1) for every |u| <= u_max."""
    k = alpha * beta
    speed = math.sqrt(float(velocity @ velocity))
    radius = u_max / k + math.sqrt(((alpha + beta) * speed + u_max) ** 2 / (k * k) + rho * rho)
    return position + (alpha + beta) * velocity / k, radius


class SpatialIndex:
    """Ellipsoids by bounding sphere, for "which may meet this ball" queries.

    Centres are kept in one k-d tree per size class (bounding radii within a factor of 2), so a query
    expands its radius only by the largest bounding radius of each class, not of the whole map. The
    result is exact for bounding spheres: index i is returned iff |mu_i - c| <= radius + R_i.
    A query touches only the ellipsoids near the ball, so its cost does not grow with the map at fixed
    local density (k-d tree descent is logarithmic).
    """

    MERGE_FRACTION = 0.1

    def __init__(self, centres: np.ndarray, bounding_radii: np.ndarray):
        self.centres = centres
        self.radii = bounding_radii
        self._classes: list[tuple[cKDTree, np.ndarray, float]] = []
        if centres.shape[0] == 0:
            return
        cls = np.floor(np.log2(np.maximum(bounding_radii, 1e-9))).astype(np.int64)
        # Few classes: one scan per class beats sorting every index by class.
        groups = [np.flatnonzero(cls == c) for c in np.unique(cls)]
        # A small class is folded into the next larger one: its query radius grows by less than a
        # factor of 2 of its own tiny radius, which costs far less than one more tree query.
        merged: list[np.ndarray] = []
        for members in groups:
            while merged and merged[-1].size < self.MERGE_FRACTION * members.size:
                members = np.concatenate([merged.pop(), members])
            merged.append(members)
        for members in merged:
            tree = cKDTree(centres[members], leafsize=64, balanced_tree=False, compact_nodes=False)
            self._classes.append((tree, members, float(bounding_radii[members].max())))

    def query(self, centre: np.ndarray, radius: float) -> np.ndarray:
        """Sorted indices of ellipsoids whose bounding sphere meets the closed ball B(centre, radius)."""
        found = []
        for tree, members, r_max in self._classes:
            hits = tree.query_ball_point(centre, radius + r_max, return_sorted=False)
            if hits:
                found.append(members[np.asarray(hits, dtype=np.int64)])
        if not found:
            return np.zeros(0, dtype=np.int64)
        idx = np.concatenate(found)
        d = self.centres[idx] - centre
        keep = np.einsum("ki,ki->k", d, d) <= (radius + self.radii[idx]) ** 2
        return np.sort(idx[keep])

    def nearest(self, point: np.ndarray) -> np.ndarray:
        """Index of the nearest centre in each size class (a cheap handle on the closest obstacle)."""
        out = [members[tree.query(point)[1]] for tree, members, _ in self._classes]
        return np.asarray(out, dtype=np.int64)
