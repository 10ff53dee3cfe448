"""mapping.view_pose: the pose correction of a training view, against independent references
(scipy's rotations, the explicitly moved camera, finite differences) and in a refinement that has
to find a perturbed keyframe pose again."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from mapping.camera import Camera, Intrinsics
from mapping.gaussians import Gaussians
from mapping.losses import view_loss
from mapping.rasterize import rasterize
from mapping.refine import RefineConfig, Refiner, TrainingView
from mapping.view_pose import PoseCorrection, quat_multiply, quat_to_matrix

K = Intrinsics(40.0, 40.0, 19.5, 14.5, 40, 30)


def _camera(yaw_deg=10.0, centre=(0.2, -0.1, 0.3), intrinsics=K) -> Camera:
    R_cw = Rotation.from_euler("zyx", [yaw_deg, 5.0, -3.0], degrees=True).as_matrix()
    R = R_cw.T
    return Camera(intrinsics, R, -R @ np.asarray(centre, float))


def _correction(w, t, dtype=torch.float32) -> PoseCorrection:
    return PoseCorrection(torch.tensor(w, dtype=dtype, requires_grad=True),
                          torch.tensor(t, dtype=dtype, requires_grad=True))


def _textured_scene(camera: Camera, k=300, seed=0, scale_m=0.06) -> Gaussians:
    """Random-coloured Gaussians (semi-axes `scale_m`) on two planes 1.5 m and 2.5 m in front of
    `camera`."""
    rng = np.random.default_rng(seed)
    depth = np.where(rng.random(k) < 0.5, 1.5, 2.5)
    x_cam = np.column_stack([rng.uniform(-0.6, 0.6, k) * depth, rng.uniform(-0.45, 0.45, k) * depth, depth])
    means = (x_cam - camera.t_world_to_cam) @ camera.R_world_to_cam
    quats = Rotation.random(k, random_state=seed).as_quat()[:, [3, 0, 1, 2]]
    return Gaussians.from_geometry(means, quats, np.full((k, 3), scale_m), np.full(k, 0.9), rng.uniform(0.05, 0.95, (k, 3)))


def _params(g: Gaussians, dtype):
    t = [torch.tensor(np.asarray(x), dtype=dtype) for x in (g.means, g.quats_wxyz, g.log_scales, g.opacity_logits)]
    return (*t, torch.tensor(g.colours(), dtype=dtype), torch.full((3,), 0.5, dtype=dtype))


def test_quaternion_helpers_match_scipy():
    a, b = Rotation.random(5, random_state=2), Rotation.random(5, random_state=3)
    qa = torch.tensor(a.as_quat()[:, [3, 0, 1, 2]])
    qb = torch.tensor(b.as_quat()[:, [3, 0, 1, 2]])
    ab = quat_multiply(qa, qb).numpy()
    np.testing.assert_allclose(quat_to_matrix(qa).numpy(), a.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(Rotation.from_quat(ab[:, [1, 2, 3, 0]]).as_matrix(), (a * b).as_matrix(), atol=1e-12)


def test_the_correction_is_a_rotation_about_w_by_twice_atan_of_half_its_norm():
    w = np.array([0.04, -0.03, 0.12])
    pose = _correction(w, [0.0, 0.0, 0.0], torch.float64)
    angle = 2 * math.atan(0.5 * np.linalg.norm(w))
    expected = Rotation.from_rotvec(w / np.linalg.norm(w) * angle)
    got = pose.quat_wxyz().detach().numpy()
    np.testing.assert_allclose(Rotation.from_quat(got[[1, 2, 3, 0]]).as_matrix(), expected.as_matrix(), atol=1e-12)
    assert pose.angle_rad == pytest.approx(angle)


def test_corrected_camera_moves_the_centre_by_t_and_turns_about_it():
    cam = _camera()
    w, t = np.array([0.03, -0.02, 0.05]), np.array([0.02, -0.01, 0.03])
    pose = _correction(w, t, torch.float64)
    moved = pose.corrected_camera(cam)
    q = pose.quat_wxyz().detach().numpy()
    R_d = Rotation.from_quat(q[[1, 2, 3, 0]]).as_matrix()
    np.testing.assert_allclose(moved.centre_ned, cam.centre_ned + t, atol=1e-12)
    np.testing.assert_allclose(moved.R_world_to_cam.T, R_d @ cam.R_world_to_cam.T, atol=1e-12)
    # a point rigidly attached to the camera moves with it
    x_cam = np.array([[0.1, -0.2, 1.7]])
    before = (x_cam - cam.t_world_to_cam) @ cam.R_world_to_cam
    after = (x_cam - moved.t_world_to_cam) @ moved.R_world_to_cam
    np.testing.assert_allclose(after, (before - cam.centre_ned) @ R_d.T + cam.centre_ned + t, atol=1e-12)


@pytest.mark.parametrize("backend", ["reference", "cpu"])
def test_rendering_the_moved_map_is_rendering_through_the_corrected_camera(backend):
    cam = _camera()
    g = _textured_scene(cam, k=40 if backend == "reference" else 300)
    means, quats, log_s, opa, col, bg = _params(g, torch.float64)
    pose = _correction([0.03, -0.02, 0.05], [0.02, -0.01, 0.03], torch.float64)
    with torch.no_grad():
        moved_means, moved_quats = pose.move_map(means, quats, cam.centre_ned)
        a = rasterize(moved_means, moved_quats, log_s, opa, col, cam, bg, backend)
        b = rasterize(means, quats, log_s, opa, col, pose.corrected_camera(cam), bg, backend)
    assert float(b.alpha.max()) > 0.5  # the view is not empty
    for x, y in ((a.rgb, b.rgb), (a.depth, b.depth), (a.alpha, b.alpha)):
        np.testing.assert_allclose(x.numpy(), y.numpy(), atol=1e-8)


def test_correction_gradient_matches_finite_differences():
    cam = _camera()
    g = _textured_scene(cam, k=120, seed=4)
    means, quats, log_s, opa, col, bg = _params(g, torch.float64)
    target = torch.rand(K.height, K.width, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    pose = _correction([0.01, -0.02, 0.015], [0.01, 0.02, -0.01], torch.float64)

    def loss(w, t):
        p = PoseCorrection(w, t)
        m, q = p.move_map(means, quats, cam.centre_ned)
        r = rasterize(m, q, log_s, opa, col, cam, bg, "cpu")
        return ((r.rgb - target) ** 2).sum() + (r.depth ** 2).sum() * 1e-2

    loss(pose.rotation, pose.translation_m).backward()
    analytic = torch.cat([pose.rotation.grad, pose.translation_m.grad]).numpy()
    x0 = torch.cat([pose.rotation, pose.translation_m]).detach()
    numeric = np.zeros(6)
    h = 1e-6
    for i in range(6):
        d = torch.zeros(6, dtype=torch.float64)
        d[i] = h
        hi, lo = x0 + d, x0 - d
        numeric[i] = float(loss(hi[:3], hi[3:]) - loss(lo[:3], lo[3:])) / (2 * h)
    assert np.abs(numeric).max() > 1e-2  # the loss does depend on the pose
    np.testing.assert_allclose(analytic, numeric, rtol=1e-4, atol=1e-6 * np.abs(numeric).max())


def _perturbed_view(truth_cam: Camera, vio_cam: Camera, g: Gaussians) -> TrainingView:
    """The image and ToF depth the true camera sees, filed under the (wrong) odometry pose."""
    with torch.no_grad():
        r = Refiner(g, RefineConfig(backend="cpu")).render(truth_cam)
    depth = torch.where(r.alpha > 0.5, r.depth / r.alpha.clamp(min=1e-6), torch.zeros_like(r.depth))
    return TrainingView(vio_cam, r.rgb.float(), depth.float(), 0.0)


def _pose_error(a: Camera, b: Camera) -> tuple[float, float]:
    """Centre distance (m) and rotation angle (rad) between two cameras."""
    dR = a.R_world_to_cam @ b.R_world_to_cam.T
    return float(np.linalg.norm(a.centre_ned - b.centre_ned)), float(Rotation.from_matrix(dR).magnitude())


def test_the_view_loss_leads_a_perturbed_keyframe_pose_back_to_the_truth():
    # the map held fixed (with the map free as well, a single view cannot tell a moved camera from a
    # moved map); 3 cm and ~1 deg off (2 px at this resolution), 3 cm blobs on planes at 1.5 / 2.5 m
    k = Intrinsics(120.0, 120.0, 59.5, 44.5, 120, 90)
    truth = _camera(intrinsics=k)
    g = _textured_scene(truth, k=1500, seed=7, scale_m=0.03)
    vio = _correction([0.012, -0.008, 0.01], [0.02, -0.015, 0.01], torch.float64).corrected_camera(truth)
    view = _perturbed_view(truth, vio, g)
    means, quats, log_s, opa, col, bg = _params(g, torch.float32)
    pose = PoseCorrection()
    before = _pose_error(pose.corrected_camera(vio), truth)
    for _ in range(100):
        pose.zero_grad()
        m, q = pose.move_map(means, quats, vio.centre_ned)
        r = rasterize(m, q, log_s, opa, col, vio, bg, "cpu")
        view_loss(r.rgb, r.depth, r.alpha, view.rgb, view.depth_m, 0.2, 0.5).backward()
        pose.step(1e-3, 0.05, math.radians(2.0))
    after = _pose_error(pose.corrected_camera(vio), truth)
    print(f"pose error before {before[0] * 100:.2f} cm {math.degrees(before[1]):.2f} deg, "
          f"after {after[0] * 100:.2f} cm {math.degrees(after[1]):.2f} deg")
    assert after[0] < 0.2 * before[0]
    assert after[1] < 0.25 * before[1]


def test_a_steady_push_ends_at_the_clamp():
    pose = PoseCorrection()
    for _ in range(40):  # unclamped, Adam would carry it ~0.8 m and ~0.8 rad
        pose.rotation.grad = torch.tensor([-1.0, 0.5, 0.0])
        pose.translation_m.grad = torch.tensor([0.0, 2.0, -1.0])
        pose.step(2e-2, 0.04, math.radians(1.5))
    assert pose.offset_m == pytest.approx(0.04, rel=1e-5)
    assert pose.angle_rad == pytest.approx(math.radians(1.5), rel=1e-5)
    # downhill, one Adam-normalised step per coordinate: -sign(gradient), scaled onto the bound
    np.testing.assert_allclose(pose.translation_m.detach().numpy() / 0.04, [0.0, -1.0, 1.0] / np.sqrt(2.0), atol=1e-5)


def test_the_correction_never_exceeds_its_bounds_and_is_left_alone_when_off():
    truth = _camera()
    g = _textured_scene(truth, k=300, seed=8)
    vio = _correction([0.2, 0.0, 0.0], [0.3, 0.0, 0.0], torch.float64).corrected_camera(truth)
    cfg = RefineConfig(backend="cpu", densify_every=0, refine_poses=True, lr_pose=2e-2, pose_prior=0.0,
                       max_pose_correction_m=0.04, max_pose_correction_rad=math.radians(1.5))
    view = _perturbed_view(truth, vio, g)
    refiner = Refiner(g, cfg)
    for _ in range(40):
        refiner.step(view)
        assert view.pose.offset_m <= 0.04 + 1e-7
        assert view.pose.angle_rad <= math.radians(1.5) + 1e-7

    off = _perturbed_view(truth, vio, g)
    refiner = Refiner(g, RefineConfig(backend="cpu", densify_every=0))
    for _ in range(5):
        refiner.step(off)
    assert off.pose.offset_m == 0.0 and off.pose.angle_rad == 0.0


@pytest.mark.parametrize("prior", [0.0, 0.05])
def test_the_prior_pulls_a_correction_the_images_do_not_support_back_to_the_odometry_pose(prior):
    cam = _camera()
    g = _textured_scene(cam, k=50, seed=9)
    behind = Gaussians(-g.means + 2 * cam.centre_ned, g.log_scales, g.quats_wxyz, g.opacity_logits, g.f_dc, g.f_rest)
    view = TrainingView(cam, torch.full((K.height, K.width, 3), 0.3), torch.zeros(K.height, K.width), 0.0,
                        _correction([0.02, 0.0, 0.0], [0.03, 0.0, 0.0]))
    refiner = Refiner(behind, RefineConfig(backend="cpu", densify_every=0, refine_poses=True, pose_prior=prior))
    with torch.no_grad():
        assert float(refiner.render(cam).alpha.max()) == 0.0  # the map is behind the camera: no image gradient
    for _ in range(60):
        refiner.step(view)
    if prior:
        assert view.pose.offset_m < 0.005 and view.pose.angle_rad < 0.005
    else:
        assert view.pose.offset_m == pytest.approx(0.03) and view.pose.angle_rad == pytest.approx(2 * math.atan(0.01))
