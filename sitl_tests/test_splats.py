"""Synthetic splat maps: the Gaussians lie flat on the true surfaces, cover them without gaps, and
stick out of them by no more than a few millimetres. Judged against Scene.signed_distance and
independent surface samplers."""
import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from sitl_tests.scenes import load_scene, scene_from_dict
from sitl_tests.splats import SplatCloud, benchmark_world, scene_splats

SPACING = 0.03
SIGMA_N = 0.002


def _quat_rotate(q, v):
    """Rotate v (N,3) by quaternions q (N,4) w,x,y,z: v' = q v q* (independent of the module)."""
    w, u = q[:, :1], q[:, 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def _scene(*prims):
    return scene_from_dict({"name": "t", "spawn": [0.0, 0.0, -1.5], "primitives": list(prims)})


QUAT = (np.array([0.9, 0.2, -0.3, 0.25]) / np.linalg.norm([0.9, 0.2, -0.3, 0.25])).tolist()
PRIMS = {
    "box": {"type": "box", "centre": [1.0, -0.5, -1.2], "size": [0.8, 0.5, 1.1],
            "quat_wxyz": QUAT, "colour": [0.5, 0.5, 0.5]},
    "cylinder": {"type": "cylinder", "centre": [0, 1, -1.0], "radius": 0.25, "height": 1.2,
                 "colour": [0.5, 0.5, 0.5]},
    "pole": {"type": "pole", "centre": [0, 1, -1.0], "radius": 0.015, "height": 1.0,
             "colour": [0.5, 0.5, 0.5]},
    "sphere": {"type": "sphere", "centre": [0, 0, -2.0], "radius": 0.3, "colour": [0.5, 0.5, 0.5]},
    "gate": {"type": "wall", "centre": [3.0, 0.5, -1.5], "width": 2.0, "height": 1.6,
             "thickness": 0.12, "yaw_deg": 35.0,
             "holes": [{"centre": [0.2, -0.1], "size": [0.8, 0.6]},
                       {"centre": [-0.7, 0.4], "size": [0.2, 0.25]}],
             "colour": [0.5, 0.5, 0.5]},
}


@pytest.fixture(scope="module")
def clouds():
    return {k: (_scene(p), scene_splats(_scene(p), SPACING, SIGMA_N, seed=3))
            for k, p in PRIMS.items()}


def _mahalanobis_min(cloud: SplatCloud, points, k=64):
    """Smallest Mahalanobis radius of each point over its k nearest splats (brute-force maths)."""
    _, nn = cKDTree(cloud.means).query(points, k=k)
    R = cloud.rotations()[nn]                                  # (N,k,3,3)
    local = np.einsum("nkji,nkj->nki", R, points[:, None, :] - cloud.means[nn])
    return np.sqrt(((local / cloud.scales[nn]) ** 2).sum(-1)).min(axis=1)


# ------------------------------------------------ independent surface samplers (test side)

def _sample_box(p, n, rng):
    half = np.array(p["size"]) / 2
    q = np.array(p["quat_wxyz"])
    k = rng.integers(0, 3, n)
    local = rng.uniform(-1, 1, (n, 3)) * half
    local[np.arange(n), k] = rng.choice([-1, 1], n) * half[k]
    # edges and corners: snap a second coordinate too for a quarter of the samples
    m = rng.random(n) < 0.25
    k2 = (k + 1) % 3
    local[m, k2[m]] = rng.choice([-1, 1], m.sum()) * half[k2[m]]
    local[:8] = [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)] * half
    return np.array(p["centre"]) + _quat_rotate(np.tile(q, (n, 1)), local)


def _sample_cylinder(p, n, rng):
    r, h = p["radius"], p["height"] / 2
    phi = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(-h, h, n)
    rad = np.full(n, r)
    cap = rng.random(n) < 0.35
    rad[cap] = r * np.sqrt(rng.random(cap.sum()))
    z[cap] = rng.choice([-h, h], cap.sum())
    rim = rng.random(n) < 0.1
    rad[rim], z[rim] = r, rng.choice([-h, h], rim.sum())
    centre_pts = rng.random(n) < 0.02
    rad[centre_pts], z[centre_pts] = 0.0, rng.choice([-h, h], centre_pts.sum())
    return np.array(p["centre"]) + np.stack([rad * np.cos(phi), rad * np.sin(phi), z], 1)


def _sample_sphere(p, n, rng):
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[:2] = [[0, 0, 1], [0, 0, -1]]
    return np.array(p["centre"]) + p["radius"] * d


def _sample_gate(p, n, rng):
    t, W, H = p["thickness"] / 2, p["width"] / 2, p["height"] / 2
    holes = [(h["centre"][0], h["centre"][1], h["size"][0] / 2, h["size"][1] / 2) for h in p["holes"]]
    pts = []
    # faces: uniform on the slab boundary, rejecting hole openings
    while sum(len(x) for x in pts) < n // 2:
        half = np.array([t, W, H])
        k = rng.choice(3, n, p=[0.8, 0.1, 0.1])
        loc = rng.uniform(-1, 1, (n, 3)) * half
        loc[np.arange(n), k] = rng.choice([-1, 1], n) * half[k]
        ok = np.ones(n, bool)
        for hy, hz, hw, hh in holes:
            ok &= ~((np.abs(loc[:, 1] - hy) < hw) & (np.abs(loc[:, 2] - hz) < hh))
        pts.append(loc[ok])
    # hole tunnels and hole edges
    for hy, hz, hw, hh in holes:
        m = n // 4
        loc = np.stack([rng.uniform(-t, t, m), rng.uniform(-hw, hw, m), rng.uniform(-hh, hh, m)], 1)
        side = rng.random(m) < 0.5
        loc[side, 1] = hy + rng.choice([-1, 1], side.sum()) * hw
        loc[~side, 2] = hz + rng.choice([-1, 1], (~side).sum()) * hh
        loc[side, 2] += hz
        loc[~side, 1] += hy
        edge = rng.random(m) < 0.3
        loc[edge, 0] = rng.choice([-t, t], edge.sum())
        pts.append(loc)
    loc = np.concatenate(pts)
    y = math.radians(p["yaw_deg"])
    R = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    return np.array(p["centre"]) + loc @ R.T


SAMPLERS = {"box": _sample_box, "cylinder": _sample_cylinder, "pole": _sample_cylinder,
            "sphere": _sample_sphere, "gate": _sample_gate}


# ------------------------------------------------ tests

@pytest.mark.parametrize("kind", list(PRIMS))
def test_every_surface_point_lies_inside_some_splat(kind, clouds):
    scene, cloud = clouds[kind]
    pts = SAMPLERS[kind](PRIMS[kind], 6000, np.random.default_rng(5))
    np.testing.assert_allclose(scene.signed_distance(pts), 0.0, atol=1e-9)  # sampler sanity
    worst = _mahalanobis_min(cloud, pts)
    assert worst.max() <= 1.0, f"{np.sum(worst > 1)} surface points not covered"


@pytest.mark.parametrize("kind", list(PRIMS))
def test_splats_lie_on_the_surface_and_stick_out_by_at_most_a_few_mm(kind, clouds):
    scene, cloud = clouds[kind]
    np.testing.assert_allclose(scene.signed_distance(cloud.means), 0.0, atol=1e-9)
    # points on each 1-sigma ellipsoid: the 6 axis tips and 8 diagonal points
    dirs = [np.eye(3)[i] * s for i in range(3) for s in (-1, 1)]
    dirs += [np.array([a, b, c]) / math.sqrt(3) for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)]
    R = cloud.rotations()
    worst = -np.inf
    for d in dirs:
        pts = cloud.means + np.einsum("kij,kj->ki", R, cloud.scales * d)
        worst = max(worst, scene.signed_distance(pts).max())
    assert worst <= 0.0035, f"a splat sticks out {worst * 1000:.2f} mm"


@pytest.mark.parametrize("kind", list(PRIMS))
def test_quaternion_turns_the_local_normal_axis_into_the_outward_surface_normal(kind, clouds):
    scene, cloud = clouds[kind]
    q = cloud.quats
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    n = _quat_rotate(q, np.tile([0.0, 0.0, 1.0], (len(q), 1)))
    eps = 4e-4
    # outward: stepping along n leaves the solid at unit rate, stepping back enters it
    np.testing.assert_allclose(scene.signed_distance(cloud.means + eps * n), eps, atol=1e-7)
    assert np.all(scene.signed_distance(cloud.means - eps * n) < 0)
    # tangent axes: moving along them stays on the surface to first order
    for axis in ([1.0, 0, 0], [0, 1.0, 0]):
        t = _quat_rotate(q, np.tile(axis, (len(q), 1)))
        np.testing.assert_allclose(np.einsum("ij,ij->i", t, n), 0.0, atol=1e-12)


def test_analytic_normals_on_a_sphere_and_a_cylinder_side(clouds):
    _, cloud = clouds["sphere"]
    n = _quat_rotate(cloud.quats, np.tile([0.0, 0.0, 1.0], (len(cloud), 1)))
    radial = (cloud.means - PRIMS["sphere"]["centre"]) / PRIMS["sphere"]["radius"]
    np.testing.assert_allclose(n, radial, atol=1e-9)
    _, cloud = clouds["cylinder"]
    n = _quat_rotate(cloud.quats, np.tile([0.0, 0.0, 1.0], (len(cloud), 1)))
    rel = cloud.means - PRIMS["cylinder"]["centre"]
    side = np.abs(np.abs(rel[:, 2]) - 0.6) > 1e-9
    expected = rel[side] * [1, 1, 0] / 0.25
    np.testing.assert_allclose(n[side], expected, atol=1e-9)
    caps = ~side
    np.testing.assert_allclose(n[caps], np.c_[np.zeros((caps.sum(), 2)), np.sign(rel[caps, 2])],
                               atol=1e-12)


def test_splat_shape_follows_the_spacing():
    scene = _scene(PRIMS["box"])
    cloud = scene_splats(scene, spacing_m=0.05, normal_semi_axis_m=0.001)
    assert np.all(cloud.scales[:, 2] == 0.001)
    assert cloud.scales[:, :2].max() <= 0.75 * 0.05 + 1e-12
    # most splats are interior ones at 0.75 x (a step just under the spacing)
    assert np.median(cloud.scales[:, :2]) > 0.6 * 0.05
    assert np.all((cloud.opacities >= 0) & (cloud.opacities <= 1))
    assert np.all((cloud.colours >= 0) & (cloud.colours <= 1))
    area = 2 * (0.8 * 0.5 + 0.8 * 1.1 + 0.5 * 1.1)
    assert 0.8 * area / 0.05 ** 2 < len(cloud) < 2.0 * area / 0.05 ** 2


def test_ground_covers_the_scene_bounds_only_and_can_be_excluded():
    scene = load_scene("pillars")
    with_ground = scene_splats(scene, include_ground=True)
    without = scene_splats(scene, include_ground=False)
    lo, hi = scene.bounds_ned
    on_ground = np.abs(with_ground.means[:, 2]) < 1e-12
    ground_pts = with_ground.means[on_ground]
    n = _quat_rotate(with_ground.quats[on_ground], np.tile([0.0, 0.0, 1.0], (len(ground_pts), 1)))
    is_ground = n[:, 2] < -0.99  # up-facing splats at z = 0 (cylinder bottoms face down)
    g = ground_pts[is_ground]
    assert np.all(g[:, :2] >= lo[:2] - 1e-9) and np.all(g[:, :2] <= hi[:2] + 1e-9)
    assert len(g) > 0.9 * np.prod(hi[:2] - lo[:2]) / SPACING ** 2
    assert len(with_ground) - len(without) == len(g)
    area_pts = np.random.default_rng(0).uniform([lo[0], lo[1], 0], [hi[0], hi[1], 0], (3000, 3))
    assert _mahalanobis_min(with_ground, area_pts).max() <= 1.0


def test_library_scene_map_is_deterministic_and_seed_dependent():
    scene = load_scene("gate")
    a, b = scene_splats(scene, seed=1), scene_splats(scene, seed=1)
    c = scene_splats(scene, seed=2)
    np.testing.assert_array_equal(a.means, b.means)
    assert len(a) == len(c) and not np.array_equal(a.means, c.means)
    assert np.abs(a.means - c.means).max() < 0.001  # jitter is small


@pytest.mark.parametrize("n", [15_000, 100_000, 1_000_000])
def test_benchmark_world_count_is_close_to_request(n):
    scene, cloud = benchmark_world(n)
    assert abs(len(cloud) - n) <= 0.1 * n
    assert not any(p.kind == "ground" for p in scene.primitives)
    # every splat lies on the ground-truth surfaces of the returned scene
    idx = np.random.default_rng(0).choice(len(cloud), min(20000, len(cloud)), replace=False)
    np.testing.assert_allclose(scene.signed_distance(cloud.means[idx]), 0.0, atol=1e-9)


def test_benchmark_world_has_fixed_density_and_the_same_origin_cell_for_every_n():
    s1, small = benchmark_world(15_000)
    s2, big = benchmark_world(300_000)
    def near_origin(c):
        m = np.all(np.abs(c.means[:, :2]) < 1.0, axis=1)
        return c.means[m], c.quats[m]
    np.testing.assert_array_equal(near_origin(small)[0], near_origin(big)[0])
    np.testing.assert_array_equal(near_origin(small)[1], near_origin(big)[1])
    # same number per cell footprint: count per 2 m x 2 m cell is constant
    cells = np.floor((big.means[:, :2] + 1.0) / 2.0).astype(int)
    _, counts = np.unique(cells, axis=0, return_counts=True)
    assert counts.min() == counts.max() == len(small)
    # the documented layout: origin free, wall face 0.65 m north, ray north hits it
    o = np.array([[0.0, 0.0, -1.0]])
    assert s2.signed_distance(o)[0] == pytest.approx(0.65)
    t, i = s2.raycast(o, np.array([[1.0, 0.0, 0.0]]), 5.0)
    assert t[0] == pytest.approx(0.65) and s2.primitives[i[0]].kind == "wall"


def test_benchmark_world_smaller_than_a_cell_is_an_exact_subsample():
    scene, cloud = benchmark_world(1234)
    _, again = benchmark_world(1234)
    assert len(cloud) == 1234
    np.testing.assert_array_equal(cloud.means, again.means)
    np.testing.assert_allclose(scene.signed_distance(cloud.means), 0.0, atol=1e-9)


@pytest.mark.parametrize("name", ["gate", "room"])
def test_library_scene_maps_cover_what_a_camera_sees_and_do_not_stick_out(name):
    scene = load_scene(name)
    cloud = scene_splats(scene)
    rng = np.random.default_rng(9)
    d = rng.normal(size=(3000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = scene.spawn_ned + rng.normal(scale=0.3, size=d.shape)
    t, _ = scene.raycast(o, d, 8.0)
    hit = np.isfinite(t) & (scene.signed_distance(o) > 0.05)  # rays from free space only
    pts = (o + t[:, None] * d)[hit]
    lo, hi = scene.bounds_ned
    pts = pts[np.all((pts[:, :2] >= lo[:2]) & (pts[:, :2] <= hi[:2]), axis=1)]  # ground extent
    assert len(pts) > 500
    assert _mahalanobis_min(cloud, pts).max() <= 1.0
    idx = rng.choice(len(cloud), 50_000, replace=False)
    R = cloud.rotations()[idx]
    for axis in np.eye(3):
        for sign in (-1, 1):
            tips = cloud.means[idx] + np.einsum("kij,kj->ki", R, cloud.scales[idx] * axis * sign)
            assert scene.signed_distance(tips).max() <= 0.0035
