"""mapping.camera: the posed pinhole model agrees with the simulator's independent back-projection."""

import numpy as np
import pytest

from mapping.camera import Camera, Intrinsics, SensorMount, quat_wxyz_to_matrix
from sitl_tests.sensors import SensorModel, PinholeIntrinsics, backproject_depth


def _random_quat(rng):
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def test_backprojection_matches_simulator_with_offset_mount():
    rng = np.random.default_rng(3)
    k = PinholeIntrinsics(50.0, 55.0, 15.5, 11.0, 32, 24)
    R_mount = quat_wxyz_to_matrix(_random_quat(rng))
    t_mount = np.array([0.1, -0.05, 0.02])
    sim = SensorModel(k, R_mount, t_mount)
    mount = SensorMount(Intrinsics(k.fx, k.fy, k.cx, k.cy, k.width, k.height), R_mount, t_mount)
    depth = rng.uniform(0.5, 3.0, size=(24, 32)).astype(np.float32)
    depth[3, 4] = 0.0
    p, q = np.array([1.0, -2.0, -1.5]), _random_quat(rng)
    cam = Camera.from_body_pose(mount, p, q)
    pts, idx = cam.backproject(depth)
    np.testing.assert_allclose(pts, backproject_depth(depth, sim, p, q), atol=1e-9)
    assert idx.size == depth.size - 1
    # and projecting back lands on the pixel centres at the stored depth
    x_cam = cam.world_to_cam(pts)
    u = k.fx * x_cam[:, 0] / x_cam[:, 2] + k.cx
    v = k.fy * x_cam[:, 1] / x_cam[:, 2] + k.cy
    np.testing.assert_allclose(u, idx % 32, atol=1e-9)
    np.testing.assert_allclose(v, idx // 32, atol=1e-9)
    np.testing.assert_allclose(x_cam[:, 2], depth.reshape(-1)[idx], rtol=1e-6)


def test_forward_camera_looks_along_body_x_and_centre_is_mount_position():
    mount = SensorMount(Intrinsics(10, 10, 4.5, 4.5, 10, 10), t_cam_in_body_m=np.array([0.2, 0, 0]))
    yaw90 = np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])  # body x -> NED east
    cam = Camera.from_body_pose(mount, np.zeros(3), yaw90)
    np.testing.assert_allclose(cam.centre_ned, [0, 0.2, 0], atol=1e-12)
    np.testing.assert_allclose(cam.world_to_cam(np.array([[0, 5.2, 0]])), [[0, 0, 5]], atol=1e-12)


@pytest.mark.parametrize("factor", [0.5, 0.25])
def test_scaled_intrinsics_keep_pixel_footprints(factor):
    k = Intrinsics(100.0, 100.0, 79.5, 59.5, 160, 120)
    s = k.scaled(factor)
    assert (s.width, s.height) == (160 * factor, 120 * factor)
    # the centre of the image stays on the optical axis
    assert s.cx == pytest.approx((s.width - 1) / 2) and s.cy == pytest.approx((s.height - 1) / 2)
