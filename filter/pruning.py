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

try:  # the compiled twin of _SizeClass.query_numpy; optional, see setup.py
    from . import _grid as _compiled
except ImportError:  # pragma: no cover - exercised where no C compiler was available
    _compiled = None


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


#: Edge of a grid cell, m, for ellipsoids small against it (a size class uses 2 R_max if larger).
#: Query balls have radii of 0.3 - 1 m; 0.2 m cells keep them to a few dozen column ranges while the
#: cells they cover add little beyond the ball.
CELL_M = 0.2

#: A size class smaller than this share of the next larger class is folded into it: its query radius
#: grows by less than its own tiny radius, which costs far less than one more set of lookups.
_MERGE_FRACTION = 0.1


def _size_classes(radii: np.ndarray) -> list[np.ndarray]:
    """Indices (ascending) of the ellipsoids of each size class (bounding radii within a factor of 2),
    smallest class first."""
    if radii.size == 0:
        return []
    _, exponent = np.frexp(np.maximum(radii, 1e-9))  # radius in [2^(e-1), 2^e)
    low, high = int(exponent.min()), int(exponent.max())
    if low == high:
        return [np.arange(radii.size)]
    counts = np.bincount(exponent - low)
    groups: list[list[int]] = []  # exponents (minus low) of each class
    sizes: list[int] = []
    for e in np.flatnonzero(counts).tolist():
        size, members = int(counts[e]), [e]
        while sizes and sizes[-1] < _MERGE_FRACTION * size:
            size += sizes.pop()
            members = groups.pop() + members
        sizes.append(size)
        groups.append(members)
    if len(groups) == 1:
        return [np.arange(radii.size)]
    label = np.zeros(counts.size, dtype=np.int64)
    for c, members in enumerate(groups):
        label[members] = c
    of_each = label[exponent - low]
    return [np.flatnonzero(of_each == c) for c in range(len(groups))]


class _Grid:
    """Cell keys of one size class: cell (ix, iy, iz) of edge h from the class's lowest corner has key
    (ix * ny + iy) * nz + iz, so a z-run of cells in one (x, y) column is one interval of keys."""

    def __init__(self, centres: np.ndarray, r_max: float):
        self.h = max(CELL_M, 2.0 * r_max)
        # Column by column: numpy's reductions along the long axis of a (K,3) array are ~8x slower.
        self.origin = np.array([centres[:, j].min() for j in range(3)])
        span = np.array([centres[:, j].max() for j in range(3)]) - self.origin
        while True:  # keys must fit in int64 (only an absurdly wide map needs coarser cells)
            self.dims = (np.floor(span / self.h).astype(np.int64) + 1)
            if float(np.prod(self.dims.astype(float))) < 2.0**62:
                break
            self.h *= 2.0

    def keys(self, centres: np.ndarray) -> np.ndarray:
        """Cell keys of centres inside the grid's extent (c - origin >= 0, so truncation is floor)."""
        def cell(j):
            return ((centres[:, j] - self.origin[j]) / self.h).astype(np.int64)

        key = cell(0)
        key *= self.dims[1]
        key += cell(1)
        key *= self.dims[2]
        key += cell(2)
        return key

    def key_ranges(self, centre: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """First and last key of each column's z-run of cells that meet B(centre, radius)."""
        h, o, dims = self.h, self.origin, self.dims
        lo = np.maximum(np.floor((centre - radius - o) / h).astype(np.int64), 0)
        hi = np.minimum(np.floor((centre + radius - o) / h).astype(np.int64), dims - 1)
        if (lo > hi).any():
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        ix = np.arange(lo[0], hi[0] + 1)
        iy = np.arange(lo[1], hi[1] + 1)
        # Squared distance from the centre to each column's (x, y) rectangle.
        gx = o[0] + ix * h
        gy = o[1] + iy * h
        dx = np.maximum(np.maximum(gx - centre[0], centre[0] - gx - h), 0.0)
        dy = np.maximum(np.maximum(gy - centre[1], centre[1] - gy - h), 0.0)
        d2 = (dx * dx)[:, None] + (dy * dy)[None, :]
        cx, cy = np.nonzero(d2 <= radius * radius)
        dz = np.sqrt(radius * radius - d2[cx, cy])
        z_lo = np.maximum(np.floor((centre[2] - dz - o[2]) / h).astype(np.int64), 0)
        z_hi = np.minimum(np.floor((centre[2] + dz - o[2]) / h).astype(np.int64), dims[2] - 1)
        ok = z_lo <= z_hi
        base = ((ix[cx] * dims[1] + iy[cy]) * dims[2])[ok]
        return base + z_lo[ok], base + z_hi[ok]


class _SizeClass:
    """One size class: its members in cell order, their keys, centres and radii (contiguous, so the
    compiled query reads them in place)."""

    def __init__(self, centres: np.ndarray, radii: np.ndarray, members: np.ndarray):
        first, count = int(members[0]), members.size
        contiguous = int(members[-1]) - first + 1 == count
        own_c = centres[first:first + count] if contiguous else centres[members]
        own_r = radii[first:first + count] if contiguous else radii[members]
        self.r_max = float(own_r.max())
        self.grid = _Grid(own_c, self.r_max)
        keys = self.grid.keys(own_c)
        if contiguous and (keys[1:] >= keys[:-1]).all():
            # Already in cell order (see `SpatialIndex.in_cell_order`): views, and answers that
            # need only an offset to become indices.
            self.offset, self.ids = first, None
            self.keys, self.centres, self.radii = keys, np.ascontiguousarray(own_c), np.ascontiguousarray(own_r)
        else:
            order = np.argsort(keys)
            self.offset, self.ids = 0, members[order]
            self.keys, self.centres, self.radii = keys[order], np.take(own_c, order, axis=0), own_r[order]

    def query(self, centre: np.ndarray, radius: float) -> np.ndarray:
        """Indices (into the full arrays) of members whose bounding sphere meets B(centre, radius);
        ascending when the class is in cell order. Compiled (filter/_grid.c) when it was built."""
        if _compiled is None:
            pos = self.positions_numpy(centre, radius)
        else:
            g = self.grid
            pos = np.frombuffer(_compiled.query(
                np.ascontiguousarray(centre, dtype=np.float64), float(radius), self.r_max, g.origin, g.h, g.dims,
                self.keys, self.centres, self.radii), dtype=np.int64)
        return pos + self.offset if self.ids is None else self.ids[pos]

    def positions_numpy(self, centre: np.ndarray, radius: float) -> np.ndarray:
        """Positions in the class's cell order of the members meeting B(centre, radius), ascending:
        the numpy reference of the compiled query."""
        k_lo, k_hi = self.grid.key_ranges(centre, radius + self.r_max)
        start = np.searchsorted(self.keys, k_lo, side="left")
        length = np.searchsorted(self.keys, k_hi, side="right") - start
        total = int(length.sum())
        if total == 0:
            return np.zeros(0, dtype=np.int64)
        # The concatenated runs start[j] .. start[j] + length[j] - 1, in key order.
        pos = np.arange(total) + np.repeat(start - (np.cumsum(length) - length), length)
        d = self.centres[pos] - centre
        return pos[np.einsum("ki,ki->k", d, d) <= (radius + self.radii[pos]) ** 2]


class SpatialIndex:
    """Ellipsoids by bounding sphere, for "which may meet this ball" queries.

    One uniform grid per size class (bounding radii within a factor of 2), stored as the class's
    members sorted by cell key, so a query expands its radius only by the largest bounding radius
    of its own class, and finds the cells meeting the ball as one key interval per (x, y) column
    (binary search). The result is exact for bounding spheres: index i is returned iff
    |mu_i - c| <= radius + R_i. A query touches only the cells near the ball plus a binary search,
    so its cost does not grow with the map at fixed local density.
    """

    def __init__(self, centres: np.ndarray, bounding_radii: np.ndarray):
        centres = np.asarray(centres, dtype=np.float64)
        radii = np.asarray(bounding_radii, dtype=np.float64)
        if centres.ndim != 2 or centres.shape[1] != 3 or radii.shape != centres.shape[:1]:
            raise ValueError(f"SpatialIndex needs centres (K,3) and radii (K,), got {centres.shape} and {radii.shape}")
        if not (np.isfinite(centres).all() and np.isfinite(radii).all()):
            raise ValueError("SpatialIndex needs finite centres and radii")
        self.centres, self.radii = centres, radii
        self._classes = [_SizeClass(centres, radii, members) for members in _size_classes(radii)]
        offsets = [c.offset for c in self._classes]
        self._sorted = all(c.ids is None for c in self._classes) and offsets == sorted(offsets)

    @classmethod
    def in_cell_order(cls, centres: np.ndarray, bounding_radii: np.ndarray) -> tuple["SpatialIndex", np.ndarray | None]:
        """An index over the ellipsoids permuted into its cell order (by size class, then cell), and
        that permutation, or None where they already were in it.

        The index's `centres` and `radii` are the permuted arrays; the caller permutes its other
        per-ellipsoid arrays the same way. In cell order the index keeps views instead of sorted
        copies, answers ascending indices without a sort, and the candidates of a query lie in a
        few contiguous runs of memory."""
        index = cls(centres, bounding_radii)
        if index._sorted:
            return index, None
        order = np.concatenate([np.arange(c.offset, c.offset + c.keys.size) if c.ids is None else c.ids
                                for c in index._classes])
        if len(index._classes) == 1:
            index.centres, index.radii = index._classes[0].centres, index._classes[0].radii
        else:
            index.centres = np.concatenate([c.centres for c in index._classes])
            index.radii = np.concatenate([c.radii for c in index._classes])
        start = 0
        for c in index._classes:
            n = c.keys.size
            c.centres, c.radii = index.centres[start:start + n], index.radii[start:start + n]
            c.offset, c.ids = start, None
            start += n
        index._sorted = True
        return index, order

    def query(self, centre: np.ndarray, radius: float) -> np.ndarray:
        """Sorted indices of ellipsoids whose bounding sphere meets the closed ball B(centre, radius)."""
        found = [hits for c in self._classes if (hits := c.query(centre, radius)).size]
        if not found:
            return np.zeros(0, dtype=np.int64)
        idx = found[0] if len(found) == 1 else np.concatenate(found)
        return idx if self._sorted else np.sort(idx)
