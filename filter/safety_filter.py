"""SafetyFilter: the SAFER-Splat CBF-QP (Eq. 2 with the rows of Eq. 11) against a splat map.

Usage:
    sf = SafetyFilter(EllipsoidSet(means, quats, scales), FilterConfig())
    res = sf.filter(p_ned, v_ned, u_des_ned)     # res.u is the command to send, m/s^2 NED

Variants (same interface, same tests):
  * "safer_splat": the paper's ellipsoids with certified pruning (see `filter.pruning`): an active
    set is grown from the rows violated inside the ball of (P1) until the QP's answer satisfies
    every row that could bind, which makes it the answer of the full QP.
  * "full": every ellipsoid evaluated and every row checked every step (the reference's cost
    model); the QP is solved by the same active-set loop over all rows, which gives the optimum of
    the QP with all rows without handing an interior-point solver a million rows at once.
  * "ball": each ellipsoid replaced by its bounding sphere; "means": by its centre point. Both pruned.

Outcomes, in order (status field):
  * "unchanged": u_des satisfies every row and the box; returned as is, bit for bit.
  * "clipped": u_des was only outside the acceleration box; the box-clipped command satisfies every row.
  * "filtered": the QP modified the command.
  * "relaxed": the bounded QP is infeasible (braking needs more than the acceleration limit, or the
    robot is already inside the barrier); the slack QP's least-violating command is returned.
  * "recovering: back through a surface it crossed": the robot's centre is past the mid-plane of a flat
    ellipsoid it was on the other side of when last outside its barrier (see `_Step.crossed`); the
    command brakes and pushes it back to that side. Eq. (11) is symmetric about a thin surface and would
    push it on through.
  * "braking: cannot stop before the barrier": the state has left the barrier's invariant set (see
    `_beyond_recovery`); the command is full braking against the velocity, at the box limit.
  * "braking: <why>": the filter could not decide (non-finite input, solver failure); the command
    is u = -k v scaled into the box (Theorem 1's feasible direction), never u_des.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from . import qp
from .barrier import BarrierRows, cbf_rows
from .distance import Curvature, point_ellipsoid_curvature, point_points_curvature
from .ellipsoids import EllipsoidSet
from .pruning import SpatialIndex, query_ball, static_ball
from .robot import RobotShape

STATUS_OVER_BUDGET = "braking: over the time budget"  # FilterResult.status of a step that braked undecided

VARIANTS = ("safer_splat", "full", "ball", "means")
#: The surface the robot rests on (FilterConfig.recover_inside_barrier): a flat ellipsoid (smallest
#: semi-axis below FLAT_RATIO of the middle one) whose plane is within acos(SUPPORT_COS) of level and
#: whose centre is below the robot's (or level with it, within RESTING_TOLERANCE_M); any other ellipsoid whose outward normal at the closest point is
#: within acos(SUPPORT_COS) of straight up. (A floor of flat splats: the rim of a splat beside the robot
#: has a sideways normal, but its plane is the floor's.)
SUPPORT_COS = 0.5
FLAT_RATIO = 0.5
RESTING_TOLERANCE_M = 0.02
#: How far beyond the barrier (m, filter frame) the side of a flat ellipsoid is recorded (_Step.crossed): more
#: than a step's travel at any speed the filter holds (6 m/s x 20 ms = 0.12 m).
SIDE_RECORD_M = 0.15
#: A row binds at u if a u - b is below this many row tolerances (qp.row_slack units).
_BINDING_SLACK = 1e3


@dataclass(frozen=True)
class FilterConfig:
    """Filter parameters, SI units, NED.

    Defaults are for indoor multirotor flight at 1-3 m/s: with squared distances as the barrier,
    alpha = beta = 3 /s starts braking about 1 m before a wall at 2 m/s and never asks for more
    than about 2.4 m/s^2 of braking at 3 m/s (well inside the 5 m/s^2 box), while keeping the ball
    of (P1) small. The paper's alpha = 5, beta = 1 were tuned in a normalised scene.

    robot_radius_m: robot sphere radius r.
    epsilon_m: safety buffer eps added to the radius (Eq. 7), or to every robot semi-axis.
    alpha, beta: CBF gains of Eq. (1), 1/s.
    accel_limit_mps2: per-axis acceleration box |u_i| <= limit, m/s^2.
    variant: one of VARIANTS.
    robot_semi_axes_m: robot ellipsoid semi-axes (3,) (Proposition 1); replaces the sphere if set.
    robot_rotation_wxyz: robot ellipsoid orientation in NED (fixed).
    brake_gain_per_s: k of the braking command u = -k v; None means alpha + beta.
    slack_penalty: weight of the squared slacks in the infeasible fallback.
    max_refinements: active-set rounds before falling back to the static candidate set (P2).
    rows_per_round: most-violated rows added to the active set per round.
    eval_batch: candidates evaluated at a time, deepest into the ball of (P1) first.
    min_opacity: ellipsoids below this opacity are ignored (0 keeps every ellipsoid).
    remember_sides: keep, per flat ellipsoid of the map, the side of its plane the robot's centre was on when
        last clearly outside its barrier, and bring a robot whose centre has crossed to the other side back
        (module docstring, "recovering"). The record starts empty with every map (update_map).
    stop_speed_tolerance_mps: closing speed allowed beyond the stopping bound before the
        "cannot stop before the barrier" braking takes over (absorbs discretisation at the barrier).
    recover_inside_barrier: inside the barrier (h < 0: carried in by a tracking error or a gust, or a
        map update revealed a surface close by) Eq. (11) pushes the vehicle back out. True (the default)
        keeps that push-out, at most push_out_limit_mps2 of it, except from the surface the vehicle rests
        on: a row whose outward normal is within 60 deg of straight up (the ground, a table top) only
        forbids closing in, so a landed vehicle stays put until the pilot climbs. False only forbids
        closing in, for every surface.
    push_out_limit_mps2: the most acceleration the push-out asks for, m/s^2.
    time_budget_s: a filter step that has not decided within this wall time (s) brakes instead
        ("braking: over the time budget"): checked between the pieces of the work (each batch of rows,
        each QP), and a piece is begun only while the longest piece of the step so far still fits before
        the deadline, so a step ends within the budget unless its last piece runs longer than every
        piece before it. inf: no budget
        (offline replays that compare variants, where a late answer is still the answer).
    slack_max_rows: the infeasible fallback's slack QP takes the rows most violated at the desired
        command, at most this many (with thousands of rows piqp took seconds to give up).
    tracking_error_mps2: a bound delta on the vehicle's acceleration error that stays after the
        disturbance estimate (the filter's `disturbance_ned`): a constant error delta towards a surface
        carries a vehicle held by Eq. (11) delta / (alpha beta) into the barrier, so the barrier keeps
        that much more room (`robust_margin_m`), the steady-state form of an input-to-state-safe CBF
        (Kolathaya and Ames, 2018) that keeps the rows of Eq. (11), and with them the certified pruning.
    estimate_error_m, estimate_velocity_error_mps: bounds on the error of the state estimate the filter is
        given (m, m/s). The rows hold for the estimate, so the vehicle's true gap to a surface is the gap held
        in the estimate less the position error, and a velocity error e along the normal acts as a damping
        term's error: held by Eq. (11) near a surface (g'' + (alpha + beta) g' + alpha beta g = -(alpha +
        beta) e), the vehicle is carried (alpha + beta) e / (alpha beta) in, and no further for any error
        bounded by e (the loop's roots are -alpha and -beta: its impulse response is non-negative). The barrier keeps
        both as room (`robust_margin_m`), the steady state of a measurement-robust CBF (Cosner et al., 2021).
        An estimator's own covariance is no bound: PX4 SITL's EKF2 reported 3 mm while it was 4 cm and
        0.2 m/s off the truth.
    """

    robot_radius_m: float = 0.25
    epsilon_m: float = 0.05
    alpha: float = 3.0
    beta: float = 3.0
    accel_limit_mps2: float = 5.0
    variant: str = "safer_splat"
    robot_semi_axes_m: tuple[float, float, float] | None = None
    robot_rotation_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    brake_gain_per_s: float | None = None
    slack_penalty: float = 1e6
    max_refinements: int = 25
    rows_per_round: int = 64
    eval_batch: int = 1024
    min_opacity: float = 0.0
    stop_speed_tolerance_mps: float = 0.1
    recover_inside_barrier: bool = True
    push_out_limit_mps2: float = 1.0
    tracking_error_mps2: float = 0.45
    estimate_error_m: float = 0.0
    estimate_velocity_error_mps: float = 0.0
    time_budget_s: float = 0.02
    slack_max_rows: int = 128
    remember_sides: bool = True

    def __post_init__(self):
        def need(ok: bool, name: str, allowed: str):
            if not ok:
                raise ValueError(f"FilterConfig.{name}={getattr(self, name)!r} is invalid: must be {allowed}")

        def positive(name):
            v = getattr(self, name)
            need(isinstance(v, (int, float)) and math.isfinite(v) and v > 0, name, "a finite number > 0")

        for name in ("alpha", "beta", "accel_limit_mps2", "slack_penalty", "stop_speed_tolerance_mps",
                     "push_out_limit_mps2"):
            positive(name)
        r, e = self.robot_radius_m, self.epsilon_m
        need(isinstance(r, (int, float)) and math.isfinite(r) and r >= 0, "robot_radius_m", "a finite number >= 0")
        need(isinstance(e, (int, float)) and math.isfinite(e) and e >= 0, "epsilon_m", "a finite number >= 0")
        need(self.variant in VARIANTS, "variant", f"one of {VARIANTS}")
        if self.robot_semi_axes_m is not None:
            ax = np.asarray(self.robot_semi_axes_m, dtype=float)
            need(ax.shape == (3,) and np.isfinite(ax).all() and (ax > 0).all(), "robot_semi_axes_m", "3 numbers > 0")
        q = np.asarray(self.robot_rotation_wxyz, dtype=float)
        need(q.shape == (4,) and np.isfinite(q).all() and np.linalg.norm(q) > 1e-9, "robot_rotation_wxyz",
             "a non-zero quaternion w,x,y,z")
        if self.robot_semi_axes_m is None:
            need(r + e > 0, "robot_radius_m", "> 0 together with epsilon_m")
        if self.brake_gain_per_s is not None:
            positive("brake_gain_per_s")
        need(isinstance(self.max_refinements, int) and self.max_refinements >= 1, "max_refinements", "an int >= 1")
        need(isinstance(self.rows_per_round, int) and self.rows_per_round >= 1, "rows_per_round", "an int >= 1")
        need(isinstance(self.eval_batch, int) and self.eval_batch >= 1, "eval_batch", "an int >= 1")
        need(isinstance(self.slack_max_rows, int) and self.slack_max_rows >= 1, "slack_max_rows", "an int >= 1")
        need(isinstance(self.time_budget_s, (int, float)) and self.time_budget_s > 0, "time_budget_s",
             "a number > 0 (inf: no budget, for offline replays)")
        need(0.0 <= self.min_opacity <= 1.0, "min_opacity", "in [0, 1]")
        need(isinstance(self.recover_inside_barrier, bool), "recover_inside_barrier", "true or false")
        need(isinstance(self.remember_sides, bool), "remember_sides", "true or false")
        d = self.tracking_error_mps2
        need(isinstance(d, (int, float)) and math.isfinite(d) and 0 <= d <= self.accel_limit_mps2,
             "tracking_error_mps2", "a finite number in [0, accel_limit_mps2]")
        for name in ("estimate_error_m", "estimate_velocity_error_mps"):
            v = getattr(self, name)
            need(isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v <= 1, name, "a finite number in [0, 1]")

    @classmethod
    def paper(cls, **overrides) -> "FilterConfig":
        """The paper's filter for a double integrator whose acceleration is the command: Eq. (11)'s
        push-out unbounded, no margins for tracking or estimate errors, no time budget, no memory of sides
        (the study of issue 7)."""
        return cls(**{"push_out_limit_mps2": 1e9, "tracking_error_mps2": 0.0, "estimate_error_m": 0.0,
                      "estimate_velocity_error_mps": 0.0, "time_budget_s": math.inf, "remember_sides": False,
                      **overrides})

    @property
    def robust_margin_m(self) -> float:
        """The room the barrier keeps for the tracking and estimate errors, m (see the fields)."""
        return error_margin_m(self.alpha, self.beta, self.tracking_error_mps2, self.estimate_error_m,
                              self.estimate_velocity_error_mps)


def error_margin_m(alpha: float, beta: float, tracking_error_mps2: float = 0.0, position_error_m: float = 0.0,
                   velocity_error_mps: float = 0.0) -> float:
    """The room (m) the barrier keeps for bounded errors: an acceleration error delta (m/s^2), a position error
    E_p (m) and a velocity error E_v (m/s) of the estimate, each along a surface's normal (FilterConfig's fields):

        delta / (alpha beta) + E_p + (alpha + beta) E_v / (alpha beta).
    """
    k = alpha * beta
    return (tracking_error_mps2 + (alpha + beta) * velocity_error_mps) / k + position_error_m


@dataclass
class FilterResult:
    """One filter step.

    u: command to send (3,) m/s^2 NED. modified: u differs from u_des. h_min: smallest barrier value
    (Eq. 7, m^2, filter frame) over the ellipsoids evaluated this step, i.e. those that could
    constrain the command; +inf when none could (free space, or an empty map); NaN when the step
    braked before evaluating any (bad input, solver failure). n_candidates:
    ellipsoids evaluated; n_constraints: rows in the final QP (0 when u_des passed). status: see the
    module docstring. rounds: active-set rounds. active: the final QP's rows, as the filter's own
    (prepared, cell-ordered) row ids, which the next step starts from; active_in_map: the same rows
    as positions in the EllipsoidSet the map was built from.
    """

    u: np.ndarray
    modified: bool
    h_min: float
    n_candidates: int
    n_constraints: int
    status: str
    rounds: int = 0
    active: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64), repr=False)
    active_in_map: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64), repr=False)


class _PreparedMap:
    """The map in the filter frame for one variant, with its spatial index (immutable once built),
    and the scratch arrays the steps against it use to find their rows."""

    def __init__(self, ellipsoids: EllipsoidSet, config: FilterConfig, robot: RobotShape):
        keep = ellipsoids.opacities >= config.min_opacity
        means = ellipsoids.means if keep.all() else ellipsoids.means[keep]
        self.n = int(means.shape[0])
        self.points_only = config.variant == "means"
        if self.points_only:
            self.means = robot.to_filter_frame(means)
            self.rot = self.axes = None
            radii = np.zeros(self.n)
        else:
            if config.variant == "ball":
                rmax = ellipsoids.scales[keep].max(axis=1) if self.n else np.zeros(0)
                axes = np.repeat(rmax[:, None], 3, axis=1)
                rots = np.broadcast_to(np.eye(3), (self.n, 3, 3)).copy()
            else:
                rots, axes = ellipsoids.principal_frames()  # columns by descending semi-axis
                rots, axes = (rots, axes) if keep.all() else (rots[keep], axes[keep])
            m, r, a = robot.transform_ellipsoids(means, rots, axes)
            # Contiguous float64, so the compiled kernel reads them in place.
            self.means, self.rot, self.axes = (np.ascontiguousarray(x, dtype=np.float64) for x in (m, r, a))
            radii = self.axes[:, 0] if self.n else np.zeros(0)
        # Map position of each prepared row (None: the same position).
        self.source = None if keep.all() else np.flatnonzero(keep)
        self.index = None
        if config.variant != "full":
            self.index, order = SpatialIndex.in_cell_order(self.means, radii)
            if order is not None:
                self.means, radii = self.index.centres, self.index.radii
                if not self.points_only:
                    self.rot, self.axes = np.take(self.rot, order, axis=0), np.take(self.axes, order, axis=0)
                self.source = order if self.source is None else self.source[order]
        self.radii = radii
        # The map's extent (every ellipsoid's bounding sphere inside): a query ball holding it all needs
        # no index walk (at a huge speed the balls grow far past the map).
        if self.n:
            self.extent = (np.min(self.means - radii[:, None], axis=0), np.max(self.means + radii[:, None], axis=0))
        else:
            self.extent = (np.zeros(3), np.zeros(3))
        self.stamps = np.zeros(self.n, dtype=np.int32)
        # Flat ellipsoids (FLAT_RATIO), their thin axis (filter frame), and the side of its plane the robot's
        # centre was last on while clearly outside their barrier: +1, -1, 0 unknown (_Step.crossed).
        if self.points_only or not self.n:
            self.flat = np.zeros(self.n, dtype=bool)
        else:
            self.flat = self.axes[:, 2] < FLAT_RATIO * self.axes[:, 1]
        self.any_flat = bool(self.flat.any())
        self.sides = np.zeros(self.n, dtype=np.int8)
        self.slots = np.zeros(self.n, dtype=np.int32)
        self._stamp = 0

    def map_positions(self, idx: np.ndarray) -> np.ndarray:
        """Positions in the EllipsoidSet the map was built from of prepared rows `idx`."""
        return idx if self.source is None else np.sort(self.source[idx])

    def next_stamp(self) -> int:
        """A fresh step id: a row belongs to the current step iff stamps[i] equals it."""
        if self._stamp == np.iinfo(np.int32).max:
            self.stamps[:] = 0
            self._stamp = 0
        self._stamp += 1
        return self._stamp

    def curvature(self, idx: np.ndarray, p_f: np.ndarray, v_f: np.ndarray) -> Curvature:
        """Distance data of ellipsoids `idx` for the robot at p_f moving at v_f (filter frame)."""
        if self.points_only:
            return point_points_curvature(p_f, v_f, self.means[idx])
        return point_ellipsoid_curvature(p_f, v_f, self.means, self.rot, self.axes, idx)


class _RowCache:
    """Rows evaluated during one step, looked up by ellipsoid index: world-frame a, b; h; and the
    filter-frame gradient with phi for the recovery check.

    Membership is a per-map stamp array (ellipsoid -> step that evaluated it) and a slot array
    (ellipsoid -> row position), so lookups are gathers, not searches; rows are appended in place.
    A map's arrays serve one step at a time (`SafetyFilter.filter` is not re-entrant).
    """

    _FIELDS = {"a": ((3,), np.float64), "a_filter": ((3,), np.float64), "b": ((), np.float64),
               "h": ((), np.float64), "phi": ((), np.float64), "active": ((), np.bool_)}

    def __init__(self, m: "_PreparedMap"):
        self.stamps, self.slots = m.stamps, m.slots
        self.stamp = m.next_stamp()
        self.count = 0
        for name, (shape, dtype) in self._FIELDS.items():
            setattr(self, name, np.empty((256,) + shape, dtype=dtype))

    def _grow(self, capacity: int):
        for name in self._FIELDS:
            old = getattr(self, name)
            new = np.empty((capacity,) + old.shape[1:], dtype=old.dtype)
            new[: self.count] = old[: self.count]
            setattr(self, name, new)

    def add(self, idx: np.ndarray, rows: BarrierRows, a_world: np.ndarray, phi: np.ndarray):
        k = idx.size
        if self.count + k > self.b.shape[0]:
            self._grow(max(2 * self.b.shape[0], self.count + k))
        sl = slice(self.count, self.count + k)
        self.a[sl], self.b[sl], self.h[sl], self.a_filter[sl], self.phi[sl] = a_world, rows.b, rows.h, rows.a, phi
        self.active[sl] = False
        self.stamps[idx] = self.stamp
        self.slots[idx] = np.arange(self.count, self.count + k, dtype=self.slots.dtype)
        self.count += k

    def missing(self, idx: np.ndarray) -> np.ndarray:
        """The entries of `idx` that have no row yet (order kept)."""
        return idx[self.stamps[idx] != self.stamp]

    def lookup(self, idx: np.ndarray) -> np.ndarray:
        """Row positions of `idx`; every entry must have a row."""
        return self.slots[idx]

    def h_min(self) -> float:
        return float(self.h[: self.count].min()) if self.count else math.inf


class SafetyFilter:
    """The CBF safety filter. `filter` is safe to call while another thread calls `update_map`:
    each step reads the current prepared map once, so it sees the old map or the new one, never a mix."""

    def __init__(self, ellipsoids: EllipsoidSet, config: FilterConfig | None = None):
        self.config = config or FilterConfig()
        c = self.config
        self.robot = RobotShape(c.robot_radius_m, c.epsilon_m + c.robust_margin_m, c.robot_semi_axes_m,
                                c.robot_rotation_wxyz)
        self._map = _PreparedMap(ellipsoids, c, self.robot)
        # Last step's map, binding rows and command: the next step starts its active set there.
        self._warm: tuple[_PreparedMap, np.ndarray, np.ndarray] | None = None
        self._last_velocity = np.zeros(3)

    @property
    def map_size(self) -> int:
        return self._map.n

    def forget_sides(self) -> None:
        """Drop the record of which side of each flat ellipsoid the robot was on (FilterConfig.remember_sides):
        for a state that does not continue the last one (a new flight, a jump of the position estimate)."""
        self._map.sides[:] = 0

    def update_map(self, ellipsoids: EllipsoidSet) -> None:
        """Build the new map's index, then swap it in with one reference assignment."""
        self._map = _PreparedMap(ellipsoids, self.config, self.robot)

    def filter(self, position_ned, velocity_ned, u_des, disturbance_ned=None, resting: bool = True,
               margin_m: float = 0.0) -> FilterResult:
        """Filter the desired acceleration u_des (m/s^2 NED) at position (m) and velocity (m/s) NED.

        disturbance_ned (m/s^2 NED, optional): an acceleration the vehicle gets besides the command (an
        estimate of its bias); the rows of Eq. (11) then hold for u + disturbance, the vehicle's
        acceleration, and the pruning balls of (P1) are taken at u + disturbance too, so every dropped
        row is still certified. It must be finite and within the box.

        resting: the vehicle may be resting on a surface (landed, taking off or landing, or not known):
        the push-out of recover_inside_barrier then skips what it rests on. False (PX4 says it is in the
        air): the floor pushes out like any surface.

        margin_m (m, >= 0): room the barrier keeps this step beyond the configured margins (an estimate
        worse than configured, `error_margin_m` of its bounds): the robot is inflated by it, in the filter
        frame by stretch x margin_m, which covers a world-frame offset of margin_m in every direction. The
        rows, the pruning balls and the stopping check all take the inflated robot, so every dropped row is
        still certified; the "cannot stop" check keeps measuring to the robot inflated by eps only."""
        p = np.asarray(position_ned, dtype=np.float64).reshape(-1)
        v = np.asarray(velocity_ned, dtype=np.float64).reshape(-1)
        ud = np.asarray(u_des, dtype=np.float64).reshape(-1)
        if p.shape != (3,) or v.shape != (3,) or not (np.isfinite(p).all() and np.isfinite(v).all()):
            return self.brake(self._last_velocity, "braking: non-finite or malformed state")
        self._last_velocity = v.copy()
        if ud.shape != (3,) or not np.isfinite(ud).all():
            return self.brake(v, "braking: non-finite or malformed command")
        d = np.zeros(3) if disturbance_ned is None else np.asarray(disturbance_ned, dtype=np.float64).reshape(-1)
        if d.shape != (3,) or not np.isfinite(d).all() or np.abs(d).max() > self.config.accel_limit_mps2:
            return self.brake(v, "braking: non-finite or out-of-box disturbance")
        if not (isinstance(margin_m, (int, float)) and math.isfinite(margin_m) and margin_m >= 0.0):
            return self.brake(v, "braking: non-finite or negative margin")
        try:
            m = self._map
            warm = self._warm[1:] if self._warm is not None and self._warm[0] is m else None
            step = _Step(self, m, p, v, ud, d, time.perf_counter() + self.config.time_budget_s, resting,
                         float(margin_m))
            result = step.run(warm)
            if result.status in ("filtered", "relaxed", "unchanged", "clipped"):
                self._warm = (m, step.binding(result), result.u)
            return result
        except _OverBudget:
            self._warm = None
            return self.brake(v, STATUS_OVER_BUDGET)
        except Exception as exc:  # noqa: BLE001 - the vehicle brakes; the raw command never passes
            return self.brake(v, f"braking: filter error {type(exc).__name__}: {exc}")

    def brake(self, velocity_ned, status: str, at_limit: bool = False, push_ned=None) -> FilterResult:
        """Braking command: u = -k v (plus push_ned, m/s^2, if given) scaled into the box, or (at_limit) the
        box's full deceleration."""
        c = self.config
        v = np.asarray(velocity_ned, dtype=np.float64)
        gain = c.brake_gain_per_s if c.brake_gain_per_s is not None else c.alpha + c.beta
        u = -gain * v if push_ned is None else -gain * v + push_ned
        peak = float(np.abs(u).max())
        if peak > c.accel_limit_mps2 or (at_limit and peak > 0):
            u = u * (c.accel_limit_mps2 / peak)
        return FilterResult(u, True, float("nan"), 0, 0, status)


#: Ellipsoids beyond_recovery tests between two looks at the deadline (~1 ms of work).
_RECOVERY_CHUNK = 16384


class _OverBudget(Exception):
    """A step ran past its deadline (FilterConfig.time_budget_s)."""


class _Step:
    """One filter step: the state in the filter frame, the rows evaluated so far, and the solve."""

    def __init__(self, sf: SafetyFilter, m: _PreparedMap, p: np.ndarray, v: np.ndarray, ud: np.ndarray,
                 d: np.ndarray, deadline_s: float = math.inf, resting: bool = True, margin_m: float = 0.0):
        self.sf, self.m, self.c, self.robot = sf, m, sf.config, sf.robot
        #: The robot's radius in the filter frame this step: the configured one inflated by margin_m.
        self.rho = sf.robot.rho + sf.robot.stretch * margin_m
        self.deadline_s = deadline_s
        self._last_check_s = time.perf_counter()
        self._longest_piece_s = 0.0  # the longest work between two deadline checks so far, s
        self.resting = resting
        self.v, self.ud, self.d = v, ud, d
        self.d_f = self.robot.to_filter_frame(d)
        lim = self.c.accel_limit_mps2
        self.u_box = np.clip(ud, -lim, lim)
        self.box_status = "unchanged" if np.array_equal(self.u_box, ud) else "clipped"
        self.p_f = self.robot.to_filter_frame(p)
        #: The robot inflated by eps only, filter frame (beyond_recovery).
        self.hard_rho = self.robot.rho - self.c.robust_margin_m * self.robot.min_stretch
        self.v_f = self.robot.to_filter_frame(v)
        self.cache = _RowCache(m)
        self._balls: list[tuple[np.ndarray, float, np.ndarray]] = []
        # Rows (map indices) expected to bind at the next QP's answer: the QP's first try.
        self.guess = np.zeros(0, dtype=np.int64)

    def near(self, centre: np.ndarray, radius: float) -> np.ndarray:
        """Sorted indices of the ellipsoids whose bounding sphere meets B(centre, radius).

        Index answers are kept for the step: a later ball inside an earlier one is answered by
        filtering that answer instead of another tree query."""
        lo, hi = self.m.extent
        far = np.maximum(np.abs(centre - lo), np.abs(centre - hi))  # the farthest corner of the extent
        if radius >= math.sqrt(float(far @ far)):
            return np.arange(self.m.n)  # the ball holds the whole map
        for c0, r0, idx in self._balls:
            d = centre - c0
            if math.sqrt(float(d @ d)) + radius <= r0:
                break
        else:
            idx = self.m.index.query(centre, radius)
            self._balls.append((centre, radius, idx))
            return idx
        d = self.m.means[idx] - centre
        return idx[np.einsum("ki,ki->k", d, d) <= (radius + self.m.radii[idx]) ** 2]

    def deepest(self, idx: np.ndarray, centre: np.ndarray) -> np.ndarray:
        """The `eval_batch` ellipsoids of `idx` (sorted) reaching deepest into a ball about `centre`, sorted."""
        if idx.size <= self.c.eval_batch:
            return idx
        reach = qp.row_norms(self.m.means[idx] - centre) - self.m.radii[idx]
        return np.sort(idx[np.argpartition(reach, self.c.eval_batch)[: self.c.eval_batch]])

    def activate(self, active: np.ndarray, fresh: np.ndarray) -> np.ndarray:
        """The active set (sorted) grown by `fresh` (unique, none active yet); marks their cached rows.
        The rows binding at the last answer and the most violated fresh row are the next QP's guess."""
        self.cache.active[self.cache.lookup(fresh)] = True
        self.guess = np.concatenate((self.guess, fresh[:1]))
        return np.sort(np.concatenate((active, fresh)))

    def run(self, warm: tuple[np.ndarray, np.ndarray] | None) -> FilterResult:
        m, c, robot = self.m, self.c, self.robot
        if m.n == 0:
            return self.result(self.u_box, False, np.zeros(0, np.int64), 0)
        if c.remember_sides and m.any_flat:
            back = self.crossed()
            if back is not None:
                return self.back_to_side(back)
        if self.beyond_recovery():  # decided before any QP: a state no command in the box can save
            return self.braking_at_limit()
        every = np.arange(m.n) if m.index is None else None
        active = np.zeros(0, dtype=np.int64)
        if every is not None:
            self.evaluate(every)  # the `full` variant's cost model: every ellipsoid, every step
        elif warm is not None:
            # Last step's binding rows, plus what meets the ball of last step's command (where this
            # step's answer usually lands), evaluated in one batch: at most eval_batch of it, those reaching
            # deepest (a robot inflated by a large margin meets tens of thousands; the rounds below
            # evaluate the rest as they need it).
            warm_active, u_last = warm
            centre, radius = query_ball(self.p_f, self.v_f, robot.to_filter_frame(u_last) + self.d_f, self.rho,
                                        c.alpha, c.beta)
            self.evaluate(self.deepest(self.near(centre, radius), centre))
            self.evaluate(warm_active)
            active = self.activate(active, warm_active)
            self.guess = warm_active
        u = self.u_box
        for rounds in range(1, c.max_refinements + 1):
            if active.size:
                u, failed = self.solve_rows(active)
                if failed == "infeasible":
                    return self.solve_relaxed()
                if failed:
                    return self.sf.brake(self.v, f"braking: {failed}")
            if every is None:
                centre, radius = query_ball(self.p_f, self.v_f, robot.to_filter_frame(u) + self.d_f, self.rho,
                                            c.alpha, c.beta)
                cand = self.near(centre, radius)
            else:
                centre, cand = self.p_f, every
            fresh = self.violated_rows(cand, centre, u)
            if fresh.size == 0:
                return self.result(u, False, active, rounds)
            active = self.activate(active, fresh)
        # The active set did not settle: one QP over every ellipsoid that can ever bind here (P2).
        if every is not None:
            return self.solve_all(every)
        u_max_filter = robot.stretch * math.sqrt(3.0) * c.accel_limit_mps2 + float(np.linalg.norm(self.d_f))
        centre, radius = static_ball(self.p_f, self.v_f, u_max_filter, self.rho, c.alpha, c.beta)
        return self.solve_all(m.index.query(centre, radius))

    def violated_rows(self, cand: np.ndarray, centre: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Up to `rows_per_round` rows of `cand` violated at u and not yet active, most violated first.

        Candidates are evaluated lazily, those reaching deepest into the ball first (most likely
        violated), in batches: once a batch shows fresh violations the rest waits for the next
        command. An empty result means every candidate was evaluated and holds at u.
        """
        c, cache = self.c, self.cache
        while True:
            self.evaluate(self.deepest(cache.missing(cand), centre))
            done = cache.stamps[cand] == cache.stamp
            complete = bool(done.all())
            known = cand if complete else cand[done]
            pos = cache.lookup(known)
            a, b = cache.a[pos], cache.b[pos]
            fresh = (qp.row_slack(a, b, u) < -1.0) & ~cache.active[pos]
            if fresh.any():
                # Most violated first, by distance to the row's half-space in command space.
                depth = (b[fresh] - a[fresh] @ u) / (qp.row_norms(a[fresh]) + 1e-300)
                return known[fresh][np.argsort(-depth, kind="stable")[: c.rows_per_round]]
            if complete:
                return known[:0]

    def binding(self, result: FilterResult) -> np.ndarray:
        """Rows of the final active set that hold with (near) equality at the returned command."""
        if not result.active.size or result.status in ("unchanged", "clipped"):
            return np.zeros(0, dtype=np.int64)
        pos = self.cache.lookup(result.active)
        slack = qp.row_slack(self.cache.a[pos], self.cache.b[pos], result.u)
        return result.active[slack < _BINDING_SLACK]

    def check_time(self) -> None:
        """Raise _OverBudget unless the next piece of work, as long as the longest so far, fits."""
        now = time.perf_counter()
        self._longest_piece_s = max(self._longest_piece_s, now - self._last_check_s)
        self._last_check_s = now
        if now + self._longest_piece_s > self.deadline_s:
            raise _OverBudget()

    def evaluate(self, idx: np.ndarray) -> np.ndarray:
        """Rows for `idx` (computed once per step); returns their positions in the cache."""
        new = self.cache.missing(idx)
        if new.size:
            self.check_time()
            c = self.c
            dist = self.m.curvature(new, self.p_f, self.v_f)
            a_world = self.robot.rows_to_world(dist.grad)
            support = self.supports(new, a_world)
            rows = cbf_rows(dist, self.v_f, self.rho, c.alpha, c.beta, c.recover_inside_barrier,
                            c.push_out_limit_mps2, support if self.resting else None)
            if self.d.any():  # the rows hold for the vehicle's acceleration u + d: a (u + d) >= b
                rows = rows._replace(b=rows.b - a_world @ self.d)
            # A surface it rests on seen from below (the estimate a centimetre under the floor's splats) would
            # forbid the climb: the vehicle cannot be under what supports it, so that row holds for every u.
            under = support & (a_world[:, 2] > 0)
            if under.any():
                a_world = np.where(under[:, None], 0.0, a_world)
                rows = rows._replace(b=np.where(under, 0.0, rows.b))
            self.cache.add(new, rows, a_world, dist.phi)
        return self.cache.lookup(idx)

    def supports(self, idx: np.ndarray, a_world: np.ndarray) -> np.ndarray:
        """Which of ellipsoids `idx` (rows a_world, world frame) are the surface the robot rests on."""
        up = a_world[:, 2] < -SUPPORT_COS * qp.row_norms(a_world)  # NED: up is -z
        m = self.m
        if m.points_only:
            return up
        axes = m.axes[idx]
        flat = axes[:, 2] < FLAT_RATIO * axes[:, 1]
        if not flat.any():
            return up
        # The thin axis (last principal column) in the world frame: normals map with psi^T.
        normal = self.robot.rows_to_world(m.rot[idx][:, :, 2])
        level = np.abs(normal[:, 2]) >= SUPPORT_COS * qp.row_norms(normal)
        # NED: the splat's centre lower than the robot's, or level with it to within RESTING_TOLERANCE_M (a
        # vehicle resting on the floor has its centre in the floor's splats, give or take its estimate).
        below = self.robot.to_world(m.means[idx] - self.p_f)[:, 2] > -RESTING_TOLERANCE_M
        return np.where(flat, level & below, up)

    def solve_all(self, idx: np.ndarray) -> FilterResult:
        self.evaluate(idx)
        self.guess = idx[:0]
        u, failed = self.solve_rows(idx)
        if failed == "infeasible":
            return self.solve_relaxed()
        if failed:
            return self.sf.brake(self.v, f"braking: {failed}")
        return self.result(u, False, idx, 1)

    def solve_rows(self, idx: np.ndarray):
        """The hard QP over the cached rows of ellipsoids `idx` (sorted); returns (u, failure reason or '',
        "infeasible" when no command in the box keeps every row).

        u is `self.u_box` itself (not a copy) when that already satisfies the rows. The rows binding at
        the answer become the next solve's guess."""
        pos = self.cache.lookup(idx)
        a, b = self.cache.a[pos], self.cache.b[pos]
        if qp.row_slack(a, b, self.u_box).min(initial=np.inf) >= -1.0:
            return self.u_box, ""
        self.check_time()  # u_box violates a row here, so the QP is needed
        hard = qp.solve_hard(self.u_box, a, b, self.c.accel_limit_mps2, np.searchsorted(idx, self.guess))
        if hard.status == "optimal":
            self.guess = idx[qp.row_slack(a, b, hard.u) < _BINDING_SLACK]
            return hard.u, ""
        return None, hard.status

    def solve_relaxed(self) -> FilterResult:
        """The slack QP's least-violating command, once the hard QP has proven infeasible (rows are only added
        within a step, so it stays so): over the `slack_max_rows` rows most violated at the desired command.

        Every row violated there meets the ball of (P1) at that command, and a row's violation grows with how
        deep into that ball its ellipsoid reaches (for a point, the row is |y - q|^2 >= rho'^2), so of the
        ellipsoids meeting it the `eval_batch` reaching deepest are evaluated (by every variant alike) and the
        rows are the most violated of them. One evaluation and one small QP: rounds that each proved the
        infeasibility again took piqp tens of ms per proof, and a ball deep inside a barrier inflated by a
        large margin holds tens of thousands of ellipsoids."""
        c, m = self.c, self.m
        centre, radius = query_ball(self.p_f, self.v_f, self.robot.to_filter_frame(self.u_box) + self.d_f,
                                    self.rho, c.alpha, c.beta)
        if m.index is None:
            d = m.means - centre
            cand = np.flatnonzero(np.einsum("ki,ki->k", d, d) <= (radius + m.radii) ** 2)
        else:
            cand = self.near(centre, radius)
        cand = self.deepest(cand, centre)
        pos = self.evaluate(cand)
        a, b, rows = self.cache.a[pos], self.cache.b[pos], cand
        if len(b) > c.slack_max_rows:
            worst = np.sort(np.argpartition(qp.row_slack(a, b, self.u_box), c.slack_max_rows)[: c.slack_max_rows])
            rows, a, b = cand[worst], a[worst], b[worst]
        self.check_time()
        soft = qp.solve_slack(self.u_box, a, b, c.accel_limit_mps2, c.slack_penalty)
        if soft.status != "optimal":
            return self.sf.brake(self.v, f"braking: QP infeasible; slack QP {soft.status}")
        return self.result(soft.u, True, rows, 1)

    def result(self, u, relaxed: bool, active: np.ndarray, rounds: int) -> FilterResult:
        cache = self.cache
        h_min = cache.h_min()
        if u is self.u_box:
            status = self.box_status
            out = self.ud if status == "unchanged" else self.u_box
            n_rows = 0
        else:
            status = "relaxed" if relaxed else "filtered"
            out = u
            n_rows = int(active.size)
        return FilterResult(np.array(out, dtype=np.float64), status != "unchanged", h_min, cache.count,
                            n_rows, status, rounds, active, self.m.map_positions(active))

    def braking_at_limit(self) -> FilterResult:
        res = self.sf.brake(self.v, "braking: cannot stop before the barrier", at_limit=True)
        res.h_min, res.n_candidates = self.cache.h_min(), self.cache.count
        return res

    def crossed(self) -> np.ndarray | None:
        """Record which side of each nearby flat ellipsoid's plane the robot's centre is on, and return the
        direction back (filter frame, unit) if it has crossed one it must not have.

        The flat ellipsoids whose bounding spheres come within rho + SIDE_RECORD_M of the centre are looked
        at. One whose slab (|n (p - mu)| <= its thin semi-axis c) is at least rho away from the centre is
        clearly outside the barrier: its side sign(n (p - mu)) is recorded. One whose record is the other
        side, whose barrier the robot is inside (h < 0, exact) and which is not the surface a resting robot
        rests on has been crossed; the direction back is the sum of their recorded normals."""
        m, robot = self.m, self.robot
        reach = self.rho + SIDE_RECORD_M
        if m.index is not None:
            idx = self.near(self.p_f, reach)
        else:
            d = m.means - self.p_f
            idx = np.flatnonzero(np.einsum("ki,ki->k", d, d) <= (reach + m.radii) ** 2)
        idx = idx[m.flat[idx]]
        if not idx.size:
            return None
        normal = m.rot[idx, :, 2]
        offset = np.einsum("ki,ki->k", normal, self.p_f - m.means[idx])
        side = np.where(offset >= 0, 1, -1).astype(np.int8)
        clear = np.abs(offset) - m.axes[idx, 2] >= self.rho
        m.sides[idx[clear]] = side[clear]
        recorded = m.sides[idx]
        suspect = ~clear & (recorded != 0) & (recorded != side)
        if not suspect.any():
            return None
        cand, back = idx[suspect], normal[suspect] * recorded[suspect, None].astype(np.float64)
        pos = self.evaluate(cand)
        inside = self.cache.h[pos] < 0
        if self.resting:
            inside &= ~self.supports(cand, self.cache.a[pos])
        if not inside.any():
            return None
        direction = back[inside].sum(axis=0)
        n = float(np.linalg.norm(direction))
        return direction / n if n > 1e-9 else back[inside][0]

    def back_to_side(self, direction_f: np.ndarray) -> FilterResult:
        """Braking (u = -k v) plus push_out_limit towards `direction_f` (filter frame), in the box."""
        world = self.robot.to_world(direction_f)
        res = self.sf.brake(self.v, "recovering: back through a surface it crossed",
                            push_ned=self.c.push_out_limit_mps2 * world / float(np.linalg.norm(world)))
        res.h_min, res.n_candidates = self.cache.h_min(), self.cache.count
        return res

    def beyond_recovery(self) -> bool:
        """True if the robot cannot stop before the buffer eps of an ellipsoid it is outside of.

        Eq. (11) protects states in the invariant set of the second-order barrier; there the closing
        speed c towards an ellipsoid obeys c <= beta (d - rho^2) / (2 sqrt(d)), below the stopping
        bound sqrt(2 a gap) (gap = sqrt(d) - rho) at indoor speeds (< ~6 m/s for the defaults).
        Outside that set (an obstacle that appears close ahead, a vehicle that did not track the
        command), the v^T H v term of Eq. (11) can leave every row satisfied right up to impact.
        Then the filter brakes at the limit, beyond the paper, when for some ellipsoid

            gap > 0 and c^2 > 2 a_brake gap + tol^2,

        a_brake being the deceleration the box guarantees in any direction less the disturbance, and gap the
        distance to the robot inflated by eps only: the robust margin (FilterConfig.robust_margin_m) is room
        the tracking and estimate errors may carry the vehicle into, which the rows' push-out takes back
        (filter frame: margin times the smallest stretch, a lower bound). Measured to the barrier itself,
        the rule fired on the estimate's velocity noise wherever a pushed vehicle sat at the barrier (c > tol
        at gap ~ 0) and kicked it off at the limit, a limit cycle on PX4 SITL; inside the barrier the gap and
        with it the speed that triggers shrink to the buffer's edge. Beyond it (gap <= 0) the rows decide
        (with the push-out of recover_inside_barrier). Only ellipsoids within
        rho + (|v|^2 - tol^2) / (2 a_brake) can qualify; among those, a bounding-sphere bound
        (gap >= |p - mu| - R - rho + margin, and the direction to the closest point lies within
        asin(R / |p - mu|) of the direction to mu) discards most before the exact test, so every
        variant applies the same exact rule.
        """
        m, robot, c = self.m, self.robot, self.c
        speed = math.sqrt(float(self.v_f @ self.v_f))
        a_brake = max(c.accel_limit_mps2 * robot.min_stretch - float(np.linalg.norm(self.d_f)), 0.1)
        tol = c.stop_speed_tolerance_mps * robot.min_stretch
        if speed <= tol:
            return False
        reach = self.rho + (speed * speed - tol * tol) / (2.0 * a_brake)
        # Nearest first, in balls of doubling radius up to the reach: the obstacle that cannot be
        # stopped short of is usually in the first. Each ball's newcomers are tested in chunks with the
        # deadline checked between them, so no piece of the work is long (at a huge speed every
        # ellipsoid of a large map is within reach).
        seen = np.zeros(m.n, dtype=bool)
        radius = self.rho + 0.5
        while True:
            radius = min(radius, reach)
            idx = np.arange(m.n) if m.index is None else self.near(self.p_f, radius)
            idx = idx[~seen[idx]]
            seen[idx] = True
            for start in range(0, idx.size, _RECOVERY_CHUNK):
                chunk = idx[start:start + _RECOVERY_CHUNK]
                to_centre = m.means[chunk] - self.p_f
                if self._beyond_in(chunk, to_centre, qp.row_norms(to_centre), speed, a_brake, tol):
                    return True
                self.check_time()
            if radius >= reach or m.index is None:
                return False
            radius *= 2.0

    def _beyond_in(self, idx, to_centre, dist_c, speed, a_brake, tol) -> bool:
        """beyond_recovery's test on ellipsoids idx (their centres' offsets and distances given)."""
        m, robot, c = self.m, self.robot, self.c
        radii = m.radii[idx]
        with np.errstate(divide="ignore", invalid="ignore"):
            cos_to_centre = np.clip((to_centre @ self.v_f) / (dist_c * speed), -1.0, 1.0)
            spread = np.arcsin(np.clip(radii / dist_c, 0.0, 1.0))
        angle = np.where(dist_c > radii, np.maximum(np.arccos(cos_to_centre) - spread, 0.0), 0.0)
        closing_bound = speed * np.cos(angle)
        gap_bound = np.maximum(dist_c - radii - self.hard_rho, 0.0)
        excess = closing_bound * closing_bound - 2.0 * a_brake * gap_bound - tol * tol
        qualify = np.flatnonzero(excess > 0)
        maybe = idx[qualify[np.argsort(-excess[qualify], kind="stable")]]  # the likeliest first
        for start in range(0, maybe.size, c.eval_batch):
            pos = self.evaluate(maybe[start:start + c.eval_batch])
            outside = self.cache.phi[pos] > 0
            a_f = self.cache.a_filter[pos][outside]  # 2 (p - y*) in the filter frame
            dist = 0.5 * qp.row_norms(a_f)
            closing = -(a_f @ self.v_f) / np.maximum(2.0 * dist, 1e-300)
            gap = dist - self.hard_rho
            if np.any((gap > 0) & (closing > 0) & (closing * closing > 2.0 * a_brake * gap + tol * tol)):
                return True
        return False
