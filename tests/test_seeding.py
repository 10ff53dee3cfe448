"""mapping.seeding: Gaussians from ToF depth land on the surfaces the sensor saw, in the right frame."""

import dataclasses
import math

import numpy as np
import pytest

from filter import EllipsoidSet
from filter.ellipsoids import quat_to_matrix
from mapping.camera import Intrinsics, Keyframe, SensorMount
from mapping.gaussians import Gaussians
from mapping.seeding import (Seeder, SeedingConfig, _smallest_eigen, bench, consistent_pixels,
                             matrix_to_quat_wxyz, quat_wxyz_to_matrices, seed_keyframe)
from sitl_tests.flights import keyframe_from_rig, quat_from_euler_wxyz, tilted_mount_rotation
from sitl_tests.scenes import scene_from_dict
from sitl_tests.sensors import SensorModel, SensorRig, default_rgb, default_tof

NOISE_M = 0.01
LEVEL = np.array([1.0, 0.0, 0.0, 0.0])


def _tilted_wall_scene():
    """One wall, yawed 25 deg, front face through (2.9, 0.5, .) with normal (-cos 25, -sin 25, 0)."""
    return scene_from_dict({"name": "tilted wall", "spawn": [0, 0, -1.5], "primitives": [
        {"type": "box", "centre": [3.0, 0.5, -1.5], "size": [0.2, 10.0, 8.0], "yaw_deg": 25.0,
         "colour": [0.7, 0.6, 0.5], "texture": "checker"}]})


WALL_NORMAL = np.array([-math.cos(math.radians(25)), -math.sin(math.radians(25)), 0.0])


def _offset_rig(scene, noise=NOISE_M, seed=1):
    """ToF 10 cm ahead, 5 cm left, 3 cm down of the body origin, tilted down 15 deg, yawed 10 deg
    left and rolled 20 deg about its optical axis: a mount no identity or transpose can pass for."""
    roll = math.radians(20.0)
    about_axis = np.array([[math.cos(roll), -math.sin(roll), 0], [math.sin(roll), math.cos(roll), 0], [0, 0, 1]])
    R = about_axis @ tilted_mount_rotation(15.0, -10.0)
    tof = default_tof(noise)
    tof = SensorModel(tof.intrinsics, R, np.array([0.10, -0.05, 0.03]), tof.max_range_m, tof.min_range_m, noise)
    return SensorRig(scene, rgb=default_rgb(), tof=tof, seed=seed)


BODY_P = np.array([0.4, 0.3, -1.2])
BODY_Q = quat_from_euler_wxyz(math.radians(6.0), math.radians(-12.0), math.radians(20.0))


def _normals(g: Gaussians) -> np.ndarray:
    return quat_to_matrix(g.unit_quats())[:, :, 2]


@pytest.fixture(scope="module")
def wall_keyframe():
    rig = _offset_rig(_tilted_wall_scene())
    return keyframe_from_rig(rig, 0.0, BODY_P, BODY_Q)


@pytest.fixture(scope="module")
def wall_seeds(wall_keyframe):
    return Seeder().seed(wall_keyframe)


# --------------------------------------------------------------------------------------------
# geometry and frames
# --------------------------------------------------------------------------------------------

def test_plane_seen_by_tof_gives_gaussians_within_noise_of_the_plane(wall_keyframe, wall_seeds):
    scene = _tilted_wall_scene()
    g = wall_seeds.new
    assert len(g) > 3000
    d = scene.signed_distance(g.means)
    assert np.all(np.abs(d) <= 3 * NOISE_M), f"worst {np.abs(d).max():.3f} m off the plane"
    assert np.median(np.abs(d)) <= 0.5 * NOISE_M  # voxel means average the noise down


def test_seeded_normals_and_flat_axis_are_along_the_plane_normal(wall_seeds):
    g = wall_seeds.new
    n = _normals(g)  # third column of the rotation read as w, x, y, z
    cos = n @ WALL_NORMAL
    assert np.all(cos > 0), "normals face the sensor, which is in front of the wall"
    angle = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    assert np.median(angle) < 5.0 and np.percentile(angle, 99) < 20.0
    semi = g.semi_axes()
    assert np.all(np.argmin(semi, axis=1) == 2)
    np.testing.assert_allclose(semi[:, 2], SeedingConfig().normal_semi_axis_m)
    assert np.all(semi[:, :2] >= 2 * semi[:, 2:])


def test_the_plane_test_catches_transposed_rotations_and_xyzw_quaternions(wall_keyframe):
    """The same keyframe with each classic mistake puts the Gaussians off the plane, so the test
    above would fail on any of them."""
    scene = _tilted_wall_scene()
    kf = wall_keyframe
    q_conj = BODY_Q * np.array([1, -1, -1, -1])          # transposed body rotation
    q_xyzw = np.roll(BODY_Q, -1)                          # x, y, z, w read as w, x, y, z
    mount = kf.depth_mount
    transposed_mount = SensorMount(mount.intrinsics, mount.R_body_to_cam.T, mount.t_cam_in_body_m)
    wrong = [Keyframe(kf.t_s, kf.p_ned, q_conj, kf.rgb, kf.rgb_mount, kf.depth_m, mount),
             Keyframe(kf.t_s, kf.p_ned, q_xyzw, kf.rgb, kf.rgb_mount, kf.depth_m, mount),
             Keyframe(kf.t_s, kf.p_ned, kf.q_body_to_ned_wxyz, kf.rgb, kf.rgb_mount, kf.depth_m, transposed_mount)]
    for bad in wrong:
        g = seed_keyframe(bad)
        off = np.abs(scene.signed_distance(g.means)) > 3 * NOISE_M
        assert off.mean() > 0.5


def test_the_normal_test_catches_a_quaternion_written_as_xyzw(wall_seeds):
    g = wall_seeds.new
    as_xyzw = Gaussians(g.means, g.log_scales, np.roll(g.quats_wxyz, 1, axis=1), g.opacity_logits, g.f_dc, g.f_rest)
    cos = np.abs(_normals(as_xyzw) @ WALL_NORMAL)
    assert np.mean(cos > math.cos(math.radians(20))) < 0.5


def test_seeded_ellipsoids_cover_the_observed_plane(wall_keyframe, wall_seeds):
    from sitl_tests.map_quality import evaluate, observed_samples
    rig = _offset_rig(_tilted_wall_scene())
    samples = observed_samples(rig.scene, rig.tof, [BODY_P], [BODY_Q], stride_px=2)
    q = evaluate(rig.scene, wall_seeds.new, samples, tolerance_m=0.01)
    assert q.completeness >= 0.99 and q.n_floaters == 0, str(q)


def test_output_is_a_valid_map(wall_seeds):
    g = wall_seeds.new
    np.testing.assert_allclose(np.linalg.norm(g.quats_wxyz, axis=1), 1.0, atol=1e-12)
    assert np.all(g.quats_wxyz[:, 0] >= 0)
    assert np.all(np.isfinite(g.means)) and np.all(np.isfinite(g.log_scales)) and np.all(np.isfinite(g.f_dc))
    np.testing.assert_allclose(g.opacities(), SeedingConfig().opacity)
    ell = EllipsoidSet(g.means, g.quats_wxyz, g.semi_axes(), g.opacities())
    assert ell.n_dropped == 0 and len(ell) == len(g)
    s = wall_seeds.stats
    assert s.n_new == len(g) and s.n_pixels == 224 * 172 and s.n_voxels >= s.n_new


# --------------------------------------------------------------------------------------------
# colour
# --------------------------------------------------------------------------------------------

def _flat_keyframe(depth, rgb=None, rgb_mount=None, tof_k=None, p=np.zeros(3), q=LEVEL):
    tof_k = tof_k or Intrinsics(100.0, 100.0, 79.5, 59.5, 160, 120)
    rgb_mount = rgb_mount or SensorMount(Intrinsics(100.0, 100.0, 79.5, 59.5, 160, 120))
    if rgb is None:
        rgb = np.full((rgb_mount.intrinsics.height, rgb_mount.intrinsics.width, 3), 128, np.uint8)
    return Keyframe(0.0, np.asarray(p, float), np.asarray(q, float), rgb, rgb_mount, depth, SensorMount(tof_k))


def test_colour_is_sampled_where_the_gaussian_projects_into_the_rgb_camera():
    """A wall 2 m ahead; the RGB camera (offset 0.1 m to the right, narrower) sees red on its left
    half and blue on its right; what it cannot see is neutral grey."""
    k_rgb = Intrinsics(120.0, 120.0, 63.5, 47.5, 128, 96)
    rgb = np.zeros((96, 128, 3), np.uint8)
    rgb[:, :64] = (200, 30, 20)
    rgb[:, 64:] = (20, 40, 210)
    mount = SensorMount(k_rgb, t_cam_in_body_m=np.array([0.0, 0.1, 0.0]))
    kf = _flat_keyframe(np.full((120, 160), 2.0, np.float32), rgb, mount)
    g = seed_keyframe(kf)
    x_cam = kf.rgb_camera.world_to_cam(g.means)
    u = k_rgb.fx * x_cam[:, 0] / x_cam[:, 2] + k_rgb.cx
    v = k_rgb.fy * x_cam[:, 1] / x_cam[:, 2] + k_rgb.cy
    inside_v = (v >= 0) & (v <= 95)
    red, blue = inside_v & (u >= 0) & (u < 62.5), inside_v & (u > 64.5) & (u <= 127)
    outside = (u < -1) | (u > 128) | (v < -1) | (v > 96)
    assert red.sum() > 100 and blue.sum() > 100 and outside.sum() > 100
    np.testing.assert_allclose(g.colours()[red], np.tile([200, 30, 20], (red.sum(), 1)) / 255, atol=1e-4)
    np.testing.assert_allclose(g.colours()[blue], np.tile([20, 40, 210], (blue.sum(), 1)) / 255, atol=1e-4)
    np.testing.assert_allclose(g.colours()[outside], 0.5, atol=1e-4)


def test_a_surface_of_known_colour_gets_its_rendered_colour():
    scene = scene_from_dict({"name": "green wall", "spawn": [0, 0, -1.5], "primitives": [
        {"type": "box", "centre": [3.1, 0.0, -1.5], "size": [0.2, 10.0, 8.0], "colour": [0.2, 0.7, 0.3]}]})
    rig = SensorRig(scene, tof=default_tof(0.0))
    kf = keyframe_from_rig(rig, 0.0, [0.0, 0.0, -1.5], LEVEL)
    c = seed_keyframe(kf).colours()
    # Lambert shading scales the albedo; the hue is the surface's
    chroma = c / c.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(np.median(chroma, axis=0), np.array([0.2, 0.7, 0.3]) / 1.2, atol=0.01)


# --------------------------------------------------------------------------------------------
# what the map already explains
# --------------------------------------------------------------------------------------------

def test_reseeding_the_same_view_adds_almost_nothing_and_a_new_surface_adds_gaussians():
    scene = scene_from_dict({"name": "wall", "spawn": [0, 0, -1.5], "primitives": [
        {"type": "ground", "z": 0.0, "colour": [0.4, 0.4, 0.4]},
        {"type": "box", "centre": [3.1, 0.0, -1.5], "size": [0.2, 6.0, 3.0], "colour": [0.7, 0.7, 0.6]}]})
    rig = _offset_rig(scene, seed=2)
    seeder = Seeder()
    p, q_wall = np.array([0.5, 0.0, -1.5]), LEVEL
    first = seeder.seed(keyframe_from_rig(rig, 0.0, p, q_wall)).new
    same = keyframe_from_rig(rig, 0.1, p, q_wall)  # same pose, fresh noise
    again = seeder.seed(same, first)
    assert again.stats.n_new <= 0.02 * len(first), again.stats
    both = Gaussians.concatenate([first, again.new])
    assert seeder.seed(same, both).stats.n_new == 0  # the very same frame again: nothing
    behind = seeder.seed(keyframe_from_rig(rig, 0.2, p, quat_from_euler_wxyz(0.0, math.radians(-30), math.pi)), both)
    assert behind.stats.n_new > 0.5 * behind.stats.n_voxels  # the ground behind was never seen


def test_transparent_gaussians_explain_nothing(wall_keyframe, wall_seeds):
    g = wall_seeds.new
    ghost = Gaussians(g.means, g.log_scales, g.quats_wxyz, np.full(len(g), -10.0), g.f_dc, g.f_rest)
    assert len(seed_keyframe(wall_keyframe, ghost)) == len(g)


def test_a_corrupt_existing_map_neither_crashes_nor_hides_the_surface(wall_keyframe, wall_seeds):
    g = wall_seeds.new
    n = len(g)
    bad_scales = g.log_scales.copy()
    bad_scales[: n // 3] = np.inf           # infinitely large: would "explain" everything
    bad_scales[n // 3: n // 2] = np.nan
    quats = g.quats_wxyz.copy()
    quats[n // 2:] = 0.0                    # no rotation at all
    corrupt = Gaussians(g.means, bad_scales, quats, g.opacity_logits, g.f_dc, g.f_rest)
    new = seed_keyframe(wall_keyframe, corrupt)
    np.testing.assert_allclose(new.means, g.means)
    nan_means = Gaussians(np.full_like(g.means, np.nan), g.log_scales, g.quats_wxyz, g.opacity_logits, g.f_dc, g.f_rest)
    assert len(seed_keyframe(wall_keyframe, nan_means)) == n


def test_a_map_far_away_changes_nothing(wall_keyframe, wall_seeds):
    g = wall_seeds.new
    far = Gaussians(g.means + 100.0, g.log_scales, g.quats_wxyz, g.opacity_logits, g.f_dc, g.f_rest)
    new = seed_keyframe(wall_keyframe, far)
    np.testing.assert_allclose(new.means, g.means)


# --------------------------------------------------------------------------------------------
# flying pixels
# --------------------------------------------------------------------------------------------

def _step_depth(rng, fg=1.5, bg=3.0, mixed=True, noise=NOISE_M):
    """Foreground plane (left of column 80), background plane (right), a column of mixed pixels."""
    z = np.full((120, 160), bg)
    z[:, :80] = fg
    if mixed:
        z[:, 80] = rng.uniform(fg + 0.25 * (bg - fg), bg - 0.25 * (bg - fg), size=120)
    return (z + rng.normal(0, noise, z.shape)).astype(np.float32)


def _off_both_planes(g, fg=1.5, bg=3.0, far_m=0.10):
    x = g.means[:, 0]  # level forward camera at the origin: camera z = NED x
    return (np.abs(x - fg) > far_m) & (np.abs(x - bg) > far_m)


def test_flying_pixels_at_a_depth_step_are_rejected():
    rng = np.random.default_rng(4)
    kf = _flat_keyframe(_step_depth(rng))
    on = Seeder().seed(kf)
    off = Seeder(SeedingConfig(reject_flying_pixels=False)).seed(kf)
    assert _off_both_planes(off.new).sum() >= 20  # without the test: a line of floaters
    assert _off_both_planes(on.new).sum() == 0
    assert on.stats.n_flying >= 120


def test_flying_pixel_test_keeps_planes_thin_poles_and_grazing_surfaces():
    rng = np.random.default_rng(5)
    z = _step_depth(rng, mixed=False)
    ok = consistent_pixels(z.astype(float), np.full(z.shape, NOISE_M), 3.0)
    assert ok[:, 3:77].mean() > 0.99 and ok[:, 84:157].mean() > 0.99
    # a pole one pixel wide in front of the background
    pole = np.full((120, 160), 3.0) + rng.normal(0, NOISE_M, (120, 160))
    pole[:, 60] = 1.0 + rng.normal(0, NOISE_M, 120)
    ok = consistent_pixels(pole, np.full(pole.shape, NOISE_M), 3.0)
    assert ok[:, 60].mean() > 0.95
    g = seed_keyframe(_flat_keyframe(pole.astype(np.float32)))
    assert np.sum(np.abs(g.means[:, 0] - 1.0) < 0.03) >= 20
    # a floor seen from 0.5 m up, out to 85 deg incidence
    scene = scene_from_dict({"name": "floor", "spawn": [0, 0, -0.5], "primitives": [
        {"type": "ground", "z": 0.0, "colour": [0.5, 0.5, 0.5]}]})
    rig = SensorRig(scene, tof=default_tof(NOISE_M), seed=3)
    res = Seeder().seed(keyframe_from_rig(rig, 0.0, [0, 0, -0.5], LEVEL))
    valid = res.stats.n_pixels - res.stats.n_invalid
    assert res.stats.n_flying < 0.02 * valid
    assert np.all(np.abs(res.new.means[:, 2]) <= 3 * NOISE_M)


# --------------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------------

def _plane(value=2.0):
    return np.full((120, 160), value, np.float32)


def test_nan_inf_and_negative_depths_are_invalid_pixels_not_points():
    rng = np.random.default_rng(6)
    z = _plane() + rng.normal(0, NOISE_M, (120, 160)).astype(np.float32)
    bad = rng.random(z.shape) < 0.05
    dirty = z.copy()
    dirty[bad] = rng.choice(np.array([np.nan, np.inf, -np.inf, -1.0, 0.0], np.float32), size=bad.sum())
    clean = z.copy()
    clean[bad] = 0.0
    a, b = Seeder().seed(_flat_keyframe(dirty)), Seeder().seed(_flat_keyframe(clean))
    assert np.all(np.isfinite(a.new.means))
    np.testing.assert_array_equal(a.new.means, b.new.means)
    assert a.stats.n_invalid == bad.sum()


@pytest.mark.parametrize("fill", [0.0, np.nan, -1.0, np.inf])
def test_an_all_invalid_frame_seeds_nothing(fill):
    res = Seeder().seed(_flat_keyframe(np.full((120, 160), fill, np.float32)))
    assert len(res.new) == 0 and res.stats.n_points == 0


def test_out_of_range_depth_is_ignored_and_a_single_pixel_is_an_outlier():
    far = _plane(9.0)
    far[:, :40] = 0.05  # closer than min_range_m
    res = Seeder().seed(_flat_keyframe(far))
    assert len(res.new) == 0 and res.stats.n_out_of_range == far.size
    speck = np.zeros((120, 160), np.float32)
    speck[60, 80] = 2.0
    res = Seeder().seed(_flat_keyframe(speck))
    assert len(res.new) == 0 and res.stats.n_isolated == 1


def test_the_cap_keeps_the_nearest_new_gaussians():
    z = _plane(3.0)
    z[:, :80] = 1.0
    res = Seeder(SeedingConfig(max_new_per_frame=300)).seed(_flat_keyframe(z))
    assert len(res.new) == 300 and res.stats.n_capped > 0
    assert np.all(np.abs(res.new.means[:, 0] - 1.0) < 0.05)


def test_mismatched_images_and_bad_poses_raise_clear_errors():
    k = Intrinsics(100.0, 100.0, 79.5, 59.5, 160, 120)
    good = _flat_keyframe(_plane())
    cases = [
        (Keyframe(0.0, np.zeros(3), LEVEL, good.rgb, good.rgb_mount, np.zeros((100, 160), np.float32),
                  SensorMount(k)), "depth image"),
        (Keyframe(0.0, np.zeros(3), LEVEL, np.zeros((10, 10, 3), np.uint8), good.rgb_mount, _plane(),
                  SensorMount(k)), "RGB image"),
        (Keyframe(0.0, np.zeros(3), LEVEL, good.rgb, good.rgb_mount, np.full((120, 160), 2000, np.uint16),
                  SensorMount(k)), "float"),
        (Keyframe(0.0, np.array([np.nan, 0, 0]), LEVEL, good.rgb, good.rgb_mount, _plane(), SensorMount(k)),
         "p_ned"),
        (Keyframe(0.0, np.zeros(3), np.zeros(4), good.rgb, good.rgb_mount, _plane(), SensorMount(k)),
         "q_body_to_ned"),
        (Keyframe(0.0, np.zeros(3), LEVEL, good.rgb, good.rgb_mount, _plane(),
                  SensorMount(k, R_body_to_cam=2 * np.eye(3))), "R_body_to_cam"),
        (Keyframe(0.0, np.zeros(3), LEVEL, good.rgb, good.rgb_mount, _plane(),
                  SensorMount(Intrinsics(-100.0, 100.0, 79.5, 59.5, 160, 120))), "fx"),
    ]
    for kf, what in cases:
        with pytest.raises(ValueError, match=what):
            Seeder().seed(kf)


def test_a_keyframe_without_rgb_gets_neutral_colours():
    kf = _flat_keyframe(_plane())
    kf = Keyframe(kf.t_s, kf.p_ned, kf.q_body_to_ned_wxyz, None, kf.rgb_mount, kf.depth_m, kf.depth_mount)
    np.testing.assert_allclose(seed_keyframe(kf).colours(), 0.5, atol=1e-6)


def _depth_only(kf: Keyframe) -> Keyframe:
    return Keyframe(kf.t_s, kf.p_ned, kf.q_body_to_ned_wxyz, None, None, kf.depth_m, kf.depth_mount)


def test_a_depth_only_keyframe_seeds_the_same_geometry_as_with_its_image_only_grey(wall_keyframe, wall_seeds):
    """The checkered wall seen through the offset ToF, once with its camera image and once without."""
    grey = Seeder().seed(_depth_only(wall_keyframe))
    assert dataclasses.asdict(grey.stats) | {"elapsed_s": 0} == dataclasses.asdict(wall_seeds.stats) | {"elapsed_s": 0}
    a, b = wall_seeds.new, grey.new
    for name in ("means", "log_scales", "quats_wxyz", "opacity_logits"):
        np.testing.assert_array_equal(getattr(b, name), getattr(a, name), err_msg=name)
    np.testing.assert_array_equal(b.colours(), np.full((len(b), 3), 0.5))  # SeedingConfig.neutral_rgb
    assert np.ptp(a.colours()) > 0.2  # with the image: the checker's colours


def test_a_depth_only_keyframe_is_explained_by_the_map_as_its_image_would_be(wall_keyframe):
    rig = _offset_rig(_tilted_wall_scene(), seed=3)
    moved = keyframe_from_rig(rig, 0.5, BODY_P + [0.3, -0.4, 0.0], quat_from_euler_wxyz(0.0, 0.0, math.radians(35.0)))
    seeder = Seeder()
    existing = seeder.seed(wall_keyframe).new
    with_rgb, grey = seeder.seed(moved, existing), seeder.seed(_depth_only(moved), existing)
    assert 0 < grey.stats.n_new < grey.stats.n_voxels and grey.stats.n_explained > 0
    assert grey.stats.n_new == with_rgb.stats.n_new and grey.stats.n_explained == with_rgb.stats.n_explained
    np.testing.assert_array_equal(grey.new.means, with_rgb.new.means)


def test_an_rgb_image_without_its_mount_is_refused():
    kf = _flat_keyframe(_plane())
    bad = Keyframe(kf.t_s, kf.p_ned, kf.q_body_to_ned_wxyz, kf.rgb, None, kf.depth_m, kf.depth_mount)
    with pytest.raises(ValueError, match="rgb_mount"):
        Seeder().seed(bad)


@pytest.mark.parametrize("kw, key", [
    ({"voxel_m": 0.0}, "voxel_m"),
    ({"voxel_m": float("nan")}, "voxel_m"),
    ({"min_range_m": 3.0, "max_range_m": 2.0}, "min_range_m"),
    ({"opacity": 1.0}, "opacity"),
    ({"depth_noise_m": -0.01}, "depth_noise_m"),
    ({"max_neighbours": 0}, "max_neighbours"),
    ({"spacing_neighbour": 9}, "spacing_neighbour"),
    ({"min_tangential_m": 0.2}, "min_tangential_m"),
    ({"neutral_rgb": (0.5, 0.5)}, "neutral_rgb"),
    ({"reject_flying_pixels": "yes"}, "reject_flying_pixels"),
    ({"max_new_per_frame": 2.5}, "max_new_per_frame"),
    ({"voxel_m": 0.1}, "neighbour_radius_m"),
])
def test_bad_config_names_the_field(kw, key):
    with pytest.raises(ValueError, match=key):
        SeedingConfig(**kw)


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------

def test_matrix_to_quaternion_round_trips_including_half_turns():
    rng = np.random.default_rng(7)
    q = rng.normal(size=(500, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    half_turns = np.array([[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 1, 1, 0] / np.sqrt(2)])
    q = np.concatenate([q, half_turns, [[1, 0, 0, 0]]])
    R = quat_wxyz_to_matrices(q)
    np.testing.assert_allclose(quat_to_matrix(q), R, atol=1e-12)
    back = matrix_to_quat_wxyz(R)
    np.testing.assert_allclose(quat_wxyz_to_matrices(back), R, atol=1e-12)
    np.testing.assert_allclose(np.abs(np.sum(back * q, axis=1)), 1.0, atol=1e-12)


def test_closed_form_smallest_eigenvector_matches_eigh():
    rng = np.random.default_rng(8)
    a = rng.normal(size=(400, 3, 5)) * np.array([1.0, 0.3, 0.01])[None, :, None]
    rot = quat_wxyz_to_matrices(rng.normal(size=(400, 4)) / 2)
    rot /= np.cbrt(np.linalg.det(rot))[:, None, None]
    cov = rot @ (a @ a.transpose(0, 2, 1)) @ rot.transpose(0, 2, 1)
    line = np.outer([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])[None]
    cov = np.concatenate([cov, line, np.eye(3)[None], np.zeros((1, 3, 3))])
    lam, vec = _smallest_eigen(cov)
    ev, evec = np.linalg.eigh(cov)
    np.testing.assert_allclose(lam, ev[:, 0], atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(vec, axis=1), 1.0, atol=1e-9)
    residual = np.linalg.norm(np.einsum("nij,nj->ni", cov, vec) - lam[:, None] * vec, axis=1)
    assert np.all(residual <= 1e-7 * np.maximum(1.0, ev[:, 2]))


def test_bench_reports_one_row_per_map_size():
    rows = bench(map_sizes=(0, 2000), n_frames=1, warmup_frames=2)
    assert [r["map_size"] for r in rows] == [0, 2000]
    assert all(r["median_ms"] > 0 and r["mean_new"] >= 0 for r in rows)
