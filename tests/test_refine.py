"""mapping.refine: Adam state surgery, 3DGS density control and a refinement that really fits."""

import math

import numpy as np
import pytest
import torch

from mapping.camera import Camera, Intrinsics
from mapping.gaussians import Gaussians
from mapping.refine import PARAMS, RefineConfig, Refiner, TrainingView

CAM = Camera(Intrinsics(30.0, 30.0, 15.5, 11.5, 32, 24), np.eye(3), np.zeros(3))


def _gaussians(k=6, seed=0, opacity=0.8, scale=0.08):
    rng = np.random.default_rng(seed)
    means = np.column_stack([rng.uniform(-0.4, 0.4, k), rng.uniform(-0.3, 0.3, k), rng.uniform(1.5, 2.5, k)])
    return Gaussians.from_geometry(means, np.tile([1.0, 0, 0, 0], (k, 1)), np.full((k, 3), scale),
                                   np.full(k, opacity), rng.uniform(0.1, 0.9, (k, 3)))


def _view(g: Gaussians, config: RefineConfig) -> TrainingView:
    with torch.no_grad():
        r = Refiner(g, config).render(CAM)
    depth = torch.where(r.alpha > 0.5, r.depth / r.alpha.clamp(min=1e-6), torch.zeros_like(r.depth))
    return TrainingView(CAM, r.rgb.detach(), depth.detach(), 0.0)


def test_refinement_recovers_colours_and_lowers_the_loss():
    cfg = RefineConfig(backend="cpu", densify_every=0, lr_colour=0.05)
    truth = _gaussians()
    view = _view(truth, cfg)
    start = Gaussians(truth.means, truth.log_scales, truth.quats_wxyz, truth.opacity_logits,
                      np.zeros_like(truth.f_dc), truth.f_rest)  # every colour grey
    ref = Refiner(start, cfg)
    first = ref.step(view)
    for _ in range(150):
        last = ref.step(view)
    assert last < 0.2 * first
    err_before = np.abs(start.colours() - truth.colours()).mean()
    err_after = np.abs(ref.gaussians().colours() - truth.colours()).mean()
    assert err_after < 0.3 * err_before


def test_append_keeps_the_optimiser_state_of_existing_rows():
    cfg = RefineConfig(backend="cpu", densify_every=0)
    truth = _gaussians()
    ref = Refiner(_gaussians(seed=1), cfg)
    view = _view(truth, cfg)
    for _ in range(3):
        ref.step(view)
    before = {n: ref.optimizer.state[ref.params[n]]["exp_avg"].clone() for n in PARAMS}
    ref.append(_gaussians(k=2, seed=5))
    assert len(ref) == 8
    for n in PARAMS:
        st = ref.optimizer.state[ref.params[n]]
        assert torch.equal(st["exp_avg"][:6], before[n])
        assert torch.count_nonzero(st["exp_avg"][6:]) == 0
    ref.step(view)  # and training continues on the grown set
    assert all(torch.isfinite(ref.params[n]).all() for n in PARAMS)


def test_density_control_clones_small_splits_large_and_prunes_transparent():
    cfg = RefineConfig(backend="cpu", grow_grad2d=1e-3, grow_scale_m=0.05, prune_opacity=0.01)
    means = np.array([[0, 0, 2.0], [0.3, 0, 2.0], [-0.3, 0, 2.0], [0, 0.2, 2.0]])
    semi = np.array([[0.02] * 3, [0.2, 0.1, 0.05], [0.02] * 3, [0.02] * 3])
    g = Gaussians.from_geometry(means, np.tile([1.0, 0, 0, 0], (4, 1)), semi, [0.8, 0.8, 0.005, 0.8],
                                np.full((4, 3), 0.5))
    ref = Refiner(g, cfg)
    ref._grad2d[:] = torch.tensor([5e-3, 5e-3, 0.0, 1e-4])  # 0 small+high, 1 large+high, 3 low
    ref._seen[:] = 1.0
    counts = ref.densify_and_prune()
    assert counts == {"cloned": 1, "split": 1, "pruned": 2}  # pruned: the transparent one and the split parent
    out = ref.gaussians()
    assert len(out) == 4 - 2 + 1 + 2
    # survivors first (0 and 3), then the clone of 0, then the two samples of 1
    np.testing.assert_allclose(out.means[:3], means[[0, 3, 0]], atol=1e-6)
    children = out.subset(slice(3, 5))
    np.testing.assert_allclose(children.semi_axes(), np.tile(semi[1] / 1.6, (2, 1)), rtol=1e-5)
    assert (np.abs((children.means - means[1]) / semi[1]) < 5).all()


@pytest.mark.parametrize("name,value", [("lr_means_m", 0.0), ("ssim_weight", 1.0), ("densify_every", -1),
                                         ("depth_weight", -0.1)])
def test_config_rejects_bad_values(name, value):
    with pytest.raises(ValueError, match=name):
        RefineConfig(**{name: value})


def test_training_view_reprojects_tof_depth_into_the_rgb_camera():
    from mapping.camera import Keyframe, SensorMount

    k = Intrinsics(40.0, 40.0, 19.5, 14.5, 40, 30)
    mount = SensorMount(k)  # forward camera
    depth = np.full((30, 40), 2.0, np.float32)  # a wall 2 m ahead of the body
    kf = Keyframe(0.0, np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros((30, 40, 3), np.uint8), mount, depth, mount)
    view = TrainingView.from_keyframe(kf, render_scale=0.5)
    assert view.depth_m.shape == (15, 20)
    covered = view.depth_m > 0
    assert covered.float().mean() > 0.9
    np.testing.assert_allclose(view.depth_m[covered].numpy(), 2.0, atol=1e-5)
    assert math.isclose(view.camera.intrinsics.fx, 20.0)


# --- depth-only keyframes (no camera image): the depth term only ---------------------------------------


def _depth_loss_reference(depth: np.ndarray, alpha: np.ndarray, tof: np.ndarray) -> float:
    """mapping.losses.depth_loss written out: expected depth where the render covers the pixel, else the
    accumulated depth against alpha * ToF; the mean absolute error over the valid ToF pixels."""
    covered = alpha > 0.5
    err = np.where(covered, depth / np.where(covered, alpha, 1.0) - tof, depth - alpha * tof)
    return float(np.abs(err[tof > 0]).mean())


def test_training_view_of_a_depth_only_keyframe_is_the_tof_camera_without_an_image():
    from mapping.camera import Keyframe, SensorMount

    k_tof = Intrinsics(40.0, 40.0, 19.5, 14.5, 40, 30)
    mount = SensorMount(k_tof, t_cam_in_body_m=np.array([0.1, 0.0, 0.0]))
    kf = Keyframe(0.0, np.zeros(3), np.array([1.0, 0, 0, 0]), None, None, np.full((30, 40), 2.0, np.float32), mount)
    view = TrainingView.from_keyframe(kf, render_scale=0.5)
    assert view.rgb is None and not view.has_rgb
    assert view.camera.intrinsics == k_tof.scaled(0.5)
    np.testing.assert_allclose(view.camera.centre_ned, [0.1, 0.0, 0.0], atol=1e-12)
    covered = view.depth_m > 0
    assert covered.float().mean() > 0.9
    np.testing.assert_allclose(view.depth_m[covered].numpy(), 2.0, atol=1e-5)


def test_a_depth_only_view_trains_the_geometry_on_its_depth_and_leaves_the_colours_alone():
    cfg = RefineConfig(backend="cpu", densify_every=0, lr_means_m=2e-3)
    truth = _gaussians()
    rgb_view = _view(truth, cfg)
    depth_view = TrainingView(CAM, None, rgb_view.depth_m, 0.0)
    start = Gaussians(truth.means + [0.0, 0.0, 0.1], truth.log_scales, truth.quats_wxyz, truth.opacity_logits,
                      np.zeros_like(truth.f_dc), truth.f_rest)  # 10 cm too far, every colour grey
    ref = Refiner(start, cfg)
    for _ in range(3):  # RGB steps first: the colours have momentum now
        ref.step(rgb_view)
    with torch.no_grad():
        r = ref.render(CAM)
        expected = cfg.depth_weight * _depth_loss_reference(r.depth.numpy(), r.alpha.numpy(), depth_view.depth_m.numpy())
        assert float(ref.loss(depth_view)) == pytest.approx(expected, rel=1e-5)
        assert float(ref.loss(rgb_view)) > expected + 1e-3  # the photometric terms are not in it
    colours = ref.params["f_dc"].detach().clone()
    colour_state = {k: v.clone() for k, v in ref.optimizer.state[ref.params["f_dc"]].items()}
    losses = [ref.step(depth_view) for _ in range(40)]
    assert torch.equal(ref.params["f_dc"].detach(), colours)
    for k, v in ref.optimizer.state[ref.params["f_dc"]].items():
        assert torch.equal(v, colour_state[k]), k
    assert losses[-1] < 0.5 * losses[0]
    z_err = np.abs(ref.gaussians().means[:, 2] - truth.means[:, 2]).mean()
    assert z_err < 0.5 * 0.1


def test_a_depth_only_view_with_no_depth_weight_is_skipped():
    cfg = RefineConfig(backend="cpu", densify_every=0, depth_weight=0.0)
    truth = _gaussians()
    ref = Refiner(truth, cfg)
    before = ref.gaussians()
    assert ref.step(TrainingView(CAM, None, _view(truth, cfg).depth_m, 0.0)) == 0.0
    assert ref.iterations == 0 and np.array_equal(ref.gaussians().means, before.means)


def test_refinement_over_a_buffer_mixing_rgb_and_depth_only_keyframes_runs_and_never_colours_from_no_image():
    from mapping.camera import Keyframe
    from mapping.mapper import Mapper, MapperConfig
    from sitl_tests.flights import keyframe_from_rig
    from sitl_tests.scenes import load_scene
    from sitl_tests.sensors import SensorRig, default_tof

    rig = SensorRig(load_scene("wall"), tof=default_tof(noise_std_m=0.0))
    level = np.array([1.0, 0, 0, 0])
    with_rgb = keyframe_from_rig(rig, 0.0, [0.0, 0.0, -1.5], level)
    seen = keyframe_from_rig(rig, 1.0, [0.5, 0.3, -1.5], level)
    grey = Keyframe(seen.t_s, seen.p_ned, seen.q_body_to_ned_wxyz, None, None, seen.depth_m, seen.depth_mount)
    cfg = MapperConfig(refine=RefineConfig(backend="cpu", densify_every=4), render_scale=0.25)

    only_grey = Mapper(cfg)
    assert only_grey.add_keyframe(grey) > 0
    seeded = only_grey.gaussians()
    only_grey.refine(6)
    assert len(only_grey.last_losses) == 6 and all(math.isfinite(x) for x in only_grey.last_losses)
    after = only_grey.gaussians()
    np.testing.assert_array_equal(seeded.colours(), 0.5)
    np.testing.assert_allclose(after.colours(), 0.5, atol=1e-6)  # still the seeded grey (clones copy it)
    n = min(len(after), len(seeded))
    assert not np.array_equal(after.means[:n], seeded.means[:n])  # the depth term did move the geometry

    mixed = Mapper(cfg)
    mixed.add_keyframe(with_rgb)
    mixed.add_keyframe(grey)
    assert [v.has_rgb for v in mixed.views] == [True, False]
    assert mixed.views[1].camera.intrinsics == grey.depth_mount.intrinsics.scaled(0.25)
    mixed.refine(12)
    assert len(mixed.last_losses) == 12 and all(math.isfinite(x) for x in mixed.last_losses)
    assert len(mixed) > 0 and np.isfinite(mixed.gaussians().means).all()
