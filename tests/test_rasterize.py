"""The rasterizer: the cpu backend against the brute-force reference (images and gradients), its
backward against finite differences, the edge cases of the model, the frame conventions, and the
backend choice. Tiny images; no timing."""

from __future__ import annotations

import math

import numpy as np
import pytest
import structlog
import torch

from mapping.camera import R_FORWARD_CAMERA, Camera, Intrinsics, SensorMount
from mapping.raster_cpu import bench, project, render_cpu
from mapping.raster_reference import render_reference
from mapping.rasterize import EPS2D_PX2, NEAR_PLANE_M, Render, auto_backend, expected_depth, fov_clamp, rasterize

F64 = torch.float64


def forward_camera(width: int = 24, height: int = 18, f: float = 20.0) -> Camera:
    """At the origin looking north: image right = east, image down = down."""
    return Camera(Intrinsics(f, f, (width - 1) / 2, (height - 1) / 2, width, height),
                  R_FORWARD_CAMERA.copy(), np.zeros(3))


def random_scene(n: int, seed: int, camera: Camera, dtype=F64, scale=(0.05, 0.35), opacity_sd=2.0):
    """n Gaussians in and around the view at 1-4 m; returns the 6 differentiable inputs."""
    g = torch.Generator().manual_seed(seed)
    k = camera.intrinsics
    z = 1.0 + 3.0 * torch.rand(n, generator=g, dtype=dtype)
    u = (torch.rand(n, generator=g, dtype=dtype) * 1.3 - 0.15) * k.width
    v = (torch.rand(n, generator=g, dtype=dtype) * 1.3 - 0.15) * k.height
    cam = torch.stack([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z], 1)
    R = torch.as_tensor(camera.R_world_to_cam, dtype=dtype)
    t = torch.as_tensor(camera.t_world_to_cam, dtype=dtype)
    means = (cam - t) @ R
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    lo, hi = scale
    log_scales = torch.log(lo + (hi - lo) * torch.rand(n, 3, generator=g, dtype=dtype))
    opacity_logits = opacity_sd * torch.randn(n, generator=g, dtype=dtype)
    colours = torch.rand(n, 3, generator=g, dtype=dtype)
    background = torch.tensor([0.1, 0.5, 0.9], dtype=dtype)
    return [means, quats, log_scales, opacity_logits, colours, background]


def gaussians(rows, dtype=F64):
    """Inputs from rows of (mean_ned (3), semi_axes_m (3), quat_wxyz (4), opacity, colour (3))."""
    cols = list(zip(*rows))
    means = torch.tensor(cols[0], dtype=dtype).reshape(-1, 3)
    log_scales = torch.log(torch.tensor(cols[1], dtype=dtype)).reshape(-1, 3)
    quats = torch.tensor(cols[2], dtype=dtype).reshape(-1, 4)
    op = torch.tensor(cols[3], dtype=dtype).reshape(-1)
    colours = torch.tensor(cols[4], dtype=dtype).reshape(-1, 3)
    return [means, quats, log_scales, torch.log(op / (1 - op)), colours, torch.tensor([0.0, 0.0, 0.0], dtype=dtype)]


def render(fn, inputs, camera) -> Render:
    means, quats, log_scales, opacity_logits, colours, background = inputs
    return fn(means, quats, log_scales, opacity_logits, colours, camera, background)


def weighted_loss(r: Render, seed: int = 7) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    h, w = r.depth.shape
    wts = (torch.rand(h, w, 5, generator=g, dtype=F64) - 0.3).to(r.rgb.dtype)
    return (r.rgb * wts[..., :3]).sum() + (r.depth * wts[..., 3]).sum() + (r.alpha * wts[..., 4]).sum()


def grads(fn, inputs, camera):
    leaves = [x.detach().clone().requires_grad_(True) for x in inputs]
    r = render(fn, leaves, camera)
    return r, torch.autograd.grad(weighted_loss(r), leaves, allow_unused=True)


def assert_renders_close(a: Render, b: Render, atol=1e-10):
    for name in ("rgb", "depth", "alpha"):
        x, y = getattr(a, name), getattr(b, name)
        assert torch.isfinite(x).all(), name
        torch.testing.assert_close(x, y, atol=atol, rtol=0, msg=lambda m: f"{name}: {m}")


def assert_cpu_matches_reference(inputs, camera, atol=1e-10, grad_rtol=1e-8):
    """Images and the gradient of a random weighted loss w.r.t. every input, cpu vs reference."""
    a, ga = grads(render_cpu, inputs, camera)
    b, gb = grads(render_reference, inputs, camera)
    assert_renders_close(a, b, atol)
    names = ("means", "quats_wxyz", "log_scales", "opacity_logits", "colours", "background")
    for name, x, y in zip(names, ga, gb):
        y = torch.zeros_like(x) if y is None else y
        assert torch.isfinite(x).all(), name
        scale = max(1.0, float(y.abs().max()))
        torch.testing.assert_close(x, y, atol=grad_rtol * scale, rtol=0, msg=lambda m: f"d/d{name}: {m}")
    return a


def image_moments(alpha: torch.Tensor):
    """Alpha-weighted centroid (u, v) and variances (var_u, var_v) in pixels."""
    h, w = alpha.shape
    v, u = torch.meshgrid(torch.arange(h, dtype=alpha.dtype), torch.arange(w, dtype=alpha.dtype), indexing="ij")
    s = alpha.sum()
    mu, mv = (alpha * u).sum() / s, (alpha * v).sum() / s
    return (float(mu), float(mv)), (float((alpha * (u - mu) ** 2).sum() / s), float((alpha * (v - mv) ** 2).sum() / s))


# ---------------------------------------------------------------------------------------------
# against the reference


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cpu_matches_reference_images_and_gradients_float64(seed):
    camera = forward_camera()
    r = assert_cpu_matches_reference(random_scene(40, seed, camera), camera)
    assert float(r.alpha.detach().max()) > 0.5  # the scene is not empty


def test_cpu_matches_reference_in_float32():
    camera = forward_camera()
    inputs = random_scene(30, 3, camera, dtype=torch.float32)
    a, ga = grads(render_cpu, inputs, camera)
    b, gb = grads(render_reference, [x.to(F64) for x in inputs], camera)
    assert a.rgb.dtype == torch.float32
    for name in ("rgb", "depth", "alpha"):
        torch.testing.assert_close(getattr(a, name).to(F64), getattr(b, name), atol=2e-5, rtol=0)
    for x, y in zip(ga, gb):
        torch.testing.assert_close(x.to(F64), y, atol=2e-4 * max(1.0, float(y.abs().max())), rtol=0)


def test_cpu_matches_reference_with_a_gaussian_covering_many_tiles():
    camera = forward_camera(64, 48, f=40.0)  # 4 x 3 tiles
    big = gaussians([((3.0, 0.2, -0.1), (0.1, 1.5, 1.0), (0.9, 0.1, -0.2, 0.3), 0.7, (1.0, 0.2, 0.1))])
    small = random_scene(20, 4, camera)
    inputs = [torch.cat([b, s]) for b, s in zip(big[:5], small[:5])] + [small[5]]
    r = assert_cpu_matches_reference(inputs, camera)
    assert float((r.alpha.detach() > 0.3).double().mean()) > 0.5


def test_backward_agrees_with_finite_differences():
    camera = forward_camera(14, 11, f=12.0)
    inputs = random_scene(4, 5, camera, scale=(0.15, 0.4), opacity_sd=0.5)
    g = torch.Generator().manual_seed(3)
    wts = torch.rand(11, 14, 5, generator=g, dtype=F64)

    def outputs(means, quats, log_scales, opacity_logits, colours, background):
        r = render_cpu(means, quats, log_scales, opacity_logits, colours, camera, background)
        return torch.stack([(r.rgb * wts[..., :3]).sum(), (r.depth * wts[..., 3]).sum(), (r.alpha * wts[..., 4]).sum()])

    leaves = tuple(x.detach().clone().requires_grad_(True) for x in inputs)
    assert float(render(render_cpu, leaves, camera).alpha.detach().max()) > 0.2
    assert torch.autograd.gradcheck(outputs, leaves, eps=1e-6, atol=1e-5, rtol=1e-4)


# ---------------------------------------------------------------------------------------------
# edge cases


def test_no_gaussians_render_the_background_with_zero_alpha():
    camera = forward_camera()
    empty = [torch.zeros(0, 3, dtype=F64), torch.zeros(0, 4, dtype=F64), torch.zeros(0, 3, dtype=F64),
             torch.zeros(0, dtype=F64), torch.zeros(0, 3, dtype=F64), torch.tensor([0.1, 0.5, 0.9], dtype=F64)]
    for fn in (render_cpu, render_reference):
        r = render(fn, empty, camera)
        assert torch.equal(r.alpha, torch.zeros(18, 24, dtype=F64))
        assert torch.equal(r.depth, torch.zeros(18, 24, dtype=F64))
        assert torch.equal(r.rgb, empty[5].expand(18, 24, 3))


def test_gaussians_behind_the_camera_or_the_near_plane_are_culled_without_nan():
    camera = forward_camera()
    scene = random_scene(10, 6, camera)
    culled = gaussians([((-2.0, 0.0, 0.0), (0.5, 0.5, 0.5), (1, 0, 0, 0), 0.9, (1, 0, 0)),  # behind
                        ((0.0, 0.3, 0.1), (0.5, 0.5, 0.5), (1, 0, 0, 0), 0.9, (1, 0, 0)),  # tz = 0
                        ((0.005, 0.0, 0.0), (0.5, 0.5, 0.5), (1, 0, 0, 0), 0.9, (1, 0, 0))])  # inside near
    inputs = [torch.cat([s, c]) for s, c in zip(scene[:5], culled[:5])] + [scene[5]]
    a, ga = grads(render_cpu, inputs, camera)
    b, _ = grads(render_cpu, scene, camera)
    assert_renders_close(a, b, atol=0)
    for x in ga[:5]:
        assert torch.isfinite(x).all()
        assert torch.equal(x[10:], torch.zeros_like(x[10:]))
    assert_cpu_matches_reference(inputs, camera)


def test_gaussian_straddling_the_near_plane_is_rendered_finite_and_matches_reference():
    camera = forward_camera()
    inputs = gaussians([((0.05, 0.01, 0.0), (0.3, 0.3, 0.3), (1, 0, 0, 0), 0.5, (0.2, 0.9, 0.1)),
                        ((2.0, 0.0, 0.0), (0.2, 0.2, 0.2), (1, 0, 0, 0), 0.8, (0.9, 0.1, 0.1))])
    r = assert_cpu_matches_reference(inputs, camera)
    assert float(r.alpha.detach().min()) > 0.4  # the near one covers the whole image


def test_off_screen_gaussians_are_culled():
    camera = forward_camera()
    inputs = gaussians([((2.0, 30.0, 0.0), (0.1, 0.1, 0.1), (1, 0, 0, 0), 0.9, (1, 0, 0)),
                        ((2.0, 0.0, -40.0), (0.1, 0.1, 0.1), (1, 0, 0, 0), 0.9, (1, 0, 0))])
    proj = project(*inputs[:4], camera)
    assert proj.index.numel() == 0
    r, g = grads(render_cpu, inputs, camera)
    assert torch.equal(r.alpha, torch.zeros_like(r.alpha))
    assert all(torch.equal(x, torch.zeros_like(x)) for x in g[:5])


def test_very_thin_gaussians_match_reference():
    camera = forward_camera()
    e = math.exp(-9)
    inputs = gaussians([((2.0, 0.0, 0.0), (0.3, e, 0.3), (0.8, 0.2, 0.3, -0.1), 0.9, (1, 0, 0)),
                        ((2.5, 0.2, 0.1), (e, e, 0.4), (1, 0, 0, 0), 0.9, (0, 1, 0)),
                        ((3.0, -0.2, 0.0), (e, e, e), (1, 0, 0, 0), 0.9, (0, 0, 1))])
    assert_cpu_matches_reference(inputs, camera)


def test_overlapping_gaussians_at_the_same_depth_match_reference():
    camera = forward_camera()
    inputs = gaussians([((2.0, 0.0, 0.0), (0.2, 0.2, 0.2), (1, 0, 0, 0), 0.6, (1, 0, 0)),
                        ((2.0, 0.1, 0.0), (0.2, 0.2, 0.2), (1, 0, 0, 0), 0.6, (0, 1, 0)),
                        ((2.0, 0.0, 0.1), (0.3, 0.1, 0.2), (1, 0, 0, 0), 0.6, (0, 0, 1))])
    assert_cpu_matches_reference(inputs, camera)


def test_saturated_pixels_stop_compositing_like_the_reference():
    camera = forward_camera(25, 19)  # the mean of every layer projects onto pixel (12, 9) exactly
    # five layers of opacity 0.95: T = 0.05, 2.5e-3, 1.25e-4, then the fourth would bring it to
    # 6.25e-6 < 1e-4 and the pixel stops: layers 4 and 5 are invisible there.
    rows = [((1.0 + i, 0.0, 0.0), (0.1 * (1 + i), 0.1 * (1 + i), 0.1), (1, 0, 0, 0), 0.95, (i / 4, 1 - i / 4, 0.5))
            for i in range(5)]
    inputs = gaussians(rows)
    r = assert_cpu_matches_reference(inputs, camera)
    assert float(1 - r.alpha.detach()[9, 12]) == pytest.approx(1.25e-4, rel=1e-9)
    inputs[4] = inputs[4].clone()
    inputs[4][3:] = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], dtype=F64)
    r2 = render(render_cpu, inputs, camera)
    assert torch.equal(r.rgb[9, 12], r2.rgb[9, 12])
    assert not torch.equal(r.rgb, r2.rgb)  # they do show where the front layers are thinner
    assert_cpu_matches_reference(inputs, camera)
    # and a clamped opacity (0.999 -> 0.99) passes no gradient to its logit, in both
    rows[0] = ((1.0, 0.0, 0.0), (0.3, 0.3, 0.1), (1, 0, 0, 0), 0.999, (1, 1, 1))
    assert_cpu_matches_reference(gaussians(rows), camera)


def test_non_normalised_quaternions_render_like_unit_ones():
    camera = forward_camera()
    inputs = random_scene(20, 8, camera)
    unit = list(inputs)
    unit[1] = torch.nn.functional.normalize(inputs[1], dim=1)
    scaled = list(unit)
    scaled[1] = unit[1] * torch.linspace(0.2, 7.0, 20, dtype=F64)[:, None]
    assert_renders_close(render(render_cpu, scaled, camera), render(render_cpu, unit, camera), atol=1e-12)
    assert_cpu_matches_reference(scaled, camera)


# ---------------------------------------------------------------------------------------------
# frames: which way is up


def elongated(axis_m, q_wxyz=(1.0, 0.0, 0.0, 0.0), at=(4.0, 0.0, 0.0)):
    return gaussians([(at, axis_m, q_wxyz, 0.8, (1, 1, 1))])


def test_mean_lands_on_the_pixel_of_its_camera_coordinates():
    camera = forward_camera(40, 30, f=30.0)
    r = render(render_cpu, elongated((0.1, 0.1, 0.1), at=(4.0, 1.0, 0.5)), camera)
    (mu, mv), _ = image_moments(r.alpha)
    assert mu == pytest.approx(30.0 * 1.0 / 4.0 + 19.5, abs=0.02)  # east -> right, integer-centred
    assert mv == pytest.approx(30.0 * 0.5 / 4.0 + 14.5, abs=0.02)  # down -> down


@pytest.mark.parametrize("fn", [render_cpu, render_reference])
def test_elongation_along_world_axes_shows_on_the_right_image_axes(fn):
    camera = forward_camera(40, 30, f=30.0)
    _, (vu_east, vv_east) = image_moments(render(fn, elongated((0.05, 0.6, 0.05)), camera).alpha)
    _, (vu_down, vv_down) = image_moments(render(fn, elongated((0.05, 0.05, 0.6)), camera).alpha)
    _, (vu_north, vv_north) = image_moments(render(fn, elongated((0.6, 0.05, 0.05)), camera).alpha)
    assert vu_east > 4 * vv_east
    assert vv_down > 4 * vu_down
    assert vu_north == pytest.approx(vv_north, rel=0.05)  # along the optical axis: round


@pytest.mark.parametrize("fn", [render_cpu, render_reference])
def test_quaternions_are_read_w_first_and_rotate_local_to_world(fn):
    camera = forward_camera(40, 30, f=30.0)
    long_x = (0.6, 0.05, 0.05)
    # 90 deg about down maps local x to east; read as (x, y, z, w) it would turn about north instead
    c = math.cos(math.pi / 4)
    _, (vu, vv) = image_moments(render(fn, elongated(long_x, (c, 0.0, 0.0, c)), camera).alpha)
    assert vu > 4 * vv
    # 120 deg about (1,1,1) maps x->y->z->x: local x to east; the transposed rotation would give down
    _, (vu, vv) = image_moments(render(fn, elongated(long_x, (0.5, 0.5, 0.5, 0.5)), camera).alpha)
    assert vu > 4 * vv
    _, (vu, vv) = image_moments(render(fn, elongated((0.05, 0.6, 0.05), (0.5, 0.5, 0.5, 0.5)), camera).alpha)
    assert vv > 4 * vu


def test_camera_from_a_yawed_body_sees_east_ahead():
    s = math.sqrt(0.5)
    mount = SensorMount(Intrinsics(30.0, 30.0, 19.5, 14.5, 40, 30))
    camera = Camera.from_body_pose(mount, np.zeros(3), np.array([s, 0.0, 0.0, s]))  # yaw 90 deg: facing east
    r = render(render_cpu, elongated((0.6, 0.05, 0.05), at=(0.0, 4.0, 0.0)), camera)
    (mu, mv), (vu, vv) = image_moments(r.alpha)
    assert (mu, mv) == (pytest.approx(19.5, abs=0.02), pytest.approx(14.5, abs=0.02))
    assert vu > 4 * vv  # north is across the view of an east-facing camera


def test_expected_depth_is_the_surface_depth_where_covered():
    camera = forward_camera()
    inputs = gaussians([((3.0, 0.0, 0.0), (0.2, 0.3, 0.3), (1, 0, 0, 0), 0.7, (1, 1, 1))])
    r = render(render_cpu, inputs, camera)
    d = expected_depth(r)
    assert float(r.depth[8, 11]) == pytest.approx(3.0 * float(r.alpha[8, 11]))
    assert float(d[8, 11]) == pytest.approx(3.0)
    assert torch.equal(d[r.alpha <= 1e-4], torch.zeros_like(d[r.alpha <= 1e-4]))


# ---------------------------------------------------------------------------------------------
# the entry point and the backend choice


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_auto_picks_cpu_without_cuda_and_logs_why_once():
    camera = forward_camera()
    m, q, s, o, c, bg = random_scene(5, 9, camera, dtype=torch.float32)
    auto_backend.cache_clear()
    with structlog.testing.capture_logs() as logs:
        first = rasterize(m, q, s, o, c, camera, bg)
        rasterize(m, q, s, o, c, camera, bg)
    assert first.backend == "cpu"
    events = [e for e in logs if e["event"] == "rasterizer_backend"]
    assert len(events) == 1
    assert events[0]["backend"] == "cpu" and "cuda" in events[0]["reason"]


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_forcing_gsplat_without_cuda_raises_a_clear_error():
    camera = forward_camera()
    m, q, s, o, c, bg = random_scene(5, 9, camera, dtype=torch.float32)
    with pytest.raises(RuntimeError, match="CUDA"):
        rasterize(m, q, s, o, c, camera, bg, backend="gsplat")


def test_gsplat_camera_shifts_the_principal_point_to_its_pixel_centres():
    from mapping.raster_gsplat import gsplat_camera

    s = math.sqrt(0.5)
    camera = Camera.from_body_pose(SensorMount(Intrinsics(30.0, 31.0, 19.5, 14.5, 40, 30)),
                                   np.array([1.0, 2.0, -3.0]), np.array([s, 0.0, 0.0, s]))
    viewmat, K = gsplat_camera(camera, torch.float64)
    x = np.array([[2.0, 5.0, -2.5], [0.5, 4.0, -3.2]])
    x_cam = (viewmat[:3, :3] @ torch.tensor(x).T).T + viewmat[:3, 3]
    np.testing.assert_allclose(x_cam.numpy(), camera.world_to_cam(x), atol=1e-12)
    # gsplat's pixel (u, v) spans [u, u+1): the centre of our integer pixel u is at u + 0.5 there
    np.testing.assert_allclose(K.numpy(), [[30.0, 0.0, 20.0], [0.0, 31.0, 15.0], [0.0, 0.0, 1.0]])


def test_the_gsplat_bridge_projects_as_gsplats_own_reference_does():
    # gsplat's pure-torch implementation of its projection runs on a CPU: fed our
    # quaternions and scales through its own covariance function and our camera through gsplat_camera,
    # it must give our projection shifted by its +0.5 pixel centres. Gaussians reach well outside the
    # view, so J's field-of-view clamp is exercised.
    torch_impl = pytest.importorskip("gsplat.cuda._torch_impl")
    from mapping.raster_gsplat import gsplat_camera

    s = math.sqrt(0.5)
    camera = Camera.from_body_pose(SensorMount(Intrinsics(30.0, 33.0, 17.25, 15.5, 40, 30)),
                                   np.array([1.0, 2.0, -3.0]), np.array([s, 0.1, 0.0, s]))
    g = torch.Generator().manual_seed(5)
    n, k = 400, camera.intrinsics
    z = 0.5 + 4.0 * torch.rand(n, generator=g, dtype=F64)
    u = (torch.rand(n, generator=g, dtype=F64) * 2.6 - 0.8) * k.width
    v = (torch.rand(n, generator=g, dtype=F64) * 2.6 - 0.8) * k.height
    cam = torch.stack([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z], 1)
    means = (cam - torch.as_tensor(camera.t_world_to_cam)) @ torch.as_tensor(camera.R_world_to_cam)
    quats = torch.randn(n, 4, generator=g, dtype=F64)
    log_scales = torch.log(0.01 + 0.3 * torch.rand(n, 3, generator=g, dtype=F64))
    ours = project(means, quats, log_scales, torch.zeros(n, dtype=F64), camera)

    covars, _ = torch_impl._quat_scale_to_covar_preci(quats, torch.exp(log_scales), True, False, triu=False)
    viewmat, K = gsplat_camera(camera, F64)
    radii, means2d, depths, conics, _ = torch_impl._fully_fused_projection(
        means, covars, viewmat[None], K[None], k.width, k.height, eps2d=EPS2D_PX2, near_plane=NEAR_PLANE_M)
    i = ours.index
    assert len(i) > 100 and bool((radii[0, i] > 0).all())  # gsplat keeps every Gaussian we draw
    left, right, top, bottom = fov_clamp(k)
    x, y = cam[i, 0] / cam[i, 2], cam[i, 1] / cam[i, 2]
    assert int(((x < -left) | (x > right) | (y < -top) | (y > bottom)).sum()) >= 5  # drawn from beyond the clamp
    torch.testing.assert_close(means2d[0, i], ours.mean2d + 0.5, atol=1e-9, rtol=0)
    torch.testing.assert_close(depths[0, i], ours.depth, atol=1e-12, rtol=0)
    torch.testing.assert_close(conics[0, i], ours.conic, atol=1e-9, rtol=1e-9)


def _gsplat_usable() -> bool:
    if not torch.cuda.is_available():
        return False
    try:
        import gsplat  # noqa: F401
    except Exception:
        return False
    return True


@pytest.mark.skipif(not _gsplat_usable(), reason="needs CUDA and gsplat")
def test_gsplat_backend_agrees_with_cpu_up_to_its_tails():
    camera = forward_camera(48, 36, f=40.0)
    inputs = random_scene(40, 11, camera, dtype=torch.float32, opacity_sd=1.0)
    a, ga = grads(render_cpu, inputs, camera)
    b, gb = grads(lambda *x: rasterize(*x, backend="gsplat"), inputs, camera)
    assert b.backend == "gsplat"
    # gsplat keeps the tails beyond 3 sigma inside touched tiles (alpha <= 0.011 each)
    for name in ("rgb", "depth", "alpha"):
        torch.testing.assert_close(getattr(b, name), getattr(a, name), atol=0.05, rtol=0.05)
    (mu_a, mv_a), _ = image_moments(a.alpha.detach())
    (mu_b, mv_b), _ = image_moments(b.alpha.detach())
    assert (mu_b, mv_b) == (pytest.approx(mu_a, abs=0.05), pytest.approx(mv_a, abs=0.05))
    for x, y in zip(ga[:5], gb[:5]):
        assert float(torch.nn.functional.cosine_similarity(x.reshape(1, -1), y.reshape(1, -1))) > 0.95


def test_forced_backends_agree_and_name_themselves():
    camera = forward_camera()
    m, q, s, o, c, bg = random_scene(10, 10, camera)
    a = rasterize(m, q, s, o, c, camera, bg, backend="cpu")
    b = rasterize(m, q, s, o, c, camera, bg, backend="reference")
    assert (a.backend, b.backend) == ("cpu", "reference")
    assert_renders_close(a, b)


def test_bad_shapes_and_unknown_backends_are_refused():
    camera = forward_camera()
    m, q, s, o, c, bg = random_scene(5, 9, camera)
    with pytest.raises(ValueError, match="quats_wxyz"):
        rasterize(m, q[:, :3], s, o, c, camera, bg)
    with pytest.raises(ValueError, match="backend"):
        rasterize(m, q, s, o, c, camera, bg, backend="opengl")


def test_bench_reports_forward_and_backward_times():
    result = bench(200, 32, 24, repeats=1)
    assert result["forward_ms"] > 0 and result["backward_ms"] > 0
    assert result["visible"] > 0 and result["intersections"] >= result["visible"]
