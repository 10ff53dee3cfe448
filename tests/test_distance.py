"""Robot-to-ellipsoid distance, closest point, gradient and Hessian against independent references."""

import numpy as np
import pytest

from filter import distance
from filter.distance import point_ellipsoid, point_points

from .references import random_rotation, surface_distance_sq

SHAPES = {
    "general": lambda rng: rng.uniform(0.1, 2.0, 3),
    "sphere": lambda rng: np.full(3, rng.uniform(0.1, 2.0)),
    "prolate": lambda rng: np.array([2.0, 0.5, 0.5]) * rng.uniform(0.2, 2.0),
    "oblate": lambda rng: np.array([1.0, 1.0, 0.3]) * rng.uniform(0.2, 2.0),
    "disk": lambda rng: np.array([rng.uniform(0.01, 0.05), rng.uniform(0.01, 0.05), 1e-5]),
    "needle": lambda rng: np.array([rng.uniform(0.05, 0.5), 1e-5, 1e-5]),
    "huge": lambda rng: rng.uniform(100.0, 1000.0, 3),
}


def _positions(rng, s, kind):
    """A point in the ellipsoid frame: one of the positions naive code gets wrong."""
    smax = s.max()
    if kind == "near":
        return rng.normal(size=3) * smax
    if kind == "far":
        d = rng.normal(size=3)
        return d / np.linalg.norm(d) * smax * 1e4
    if kind == "inside":
        d = rng.normal(size=3)
        return d / np.linalg.norm(d) * rng.uniform(0.05, 0.95) * s * rng.uniform(0.3, 1.0)
    if kind == "principal_plane":
        p = rng.normal(size=3) * s * rng.choice([0.4, 2.0])
        p[rng.integers(3)] = 0.0
        return p
    if kind == "axis":
        p = np.zeros(3)
        p[rng.integers(3)] = rng.choice([-1, 1]) * smax * rng.uniform(0.0, 3.0)
        return p
    if kind == "centre":
        return np.zeros(3)
    raise ValueError(kind)


KINDS = ("near", "far", "inside", "principal_plane", "axis", "centre")


def _cases(n_per, seed=0):
    rng = np.random.default_rng(seed)
    for shape, make in SHAPES.items():
        for kind in KINDS:
            for _ in range(n_per):
                s = make(rng)
                yield shape, kind, s, _positions(rng, s, kind), random_rotation(rng), rng.normal(size=3) * 3


def test_distance_matches_brute_force_on_every_shape_and_position():
    cases = list(_cases(24))
    assert len(cases) >= 1000
    worst = 0.0
    for shape, kind, s, p_loc, rot, mu in cases:
        p = mu + rot @ p_loc
        res = point_ellipsoid(p, mu[None], rot[None], s[None])
        ref = surface_distance_sq(p_loc, s)
        d = res.sq_distance[0]
        assert all(np.isfinite(x).all() for x in res), (shape, kind)
        tol = 1e-6 * ref + 1e-12 * s.max() ** 2
        assert abs(d - ref) <= tol, (shape, kind, s, p_loc, d, ref)
        # The closest point lies on the surface and realises the distance (it need not be unique:
        # the centre and parts of the principal planes inside have several).
        y_loc = rot.T @ (res.closest[0] - mu)
        assert abs(np.sum((y_loc / s) ** 2) - 1.0) <= 1e-6, (shape, kind)
        assert abs(np.sum((p - res.closest[0]) ** 2) - d) <= 1e-9 * max(d, s.max() ** 2)
        inside = np.sum((p_loc / s) ** 2) <= 1.0
        assert res.phi[0] == (-1.0 if inside else 1.0)
        worst = max(worst, abs(d - ref) / max(ref, 1e-300))
    assert worst < 1e-6


def test_quaternion_and_matrix_rotations_agree():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    mats = np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )
    mu, s, p = rng.normal(size=(50, 3)), rng.uniform(0.1, 1, (50, 3)), rng.normal(size=3)
    a, b = point_ellipsoid(p, mu, q, s), point_ellipsoid(p, mu, mats, s)
    np.testing.assert_allclose(a.sq_distance, b.sq_distance, rtol=1e-12)
    np.testing.assert_allclose(a.hess, b.hess, rtol=1e-9, atol=1e-12)


def _fd_check(p, mu, rot, s, step):
    res = point_ellipsoid(p, mu[None], rot[None], s[None])

    def val(x):
        r = point_ellipsoid(x, mu[None], rot[None], s[None])
        return r.phi[0] * r.sq_distance[0]

    grad_fd = np.array([(val(p + step * e) - val(p - step * e)) / (2 * step) for e in np.eye(3)])
    hess_fd = np.array(
        [
            (point_ellipsoid(p + step * e, mu[None], rot[None], s[None]).grad[0]
             - point_ellipsoid(p - step * e, mu[None], rot[None], s[None]).grad[0]) / (2 * step)
            for e in np.eye(3)
        ]
    )
    return res, grad_fd, hess_fd


@pytest.mark.parametrize("shape", sorted(SHAPES))
def test_gradient_and_hessian_match_central_differences(shape):
    rng = np.random.default_rng(11)
    checked = 0
    while checked < 40:
        s = SHAPES[shape](rng)
        kind = rng.choice(["near", "inside", "principal_plane", "far"])
        p_loc = _positions(rng, s, kind)
        inside = np.sum((p_loc / s) ** 2) <= 1.0
        if inside and kind == "principal_plane":
            continue  # the inside of a principal plane is the medial surface: d is not differentiable
        # Stay clear of the surface and of the medial surface by more than the FD step.
        res0 = point_ellipsoid(p_loc, np.zeros((1, 3)), np.eye(3)[None], s[None])
        dist = np.sqrt(res0.sq_distance[0])
        if inside and (np.abs(p_loc) < 0.05 * s).any():
            continue
        step = 1e-4 * min(dist, s.min() if inside else dist)
        if step <= 0:
            continue
        rot, mu = random_rotation(rng), rng.normal(size=3)
        p = mu + rot @ p_loc
        res, g_fd, h_fd = _fd_check(p, mu, rot, s, step)
        g, h = res.grad[0], res.hess[0]
        assert np.isfinite(h).all()
        np.testing.assert_allclose(g, g_fd, rtol=1e-5, atol=1e-7 * max(dist, 1e-3))
        np.testing.assert_allclose(h, h_fd, rtol=1e-4, atol=1e-4 * max(1.0, np.abs(h).max()))
        np.testing.assert_allclose(h, h.T, atol=1e-12 * max(1.0, np.abs(h).max()))
        checked += 1


def test_point_on_principal_plane_outside_has_finite_fd_correct_hessian():
    s = np.array([1.0, 0.5, 0.2])
    for p in ([2.0, 0.3, 0.0], [0.0, 1.5, 0.0], [1.5, 0.0, 0.0], [0.0, 0.0, 0.7]):
        res, g_fd, h_fd = _fd_check(np.array(p), np.zeros(3), np.eye(3), s, 1e-5)
        assert np.isfinite(res.hess).all()
        np.testing.assert_allclose(res.hess[0], h_fd, atol=1e-5)


def test_outside_hessian_is_positive_semidefinite():
    rng = np.random.default_rng(5)
    for shape, kind, s, p_loc, rot, mu in _cases(10, seed=5):
        res = point_ellipsoid(mu + rot @ p_loc, mu[None], rot[None], s[None])
        if res.phi[0] > 0:
            assert np.linalg.eigvalsh(res.hess[0]).min() >= -1e-9 * np.abs(res.hess[0]).max()


def test_centre_of_ellipsoid_gives_smallest_semi_axis_and_finite_outputs():
    for s in ([1.0, 0.5, 0.2], [0.3, 0.3, 0.3], [1.0, 0.4, 0.4], [0.02, 0.02, 1e-5], [0.5, 1e-5, 1e-5]):
        s = np.array(s)
        res = point_ellipsoid(np.zeros(3), np.zeros((1, 3)), np.eye(3)[None], s[None])
        assert all(np.isfinite(x).all() for x in res)
        assert res.phi[0] == -1.0
        np.testing.assert_allclose(res.sq_distance[0], s.min() ** 2, rtol=1e-12)


def test_penetration_gives_negative_barrier_value():
    s = np.array([[1.0, 0.5, 0.2]])
    inside = point_ellipsoid(np.array([0.1, 0.1, 0.05]), np.zeros((1, 3)), np.eye(3)[None], s)
    outside = point_ellipsoid(np.array([0.1, 0.1, 0.5]), np.zeros((1, 3)), np.eye(3)[None], s)
    assert inside.phi[0] * inside.sq_distance[0] < 0 < outside.phi[0] * outside.sq_distance[0]


def test_near_degenerate_inside_point_keeps_closest_point_on_surface():
    # p_hat_3 tiny but not zero: the root sits within 1e-12 S3^2 of -S3^2.
    s = np.array([1.0, 0.6, 0.2])
    for z in (1e-6, 1e-9, 1e-12, 1e-15):
        p = np.array([0.2, 0.1, z])
        res = point_ellipsoid(p, np.zeros((1, 3)), np.eye(3)[None], s[None])
        y = res.closest[0]
        assert abs(np.sum((y / s) ** 2) - 1) < 1e-12
        ref = surface_distance_sq(p, s)
        assert abs(res.sq_distance[0] - ref) <= 1e-9 * ref
        assert np.isfinite(res.hess).all()


def test_point_obstacles_for_means_variant():
    c = np.array([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])
    r = point_points(np.array([1.0, 2.0, 4.0]), c)
    np.testing.assert_allclose(r.sq_distance, [1.0, 21.0])
    np.testing.assert_allclose(r.grad[0], [0.0, 0.0, 2.0])
    np.testing.assert_allclose(r.hess[1], 2 * np.eye(3))


@pytest.mark.skipif(not distance.COMPILED, reason="the compiled kernel was not built (no C compiler at install)")
def test_compiled_kernel_matches_the_numpy_reference_everywhere():
    from filter.ellipsoids import sort_axes_descending

    rng = np.random.default_rng(21)
    cases = list(_cases(12, seed=21))
    for shape, kind, s, p_loc, rot, mu in cases:
        r_s, a_s = sort_axes_descending(rot[None], s[None])
        p = mu + rot @ p_loc
        v = rng.normal(size=3) * 2
        fast = distance.point_ellipsoid_curvature(p, v, mu[None], r_s, a_s)
        ref = distance.point_ellipsoid_curvature_numpy(p, v, mu[None], r_s, a_s)
        # Inside, on a principal plane or axis (the medial surface), the closest point is not unique:
        # a last-bit difference in the rotated coordinate picks the mirror one. The distance is unique.
        medial = kind in ("principal_plane", "axis", "centre") and np.sum((p_loc / s) ** 2) <= 1.0
        fields = ("sq_distance", "phi") if medial else fast._fields
        for name in fields:
            x, y = getattr(fast, name), getattr(ref, name)
            np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-12 * max(1.0, np.abs(y).max()), err_msg=(shape, kind, name))
    # and on a batch, as the filter calls it
    k = len(cases)
    means = np.array([c[5] for c in cases])
    r_s, a_s = sort_axes_descending(np.array([c[4] for c in cases]), np.array([c[2] for c in cases]))
    p, v = rng.normal(size=3) * 5, rng.normal(size=3)
    fast = distance.point_ellipsoid_curvature(p, v, means, r_s, a_s)
    ref = distance.point_ellipsoid_curvature_numpy(p, v, means, r_s, a_s)
    assert fast.sq_distance.shape == (k,)
    for x, y in zip(fast, ref):
        np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-12 * max(1.0, np.abs(y).max()))


@pytest.mark.skipif(not distance.COMPILED, reason="the compiled kernel was not built (no C compiler at install)")
def test_compiled_kernel_reads_indexed_ellipsoids_in_place_and_checks_the_indices():
    from filter.ellipsoids import quat_to_matrix, sort_axes_descending

    rng = np.random.default_rng(4)
    n = 50
    means = rng.normal(size=(n, 3)) * 2
    q = rng.normal(size=(n, 4))
    r_s, a_s = sort_axes_descending(quat_to_matrix(q / np.linalg.norm(q, axis=1, keepdims=True)),
                                    rng.uniform(0.01, 0.5, (n, 3)))
    idx = np.array([7, 3, 3, 49, 0], dtype=np.int64)
    p, v = rng.normal(size=3), rng.normal(size=3)
    got = distance.point_ellipsoid_curvature(p, v, means, r_s, a_s, idx)
    ref = distance.point_ellipsoid_curvature_numpy(p, v, means[idx], r_s[idx], a_s[idx])
    for x, y in zip(got, ref):
        np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-12)
    with pytest.raises(IndexError, match="out of range"):
        distance.point_ellipsoid_curvature(p, v, means, r_s, a_s, np.array([0, n], dtype=np.int64))
