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

#: Relative tolerance on a row a^T u >= b: satisfied if a^T u - b >= -ROW_TOLERANCE * (1 + |b| + |a||u|).
ROW_TOLERANCE = 1e-7
_DENSE_MAX_ROWS = 200  # larger slack QPs (the `full` variant) use piqp's sparse solver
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


def solve_hard(u_des: np.ndarray, a: np.ndarray, b: np.ndarray, u_max: float) -> QPOutcome:
    """Eq. (2) with the rows (a, b) and the box |u_i| <= u_max."""
    bad = _check_inputs(u_des, a, b, u_max)
    if bad:
        return QPOutcome(None, f"failed: {bad}")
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


def _polish(u_des: np.ndarray, a: np.ndarray, b: np.ndarray, u_max: float, u: np.ndarray) -> np.ndarray:
    """Refine the interior-point answer by solving the KKT system of its active set exactly.

    With at most 3 active constraints g_j u >= d_j (rows, or box faces written the same way), the
    optimum is u = u_des + G^T lam with lam = (G G^T)^-1 (d - G u_des). It is kept only if lam >= 0
    and it stays in the box (the caller checks the rows); otherwise the solver's answer stands.
    """
    speed = math.sqrt(float(u @ u))
    rows = np.flatnonzero(a @ u - b <= 1e-6 * (1.0 + np.abs(b) + row_norms(a) * speed))
    upper, lower = u >= u_max * (1 - 1e-9), u <= -u_max * (1 - 1e-9)
    n_active = rows.size + int(upper.sum()) + int(lower.sum())
    if n_active == 0 or n_active > 3:
        return u
    g = np.concatenate([a[rows], -_EYE3[upper], _EYE3[lower]])
    d = np.concatenate([b[rows], np.full(n_active - rows.size, -u_max)])
    lam = _solve_spd(g @ g.T, d - g @ u_des)
    if lam is None:
        return u
    polished = u_des + g.T @ lam
    if not np.isfinite(polished).all() or lam.min() < -1e-9 or np.abs(polished).max() > u_max * (1 + 1e-12):
        return u
    return np.clip(polished, -u_max, u_max)


_EYE3 = np.eye(3)


def _solve_spd(m: np.ndarray, r: np.ndarray) -> np.ndarray | None:
    """Solve the Gram system m x = r of at most 3 unknowns; None if m is (nearly) singular."""
    n = r.shape[0]
    if n == 1:
        return r / m[0, 0] if m[0, 0] > 1e-300 else None
    # Gram matrices: det >= 0, and tiny relative to the diagonal's product means dependent rows.
    det = float(np.linalg.det(m))
    if not det > 1e-12 * float(np.prod(np.diag(m))):
        return None
    return np.linalg.solve(m, r)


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
        p = sparse.diags(p_diag).tocsc()
        g = sparse.hstack([sparse.csc_matrix(a), sparse.identity(m)]).tocsc()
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
