"""The ToF-seeded map (tier 1) of a scripted fly-through of `room`, judged against ground truth.

One fly-through (the product's keyframe selector over `room_survey`, the offset and tilted ToF of
`survey_rig`, 1 cm depth noise and flying pixels at every depth step) is mapped by seeding alone.
The figures are printed (pytest -s) as well as asserted.
"""

import numpy as np
import pytest

from mapping.camera import Camera
from mapping.keyframes import KeyframeConfig
from mapping.seeding import SeedingConfig
from sitl_tests.flights import (fly_survey, map_keyframes, mount_of, room_survey, select_keyframes,
                                survey_rig)
from sitl_tests.map_quality import completeness_after_each_keyframe, evaluate, observed_samples
from sitl_tests.scenes import load_scene

NOISE_M = 0.01


@pytest.fixture(scope="module")
def flight():
    scene = load_scene("room")
    rig = survey_rig(scene, noise_std_m=NOISE_M, rgb_scale=0.5)  # colour is not judged here
    keyframes = fly_survey(rig, room_survey(), KeyframeConfig(), mixed_pixels=True)
    samples = observed_samples(scene, rig.tof, [k.p_ned for k in keyframes],
                               [k.q_body_to_ned_wxyz for k in keyframes], stride_px=8)
    return scene, rig, keyframes, samples


@pytest.fixture(scope="module")
def seeded(flight):
    _, _, keyframes, _ = flight
    return map_keyframes(keyframes, SeedingConfig(depth_noise_m=NOISE_M))


def test_room_fly_through_map_is_complete_and_has_no_floaters(flight, seeded):
    scene, _, keyframes, samples = flight
    gaussians, _, _ = seeded
    q = evaluate(scene, gaussians, samples)
    print(f"\nroom fly-through, {len(keyframes)} keyframes, ToF noise {NOISE_M * 100:g} cm, flying pixels on: {q}")
    assert q.n_samples > 20000
    assert q.completeness >= 0.99
    assert q.floaters <= 0.01


def test_each_keyframe_view_is_mapped_as_soon_as_that_keyframe_is_seeded(flight, seeded):
    """The filter has an obstacle map within one keyframe of a surface coming into view: the first
    keyframe alone covers what it saw, and so does the map right after every later keyframe."""
    scene, _, _, samples = flight
    gaussians, _, sizes = seeded
    first = evaluate(scene, gaussians.subset(np.arange(sizes[0])), samples.of_keyframes(0))
    print(f"\nafter the first keyframe alone: {first}")
    assert first.n_samples > 300 and first.completeness >= 0.99 and first.floaters <= 0.01
    each = completeness_after_each_keyframe(samples, gaussians, sizes)
    print(f"each keyframe's view right after it is seeded: min {np.nanmin(each):.4f}, median {np.nanmedian(each):.4f}")
    assert np.nanmin(each) >= 0.99


def test_without_the_flying_pixel_test_the_floaters_figure_shows_them(flight, seeded):
    scene, _, keyframes, samples = flight
    off, _, _ = map_keyframes(keyframes, SeedingConfig(depth_noise_m=NOISE_M, reject_flying_pixels=False))
    q_off = evaluate(scene, off, samples)
    q_on = evaluate(scene, seeded[0], samples)
    print(f"\nflying-pixel test off: {q_off}\nflying-pixel test on:  {q_on}")
    assert q_off.floaters > 0.005
    assert q_on.floaters < 0.1 * q_off.floaters


def test_map_grows_by_new_surface_not_by_reobserving_it(seeded):
    """Later keyframes mostly see surface the map already has: they add few Gaussians each."""
    gaussians, stats, _ = seeded
    later = np.array([s.n_new / max(s.n_voxels, 1) for s in stats[len(stats) // 2:]])
    assert np.median(later) < 0.1
    assert all(s.n_new <= s.n_voxels for s in stats)


def test_survey_stays_clear_of_the_scene_and_the_selector_picks_its_keyframes(flight):
    scene, rig, keyframes, _ = flight
    survey = room_survey()
    assert scene.signed_distance(survey.positions_ned).min() > 0.4
    idx = select_keyframes(survey, KeyframeConfig())
    assert len(idx) == len(keyframes) and 40 <= len(idx) <= 250
    assert np.all(np.diff(survey.times_s[idx]) >= KeyframeConfig().min_interval_s - 1e-9)
    np.testing.assert_allclose([k.t_s for k in keyframes], survey.times_s[idx])


def test_keyframes_carry_the_rig_extrinsics(flight):
    _, rig, keyframes, _ = flight
    kf = keyframes[3]
    origin, dirs, _, _, _ = rig.cast(rig.tof, kf.p_ned, kf.q_body_to_ned_wxyz)
    cam = Camera.from_body_pose(mount_of(rig.tof), kf.p_ned, kf.q_body_to_ned_wxyz)
    np.testing.assert_allclose(kf.depth_camera.centre_ned, origin, atol=1e-12)
    np.testing.assert_allclose(cam.centre_ned, origin, atol=1e-12)
    # the central pixel's ray is the camera's optical axis
    k = rig.tof.intrinsics
    centre = int(round(k.cy)) * k.width + int(round(k.cx))
    axis = cam.R_world_to_cam.T @ np.array([(round(k.cx) - k.cx) / k.fx, (round(k.cy) - k.cy) / k.fy, 1.0])
    np.testing.assert_allclose(dirs[centre], axis / np.linalg.norm(axis), atol=1e-12)
