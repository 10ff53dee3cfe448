"""SafetyFilter: minimally invasive, pruned == full, closed-loop safety, and safe failure."""

import math
import threading

import numpy as np
import pytest

from filter import EllipsoidSet, FilterConfig, SafetyFilter, qp
from filter.barrier import cbf_rows
from filter.distance import point_ellipsoid

from .maps import _frames_to_quats, clutter, combine, cylinder, wall


def _cluttered_scene(seed):
    return combine(
        wall(1.2, (-1.2, 1.2), (-1.8, -0.2), spacing=0.12),
        cylinder(0.0, 1.0, 0.25, (-1.8, -0.2), spacing=0.12),
        cylinder(-0.8, -0.8, 0.015, (-1.8, -0.2), spacing=0.06),
        clutter(100, (0.0, 0.0, -1.0), 1.2, seed),
    )


def _all_rows(emap: EllipsoidSet, cfg: FilterConfig, p, v):
    """Every row of the map, as FilterConfig defines them (sphere robot: world frame = filter frame)."""
    d = point_ellipsoid(p, emap.means, emap.quats, emap.scales)
    # The surface the robot rests on: a flat ellipsoid with a level plane and its centre below the robot,
    # or another one whose outward normal is within 60 deg of straight up.
    axes = np.sort(emap.scales, axis=1)[:, ::-1]
    thin = np.argmin(emap.scales, axis=1)
    normal = emap.rotations()[np.arange(len(emap)), :, thin]
    flat = axes[:, 2] < 0.5 * axes[:, 1]
    level_below = (np.abs(normal[:, 2]) >= 0.5) & (emap.means[:, 2] > p[2] - 0.02)
    up = d.grad[:, 2] < -0.5 * np.linalg.norm(d.grad, axis=1)
    support = np.where(flat, level_below, up)
    rows = cbf_rows(d, v, cfg.robot_radius_m + cfg.epsilon_m + cfg.robust_margin_m, cfg.alpha, cfg.beta,
                    cfg.recover_inside_barrier, cfg.push_out_limit_mps2, support)
    under = support & (d.grad[:, 2] > 0)  # a support seen from below holds for every u
    return rows._replace(a=np.where(under[:, None], 0.0, rows.a), b=np.where(under, 0.0, rows.b))


def test_far_from_obstacles_command_is_returned_bit_for_bit():
    emap = combine(wall(5.0, (-1, 1), (-2, 0)))
    sf = SafetyFilter(emap, FilterConfig())
    u_des = np.array([0.1234567890123, -0.3, 1.0 / 3.0])
    res = sf.filter([0.0, 0.0, -1.0], [0.5, 0.0, 0.0], u_des)
    assert res.status == "unchanged" and not res.modified
    assert res.u.tobytes() == u_des.tobytes()
    assert res.n_constraints == 0


def test_safe_command_outside_the_box_is_only_clipped():
    sf = SafetyFilter(combine(wall(5.0, (-1, 1), (-2, 0))), FilterConfig(accel_limit_mps2=4.0))
    res = sf.filter([0.0, 0.0, -1.0], [0.0, 0.0, 0.0], [0.0, -9.0, 1.0])
    assert res.status == "clipped" and res.modified
    np.testing.assert_array_equal(res.u, [0.0, -4.0, 1.0])


def test_command_into_a_wall_is_modified_to_satisfy_every_row():
    emap = combine(wall(1.0, (-1, 1), (-2, 0)))
    cfg = FilterConfig()
    sf = SafetyFilter(emap, cfg)
    p, v = np.array([0.3, 0.0, -1.0]), np.array([1.5, 0.0, 0.0])
    res = sf.filter(p, v, [3.0, 0.0, 0.0])
    assert res.status == "filtered" and res.modified
    rows = _all_rows(emap, cfg, p, v)
    assert qp.row_slack(rows.a, rows.b, res.u).min() >= -1.0
    assert res.u[0] < 0.0  # it brakes
    assert res.n_constraints >= 1 and res.n_candidates >= res.n_constraints


@pytest.mark.parametrize("seed, recover", [(0, False), (1, True)])
def test_pruned_filter_equals_full_filter_on_random_states(seed, recover):
    emap = _cluttered_scene(seed)
    cfg = FilterConfig(recover_inside_barrier=recover, time_budget_s=math.inf)  # equal answers, however late
    pruned = SafetyFilter(emap, cfg)
    full = SafetyFilter(emap, FilterConfig(variant="full", recover_inside_barrier=recover, time_budget_s=math.inf))
    rng = np.random.default_rng(100 + seed)
    n_states, n_modified, n_relaxed = 2600, 0, 0
    for _ in range(n_states):
        # Positions near surfaces (some within the barrier), random velocities and commands.
        anchor = emap.means[rng.integers(len(emap))]
        p = anchor + rng.normal(size=3) * rng.choice([0.15, 0.4, 1.0])
        v = rng.normal(size=3) * rng.uniform(0, 1.5)
        u_des = rng.normal(size=3) * 3.0
        a, b = pruned.filter(p, v, u_des), full.filter(p, v, u_des)
        assert a.status == b.status, (p, v, u_des, a.status, b.status)
        # Interior-point answers with thousands of rows agree to ~1e-6 m/s^2 at the box faces.
        np.testing.assert_allclose(a.u, b.u, atol=1e-5, rtol=0, err_msg=a.status)
        if a.status in ("unchanged", "clipped", "filtered"):
            rows = _all_rows(emap, cfg, p, v)
            assert qp.row_slack(rows.a, rows.b, a.u).min() >= -1.0
        n_modified += a.status == "filtered"
        n_relaxed += a.status == "relaxed"
    # The sample must exercise the interesting cases, not only free space (Eq. 11's push-out from
    # inside the barrier is what makes the bounded QP infeasible).
    assert n_modified > 300 and (n_relaxed > 10 or not recover)


def _fly(sf: SafetyFilter, surface_distance, p0, goal, dt, seconds, v_max=3.0, kp=2.0, kd=2.0):
    """Double integrator (exact zero-order hold) with a PD pilot towards `goal` through the filter.

    Returns the smallest distance from the robot centre to the true surface the splats lie on."""
    p, v = np.array(p0, float), np.zeros(3)
    lim = sf.config.accel_limit_mps2
    min_clear, unchanged = np.inf, 0
    steps = int(seconds / dt)
    for _ in range(steps):
        v_cmd = kp * (np.asarray(goal) - p)
        speed = np.linalg.norm(v_cmd)
        if speed > v_max:
            v_cmd *= v_max / speed
        u_des = np.clip(kd * (v_cmd - v) * 3.0, -lim, lim)
        res = sf.filter(p, v, u_des)
        assert np.isfinite(res.u).all() and np.abs(res.u).max() <= lim + 1e-9
        unchanged += res.status == "unchanged"
        p = p + v * dt + 0.5 * res.u * dt * dt
        v = v + res.u * dt
        min_clear = min(min_clear, surface_distance(p))
    return min_clear, unchanged / steps, p


def _plane_x(x0):
    return lambda p: abs(x0 - p[0])


def _vertical_cylinder(cx, cy, r):
    return lambda p: abs(np.hypot(p[0] - cx, p[1] - cy) - r)


# name: (splat map, true surface distance, start, goal). The pilot flies through the middle of each
# surface, so the distance to the unbounded plane / cylinder is the distance to the obstacle.
OBSTACLES = {
    "wall": (combine(wall(1.5, (-1.5, 1.5), (-2.5, 0.0))), _plane_x(1.5), (-1.0, 0.0, -1.0), (4.0, 0.0, -1.0)),
    "pillar": (combine(cylinder(1.5, 0.0, 0.3, (-2.5, 0.0))), _vertical_cylinder(1.5, 0.0, 0.3),
               (-1.0, 0.02, -1.0), (4.0, 0.02, -1.0)),
    "thin_pole": (combine(cylinder(1.5, 0.0, 0.015, (-2.5, 0.0), spacing=0.02)), _vertical_cylinder(1.5, 0.0, 0.015),
                  (-1.0, 0.0, -1.0), (4.0, 0.0, -1.0)),
    "wall_oblique": (combine(wall(1.5, (-3.0, 3.0), (-2.5, 0.0))), _plane_x(1.5), (-1.0, -1.5, -1.0), (4.0, 1.5, -1.0)),
}


@pytest.mark.parametrize("dt", [0.005, 0.02, 0.05])
@pytest.mark.parametrize("name", sorted(OBSTACLES))
def test_closed_loop_pilot_aimed_at_obstacles_never_breaches_the_barrier(name, dt):
    emap, surface_distance, start, goal = OBSTACLES[name]
    cfg = FilterConfig()
    sf = SafetyFilter(emap, cfg)
    min_clear, _, p_end = _fly(sf, surface_distance, start, goal, dt, seconds=4.0)
    rho = cfg.robot_radius_m + cfg.epsilon_m
    # Zero-order hold: within one step the command is constant where the continuous-time filter would
    # adapt; the position can drift from the continuous closed loop by at most (1/2)|du| dt^2 with
    # |du| <= 2 sqrt(3) a_max (box diagonal). The filter re-plans from the true state every step, so
    # the error does not accumulate. The splats are 2 mm thick on the true surface.
    tol = np.sqrt(3.0) * cfg.accel_limit_mps2 * dt * dt + 0.002
    assert min_clear >= rho - tol, (name, dt, min_clear)
    assert min_clear >= cfg.robot_radius_m  # never touches the robot body
    assert p_end[0] < 1.5  # it did not pass through


def test_far_from_everything_the_closed_loop_is_untouched():
    emap = combine(wall(8.0, (-1.5, 1.5), (-2.5, 0.0)))
    sf = SafetyFilter(emap, FilterConfig())
    _, share_unchanged, _ = _fly(sf, _plane_x(8.0), (0.0, 0.0, -1.0), (2.0, 1.0, -1.5), 0.02, seconds=3.0)
    assert share_unchanged == 1.0


@pytest.mark.parametrize(
    "p, v, u",
    [
        ([np.nan, 0, -1], [1, 0, 0], [1, 0, 0]),
        ([0, 0, -1], [np.inf, 0, 0], [1, 0, 0]),
        ([0, 0, -1], [1, 0, 0], [np.nan, 0, 0]),
        ([0, 0, -1], [1, 0, 0], [1, 0]),
    ],
)
def test_non_finite_inputs_give_a_finite_braking_command(p, v, u):
    sf = SafetyFilter(combine(wall(1.0, (-1, 1), (-2, 0))), FilterConfig())
    sf.filter([0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0])  # a good state first
    res = sf.filter(p, v, u)
    assert res.status.startswith("braking")
    assert np.isfinite(res.u).all() and res.modified
    assert res.u[0] < 0.0  # opposes the last good velocity


def test_unsafe_setpoint_never_passes_when_the_solver_fails(monkeypatch):
    sf = SafetyFilter(combine(wall(1.0, (-1, 1), (-2, 0))), FilterConfig())
    failed = qp.QPOutcome(None, "failed: injected")
    monkeypatch.setattr(qp, "solve_hard", lambda *a, **k: failed)
    monkeypatch.setattr(qp, "solve_slack", lambda *a, **k: failed)
    v = np.array([1.0, 0.0, 0.0])  # it can still stop short of the wall: the QP is needed
    u_des = np.array([4.0, 0.0, 0.0])
    res = sf.filter([0.4, 0.0, -1.0], v, u_des)
    assert res.status.startswith("braking") and "injected" in res.status
    assert not np.array_equal(res.u, u_des)
    np.testing.assert_allclose(res.u, [-5.0, 0.0, 0.0])  # -(alpha+beta) v, scaled into the box


def test_unsafe_setpoint_never_passes_when_the_filter_raises(monkeypatch):
    sf = SafetyFilter(combine(wall(1.0, (-1, 1), (-2, 0))), FilterConfig())

    def boom(*a, **k):
        raise FloatingPointError("injected")

    monkeypatch.setattr("filter.safety_filter.cbf_rows", boom)
    res = sf.filter([0.4, 0.0, -1.0], [1.0, 0.0, 0.0], [4.0, 0.0, 0.0])
    assert res.status.startswith("braking") and "injected" in res.status
    assert res.u[0] < 0.0


def test_infeasible_bounded_qp_falls_back_to_least_violation_braking():
    emap = combine(wall(1.0, (-1, 1), (-2, 0)))
    sf = SafetyFilter(emap, FilterConfig(time_budget_s=math.inf))  # the fallback's answer, however late
    # 3.5 m/s, 2 m from the wall: Eq. (11) asks for more braking than the 5 m/s^2 box, though the
    # robot can still stop (3.5^2 / (2 * 5) = 1.2 m < 1.7 m to the barrier).
    res = sf.filter([-1.0, 0.0, -1.0], [3.5, 0.0, 0.0], [2.0, 0.0, 0.0])
    assert res.status == "relaxed"
    assert res.u[0] == pytest.approx(-5.0, abs=1e-6)  # full braking along the approach


def test_state_beyond_recovery_brakes_at_the_limit_and_never_passes_the_command():
    # 4 m/s, 1 m from a wall: it cannot stop before the barrier (1.6 m needed, 0.7 m left), and
    # close to impact Eq. (11) alone would be satisfied by the pilot's push (its v^T H v term).
    emap = combine(wall(1.0, (-1, 1), (-2, 0)))
    cfg = FilterConfig()
    sf = SafetyFilter(emap, cfg)
    p, v, dt = np.array([0.0, 0.0, -1.0]), np.array([4.0, 0.0, 0.0]), 0.01
    rho = cfg.robot_radius_m + cfg.epsilon_m
    checked = 0
    while p[0] < 1.0 - cfg.robot_radius_m:
        res = sf.filter(p, v, [2.0, 0.0, 0.0])
        gap = 1.0 - p[0] - rho
        if v[0] ** 2 > 2 * cfg.accel_limit_mps2 * max(gap, 0.0) + 0.1**2:
            assert res.status == "braking: cannot stop before the barrier"
            np.testing.assert_allclose(res.u, [-cfg.accel_limit_mps2, 0.0, 0.0])
            checked += 1
        p, v = p + v * dt + 0.5 * res.u * dt * dt, v + res.u * dt
    assert checked > 20


def test_within_the_invariant_set_the_recovery_braking_never_triggers():
    # Approaches flown under the filter from rest stay inside the barrier's invariant set. No time budget:
    # on a loaded machine a step over the 20 ms budget brakes, which is the budget's test, not this one's.
    for name in ("wall", "pillar", "thin_pole"):
        emap, _, start, goal = OBSTACLES[name]
        sf = SafetyFilter(emap, FilterConfig(time_budget_s=math.inf))
        p, v = np.array(start, float), np.zeros(3)
        for _ in range(300):
            u_des = np.clip(3.0 * (3.0 * (np.asarray(goal) - p) / max(1.0, np.linalg.norm(goal - p)) - v), -5, 5)
            res = sf.filter(p, v, u_des)
            assert not res.status.startswith("braking"), (name, res.status)
            p, v = p + v * 0.02 + 0.5 * res.u * 0.02**2, v + res.u * 0.02


def test_empty_map_passes_commands_unchanged():
    sf = SafetyFilter(EllipsoidSet.empty(), FilterConfig())
    res = sf.filter([0, 0, 0], [1, 0, 0], [1.0, 2.0, 3.0])
    assert res.status == "unchanged" and res.h_min == np.inf


def test_update_map_is_atomic_under_concurrent_filtering():
    map_a = combine(wall(0.8, (-1, 1), (-2, 0)))
    map_b = combine(wall(-0.8, (-1, 1), (-2, 0)))
    cfg = FilterConfig(time_budget_s=math.inf)  # the swapper holds the GIL at times: no overrun braking here
    p, v, u_des = np.array([0.0, 0.0, -1.0]), np.array([0.5, 0.0, 0.0]), np.array([3.0, 0.0, 0.0])
    ref_a = SafetyFilter(map_a, cfg).filter(p, v, u_des).u
    ref_b = SafetyFilter(map_b, cfg).filter(p, v, u_des).u
    assert not np.allclose(ref_a, ref_b)
    sf = SafetyFilter(map_a, cfg)
    stop = threading.Event()

    def swapper():
        while not stop.is_set():
            sf.update_map(map_b)
            sf.update_map(map_a)

    t = threading.Thread(target=swapper)
    t.start()
    try:
        seen = set()
        for _ in range(400):
            u = sf.filter(p, v, u_des).u
            if np.allclose(u, ref_a, atol=1e-6):
                seen.add("a")
            elif np.allclose(u, ref_b, atol=1e-6):
                seen.add("b")
            else:
                raise AssertionError(f"result of neither map: {u}")
    finally:
        stop.set()
        t.join()
    assert seen  # every result was one map's


@pytest.mark.parametrize("variant", ["ball", "means"])
def test_variants_share_the_interface_and_leave_free_space_alone(variant):
    emap = combine(wall(1.0, (-1, 1), (-2, 0)))
    sf = SafetyFilter(emap, FilterConfig(variant=variant))
    free = sf.filter([-3.0, 0.0, -1.0], [0.0, 0.0, 0.0], [0.5, 0.0, 0.0])
    assert free.status == "unchanged"
    near = sf.filter([0.4, 0.0, -1.0], [1.2, 0.0, 0.0], [3.0, 0.0, 0.0])  # it can still stop: the QP decides
    assert near.status == "filtered" and near.u[0] < 3.0


def test_ball_variant_is_more_conservative_than_ellipsoids_near_a_flat_wall():
    emap = combine(wall(1.0, (-1, 1), (-2, 0), spacing=0.1))
    p, v, u_des = np.array([0.35, 0.0, -1.0]), np.array([1.0, 0.0, 0.0]), np.array([2.0, 0.0, 0.0])
    ell = SafetyFilter(emap, FilterConfig()).filter(p, v, u_des)
    ball = SafetyFilter(emap, FilterConfig(variant="ball")).filter(p, v, u_des)
    assert np.linalg.norm(ball.u - u_des) > np.linalg.norm(ell.u - u_des)


def test_invalid_config_names_the_field_and_what_is_allowed():
    with pytest.raises(ValueError, match=r"alpha=-1.*> 0"):
        FilterConfig(alpha=-1)
    with pytest.raises(ValueError, match="variant='fast'.*one of"):
        FilterConfig(variant="fast")
    with pytest.raises(ValueError, match="robot_semi_axes_m"):
        FilterConfig(robot_semi_axes_m=(0.3, 0.0, 0.1))


def _ground(spacing=0.05):
    from .maps import _frames_to_quats

    xs, ys = np.meshgrid(np.arange(-2, 2, spacing), np.arange(-2, 2, spacing))
    n = xs.size
    means = np.stack([xs.ravel(), ys.ravel(), np.zeros(n)], 1)
    quats = _frames_to_quats(np.tile([0.0, 0, -1], (n, 1)), np.tile([1.0, 0, 0], (n, 1)))
    return combine((means, quats, np.tile([0.75 * spacing, 0.75 * spacing, 0.002], (n, 1))))


def test_landed_vehicle_inside_the_barrier_does_not_take_off_on_its_own_but_may_climb():
    # Body centre 8 cm above the floor splats: inside the 0.3 m barrier, outside every ellipsoid.
    sf = SafetyFilter(_ground(), FilterConfig())
    p, v = np.array([0.0, 0.0, -0.08]), np.zeros(3)
    hold = sf.filter(p, v, np.zeros(3))
    assert hold.status == "unchanged" and hold.h_min < 0  # no push-out from the ground
    climb = sf.filter(p, v, np.array([0.0, 0.0, -2.0]))  # NED: up is -z
    assert climb.status == "unchanged"
    descend = sf.filter(p, v, np.array([0.5, 0.0, 1.0]))
    assert descend.status == "filtered" and descend.u[2] <= 1e-9  # no further into the floor
    # Sideways inside the barrier closes in on the floor splats ahead: held until it has climbed out.
    assert abs(descend.u[0]) < 1e-6


@pytest.mark.parametrize("depth_m", [0.01, 0.05, 0.2])
def test_inside_the_barrier_of_a_wall_the_vehicle_is_pushed_back_out_at_most_the_limit(depth_m):
    """Eq. (11)'s push-out, alpha beta |h| / |grad h| along the normal for a vehicle at rest, bounded by
    push_out_limit_mps2; only for surfaces it does not rest on."""
    cfg = FilterConfig()
    emap = combine(wall(1.0, (-1.5, 1.5), (-2.5, -0.5), spacing=0.04))
    rho = cfg.robot_radius_m + cfg.epsilon_m + cfg.robust_margin_m
    d = rho - depth_m  # robot centre to the wall plane (the splats are 2 mm thick)
    res = SafetyFilter(emap, cfg).filter(np.array([1.0 - d, 0.0, -1.5]), np.zeros(3), np.zeros(3))
    d_true = d - 0.002  # to the splats' face
    k = cfg.alpha * cfg.beta
    push = k * min(rho * rho - d_true * d_true, 2 * rho * cfg.push_out_limit_mps2 / k) / (2 * d_true)
    assert res.u[0] == pytest.approx(-push, rel=0.05, abs=1e-3)
    assert -res.u[0] <= cfg.push_out_limit_mps2 * rho / d_true * 1.01
    assert abs(res.u[1]) < 1e-6 and abs(res.u[2]) < 1e-6
    off = SafetyFilter(emap, FilterConfig(recover_inside_barrier=False)).filter(
        np.array([1.0 - d, 0.0, -1.5]), np.zeros(3), np.zeros(3))
    assert off.status == "unchanged"  # recover off: only closing in is forbidden


def test_descending_to_land_in_offboard_stops_above_the_floor():
    # Landing belongs to PX4's LAND mode (the daemon passes it); an offboard descent is held off.
    sf = SafetyFilter(_ground(), FilterConfig())
    p, v, dt = np.array([0.0, 0.0, -1.0]), np.zeros(3), 0.02
    for _ in range(300):
        res = sf.filter(p, v, np.clip(3.0 * (np.array([0, 0, 1.0]) - v), -5, 5))
        p, v = p + v * dt + 0.5 * res.u * dt * dt, v + res.u * dt
    assert -p[2] >= 0.3 - 0.01 and abs(v[2]) < 0.05


def test_a_step_past_its_time_budget_brakes_and_never_passes_the_command():
    emap = combine(wall(1.0, (-1.5, 1.5), (-2.5, -0.5), spacing=0.04))
    p, v, u_des = np.array([0.3, 0.0, -1.5]), np.array([1.0, 0.0, 0.0]), np.array([4.0, 0.0, 0.0])
    late = SafetyFilter(emap, FilterConfig(time_budget_s=1e-9)).filter(p, v, u_des)
    assert late.status == "braking: over the time budget"
    np.testing.assert_allclose(late.u, SafetyFilter(emap, FilterConfig()).brake(v, "").u)
    assert SafetyFilter(emap, FilterConfig()).filter(p, v, u_des).status == "filtered"  # in time: decided


def test_a_step_ends_within_its_budget_not_one_piece_of_work_after_it(monkeypatch):
    """On a clock where every reading advances 3 ms, a long step stops while the next piece still fits:
    it brakes at most the budget after it began (looking only at the deadline ran a piece past it)."""
    import filter.safety_filter as sfm

    emap = combine(wall(3.0, (-3.0, 3.0), (-3.0, 0.0), spacing=0.03))
    sf = SafetyFilter(emap, FilterConfig(time_budget_s=0.02, eval_batch=16))  # ~200 pieces to decide
    clock = {"t": 0.0}

    def perf_counter():
        clock["t"] += 3e-3
        return clock["t"]

    monkeypatch.setattr(sfm, "time", type("FakeTime", (), {"perf_counter": staticmethod(perf_counter)}))
    res = sf.filter(np.array([1.5, 0.0, -1.5]), np.array([2.0, 0.0, 0.0]), np.array([5.0, 0.0, 0.0]))
    assert res.status == "braking: over the time budget"
    # Readings: the deadline's (at 3 ms: deadline 23 ms), then one per check (pieces of 3 ms): the step
    # must stop at 21 ms; looking only at the deadline, it stopped at 24.
    assert clock["t"] <= 0.023, clock["t"]


@pytest.mark.parametrize("speed", [5.0, 8.0, 20.0, 1e3, 1e6, 1e30])
def test_states_that_once_stalled_the_filter_are_decided_by_braking(speed):
    """5 m/s at a wall 3 m ahead once took 4-7 s (the slack QP ran to piqp's iteration limit); huge but
    finite speeds walked the whole map. Now each ends braking against the velocity, never with u_des."""
    emap = combine(wall(3.0, (-3.0, 3.0), (-3.0, 0.0), spacing=0.03))
    res = SafetyFilter(emap, FilterConfig()).filter(np.array([0.0, 0.0, -1.5]), np.array([speed, 0.0, 0.0]),
                                                    np.array([5.0, 0.0, 0.0]))
    assert res.status.startswith("braking") or res.status in ("relaxed", "filtered"), res.status
    assert res.u[0] < 0  # braking, not the 5 m/s^2 towards the wall


def test_the_rows_hold_for_the_vehicles_acceleration_with_a_disturbance():
    """With an extra acceleration d, the command u is chosen so that u + d satisfies Eq. (11): the same
    answer as the disturbance-free filter asked for u_des + d, less d (an independent reformulation)."""
    emap = combine(wall(1.0, (-1.5, 1.5), (-2.5, -0.5), spacing=0.04))
    cfg = FilterConfig(time_budget_s=math.inf)
    p, v = np.array([0.35, 0.1, -1.5]), np.array([0.8, 0.2, 0.0])
    for d in (np.array([0.4, 0.0, 0.0]), np.array([-0.3, 0.2, 0.1])):
        u_des = np.array([2.0, 0.5, 0.0])
        with_d = SafetyFilter(emap, cfg).filter(p, v, u_des, d)
        shifted = SafetyFilter(emap, FilterConfig(accel_limit_mps2=50.0, time_budget_s=math.inf)).filter(p, v, u_des + d)
        if np.all(np.abs(shifted.u - d) <= cfg.accel_limit_mps2 - 1e-6):  # the box is shifted by d: same QP inside
            np.testing.assert_allclose(with_d.u, shifted.u - d, atol=1e-6)
        rows = _all_rows(emap, cfg, p, v)
        assert qp.row_slack(rows.a, rows.b, with_d.u + d).min() >= -1.0
    bad = SafetyFilter(emap, cfg).filter(p, v, u_des, np.array([math.nan, 0, 0]))
    assert bad.status.startswith("braking") and bad.u[0] < 0


def test_the_tracking_error_margin_holds_a_pushed_vehicle_farther_out_by_delta_over_k():
    """Against a wall, a double integrator pushed at the box with a constant error delta towards the wall
    settles at the barrier of rho + delta / (alpha beta): with the margin it stays outside rho, without
    it the same error carries it in."""
    emap = combine(wall(2.0, (-1.5, 1.5), (-2.5, -0.5), spacing=0.04))
    delta = 0.45
    for margin, outside in ((delta, True), (0.0, False)):
        sf = SafetyFilter(emap, FilterConfig(tracking_error_mps2=margin, time_budget_s=math.inf))
        p, v, dt = np.array([0.5, 0.0, -1.5]), np.zeros(3), 0.01
        for _ in range(1500):
            u = sf.filter(p, v, np.array([5.0, 0.0, 0.0])).u
            a = u + np.array([delta, 0.0, 0.0])
            p, v = p + v * dt + 0.5 * a * dt * dt, v + a * dt
        gap = 2.0 - 0.002 - p[0] - (0.25 + 0.05)  # to the barrier of r + eps
        assert (gap >= -1e-3) == outside, (margin, gap)


def test_the_estimate_error_margin_holds_a_vehicle_whose_estimate_lags_outside_the_buffer():
    """The filter sees a state estimate e_p behind and e_v slower towards a wall than the vehicle is: held at
    the box push by Eq. (11), the vehicle settles e_p + (alpha + beta) e_v / (alpha beta) inside the barrier
    of r + eps (the closed form); with those bounds as the margin it stays outside."""
    x_wall = 2.0 - 0.002  # the wall's splats are 4 mm thick
    emap = combine(wall(2.0, (-1.5, 1.5), (-2.5, -0.5), spacing=0.04))
    e_p, e_v = 0.03, 0.06
    cfg0 = FilterConfig(tracking_error_mps2=0.0, time_budget_s=math.inf)
    expected_in = e_p + (cfg0.alpha + cfg0.beta) * e_v / (cfg0.alpha * cfg0.beta)
    for cfg in (cfg0, FilterConfig(tracking_error_mps2=0.0, estimate_error_m=e_p, estimate_velocity_error_mps=e_v,
                                   time_budget_s=math.inf)):
        assert cfg.robust_margin_m == pytest.approx(0.0 if cfg is cfg0 else expected_in)
        sf = SafetyFilter(emap, cfg)
        p, v, dt = np.array([0.5, 0.0, -1.5]), np.zeros(3), 0.005
        for _ in range(3000):
            u = sf.filter(p - [e_p, 0, 0], v - [e_v, 0, 0], np.array([5.0, 0.0, 0.0])).u
            p, v = p + v * dt + 0.5 * u * dt * dt, v + u * dt
        gap = x_wall - p[0] - (cfg.robot_radius_m + cfg.epsilon_m)
        if cfg is cfg0:
            assert gap == pytest.approx(-expected_in, abs=0.004), gap
        else:
            assert gap >= -1e-3, gap


def test_braking_at_the_limit_waits_for_the_buffer_not_the_margin():
    """The robust margin is room errors may carry the vehicle into: at the barrier a closing speed above the
    tolerance is left to the rows; 1 cm from the buffer eps the same rule brakes at the limit (the stopping
    bound sqrt(2 a gap) is below the speed)."""
    x_wall = 1.0 - 0.002
    emap = combine(wall(1.0, (-1, 1), (-2, 0)))
    cfg = FilterConfig()
    assert cfg.robust_margin_m == pytest.approx(0.05)
    at_barrier = x_wall - (cfg.robot_radius_m + cfg.epsilon_m + cfg.robust_margin_m)
    res = SafetyFilter(emap, cfg).filter([at_barrier, 0.0, -1.0], [0.3, 0.0, 0.0], [2.0, 0.0, 0.0])
    assert res.status == "filtered" and res.u[0] < 0, res
    near_buffer = x_wall - (cfg.robot_radius_m + cfg.epsilon_m + 0.01)
    res = SafetyFilter(emap, cfg).filter([near_buffer, 0.0, -1.0], [0.5, 0.0, 0.0], [2.0, 0.0, 0.0])
    assert res.status == "braking: cannot stop before the barrier", res
    slow = SafetyFilter(emap, cfg).filter([near_buffer, 0.0, -1.0], [0.3, 0.0, 0.0], [2.0, 0.0, 0.0])
    assert not slow.status.startswith("braking"), slow  # 0.3^2 < 2 * 5 * 0.01 + 0.1^2


@pytest.mark.parametrize("height_m", [0.0, 0.001, -0.01])
def test_a_vehicle_resting_in_the_floor_splats_takes_off_on_a_climb_command(height_m):
    """Landed, its centre in the floor's (2 mm thick) splats, give or take its estimate: a zero command
    stays zero and a climb passes (the floor is what it rests on: no push-out, no block)."""
    sf = SafetyFilter(_ground(), FilterConfig())
    p = np.array([0.01, 0.02, height_m])  # NED: -z is up; 0.01 m below the surface for a negative height
    p[2] = -height_m
    hold = sf.filter(p, np.zeros(3), np.zeros(3))
    assert np.allclose(hold.u, 0.0), hold
    climb = sf.filter(p, np.zeros(3), np.array([0.0, 0.0, -3.0]))
    assert climb.u[2] == pytest.approx(-3.0), climb


def test_in_the_air_the_floor_pushes_out_like_any_surface():
    """Resting (landed, or not known) the floor only forbids closing in; in the air (PX4's land detector
    says so) a vehicle carried into the floor's barrier is pushed back up."""
    sf = SafetyFilter(_ground(), FilterConfig())
    p, v = np.array([0.0, 0.0, -0.08]), np.zeros(3)
    assert sf.filter(p, v, np.zeros(3), resting=True).status == "unchanged"
    flying = sf.filter(p, v, np.zeros(3), resting=False)
    assert flying.status == "filtered" and flying.u[2] < -0.5  # NED: up, about the push-out limit


def test_a_robot_carried_past_a_thin_wall_is_brought_back_to_its_side():
    """Past the mid-plane of a 4 mm wall of flat splats, Eq. (11)'s push-out points on through (the barrier is
    symmetric); the filter remembers the side the robot came from and brakes it back there."""
    emap = combine(wall(1.0, (-1.5, 1.5), (-2.5, -0.5), spacing=0.04))
    cfg = FilterConfig()
    sf = SafetyFilter(emap, cfg)
    assert sf.filter([0.5, 0.0, -1.5], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]).status == "unchanged"  # clear: side -x
    past, v = [1.03, 0.0, -1.5], [0.3, 0.0, 0.0]  # 3 cm through its plane, still moving on
    back = sf.filter(past, v, [2.0, 0.0, 0.0])
    assert back.status == "recovering: back through a surface it crossed", back
    gain = cfg.alpha + cfg.beta
    np.testing.assert_allclose(back.u, [-gain * 0.3 - cfg.push_out_limit_mps2, 0.0, 0.0], atol=1e-9)
    # Without the memory (a fresh filter, the paper's form) the same state is pushed on through the wall.
    for forgetful in (SafetyFilter(emap, cfg), SafetyFilter(emap, FilterConfig.paper())):
        through = forgetful.filter(past, v, [2.0, 0.0, 0.0])
        assert not through.status.startswith("recovering") and through.u[0] > 0, through
    # A new map starts with no record.
    sf.update_map(emap)
    assert not sf.filter(past, v, [2.0, 0.0, 0.0]).status.startswith("recovering")


def test_a_robot_that_flies_round_a_wall_takes_its_new_side():
    """Round the end of a short wall, clear of its barrier all the way: inside the barrier on the far side it
    is not 'recovering', and carried back through the wall from there it is brought back to the far side."""
    emap = combine(wall(1.0, (-0.5, 0.5), (-2.5, -0.5), spacing=0.04))
    sf = SafetyFilter(emap, FilterConfig())
    for x, y in [(0.55, 0.0), (0.55, 1.0), (1.0, 1.0), (1.45, 1.0), (1.45, 0.0)]:
        res = sf.filter([x, y, -1.5], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
        assert res.status == "unchanged", (x, y, res)
    near = sf.filter([1.3, 0.0, -1.5], [0.0, 0.0, 0.0], [-1.0, 0.0, 0.0])  # inside the barrier from +x
    assert not near.status.startswith("recovering") and near.u[0] >= 0, near
    back = sf.filter([0.97, 0.0, -1.5], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    assert back.status.startswith("recovering") and back.u[0] > 0, back


def test_a_landed_robot_below_the_floor_splats_is_not_pushed_up_but_one_in_the_air_is():
    """Hovering clear of the floor records its upper side. Landed (resting) with the estimate a centimetre under
    the floor's splats, the floor is what it rests on: no recovery, a zero command stays zero. In the air (PX4
    says so) the same state is below a surface it came from above: it is pushed back up."""
    sf = SafetyFilter(_ground(), FilterConfig())
    assert sf.filter([0.0, 0.0, -0.45], np.zeros(3), np.zeros(3), resting=False).status == "unchanged"
    below = [0.0, 0.0, 0.01]
    landed = sf.filter(below, np.zeros(3), np.zeros(3), resting=True)
    assert not landed.status.startswith("recovering") and np.allclose(landed.u, 0.0), landed
    flying = sf.filter(below, np.zeros(3), np.zeros(3), resting=False)
    assert flying.status.startswith("recovering") and flying.u[2] < 0, flying


def _corner(spacing: float = 0.03):
    """Walls x = 1 and y = 1, 6 m by 3 m each, of flat splats `spacing` apart (40,000 at 3 cm)."""
    means, quats, scales = wall(1.0, (-3, 3), (-3, 0), spacing=spacing)
    turned = means[:, [1, 0, 2]]
    n = len(turned)
    return combine((means, quats, scales),
                   (turned, _frames_to_quats(np.tile([0.0, 1, 0], (n, 1)), np.tile([1.0, 0, 0], (n, 1))), scales))


def test_deep_inside_a_barrier_inflated_by_a_large_margin_the_step_answers_from_a_bounded_set_of_rows():
    """A margin that grew near a corner (an estimate gone poor) leaves the state deep inside the inflated
    barrier, where the bounded QP is infeasible and thousands of ellipsoids meet the robot. The step answers
    with the slack QP's command, out of the corner, after evaluating a few batches (not the ~13,000 the ball
    holds; evaluating them all and proving the infeasibility round after round took 100-900 ms), and the
    `full` variant, which evaluates every ellipsoid, gives the same command."""
    emap = _corner()
    cfg = FilterConfig(time_budget_s=math.inf)
    pruned, full = SafetyFilter(emap, cfg), SafetyFilter(emap, FilterConfig(variant="full", time_budget_s=math.inf))
    for x in (0.2, 0.21, 0.22):  # 0.5 m inside the barrier of rho = 0.3 + 1.0 m, still closing in
        p, v, u_des = [x, x, -1.5], [0.3, 0.3, 0.0], [5.0, 5.0, 0.0]
        a, b = pruned.filter(p, v, u_des, None, False, 1.0), full.filter(p, v, u_des, None, False, 1.0)
        assert a.status == b.status == "relaxed"
        assert a.u[0] < -1.0 and a.u[1] < -1.0  # out of the corner
        np.testing.assert_allclose(a.u, b.u, atol=1e-6, rtol=0)
        assert a.n_constraints <= cfg.slack_max_rows
        assert a.n_candidates <= 4 * cfg.eval_batch < b.n_candidates
