"""Photometric refinement on the room survey: held-out views look better after refinement than after
seeding alone, and refinement keeps the obstacle geometry the filter relies on."""

import numpy as np
import pytest
import torch

from mapping.losses import psnr
from mapping.mapper import Mapper, MapperConfig
from mapping.refine import TrainingView
from sitl_tests.flights import keyframe_from_rig, room_survey, survey_rig
from sitl_tests.map_quality import evaluate, observed_samples
from sitl_tests.scenes import load_scene

MIN_PSNR_GAIN_DB = 1.5


@pytest.fixture(scope="module")
def room_run():
    scene = load_scene("room")
    rig = survey_rig(scene, noise_std_m=0.01, seed=3)
    survey = room_survey(rate_hz=2.0)
    train = np.arange(0, 24, 2)  # the first half lap, every other frame
    held = np.arange(1, 24, 4)  # poses between them, never trained on
    kfs = [keyframe_from_rig(rig, survey.times_s[i], survey.positions_ned[i], survey.quats_wxyz[i]) for i in train]
    views = [TrainingView.from_keyframe(
        keyframe_from_rig(rig, survey.times_s[i], survey.positions_ned[i], survey.quats_wxyz[i]), 0.5) for i in held]
    mapper = Mapper(MapperConfig())
    for kf in kfs:
        mapper.add_keyframe(kf)

    def score():
        with torch.no_grad():
            return float(np.mean([psnr(mapper.refiner.render(v.camera).rgb, v.rgb) for v in views]))

    samples = observed_samples(scene, rig.tof, [k.p_ned for k in kfs], [k.q_body_to_ned_wxyz for k in kfs])
    seeded = (score(), evaluate(scene, mapper.gaussians(), samples))
    mapper.refine(150)
    refined = (score(), evaluate(scene, mapper.gaussians(), samples))
    return seeded, refined


def test_refinement_raises_held_out_psnr_over_seeding_alone(room_run):
    (psnr_seeded, _), (psnr_refined, _) = room_run
    print(f"held-out PSNR: seeded {psnr_seeded:.2f} dB, refined {psnr_refined:.2f} dB")
    assert psnr_refined > psnr_seeded + MIN_PSNR_GAIN_DB


def test_refinement_keeps_the_geometry_complete_and_free_of_floaters(room_run):
    (_, q_seeded), (_, q_refined) = room_run
    print(f"seeded: {q_seeded}\nrefined: {q_refined}")
    assert q_refined.completeness >= 0.99
    assert q_refined.floaters <= 0.01


def test_the_pose_refinement_comparison_runs_and_only_its_second_run_corrects_poses():
    # `python -m sitl_tests.pose_refinement` measures the figures (README); here only that it works
    from sitl_tests.pose_refinement import compare

    off, on = compare(iterations=8, stride=12)
    assert not off["refine_poses"] and on["refine_poses"]
    assert off["correction_cm"] == 0.0 and off["correction_deg"] == 0.0
    assert on["correction_cm"] > 0.0 and on["correction_deg"] > 0.0
    assert off["psnr_seeded_db"] == on["psnr_seeded_db"]  # the same misplaced keyframes, seeded alike
    assert 0.5 < off["pose_error_cm"] < 10.0  # the keyframes were filed off their true poses
