"""The minimally invasive QP of Eq. (2) with the vehicle's acceleration box, solved with piqp.

    minimise ||u - u_des||^2  subject to  a_i^T u >= b_i (kept CBF rows),  -u_max <= u <= u_max.

`solve_slack` is the first fallback when that is infeasible: each row gets a slack s_i >= 0 with
cost `penalty * s_i^2`, which is always feasible and returns the command that violates the barrier
rows least (in the weighted least-squares sense) within the box.

Inputs are checked before they reach the solver (piqp crashes the process on some malformed input),
and the solver's answer is checked after: a result is returned only if it is finite, inside the box
and, for the hard QP, satisfies every row to `ROW_TOLERANCE`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import piqp

#: Relative tolerance on a row a^T u >= b: satisfied if a^T u - b >= -ROW_TOLERANCE * (1 + |b| + |a||u|).
ROW_TOLERANCE = 1e-7
_BOX_TOLERANCE = 1e-9


class QPOutcome(NamedTuple):
    u: np.ndarray | None  # (3,) m/s^2, None unless status == "optimal"
    status: str  # "optimal", "infeasible" or "failed: <reason>"


def row_slack(a: np.ndarray, b: np.ndarray, u: np.ndarray) -> np.ndarray:
    """a u - b scaled to the row tolerance: a row is satisfied iff the value is >= -1."""
    scale = ROW_TOLERANCE * (1.0 + np.abs(b) + np.linalg.norm(a, axis=1) * float(np.linalg.norm(u)))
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
    u = outcome.u
    if a.shape[0] and row_slack(a, b, u).min() < -1.0:
        return QPOutcome(None, "failed: solution violates a row")
    return outcome


def solve_slack(u_des: np.ndarray, a: np.ndarray, b: np.ndarray, u_max: float, penalty: float) -> QPOutcome:
    """Eq. (2) with a squared-penalty slack per row; always feasible."""
    bad = _check_inputs(u_des, a, b, u_max)
    if bad:
        return QPOutcome(None, f"failed: {bad}")
    m = a.shape[0]
    n = 3 + m
    p = np.zeros((n, n))
    p[:3, :3] = 2.0 * np.eye(3)
    p[3:, 3:] = 2.0 * penalty * np.eye(m)
    c = np.concatenate([-2.0 * u_des, np.zeros(m)])
    g = np.hstack([a, np.eye(m)])
    lower = np.concatenate([np.full(3, -u_max), np.zeros(m)])
    upper = np.concatenate([np.full(3, u_max), np.full(m, np.inf)])
    outcome = _run(np.asfortranarray(p), c, np.asfortranarray(g), b, lower, upper)
    if outcome.status != "optimal":
        return outcome
    return QPOutcome(outcome.u[:3].copy(), "optimal")


def _check_inputs(u_des, a, b, u_max) -> str:
    if u_des.shape != (3,) or a.ndim != 2 or a.shape[1] != 3 or b.shape != (a.shape[0],):
        return "bad shapes"
    if not (np.isfinite(u_des).all() and np.isfinite(a).all() and np.isfinite(b).all()):
        return "non-finite input"
    if not (np.isfinite(u_max) and u_max > 0):
        return "bad acceleration limit"
    return ""


def _run(p, c, g, h_lower, x_lower, x_upper) -> QPOutcome:
    solver = piqp.DenseSolver()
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
    u = x[:3]
    if not np.isfinite(x).all() or np.abs(u).max() > x_upper[0] * (1 + _BOX_TOLERANCE) + _BOX_TOLERANCE:
        return QPOutcome(None, "failed: solution outside the box")
    return QPOutcome(np.clip(x, x_lower, x_upper), "optimal")
