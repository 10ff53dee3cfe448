"""Simulated RGB and ToF sensors: depth against analytic ray distances, the extrinsic chain against
the ground truth (back-projected depth lies on the surfaces), and the TUM RGB-D recording."""
import math

import cv2
import numpy as np
import pytest

from sitl_tests.scenes import load_scene, scene_from_dict
from sitl_tests.sensors import (DEPTH_FACTOR, R_FORWARD_CAMERA, PinholeIntrinsics, SensorModel,
                                SensorRig, backproject_depth, default_rgb, default_tof,
                                read_tum, record_flight)

LEVEL = np.array([1.0, 0.0, 0.0, 0.0])


def _quat_rotate(q, v):
    """Rotate v (N,3) by one quaternion q (w,x,y,z): v' = q v q* (independent of the module)."""
    w, u = q[0], np.asarray(q[1:])
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def _quat_from_euler(yaw, pitch, roll):
    """Aerospace z-y-x (yaw, pitch, roll) in radians -> quaternion w,x,y,z body -> NED."""
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    return np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])


def _pixel_rays(k: PinholeIntrinsics):
    v, u = np.mgrid[0:k.height, 0:k.width]
    return np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u, float)], -1)


def _wall_scene(x_face):
    return scene_from_dict({"name": "w", "spawn": [0, 0, -1.5], "primitives": [
        {"type": "box", "centre": [x_face + 0.5, 0, -1.5], "size": [1.0, 40.0, 40.0],
         "colour": [0.8, 0.2, 0.2], "texture": {"kind": "checker", "size_m": 0.5}}]})


def test_default_tof_is_224x172_with_100_degree_fov():
    k = default_tof().intrinsics
    assert (k.width, k.height) == (224, 172)
    hfov = 2 * math.degrees(math.atan((k.width / 2) / k.fx))
    assert hfov == pytest.approx(100.0)
    assert default_tof().max_range_m == 4.0


def test_facing_a_wall_depth_is_the_wall_distance_in_every_pixel():
    rig = SensorRig(_wall_scene(2.0), tof=default_tof(noise_std_m=0.0))
    depth = rig.render_depth([0.0, 0.0, -1.5], LEVEL)
    assert depth.shape == (172, 224) and depth.dtype == np.float32
    np.testing.assert_allclose(depth, 2.0, atol=1e-6)  # z-depth, not range along the ray


def test_pixels_beyond_max_range_are_invalid_zero():
    rig = SensorRig(_wall_scene(3.5), tof=default_tof(noise_std_m=0.0))
    depth = rig.render_depth([0.0, 0.0, -1.5], LEVEL)
    ray_range = 3.5 * np.linalg.norm(_pixel_rays(rig.tof.intrinsics), axis=-1)
    expected_valid = ray_range <= 4.0
    assert 0 < expected_valid.sum() < expected_valid.size
    np.testing.assert_array_equal(depth > 0, expected_valid)
    np.testing.assert_allclose(depth[expected_valid], 3.5, atol=1e-6)
    far = SensorRig(_wall_scene(5.0), tof=default_tof(noise_std_m=0.0))
    assert np.all(far.render_depth([0.0, 0.0, -1.5], LEVEL) == 0)


def test_pitched_down_over_ground_depth_matches_analytic_ray_distance():
    scene = scene_from_dict({"name": "g", "spawn": [0, 0, -1.5], "primitives": [
        {"type": "ground", "z": 0.0, "colour": [0.5, 0.5, 0.5]}]})
    rig = SensorRig(scene, tof=default_tof(noise_std_m=0.0))
    h, pitch = 1.2, math.radians(-35.0)  # nose down
    q = _quat_from_euler(0.3, pitch, 0.0)
    depth = rig.render_depth([1.0, 2.0, -h], q)
    rays_cam = _pixel_rays(rig.tof.intrinsics).reshape(-1, 3)
    rays_body = rays_cam @ R_FORWARD_CAMERA  # R^T applied to row vectors
    rays_ned = _quat_rotate(q, rays_body)
    # ground z = 0: o_z + s * r_z = 0 with r = rays_cam scaled to z_cam = 1, so s is the z-depth
    s = np.where(rays_ned[:, 2] > 0, h / np.where(rays_ned[:, 2] > 0, rays_ned[:, 2], 1), np.inf)
    ray_range = s * np.linalg.norm(rays_cam, axis=1)
    expected = np.where(ray_range <= 4.0, s, 0.0).reshape(depth.shape)
    assert (expected > 0).mean() > 0.3
    np.testing.assert_allclose(depth, expected, atol=2e-6)


@pytest.mark.parametrize("yaw_pitch_roll_deg", [(0, 0, 0), (40, -20, 10), (-130, 15, -25)])
def test_backprojected_depth_lies_on_the_true_surfaces(yaw_pitch_roll_deg):
    scene = load_scene("room")
    tilt = math.radians(15.0)  # camera pitched down 15 deg about the camera x axis
    R_tilt = np.array([[1, 0, 0], [0, math.cos(tilt), -math.sin(tilt)],
                       [0, math.sin(tilt), math.cos(tilt)]])
    tof = SensorModel(default_tof().intrinsics, R_body_to_cam=R_tilt @ R_FORWARD_CAMERA,
                      t_cam_in_body_m=np.array([0.12, 0.03, -0.05]), noise_std_m=0.0)
    rig = SensorRig(scene, tof=tof)
    q = _quat_from_euler(*np.radians(yaw_pitch_roll_deg))
    p = np.array([-1.5, 0.4, -1.3])
    depth = rig.render_depth(p, q)
    valid = depth > 0
    assert valid.mean() > 0.5
    # independent chain: pixel -> camera -> body (R^T, + t) -> NED (q v q*, + p)
    x_cam = _pixel_rays(tof.intrinsics)[valid] * depth[valid][:, None]
    x_body = x_cam @ tof.R_body_to_cam + tof.t_cam_in_body_m
    x_ned = p + _quat_rotate(q, x_body)
    np.testing.assert_allclose(scene.signed_distance(x_ned), 0.0, atol=2e-5)
    np.testing.assert_allclose(backproject_depth(depth, tof, p, q), x_ned, atol=1e-9)
    if yaw_pitch_roll_deg != (0, 0, 0):
        # the test can tell conventions apart: an x,y,z,w reading of the quaternion is far off
        wrong = p + _quat_rotate(np.r_[q[1:], q[0]], x_body)
        assert np.abs(scene.signed_distance(wrong)).mean() > 0.05


def test_depth_noise_has_the_configured_sigma():
    rig = SensorRig(_wall_scene(2.0), tof=default_tof(noise_std_m=0.01), seed=4)
    depth = rig.render_depth([0.0, 0.0, -1.5], LEVEL)
    err = depth[depth > 0] - 2.0
    assert abs(err.mean()) < 0.001
    assert err.std() == pytest.approx(0.01, rel=0.05)


def test_rgb_shows_the_primitive_colour_texture_and_sky():
    scene = load_scene("gate")
    rig = SensorRig(scene)
    rgb = rig.render_rgb(scene.spawn_ned, LEVEL)
    k = default_rgb().intrinsics
    assert rgb.shape == (k.height, k.width, 3) and rgb.dtype == np.uint8
    # through the gate the camera sees sky (the background colour) at the image centre
    centre = rgb[k.height // 2, k.width // 2].astype(float) / 255
    np.testing.assert_allclose(centre, [0.62, 0.72, 0.85], atol=0.01)
    # the wall's checker gives at least two distinct shades on the wall
    wall_row = rgb[k.height // 2, 40:100]
    assert len({tuple(p) for p in wall_row}) >= 2
    # the ground (bottom rows) is darker than the sky and grey-brown, not blue
    bottom = rgb[-5:].reshape(-1, 3).astype(float)
    assert bottom[:, 2].mean() < 0.62 * 255


def test_rgb_colour_follows_the_hit_primitive():
    rig = SensorRig(_wall_scene(2.0))
    rgb = rig.render_rgb([0.0, 0.0, -1.5], LEVEL).astype(int)
    assert np.all(rgb[..., 0] > rgb[..., 1]) and np.all(rgb[..., 0] > rgb[..., 2])  # red wall


def test_tum_recording_round_trip(tmp_path):
    scene = load_scene("pillars")
    rig = SensorRig(scene, tof=default_tof(noise_std_m=0.0))
    times = [0.0, 0.1, 0.2]
    positions = [scene.spawn_ned + [0.3 * i, 0.05 * i, -0.02 * i] for i in range(3)]
    quats = [_quat_from_euler(0.1 * i, -0.05 * i, 0.02 * i) for i in range(3)]
    root = record_flight(rig, tmp_path / "flight", times, positions, quats)
    for name in ("rgb.txt", "depth.txt", "groundtruth.txt", "intrinsics.yaml"):
        assert (root / name).exists()
    assert len(list((root / "rgb").glob("*.png"))) == 3
    raw = cv2.imread(str(next((root / "depth").glob("*.png"))), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (172, 224)
    # groundtruth lines are 't tx ty tz qx qy qz qw'
    gt = [ln.split() for ln in open(root / "groundtruth.txt") if not ln.startswith("#")]
    np.testing.assert_allclose(np.array(gt[2][4:], float), np.r_[quats[2][1:], quats[2][0]],
                               atol=1e-9)
    frames, meta = read_tum(root)
    assert [f.t_s for f in frames] == times
    assert meta["depth_factor"] == DEPTH_FACTOR
    for f, p, q in zip(frames, positions, quats):
        rgb, depth = rig.render(p, q)
        np.testing.assert_array_equal(f.rgb, rgb)
        np.testing.assert_allclose(f.depth_m, depth, atol=0.5 / DEPTH_FACTOR + 1e-7)
        assert np.array_equal(f.depth_m > 0, depth > 0)
        np.testing.assert_allclose(f.position_ned, p, atol=1e-9)
        np.testing.assert_allclose(f.quat_wxyz, q, atol=1e-9)
    assert meta["tof_model"].intrinsics == rig.tof.intrinsics
    np.testing.assert_array_equal(meta["rgb_model"].R_body_to_cam, rig.rgb.R_body_to_cam)
