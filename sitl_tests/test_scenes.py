"""Ground-truth scenes: exact distance functions, ray casts and the YAML format.

References are independent of the implementation: dense surface sampling (brute-force nearest
surface point), closed-form distances, and sphere tracing of signed_distance for the ray caster.
"""
import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from sitl_tests.scenes import (BACKGROUND_RGB, SCENE_NAMES, SceneError, load_scene,
                               scene_from_dict)


def _quat_rotate(q, v):
    """Rotate vectors v (N,3) by quaternion q (w,x,y,z) via q v q* (Hamilton product)."""
    w, u = q[0], np.asarray(q[1:])
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def _scene(*prims, spawn=(0.0, 0.0, -1.5)):
    return scene_from_dict({"name": "t", "spawn": list(spawn), "primitives": list(prims)})


def _grid_2d(half_u, half_v, step):
    u = np.arange(-half_u, half_u + 1e-12, step)
    v = np.arange(-half_v, half_v + 1e-12, step)
    if u[-1] < half_u - 1e-12:
        u = np.append(u, half_u)
    if v[-1] < half_v - 1e-12:
        v = np.append(v, half_v)
    U, V = np.meshgrid(u, v, indexing="ij")
    return U.ravel(), V.ravel()


def _box_surface_local(half, step):
    pts = []
    for k in range(3):
        a, b = (k + 1) % 3, (k + 2) % 3
        U, V = _grid_2d(half[a], half[b], step)
        for s in (-1, 1):
            p = np.zeros((len(U), 3))
            p[:, k], p[:, a], p[:, b] = s * half[k], U, V
            pts.append(p)
    return np.concatenate(pts)


QUAT = np.array([0.9, 0.2, -0.3, 0.25]) / np.linalg.norm([0.9, 0.2, -0.3, 0.25])
BOX = {"type": "box", "centre": [1.0, -0.5, -1.2], "size": [0.8, 0.5, 1.1],
       "quat_wxyz": QUAT.tolist(), "colour": [0.5, 0.5, 0.5]}


def _brute_force_sd(surface, inside_fn, queries):
    d, _ = cKDTree(surface).query(queries)
    return np.where(inside_fn(queries), -d, d)


# ---------------------------------------------------------------- library

@pytest.mark.parametrize("name", SCENE_NAMES)
def test_library_scene_loads_with_clear_spawn_and_ground_at_zero(name):
    scene = load_scene(name)
    assert scene.name == name
    assert scene.spawn_ned.shape == (3,) and scene.spawn_ned[2] < 0
    assert scene.signed_distance(scene.spawn_ned[None])[0] > 0.5
    lo, hi = scene.bounds_ned
    assert np.all(lo <= scene.spawn_ned) and np.all(scene.spawn_ned <= hi)
    assert np.all(hi - lo < 12.0), "indoor scenes are a few metres across"
    kinds = [p.kind for p in scene.primitives]
    assert "ground" in kinds
    # the ground is the half-space z >= 0: 1 m above it is 1 m away, unless something is closer
    far = np.array([[scene.spawn_ned[0], scene.spawn_ned[1], 0.1]])
    assert scene.signed_distance(far)[0] < 0


def test_room_is_closed_and_cluttered():
    scene = load_scene("room")
    kinds = [p.kind for p in scene.primitives]
    assert kinds.count("box") >= 7 and "cylinder" in kinds and "pole" in kinds
    # every ray from the spawn point hits something within 10 m (closed room)
    rng = np.random.default_rng(1)
    d = rng.normal(size=(2000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t, idx = scene.raycast(np.broadcast_to(scene.spawn_ned, d.shape), d, 10.0)
    assert np.all(np.isfinite(t)) and np.all(idx >= 0)


def test_gate_scene_has_a_fly_through_hole_at_flight_altitude():
    scene = load_scene("gate")
    o = scene.spawn_ned[None]
    t, idx = scene.raycast(o, np.array([[1.0, 0.0, 0.0]]), 10.0)
    assert np.isinf(t[0]) and idx[0] == -1
    t, idx = scene.raycast(o + [0, 1.0, 0], np.array([[1.0, 0.0, 0.0]]), 10.0)
    assert t[0] == pytest.approx(3.0 - 0.075) and scene.primitives[idx[0]].kind == "wall"


# ---------------------------------------------------------------- exact distances

def test_rotated_box_distance_matches_brute_force_inside_and_outside():
    scene = _scene(BOX)
    box = scene.primitives[0]
    R = np.stack([_quat_rotate(QUAT, e[None])[0] for e in np.eye(3)], axis=1)
    half = np.array(BOX["size"]) / 2
    surface = box.centre + _box_surface_local(half, 0.004) @ R.T
    rng = np.random.default_rng(0)
    q_local = rng.uniform(-1.0, 1.0, size=(3000, 3)) * (half + 0.3)
    queries = box.centre + q_local @ R.T

    def inside(p):
        return np.all(np.abs((p - box.centre) @ R) <= half, axis=1)

    ref = _brute_force_sd(surface, inside, queries)
    assert np.any(ref < 0) and np.any(ref > 0)
    np.testing.assert_allclose(box.signed_distance(queries), ref, atol=0.003)


def test_box_distance_at_edges_and_corners_is_exact():
    scene = _scene(BOX)
    box = scene.primitives[0]
    R = np.stack([_quat_rotate(QUAT, e[None])[0] for e in np.eye(3)], axis=1)
    half = np.array(BOX["size"]) / 2
    local = np.array([
        [half[0] + 0.3, half[1] + 0.4, half[2] + 0.12],  # beyond a corner: Euclidean to corner
        [half[0] + 0.3, half[1] + 0.4, 0.0],              # beyond an edge
        [half[0], half[1], half[2]],                      # on the corner
        [half[0], half[1], 0.1],                          # on the edge
        [half[0] - 0.05, half[1] - 0.02, 0.0],            # inside near an edge: nearest face
        [0.0, 0.0, 0.0],                                  # centre: min half extent
    ])
    expected = [math.sqrt(0.3 ** 2 + 0.4 ** 2 + 0.12 ** 2), 0.5, 0.0, 0.0, -0.02, -half.min()]
    np.testing.assert_allclose(box.signed_distance(box.centre + local @ R.T), expected, atol=1e-12)


def test_cylinder_distance_radial_axial_rim_and_inside():
    scene = _scene({"type": "cylinder", "centre": [2.0, 1.0, -1.0], "radius": 0.3, "height": 2.0,
                    "colour": [1, 1, 1]})
    c = np.array([2.0, 1.0, -1.0])
    pts = c + np.array([
        [0.5, 0.0, 0.0],                   # radial, outside: 0.2
        [0.0, 0.0, -1.4],                  # above the top cap: 0.4
        [0.3 + 0.3, 0.0, -1.0 - 0.4],      # beyond the rim (top edge): hypot(0.3, 0.4)
        [0.1, 0.0, 0.0],                   # inside, nearest the side: -0.2
        [0.0, 0.0, 0.95],                  # inside, nearest the bottom cap: -0.05
        [0.3 / math.sqrt(2), 0.3 / math.sqrt(2), 0.2],  # on the side
    ])
    np.testing.assert_allclose(scene.signed_distance(pts), [0.2, 0.4, 0.5, -0.2, -0.05, 0.0],
                               atol=1e-12)


def test_cylinder_distance_matches_brute_force():
    r, h = 0.25, 1.0
    scene = _scene({"type": "cylinder", "centre": [0, 0, -1.0], "radius": r, "height": h,
                    "colour": [1, 1, 1]})
    phi = np.linspace(0, 2 * np.pi, 600, endpoint=False)
    z = np.linspace(-h / 2, h / 2, 300)
    P, Z = np.meshgrid(phi, z)
    side = np.stack([r * np.cos(P.ravel()), r * np.sin(P.ravel()), Z.ravel()], 1)
    rr = np.sqrt(np.random.default_rng(3).uniform(0, r * r, 40000))
    pp = np.random.default_rng(4).uniform(0, 2 * np.pi, 40000)
    disk = np.stack([rr * np.cos(pp), rr * np.sin(pp)], 1)
    caps = np.concatenate([np.c_[disk, np.full(len(disk), s * h / 2)] for s in (-1, 1)])
    surface = np.concatenate([side, caps]) + [0, 0, -1.0]
    q = np.random.default_rng(5).uniform([-0.6, -0.6, -1.9], [0.6, 0.6, -0.1], size=(2000, 3))

    def inside(p):
        return (np.hypot(p[:, 0], p[:, 1]) <= r) & (np.abs(p[:, 2] + 1.0) <= h / 2)

    np.testing.assert_allclose(scene.signed_distance(q), _brute_force_sd(surface, inside, q),
                               atol=0.006)


def test_sphere_and_ground_distances_are_analytic():
    scene = _scene({"type": "sphere", "centre": [0, 0, -2.0], "radius": 0.5, "colour": [1, 1, 1]})
    pts = np.array([[0, 0, -2.0], [1.0, 0, -2.0], [0.3, 0.4, -2.0]])
    np.testing.assert_allclose(scene.signed_distance(pts), [-0.5, 0.5, 0.0], atol=1e-12)
    ground = _scene({"type": "ground", "z": 0.0, "colour": [1, 1, 1]})
    np.testing.assert_allclose(ground.signed_distance(np.array([[5, 3, -1.5], [0, 0, 0.2]])),
                               [1.5, -0.2])


GATE = {"type": "wall", "centre": [3.0, 0.5, -1.5], "width": 3.0, "height": 2.0, "thickness": 0.2,
        "yaw_deg": 35.0, "holes": [{"centre": [0.3, -0.1], "size": [1.0, 0.8]},
                                   {"centre": [-1.1, 0.5], "size": [0.3, 0.3]}],
        "colour": [0.5, 0.5, 0.5]}


def _gate_frame():
    y = math.radians(GATE["yaw_deg"])
    R = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    return np.array(GATE["centre"]), R


def _gate_inside_local(q):
    t, W, H = GATE["thickness"] / 2, GATE["width"] / 2, GATE["height"] / 2
    inside = (np.abs(q[:, 0]) <= t) & (np.abs(q[:, 1]) <= W) & (np.abs(q[:, 2]) <= H)
    for h in GATE["holes"]:
        (hy, hz), (hw, hh) = h["centre"], h["size"]
        in_hole = (np.abs(q[:, 1] - hy) < hw / 2) & (np.abs(q[:, 2] - hz) < hh / 2)
        inside &= ~in_hole
    return inside


def _gate_surface_local(step):
    """Dense samples of the gate's boundary: a fine box grid minus hole interiors + tunnels."""
    t, W, H = GATE["thickness"] / 2, GATE["width"] / 2, GATE["height"] / 2
    pts = _box_surface_local(np.array([t, W, H]), step)
    keep = np.ones(len(pts), bool)
    for h in GATE["holes"]:
        (hy, hz), (hw, hh) = h["centre"], h["size"]
        keep &= ~((np.abs(pts[:, 1] - hy) < hw / 2) & (np.abs(pts[:, 2] - hz) < hh / 2))
    pts = [pts[keep]]
    for h in GATE["holes"]:
        (hy, hz), (hw, hh) = h["centre"], h["size"]
        tunnel = _box_surface_local(np.array([t, hw / 2, hh / 2]), step)
        tunnel = tunnel[np.abs(np.abs(tunnel[:, 0]) - t) > 1e-12]  # drop the (open) ends
        pts.append(tunnel + [0, hy, hz])
    return np.concatenate(pts)


def test_gate_distance_matches_brute_force_including_hole_and_wall_interior():
    scene = _scene(GATE)
    c, R = _gate_frame()
    rng = np.random.default_rng(7)
    q_local = rng.uniform([-0.5, -1.8, -1.3], [0.5, 1.8, 1.3], size=(4000, 3))
    # bias a third of the queries into the big hole's tunnel and the wall slab
    q_local[:1000, 0] = rng.uniform(-0.12, 0.12, 1000)
    q_local[1000:1400, 1:] = rng.uniform([-0.25, -0.55], [0.85, 0.35], size=(400, 2))
    surface = _gate_surface_local(0.004)
    ref = _brute_force_sd(surface, _gate_inside_local, q_local)
    got = scene.signed_distance(c + q_local @ R.T)
    assert np.any(ref < 0)
    np.testing.assert_allclose(got, ref, atol=0.003)


def test_gate_hole_centre_is_half_the_hole_size_away():
    scene = _scene(GATE)
    c, R = _gate_frame()
    local = np.array([[0.0, 0.3, -0.1],            # centre of the big hole, in the wall plane
                      [0.0, 0.3 - 0.5 + 0.05, -0.1],  # 5 cm from the hole's side
                      [1.0, 0.3, -0.1]])            # 1 m in front of the hole centre
    expected = [0.4, 0.05, math.hypot(1.0 - 0.1, 0.4)]
    np.testing.assert_allclose(scene.signed_distance(c + local @ R.T), expected, atol=1e-12)


def test_union_distance_is_min_over_primitives_outside():
    scene = load_scene("room")
    rng = np.random.default_rng(2)
    lo, hi = scene.bounds_ned
    p = rng.uniform(lo, hi, size=(5000, 3))
    each = np.stack([prim.signed_distance(p) for prim in scene.primitives])
    np.testing.assert_array_equal(scene.signed_distance(p), each.min(axis=0))


# ---------------------------------------------------------------- ray casting

def _sphere_trace(scene, o, d, max_range):
    t = np.zeros(len(o))
    active = np.ones(len(o), bool)
    for _ in range(3000):
        sd = scene.signed_distance(o + t[:, None] * d)
        active &= (sd > 1e-7) & (t <= max_range)
        if not active.any():
            break
        t = np.where(active, t + np.maximum(sd, 0.0), t)
    return np.where(t <= max_range, t, np.inf)


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_raycast_agrees_with_sphere_tracing_the_distance_function(name):
    scene = load_scene(name)
    rng = np.random.default_rng(11)
    d = rng.normal(size=(400, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = scene.spawn_ned + rng.normal(scale=0.2, size=(400, 3))
    t, idx = scene.raycast(o, d, 6.0)
    ref = _sphere_trace(scene, o, d, 6.0)
    assert np.sum(np.isfinite(t)) > 50
    np.testing.assert_array_equal(np.isfinite(t), np.isfinite(ref))
    hit = np.isfinite(t)
    np.testing.assert_allclose(t[hit], ref[hit], atol=1e-5)
    # the reported primitive is the one whose surface the hit lies on
    p = o[hit] + t[hit, None] * d[hit]
    on_prim = np.array([scene.primitives[i].signed_distance(p[k:k + 1])[0]
                        for k, i in enumerate(idx[hit])])
    np.testing.assert_allclose(on_prim, 0.0, atol=1e-9)
    assert np.all(idx[~hit] == -1)


def test_raycast_wall_at_known_distance_and_range_limit():
    scene = load_scene("wall")
    o = np.array([[0.0, 0.0, -1.5], [0.0, 0.0, -1.5], [0.0, 0.0, -1.5]])
    d = np.array([[1.0, 0.0, 0.0], [0.6, 0.8, 0.0], [-1.0, 0.0, 0.0]])
    t, idx = scene.raycast(o, d, 4.0)
    np.testing.assert_allclose(t[:2], [3.0, 3.0 / 0.6 if 3.0 / 0.6 <= 4.0 else np.inf])
    assert idx[0] == 1 and np.isinf(t[2]) and idx[2] == -1
    t, _ = scene.raycast(o[:1], d[:1], 2.5)
    assert np.isinf(t[0])


def test_raycast_from_inside_an_obstacle_hits_at_zero():
    scene = _scene(BOX)
    t, idx = scene.raycast(np.array([BOX["centre"]]), np.array([[0.0, 0.0, 1.0]]), 5.0)
    assert t[0] == 0.0 and idx[0] == 0


def test_raycast_along_a_face_plane_and_vertical_rays_into_a_cylinder():
    scene = _scene({"type": "box", "centre": [2, 0, -1], "size": [1, 1, 1], "colour": [1, 1, 1]},
                   {"type": "cylinder", "centre": [0, 3, -1], "radius": 0.2, "height": 1.0,
                    "colour": [1, 1, 1]})
    o = np.array([[0.0, 0.5, -1.0], [0.0, 3.1, -3.0], [0.0, 3.3, -3.0]])
    d = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    t, idx = scene.raycast(o, d, 10.0)
    np.testing.assert_allclose(t[:2], [1.5, 1.5])  # grazing the face y = 0.5; top cap at z=-1.5
    assert list(idx) == [0, 1, -1]


# ---------------------------------------------------------------- colour

def test_checker_texture_alternates_and_background_for_misses():
    scene = _scene({"type": "ground", "z": 0.0, "colour": [0.8, 0.6, 0.4],
                    "texture": {"kind": "checker", "size_m": 0.5}})
    p = np.array([[0.1, 0.1, 0.0], [0.6, 0.1, 0.0], [0.6, 0.6, 0.0]])
    c = scene.colour_at(p, np.array([0, 0, 0]))
    assert not np.allclose(c[0], c[1]) and np.allclose(c[0], c[2])
    assert np.all((c >= 0) & (c <= 1))
    assert np.allclose(c.max(axis=0), [0.8, 0.6, 0.4])
    np.testing.assert_allclose(scene.colour_at(p[:1], np.array([-1])), BACKGROUND_RGB[None])


# ---------------------------------------------------------------- validation

@pytest.mark.parametrize("patch, key, value_text", [
    ({"colour": [1.2, 0, 0]}, "colour", "1.2"),
    ({"size": [1, -2, 1]}, "size", "-2"),
    ({"size": [1, 2]}, "size", "[1, 2]"),
    ({"type": "cube"}, "type", "cube"),
    ({"radius": 0.3}, "radius", "0.3"),
    ({"quat_wxyz": [1, 1, 0, 0]}, "quat_wxyz", "[1, 1, 0, 0]"),
    ({"texture": "plaid"}, "texture", "plaid"),
])
def test_invalid_box_reports_key_and_value(patch, key, value_text):
    prim = {"type": "box", "centre": [0, 0, -1], "size": [1, 1, 1], "colour": [0.5, 0.5, 0.5]}
    prim.update(patch)
    with pytest.raises(SceneError) as e:
        _scene(prim)
    msg = str(e.value)
    assert f"'{key}'" in msg and value_text in msg and "primitives[0]" in msg


def test_invalid_pole_and_gate_report_key_and_value():
    with pytest.raises(SceneError, match=r"'radius'.*0\.2"):
        _scene({"type": "pole", "centre": [0, 0, -1], "radius": 0.2, "height": 2,
                "colour": [1, 1, 1]})
    wall = dict(GATE, holes=[{"centre": [1.4, 0.0], "size": [0.5, 0.5]}])
    with pytest.raises(SceneError, match=r"holes\[0\].*'centre'.*1\.4"):
        _scene(wall)
    wall = dict(GATE, holes=[{"centre": [0.0, 0.0], "size": [0.5, 0.5]},
                             {"centre": [0.4, 0.0], "size": [0.5, 0.5]}])
    with pytest.raises(SceneError, match=r"overlaps holes\[0\]"):
        _scene(wall)
    with pytest.raises(SceneError, match=r"'spawn'"):
        scene_from_dict({"name": "x", "primitives": [GATE]})
    with pytest.raises(SceneError, match=r"'heigth'"):
        _scene(dict(GATE, heigth=2.0))


def test_unknown_scene_name_lists_the_library():
    with pytest.raises(SceneError, match="pillars"):
        load_scene("no_such_scene")


def test_scene_loads_from_a_yaml_path_and_reports_bad_yaml(tmp_path):
    good = tmp_path / "mine.yaml"
    good.write_text("name: mine\nspawn: [0, 0, -1]\nprimitives:\n"
                    "  - {type: sphere, centre: [2, 0, -1], radius: 0.5, colour: [1, 0, 0]}\n")
    scene = load_scene(str(good))
    assert scene.name == "mine"
    assert scene.signed_distance(np.array([[0.0, 0.0, -1.0]]))[0] == pytest.approx(1.5)
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: [unclosed\n")
    with pytest.raises(SceneError, match="not valid YAML"):
        load_scene(str(bad))
