"""Observed free space (mapping.free_space): carving against a fine traversal, a keyframe at a wall,
invalid, max-range and flying pixels, storage."""

import math

import numpy as np
import pytest

from mapping.camera import Intrinsics, Keyframe, SensorMount
from mapping.free_space import FreeSpace, FreeSpaceConfig

TOF = Intrinsics(fx=40.0, fy=40.0, cx=39.5, cy=29.5, width=80, height=60)


def keyframe(depth, p=(0.0, 0.0, -1.5)):
    """A level body at p looking north (the forward camera of mapping.camera)."""
    return Keyframe(0.0, np.array(p, float), np.array([1.0, 0, 0, 0]), None, None,
                    np.asarray(depth, np.float32), SensorMount(TOF))


def fine_voxels(origin, d, t0, t1, voxel, step=1e-4):
    """Every voxel the segment crosses, by sampling 500x finer than the carving (independent reference),
    with the length of the segment inside each."""
    t = np.arange(t0, t1, step)
    v = np.floor((origin + d * t[:, None]) / voxel).astype(np.int64)
    keys, counts = np.unique(v, axis=0, return_counts=True)
    return {tuple(k): c * step for k, c in zip(keys, counts)}


def test_carved_voxels_are_exactly_the_crossed_ones_a_half_voxel_step_can_see():
    rng = np.random.default_rng(3)
    fs = FreeSpace(0.1)
    for _ in range(30):
        origin = rng.uniform(-1, 1, 3)
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        fs = FreeSpace(0.1)
        fs.carve_rays(origin, d[None], np.array([0.05]), np.array([1.3]))
        crossed = fine_voxels(origin, d, 0.05, 1.3, 0.1)
        centres = (np.array(list(crossed)) + 0.5) * 0.1
        carved = {k for k, inside in zip(crossed, fs.contains(centres)) if inside}
        assert len(fs) == len(carved)  # nothing outside the crossed voxels is free
        # every voxel the ray is inside for at least one step length is free
        assert {k for k, length in crossed.items() if length >= 0.05 + 1e-3} <= carved


def test_negative_coordinates_and_block_edges_address_the_right_voxel():
    fs = FreeSpace(0.1)
    pts = np.array([[-0.05, -0.75, -3.15], [0.79, 0.81, -0.01], [-12.3, 45.6, 7.8]])
    assert fs.mark(pts) == 3 and len(fs) == 3
    assert fs.contains(pts).all()
    assert not fs.contains(pts + np.array([0.1, 0, 0])).any()  # the next voxel along x
    assert fs.mark(pts) == 0  # already free
    expected = (np.floor(pts / 0.1) + 0.5) * 0.1
    np.testing.assert_allclose(np.sort(fs.centres(), axis=0), np.sort(expected, axis=0), atol=1e-9)
    assert not fs.contains(np.array([[math.nan, 0, 0]])).any() and fs.mark(np.array([[math.inf, 0, 0]])) == 0


def test_a_keyframe_at_a_wall_frees_the_space_before_it_and_nothing_at_or_behind_it():
    fs = FreeSpace(0.1)
    assert fs.carve_keyframe(keyframe(np.full((60, 80), 2.0))) > 0
    ys = np.linspace(-0.5, 0.5, 11)
    before = np.array([[x, y, -1.5] for x in np.arange(0.8, 1.8, 0.1) for y in ys])  # inside the 90 deg view
    assert fs.contains(before).all()
    behind = np.array([[x, y, z] for x in np.arange(2.0, 3.0, 0.05) for y in np.linspace(-2, 2, 41)
                       for z in np.linspace(-3, 0, 31)])
    assert not fs.contains(behind).any()
    assert not fs.contains(np.array([[-0.5, 0, -1.5], [0.5, 0, 0.5]])).any()  # behind the sensor, outside the view


def test_no_return_frees_nothing_unless_the_sensor_model_says_so_and_range_is_capped():
    depth = np.full((60, 80), 2.0)
    depth[:, :40] = 0.0  # the left half (west) returned nothing
    west = np.array([[1.0, -0.6, -1.5]])
    fs = FreeSpace(0.1)
    fs.carve_keyframe(keyframe(depth))
    assert not fs.contains(west).any() and fs.contains(np.array([[1.0, 0.6, -1.5]])).all()
    fs = FreeSpace(0.1)
    fs.carve_keyframe(keyframe(depth), FreeSpaceConfig(no_return_free_m=1.5))
    assert fs.contains(west).all() and not fs.contains(np.array([[1.8, -1.2, -1.5]])).any()
    fs = FreeSpace(0.1)
    fs.carve_keyframe(keyframe(np.full((60, 80), 10.0)), FreeSpaceConfig(max_range_m=3.0))
    assert fs.contains(np.array([[2.8, 0, -1.5]])).all() and not fs.contains(np.array([[3.2, 0, -1.5]])).any()


def test_flying_pixels_free_nothing():
    """A column of mixed pixels between a 1 m box (east half) and a 3 m wall: carving them would free the box's
    edge. They add no free voxel to what the same image with them invalid frees (their neighbours at the image's
    corners may fail the flying-pixel test too, so it can be less)."""
    depth = np.full((60, 80), 3.0)
    depth[:, 41:] = 1.0
    mixed = depth.copy()
    mixed[:, 40] = 2.0
    dropped = depth.copy()
    dropped[:, 40] = 0.0
    with_mixed, without = FreeSpace(0.1), FreeSpace(0.1)
    cfg = FreeSpaceConfig(pixel_step=1)
    with_mixed.carve_keyframe(keyframe(mixed), cfg)
    without.carve_keyframe(keyframe(dropped), cfg)
    assert 0 < len(with_mixed) <= len(without)
    assert without.contains(with_mixed.centres()).all()
    # carving the mixed column as if it were a surface would have freed voxels the image never saw free
    naive = FreeSpace(0.1)
    naive.carve_keyframe(keyframe(mixed), FreeSpaceConfig(pixel_step=1, edge_sigmas=1e9))
    assert not without.contains(naive.centres()).all()


def test_storage_round_trip_and_corrupt_records_are_refused():
    fs = FreeSpace(0.1)
    fs.carve_keyframe(keyframe(np.full((60, 80), 2.0)))
    back = FreeSpace.from_arrays(fs.to_arrays())
    assert len(back) == len(fs) and back.voxel_m == fs.voxel_m
    np.testing.assert_array_equal(back.masks, fs.masks)
    bad = fs.to_arrays()
    bad["block_keys"] = bad["block_keys"][::-1].copy()
    with pytest.raises(ValueError, match="not sorted"):
        FreeSpace.from_arrays(bad)
    with pytest.raises(ValueError, match="not a free-space record"):
        FreeSpace.from_arrays({"voxel_m": 0.1})
    with pytest.raises(ValueError, match="wrong type or shape"):
        FreeSpace.from_arrays({**fs.to_arrays(), "masks": np.zeros((1, 8))})


@pytest.mark.parametrize("bad", [{"voxel_m": 0.0}, {"max_range_m": math.nan}, {"min_range_m": 5.0},
                                 {"surface_margin_m": -0.1}, {"pixel_step": 0}])
def test_bad_config_names_its_field(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        FreeSpaceConfig(**bad)


def test_carving_the_benchmark_room_frees_most_of_it_and_no_voxel_centred_in_a_wall_or_the_box():
    """Seeding's benchmark room (6 x 5 x 3 m with a box, 1 cm depth noise), 24 keyframes on its loop, against
    the room's exact geometry."""
    from mapping.free_space import bench
    from mapping.seeding import _BENCH_BOX, _BENCH_ROOM, _bench_keyframe, _pinhole

    rng = np.random.default_rng(0)
    tof, rgb = SensorMount(_pinhole(224, 172, 100.0)), SensorMount(_pinhole(320, 240, 90.0))
    fs = FreeSpace(0.1)
    for i in range(24):
        fs.carve_keyframe(_bench_keyframe(i, 24, tof, rgb, rng))
    c = fs.centres()
    (lo, hi), (blo, bhi) = _BENCH_ROOM, _BENCH_BOX
    assert np.maximum(lo - c, c - hi).max() < 0  # every centre inside the room
    assert np.maximum(blo - c, c - bhi).max(axis=1).min() > 0  # none inside the box
    assert len(fs) * 0.1 ** 3 > 0.8 * np.prod(hi - lo)
    report = bench(n_frames=3)
    assert report["voxels"] > 0 and report["bytes"] == report["blocks"] * 72


def test_the_frontier_is_every_face_between_free_and_not_free_by_brute_force():
    fs = FreeSpace(0.1)
    rng = np.random.default_rng(5)
    pts = rng.uniform(-0.4, 0.4, (60, 3))
    fs.mark(pts)
    assert {tuple(v) for v in np.floor(fs.centres() / 0.1).astype(int)} == \
        {tuple(v) for v in np.floor(pts / 0.1).astype(int)}  # the record holds the marked voxels, no more
    expected = set()
    for v, axis, sign in _brute_faces(fs):
        centre = (np.array(v) + 0.5) * 0.1
        centre[axis] += sign * 0.05
        expected.add((tuple(np.round(centre, 6)), axis, sign))
    centres, normals = fs.frontier()
    got = {(tuple(np.round(c, 6)), int(np.argmax(np.abs(n))), int(np.sign(n[np.argmax(np.abs(n))])))
           for c, n in zip(centres, normals)}
    assert got == expected and len(centres) == len(expected)


def test_the_filter_holds_a_vehicle_inside_observed_free_space():
    """A 3 m cube of observed free space and a pilot pushing at 5 m/s^2 towards unknown space: the robot
    sphere stops inside the cube (the frontier as flat ellipsoids, the filter as it is)."""
    from filter import FilterConfig, SafetyFilter
    from mapping.free_space import frontier_ellipsoids

    fs = FreeSpace(0.1)
    g = np.arange(-1.45, 1.5, 0.1)
    fs.mark(np.stack(np.meshgrid(g, g, g - 1.5), axis=-1).reshape(-1, 3))
    emap = frontier_ellipsoids(fs)
    assert len(emap.means) == 6 * 30 * 30
    sf = SafetyFilter(emap, FilterConfig())
    p, v, dt = np.array([0.0, 0.0, -1.5]), np.zeros(3), 0.02
    worst = 0.0
    for _ in range(500):
        u = sf.filter(p, v, np.array([5.0, 2.0, 0.0])).u
        p, v = p + v * dt + 0.5 * u * dt * dt, v + u * dt
        worst = max(worst, p[0], p[1])
    assert worst <= 1.5 - 0.25  # the sphere (r = 0.25) never left the observed cube
    assert p[0] > 1.0  # and it got close: the frontier is where it stops, not far before


def _brute_faces(fs):
    """The frontier by brute force over a set of the free voxels (independent of the block bookkeeping)."""
    free = {tuple(v) for v in np.floor(fs.centres() / fs.voxel_m).astype(int)}
    out = set()
    for v in free:
        for axis in range(3):
            for sign in (1, -1):
                n = list(v)
                n[axis] += sign
                if tuple(n) not in free:
                    out.add((v, axis, sign))
    return out


def _faces(fs):
    centres, normals = fs.frontier()
    axis = np.argmax(np.abs(normals), axis=1)
    sign = np.sign(normals[np.arange(len(axis)), axis]).astype(int)
    owner = np.floor((centres - normals * fs.voxel_m / 2) / fs.voxel_m + 1e-6).astype(int)
    return {(tuple(o), int(a), int(s)) for o, a, s in zip(owner, axis, sign)}


def test_the_incremental_frontier_after_each_carve_equals_a_fresh_brute_force_one():
    """Carves that touch some blocks and their neighbours (across block edges, negative coordinates): the
    frontier kept block by block is the frontier of the whole record every time."""
    rng = np.random.default_rng(11)
    fs = FreeSpace(0.1)
    for i in range(6):
        origin = rng.uniform(-1.0, 1.0, 3)
        d = rng.normal(size=(40, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        fs.carve_rays(origin, d, np.zeros(40), rng.uniform(0.2, 1.5, 40))
        if i == 3:
            fs.mark_ball(origin, 0.35)
        got = _faces(fs)
        assert got == _brute_faces(fs) and len(fs.frontier()[0]) == len(got)
    again = FreeSpace.from_arrays(fs.to_arrays())  # recomputed whole
    assert _faces(again) == _faces(fs)


def test_ball_and_column_free_exactly_the_voxels_whose_centres_are_inside():
    fs = FreeSpace(0.1)
    fs.mark_ball([0.03, -0.02, -1.5], 0.5)
    c = fs.centres()
    assert np.linalg.norm(c - [0.03, -0.02, -1.5], axis=1).max() <= 0.5
    g = np.arange(-0.95, 1.0, 0.1)
    grid = np.stack(np.meshgrid(g, g, g - 1.5), axis=-1).reshape(-1, 3)
    inside = np.linalg.norm(grid - [0.03, -0.02, -1.5], axis=1) <= 0.5
    assert fs.contains(grid).tolist() == inside.tolist()
    col = FreeSpace(0.1)
    col.mark_column([1.0, 2.0, 0.0], 0.45, 3.0)
    c = col.centres()
    assert np.hypot(c[:, 0] - 1.0, c[:, 1] - 2.0).max() <= 0.45 and c[:, 2].min() >= -3.0 and c[:, 2].max() <= 0.0
    assert col.contains(np.array([[1.0, 2.0, -2.9], [1.3, 2.0, -0.05]])).all()
    assert not col.contains(np.array([[1.0, 2.0, 0.05], [1.0, 2.0, -3.05], [1.5, 2.0, -1.0]])).any()


def test_a_saved_record_loads_with_its_frontier_and_a_corrupt_one_is_a_clear_error(tmp_path):
    from mapping.free_space import load, record_path, save

    fs = FreeSpace(0.1)
    fs.carve_keyframe(keyframe(np.full((60, 80), 2.0)))
    path = str(tmp_path / "map.free.npz")
    save(fs, path)
    back = load(path)
    np.testing.assert_array_equal(back.masks, fs.masks)
    assert _faces(back) == _faces(fs)
    assert not list(tmp_path.glob("*.tmp*"))
    (tmp_path / "bad.npz").write_bytes(b"PK\x03\x04 not a zip archive at all")
    with pytest.raises(ValueError, match="bad.npz"):
        load(str(tmp_path / "bad.npz"))
    arrays = fs.to_arrays()
    arrays["masks"] = arrays["masks"][:-1]
    np.savez(tmp_path / "short.npz", **arrays)
    with pytest.raises(ValueError, match="short.npz.*wrong type or shape"):
        load(str(tmp_path / "short.npz"))
    with pytest.raises(FileNotFoundError):
        load(str(tmp_path / "none.npz"))
    assert record_path("/var/lib/safer-splat/map.ply") == "/var/lib/safer-splat/map.free.npz"
    assert record_path("scan.PLY") == "scan.free.npz" and record_path("scan") == "scan.free.npz"
