"""Independent references for the filter tests: brute-force optimisation, not the code under test."""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize


def surface_distance_sq(p_local: np.ndarray, s: np.ndarray) -> float:
    """Squared distance from p (ellipsoid frame) to the surface of the axis-aligned ellipsoid s.

    A dense angle grid over three differently oriented parametrisations (so no closest point sits only
    at a parametrisation pole), then BFGS with the analytic gradient from the best grid points, in
    coordinates scaled by the problem size and with the objective normalised by its grid minimum.
    """
    scale = max(float(np.max(s)), float(np.linalg.norm(p_local)))
    best = np.inf
    for perm in ((0, 1, 2), (2, 0, 1), (1, 2, 0)):
        sp = s[list(perm)] / scale
        pp = p_local[list(perm)] / scale
        th, ph = np.meshgrid(np.linspace(0, np.pi, 41), np.linspace(-np.pi, np.pi, 81), indexing="ij")
        pts = np.stack([sp[0] * np.sin(th) * np.cos(ph), sp[1] * np.sin(th) * np.sin(ph), sp[2] * np.cos(th)], -1)
        d = ((pts - pp) ** 2).sum(-1)
        norm = max(float(d.min()), 1e-300)
        for flat in np.argsort(d, axis=None)[:2]:
            i, j = np.unravel_index(flat, d.shape)

            def f(a, sp=sp, pp=pp, norm=norm):
                st, ct, sf, cf = np.sin(a[0]), np.cos(a[0]), np.sin(a[1]), np.cos(a[1])
                y = np.array([sp[0] * st * cf, sp[1] * st * sf, sp[2] * ct])
                dy_dt = np.array([sp[0] * ct * cf, sp[1] * ct * sf, -sp[2] * st])
                dy_df = np.array([-sp[0] * st * sf, sp[1] * st * cf, 0.0])
                r = y - pp
                return float(r @ r) / norm, np.array([2 * r @ dy_dt, 2 * r @ dy_df]) / norm

            res = minimize(f, np.array([th[i, j], ph[i, j]]), jac=True, method="BFGS", options={"gtol": 1e-12})
            best = min(best, res.fun * norm, d[i, j])
    return best * scale * scale


def ellipsoid_gap(c1, r1, a1, c2, r2, a2) -> float:
    """Euclidean distance between two solid ellipsoids (0 when they intersect), by SLSQP.

    Ellipsoid j: centre cj, rotation rj (columns = axes), semi-axes aj. Points are x = c + R diag(a) z
    with |z| <= 1, so both feasible sets are unit balls in z.
    """
    m1, m2 = r1 * a1, r2 * a2

    def obj(z):
        d = c1 + m1 @ z[:3] - c2 - m2 @ z[3:]
        return float(d @ d)

    cons = [
        {"type": "ineq", "fun": lambda z: 1.0 - z[:3] @ z[:3]},
        {"type": "ineq", "fun": lambda z: 1.0 - z[3:] @ z[3:]},
    ]
    best = np.inf
    d0 = c2 - c1
    starts = [np.concatenate([np.linalg.solve(m1, d0) * 0.0, np.zeros(3)])]
    rng = np.random.default_rng(0)
    starts += [np.concatenate([v / np.linalg.norm(v), w / np.linalg.norm(w)]) * 0.5 for v, w in rng.normal(size=(6, 2, 3))]
    for z0 in starts:
        res = minimize(obj, z0, method="SLSQP", constraints=cons, options={"ftol": 1e-15, "maxiter": 500})
        best = min(best, res.fun)
    return float(np.sqrt(max(best, 0.0)))


def random_rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
