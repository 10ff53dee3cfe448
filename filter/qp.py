"""The minimally invasive QP of Eq. (2) with the vehicle's acceleration box, solved with piqp.

    minimise ||u - u_des||^2  subject to  a_i^T u >= b_i (kept CBF rows),  -u_max <= u <= u_max.

`solve_slack` is the first fallback when that is infeasible: each row gets a slack s_i >= 0 at cost
`penalty * s_i^2`; it is always feasible and returns the command that violates the barrier rows
least (weighted least squares) within the box.

Inputs are checked before they reach the solver (piqp crashes the process on some malformed input),
and the solver's answer is checked after: a result is returned only if it is finite, inside the box
and, for the hard QP, satisfies every row to `ROW_TOLERANCE`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import piqp
from scipy import sparse

try:  # the compiled twin of certified_guess_numpy; optional, see setup.py
    from . import _active_set as _compiled
except ImportError:  # pragma: no cover - exercised where no C compiler was available
    _compiled = None

#: Relative tolerance on a row a^T u >= b: satisfied if a^T u - b >= -ROW_TOLERANCE * (1 + |b| + |a||u|).
ROW_TOLERANCE = 1e-7
_DENSE_MAX_ROWS = 64  # larger slack QPs use piqp's sparse solver (at 128 rows: 2.7 ms against 9 ms dense)
_BOX_TOLERANCE = 1e-6  # interior-point solutions sit up to ~1e-8 outside; they are clipped


class QPOutcome(NamedTuple):
    u: np.ndarray | None  # (3,) m/s^2, None unless status == "optimal"
    status: str  # "optimal", "infeasible" or "failed: <reason>"


def row_norms(a: np.ndarray) -> np.ndarray:
    """|a_i| for rows (K,3)."""
    return np.sqrt(np.einsum("ij,ij->i", a, a))


def row_slack(a: np.ndarray, b: np.ndarray, u: np.ndarray) -> np.ndarray:
    """a u - b scaled to the row tolerance: a row is satisfied iff the value is >= -1."""
    scale = ROW_TOLERANCE * (1.0 + np.abs(b) + row_norms(a) * math.sqrt(float(u @ u)))
    return (a @ u - b) / scale


def solve_hard(u_des: np.ndarray, a: np.ndarray, b: np.ndarray, u_max: float,
               guess: np.ndarray | None = None) -> QPOutcome:
    """Eq. (2) with the rows (a, b) and the box |u_i| <= u_max.

    guess: rows (indices into a) believed to be active at the optimum, e.g. those binding at the
    previous answer; `certified_guess` starts from them and returns only a point that satisfies
    this strictly convex QP's KKT conditions, i.e. its unique optimum. Where that search gives up,
    piqp solves the QP.
    """
    bad = _check_inputs(u_des, a, b, u_max)
    if bad:
        return QPOutcome(None, f"failed: {bad}")
    if guess is not None:
        u = certified_guess(u_des, a, b, u_max, guess)
        if u is not None:
            return QPOutcome(u, "optimal")
    n = 3
    box = np.full(n, u_max)
    outcome = _run(
        np.asfortranarray(2.0 * np.eye(n)), -2.0 * u_des, np.asfortranarray(a), b, -box, box
    )
    if outcome.status != "optimal":
        return outcome
    u_solver = outcome.u
    u = _polish(u_des, a, b, u_max, u_solver)
    if a.shape[0] and row_slack(a, b, u).min() < -1.0:
        if u is u_solver or row_slack(a, b, u_solver).min() < -1.0:
            return QPOutcome(None, "failed: solution violates a row")
        u = u_solver
    return QPOutcome(u, "optimal")


def certified_guess(u_des: np.ndarray, a: np.ndarray, b: np.ndarray, u_max: float, start: np.ndarray) -> np.ndarray | None:
    """The optimum of Eq. (2) by a few active-set changes from `start` (then from nothing), or None;
    compiled (filter/_active_set.c) when it was built, else `certified_guess_numpy`."""
    if _compiled is None:
        return certified_guess_numpy(u_des, a, b, u_max, start)
    u = np.empty(3)
    found = _compiled.certified_guess(np.ascontiguousarray(u_des, dtype=np.float64),
                                      np.ascontiguousarray(a, dtype=np.float64), np.ascontiguousarray(b, dtype=np.float64),
                                      float(u_max), ROW_TOLERANCE, np.ascontiguousarray(start, dtype=np.int64), u)
    return u if found else None


def certified_guess_numpy(u_des: np.ndarray, a: np.ndarray, b: np.ndarray, u_max: float,
                          start: np.ndarray) -> np.ndarray | None:
    """The optimum of Eq. (2) by a few active-set changes from `start` (then from nothing), or None.

    The working set W (rows and box faces, at most 3: the problem has 3 unknowns) is held with
    equality and its KKT point computed: a negative multiplier drops that member, else the most
    violated constraint joins. A point with non-negative multipliers that violates no row and no
    box face (to ROW_TOLERANCE) satisfies the KKT conditions, and the QP is strictly convex, so it
    is the optimum. A search gives up after a few changes, on a dependent working set (parallel
    rows of one flat surface) or on a fourth member; the caller then runs the solver.
    """
    g = np.concatenate([a, -_EYE3, _EYE3])  # box faces as rows: -u_i >= -u_max, u_i >= -u_max
    d = np.concatenate([b, np.full(6, -u_max)])
    u = _active_set_search(u_des, g, d, [int(i) for i in start[:3]], 3) if start.size else None
    if u is None:
        u = _active_set_search(u_des, g, d, [], 4)
    if u is None:
        return None
    u = np.clip(u, -u_max, u_max)
    return u if np.isfinite(u).all() and (a.shape[0] == 0 or row_slack(a, b, u).min() >= -1.0) else None


def _active_set_search(u_des: np.ndarray, g_all: np.ndarray, d_all: np.ndarray, work: list[int],
                       max_changes: int) -> np.ndarray | None:
    """The KKT point of rows g_all u >= d_all reached from working set `work`, or None (see
    `certified_guess`)."""
    norms, base = row_norms(g_all), 1.0 + np.abs(d_all)  # row_slack's scale, without the |u| term
    for _ in range(max_changes + 1):
        if work:
            g = g_all[work]
            lam = _solve_spd(g @ g.T, d_all[work] - g @ u_des)
            if lam is None:
                return None
            if lam.min() < -1e-9:
                del work[int(np.argmin(lam))]
                continue
            u = u_des + g.T @ lam
        else:
            u = u_des
        slack = (g_all @ u - d_all) / (ROW_TOLERANCE * (base + norms * math.sqrt(float(u @ u))))
        worst = int(np.argmin(slack))  # the first most violated (or the first NaN)
        if slack[worst] >= -1.0:
            return u
        if not math.isfinite(slack[worst]):
            return None
        if len(work) == 3 or worst in work:
            return None
        work.append(worst)
    return None


def _polish(u_des: np.ndarray, a: np.ndarray, b: np.ndarray, u_max: float, u: np.ndarray) -> np.ndarray:
    """Refine the interior-point answer u by solving the KKT system of its active set exactly (see
    `kkt_point`); the solver's answer stands where that fails (the caller checks the rows)."""
    speed = math.sqrt(float(u @ u))
    rows = np.flatnonzero(a @ u - b <= 1e-6 * (1.0 + np.abs(b) + row_norms(a) * speed))
    upper, lower = u >= u_max * (1 - 1e-9), u <= -u_max * (1 - 1e-9)
    polished = kkt_point(u_des, a, b, u_max, rows, upper, lower)
    return u if polished is None else polished


def kkt_point(u_des: np.ndarray, a: np.ndarray, b: np.ndarray, u_max: float, rows: np.ndarray,
              upper: np.ndarray, lower: np.ndarray) -> np.ndarray | None:
    """The minimiser of ||u - u_des||^2 with the rows `rows` and the box faces `upper` / `lower`
    (boolean (3,)) held with equality, if it has non-negative multipliers and lies in the box.

    With at most 3 active constraints g_j u >= d_j (rows, or box faces written the same way), it is
    u = u_des + G^T lam with lam = (G G^T)^-1 (d - G u_des). None if there are none or more than 3,
    if G G^T is (nearly) singular, if some lam < 0, or if u leaves the box. The caller checks the
    other rows.
    """
    n_active = rows.size + int(upper.sum()) + int(lower.sum())
    if n_active == 0 or n_active > 3:
        return None
    g = np.concatenate([a[rows], -_EYE3[upper], _EYE3[lower]])
    d = np.concatenate([b[rows], np.full(n_active - rows.size, -u_max)])
    lam = _solve_spd(g @ g.T, d - g @ u_des)
    if lam is None:
        return None
    u = u_des + g.T @ lam
    if not np.isfinite(u).all() or lam.min() < -1e-9 or np.abs(u).max() > u_max * (1 + 1e-12):
        return None
    return np.clip(u, -u_max, u_max)


_EYE3 = np.eye(3)


def _solve_spd(m: np.ndarray, r: np.ndarray) -> np.ndarray | None:
    """Solve the Gram system m x = r of at most 3 unknowns by the adjugate (Cramer's rule); None if
    m is (nearly) singular: for a Gram matrix det >= 0, and a det tiny relative to the product of
    the diagonal means (nearly) dependent rows."""
    n = r.shape[0]
    if n == 1:
        return r / m[0, 0] if m[0, 0] > 1e-300 else None
    if n == 2:
        (a, b), (_, d) = m.tolist()
        det = a * d - b * b
        if not det > 1e-12 * a * d:
            return None
        r0, r1 = r.tolist()
        return np.array([(d * r0 - b * r1) / det, (a * r1 - b * r0) / det])
    (a, b, c), (_, d, e), (_, _, f) = m.tolist()
    adj = ((d * f - e * e, c * e - b * f, b * e - c * d),
           (c * e - b * f, a * f - c * c, b * c - a * e),
           (b * e - c * d, b * c - a * e, a * d - b * b))
    det = a * adj[0][0] + b * adj[0][1] + c * adj[0][2]
    if not det > 1e-12 * a * d * f:
        return None
    r0, r1, r2 = r.tolist()
    return np.array([(row[0] * r0 + row[1] * r1 + row[2] * r2) / det for row in adj])


def solve_slack(u_des: np.ndarray, a: np.ndarray, b: np.ndarray, u_max: float, penalty: float) -> QPOutcome:
    """Eq. (2) with a slack s_i >= 0 per row at cost penalty * s_i^2; always feasible.

        minimise ||u - u_des||^2 + penalty sum_i s_i^2  s.t.  a_i^T u + s_i >= b_i,  |u_j| <= u_max.

    A row u cannot influence (a_i ~ 0: the robot centre on an ellipsoid's surface) only takes its
    own slack and does not distort the command. Returns u (3,).
    """
    bad = _check_inputs(u_des, a, b, u_max)
    if bad:
        return QPOutcome(None, f"failed: {bad}")
    m = a.shape[0]
    p_diag = np.concatenate([np.full(3, 2.0), np.full(m, 2.0 * penalty)])
    c = np.concatenate([-2.0 * u_des, np.zeros(m)])
    lower = np.concatenate([np.full(3, -u_max), np.zeros(m)])
    upper = np.concatenate([np.full(3, u_max), np.full(m, np.inf)])
    if m <= _DENSE_MAX_ROWS:
        p = np.asfortranarray(np.diag(p_diag))
        g = np.asfortranarray(np.hstack([a, np.eye(m)]))
    else:
        p = sparse.diags(p_diag, format="csc")
        # [a | I] column by column: three dense columns, then one entry per slack (scipy's hstack costs ms).
        data = np.concatenate([a.T.ravel(), np.ones(m)])
        rows = np.concatenate([np.tile(np.arange(m), 3), np.arange(m)])
        g = sparse.csc_matrix((data, rows, np.concatenate([m * np.arange(4), 3 * m + 1 + np.arange(m)])),
                              shape=(m, m + 3))
    outcome = _run(p, c, g, b, lower, upper)
    return outcome if outcome.u is None else QPOutcome(outcome.u[:3].copy(), outcome.status)


def _check_inputs(u_des, a, b, u_max) -> str:
    if u_des.shape != (3,) or a.ndim != 2 or a.shape[1] != 3 or b.shape != (a.shape[0],):
        return "bad shapes"
    if not (np.isfinite(u_des).all() and np.isfinite(a).all() and np.isfinite(b).all()):
        return "non-finite input"
    if not (np.isfinite(u_max) and u_max > 0):
        return "bad acceleration limit"
    return ""


def _run(p, c, g, h_lower, x_lower, x_upper) -> QPOutcome:
    solver = piqp.SparseSolver() if sparse.issparse(p) else piqp.DenseSolver()
    solver.settings.verbose = False
    solver.settings.eps_abs = 1e-10
    solver.settings.eps_rel = 1e-11
    try:
        if g.shape[0]:
            solver.setup(p, c, None, None, g, h_lower, None, x_lower, x_upper)
        else:
            solver.setup(p, c, None, None, None, None, None, x_lower, x_upper)
        status = solver.solve()
    except Exception as exc:  # noqa: BLE001 - any solver error is a failed solve, never a pass-through
        return QPOutcome(None, f"failed: solver raised {type(exc).__name__}")
    if status == piqp.PIQP_PRIMAL_INFEASIBLE:
        return QPOutcome(None, "infeasible")
    if status != piqp.PIQP_SOLVED:
        return QPOutcome(None, f"failed: {status}")
    x = np.array(solver.result.x, dtype=np.float64)
    if not np.isfinite(x).all() or np.abs(x[:3]).max() > x_upper[0] * (1 + _BOX_TOLERANCE) + _BOX_TOLERANCE:
        return QPOutcome(None, "failed: solution outside the box")
    return QPOutcome(np.clip(x, x_lower, x_upper), "optimal")
