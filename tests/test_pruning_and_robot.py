"""The pruning bound (P1)/(P2) by brute force, and the ellipsoid robot of Proposition 1."""

import math

import numpy as np
import pytest
from scipy.optimize import minimize

from filter import FilterConfig, SafetyFilter, qp
from filter.barrier import cbf_rows
from filter.distance import point_ellipsoid
from filter.ellipsoids import quat_to_matrix
from filter import pruning
from filter.pruning import SpatialIndex, query_ball, static_ball
from filter.robot import RobotShape

from .maps import clutter, combine, wall
from .references import ellipsoid_gap, random_rotation


def test_every_violated_row_lies_in_the_query_ball_and_the_static_ball():
    emap = combine(clutter(400, (0, 0, -1), 1.0, seed=4), wall(0.8, (-1, 1), (-2, 0), spacing=0.08))
    rho, alpha, beta, lim = 0.3, 3.0, 3.0, 5.0
    index = SpatialIndex(emap.means, emap.scales.max(axis=1))
    rng = np.random.default_rng(9)
    n_violated = 0
    for _ in range(300):
        p = rng.uniform(-1, 1, 3) + [0, 0, -1]
        v = rng.normal(size=3) * 1.5
        u = rng.uniform(-lim, lim, 3)
        rows = cbf_rows(point_ellipsoid(p, emap.means, emap.quats, emap.scales), v, rho, alpha, beta)
        violated = np.flatnonzero(rows.a @ u < rows.b)
        n_violated += violated.size
        centre, radius = query_ball(p, v, u, rho, alpha, beta)
        assert set(violated) <= set(index.query(centre, radius))
        s_centre, s_radius = static_ball(p, v, np.sqrt(3) * lim, rho, alpha, beta)
        assert np.linalg.norm(centre - s_centre) + radius <= s_radius + 1e-12
        assert set(violated) <= set(index.query(s_centre, s_radius))
    assert n_violated > 1000


def test_spatial_index_matches_brute_force_bounding_spheres():
    rng = np.random.default_rng(2)
    centres = rng.uniform(-5, 5, (5000, 3))
    radii = np.exp(rng.uniform(np.log(1e-4), np.log(1.0), 5000))
    index = SpatialIndex(centres, radii)
    for _ in range(50):
        c, r = rng.uniform(-5, 5, 3), rng.uniform(0, 2)
        brute = np.flatnonzero(np.linalg.norm(centres - c, axis=1) <= r + radii)
        np.testing.assert_array_equal(index.query(c, r), brute)


def _index_cases():
    """(centres, radii) of several shapes: mixed size classes, a flat wall of splats, huge ellipsoids
    beside tiny ones, every centre in one point, a single ellipsoid."""
    rng = np.random.default_rng(5)
    mixed = rng.uniform(-3, 3, (3000, 3)), np.exp(rng.uniform(np.log(1e-5), np.log(2.0), 3000))
    y, z = np.meshgrid(np.linspace(-2, 2, 60), np.linspace(-2, 0, 30))
    wall_c = np.stack([np.full(y.size, 1.0), y.ravel(), z.ravel()], axis=1)
    wall_r = np.full(y.size, 0.03)
    huge = np.concatenate([wall_c, [[0.0, 0.0, -1.0], [5.0, 5.0, 5.0]]]), np.concatenate([wall_r, [4.0, 0.5]])
    same = np.zeros((50, 3)) + 0.3, np.full(50, 0.1)
    single = np.array([[1.0, -2.0, 0.5]]), np.array([0.2])
    # A few tiny ellipsoids among many small ones, and among them a few mid-sized: classes folded
    # into the next larger one.
    folded = rng.uniform(-2, 2, (2100, 3)), np.concatenate([np.full(30, 1e-4), np.full(70, 0.01), np.full(2000, 0.05)])
    return {"mixed": mixed, "wall": (wall_c, wall_r), "huge": huge, "same": same, "single": single, "folded": folded}


def test_small_size_classes_are_folded_into_the_next():
    centres, radii = _index_cases()["folded"]
    classes = pruning._size_classes(radii)
    assert len(classes) == 1 and np.array_equal(classes[0], np.arange(radii.size))
    mixed = pruning._size_classes(_index_cases()["mixed"][1])
    assert len(mixed) > 5 and np.array_equal(np.sort(np.concatenate(mixed)), np.arange(3000))


@pytest.mark.parametrize("case", ["mixed", "wall", "huge", "same", "single", "folded"])
@pytest.mark.parametrize("in_cell_order", [False, True])
def test_grid_index_matches_brute_force_compiled_and_numpy(case, in_cell_order, monkeypatch):
    centres, radii = _index_cases()[case]
    if in_cell_order:
        index, order = SpatialIndex.in_cell_order(centres, radii)
        if order is not None:
            assert np.array_equal(np.sort(order), np.arange(len(radii)))
            centres, radii = centres[order], radii[order]
            np.testing.assert_array_equal(index.centres, centres)
            np.testing.assert_array_equal(index.radii, radii)
        assert SpatialIndex.in_cell_order(centres, radii)[1] is None  # in cell order now
    rng = np.random.default_rng(11)
    queries = [(rng.uniform(-4, 4, 3), rng.uniform(0, 2.5)) for _ in range(60)]
    queries += [(np.array([50.0, 0.0, 0.0]), 1.0), (np.array([0.3, 0.3, 0.3]), 0.0), (centres[0], 0.0),
                (np.array([0.0, 0.0, -40.0]), 39.0)]
    backends = [pruning._compiled, None] if pruning._compiled is not None else [None]
    for backend in backends:
        monkeypatch.setattr(pruning, "_compiled", backend)
        index = SpatialIndex(centres, radii)
        assert index._sorted == (in_cell_order or case in ("same", "single"))
        for c, r in queries:
            brute = np.flatnonzero(np.linalg.norm(centres - c, axis=1) <= r + radii)
            np.testing.assert_array_equal(index.query(c, r), brute)


def test_grid_index_refuses_bad_input():
    with pytest.raises(ValueError, match="finite"):
        SpatialIndex(np.array([[0.0, np.nan, 0.0]]), np.array([0.1]))
    with pytest.raises(ValueError, match="centres"):
        SpatialIndex(np.zeros((3, 2)), np.ones(3))
    assert SpatialIndex(np.zeros((0, 3)), np.zeros(0)).query(np.zeros(3), 1.0).size == 0


def test_filter_answers_do_not_depend_on_the_map_order():
    """The filter reorders the map into cell order; it must report rows in the map it was given and
    return the same command as for the map in any other order. No time budget: a step the host delays past
    it brakes instead (filter.time_budget_s), and that answer depends on the host, not on the order."""
    emap = combine(clutter(300, (-1.5, 0, -1), 0.5, seed=2), wall(0.8, (-1, 1), (-2, 0), spacing=0.08))
    perm = np.random.default_rng(3).permutation(len(emap))
    shuffled = type(emap)(emap.means[perm], emap.quats[perm], emap.scales[perm], emap.opacities[perm])
    cfg = FilterConfig(time_budget_s=math.inf)
    a, b = SafetyFilter(emap, cfg), SafetyFilter(shuffled, cfg)
    rng = np.random.default_rng(4)
    n_filtered = 0
    for _ in range(200):
        p = rng.uniform([-0.7, -1.0, -1.5], [0.4, 1.0, -0.5])
        v, u = rng.normal(size=3) * 0.5, rng.uniform(-5, 5, 3)
        ra, rb = a.filter(p, v, u), b.filter(p, v, u)
        np.testing.assert_allclose(ra.u, rb.u, atol=1e-7)
        assert ra.status == rb.status
        if ra.status == "filtered":
            n_filtered += 1
            np.testing.assert_array_equal(np.sort(perm[rb.active_in_map]), np.sort(ra.active_in_map))
            # Every reported row is a real constraint of the given map, binding or close to it.
            rows = cbf_rows(point_ellipsoid(p, emap.means[ra.active_in_map], emap.quats[ra.active_in_map],
                                            emap.scales[ra.active_in_map]), v, a.robot.rho, 3.0, 3.0, recover=False)
            assert qp.row_slack(rows.a, rows.b, ra.u).min() >= -1.0
    assert n_filtered > 20


def _robot_barrier(robot: RobotShape, p, mu, rot, axes):
    """h in the filter frame for one map ellipsoid, via the filter's own transform."""
    m, r, a = robot.transform_ellipsoids(mu[None], rot[None], axes[None])
    d = point_ellipsoid(robot.to_filter_frame(p), m, r, a)
    return d.phi[0] * d.sq_distance[0] - robot.rho**2


@pytest.mark.parametrize("seed", range(6))
def test_ellipsoid_robot_barrier_zero_level_is_contact_by_brute_force(seed):
    rng = np.random.default_rng(seed)
    robot_axes = rng.uniform(0.1, 0.4, 3)
    eps = 0.02
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    robot = RobotShape(0.0, eps, robot_axes, q)
    r_robot = quat_to_matrix(q[None])[0]
    mu, rot, axes = rng.normal(size=3), random_rotation(rng), rng.uniform(0.05, 0.5, 3)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    # Bisection on the filter's barrier along a line from far away to the ellipsoid centre.
    lo, hi = 0.0, 5.0  # h(mu + hi d) > 0 > h(mu + lo d)
    assert _robot_barrier(robot, mu + hi * direction, mu, rot, axes) > 0
    assert _robot_barrier(robot, mu + lo * direction, mu, rot, axes) < 0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if _robot_barrier(robot, mu + mid * direction, mu, rot, axes) > 0:
            hi = mid
        else:
            lo = mid
    contact = mu + hi * direction
    inflated = robot_axes + eps
    # At h = 0 the inflated robot ellipsoid just touches the map ellipsoid; 1 cm further out it is clear.
    assert ellipsoid_gap(contact, r_robot, inflated, mu, rot, axes) < 1e-4
    assert ellipsoid_gap(contact + 0.01 * direction, r_robot, inflated, mu, rot, axes) > 1e-3


def test_ellipsoid_robot_closed_loop_keeps_its_body_off_a_wall():
    emap = combine(wall(1.2, (-1.5, 1.5), (-2.5, 0.0)))
    axes, eps = (0.35, 0.35, 0.12), 0.03
    cfg = FilterConfig.paper(robot_semi_axes_m=axes, epsilon_m=eps)  # a double integrator: the paper's form
    sf = SafetyFilter(emap, cfg)
    p, v, dt = np.array([-0.5, 0.0, -1.0]), np.zeros(3), 0.02
    for _ in range(200):
        u_des = np.clip(3.0 * (np.array([2.5, 0.0, 0.0]) - v), -5, 5)
        res = sf.filter(p, v, u_des)
        assert not res.status.startswith("braking")
        p, v = p + v * dt + 0.5 * res.u * dt * dt, v + res.u * dt
    # The wall is the plane x = 1.2; the robot's leading semi-axis along x is 0.35 (+ eps).
    assert p[0] + axes[0] <= 1.2 + 1e-3
    assert p[0] + axes[0] + eps >= 1.2 - 0.02  # and it got close: the filter is not over-conservative


def test_ellipsoid_robot_rows_act_on_the_world_frame_command():
    emap = combine(wall(1.0, (-1, 1), (-2, 0)))
    cfg = FilterConfig(robot_semi_axes_m=(0.4, 0.2, 0.1), epsilon_m=0.0)
    sf = SafetyFilter(emap, cfg)
    p, v, u_des = np.array([0.3, 0.0, -1.0]), np.array([1.0, 0.0, 0.0]), np.array([3.0, 1.0, 0.0])
    res = sf.filter(p, v, u_des)
    assert res.status == "filtered"
    # Independent check: the world-frame rows of the transformed problem hold at res.u.
    robot = sf.robot
    m, r, a = robot.transform_ellipsoids(emap.means, emap.rotations(), emap.scales)
    d = point_ellipsoid(robot.to_filter_frame(p), m, r, a)
    rows = cbf_rows(d, robot.to_filter_frame(v), 1.0, cfg.alpha, cfg.beta, cfg.recover_inside_barrier)
    a_world = rows.a @ robot.psi
    assert qp.row_slack(a_world, rows.b, res.u).min() >= -1.0
    # ... and res.u is the world-frame QP optimum: an independent SLSQP solve of the same problem.
    ref = minimize(lambda u: float((u - u_des) @ (u - u_des)), np.zeros(3), method="SLSQP",
                   constraints=[{"type": "ineq", "fun": lambda u: a_world @ u - rows.b}],
                   bounds=[(-cfg.accel_limit_mps2, cfg.accel_limit_mps2)] * 3, options={"ftol": 1e-14, "maxiter": 500})
    np.testing.assert_allclose(res.u, ref.x, atol=1e-5)
