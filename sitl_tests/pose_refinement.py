"""What keyframe pose refinement buys: the room survey mapped from keyframes filed under noisy poses,
refined with and without pose refinement, judged on held-out views at their true poses.

    python -m sitl_tests.pose_refinement [--iterations 600] [--stride 2] [--pos-noise 0.02] [--att-noise-deg 1]

The keyframes are rendered at the survey's true poses and handed to the mapper with each position
off by N(0, pos_noise) per axis and each attitude by a rotation of N(0, att_noise) per axis (what a
drifting VIO gives a keyframe), so seeding and refinement both work from the wrong poses. Printed per
run: held-out PSNR after seeding and after refinement, the geometry figures of `map_quality`, the
mean error of the keyframes' (corrected) cameras against the truth and the mean correction.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from mapping.losses import psnr
from mapping.mapper import Mapper, MapperConfig
from mapping.refine import RefineConfig, TrainingView

from .flights import keyframe_from_rig, room_survey, survey_rig
from .map_quality import evaluate, observed_samples
from .scenes import load_scene


def _misplaced(kf, rng, pos_sigma_m: float, att_sigma_rad: float):
    q = kf.q_body_to_ned_wxyz
    turned = Rotation.from_rotvec(rng.normal(0.0, att_sigma_rad, 3)) * Rotation.from_quat([q[1], q[2], q[3], q[0]])
    x, y, z, w = turned.as_quat()
    return dataclasses.replace(kf, p_ned=kf.p_ned + rng.normal(0.0, pos_sigma_m, 3),
                               q_body_to_ned_wxyz=np.array([w, x, y, z]))


def _camera_error(a, b) -> tuple[float, float]:
    """Centre distance (m) and rotation angle (rad) between two cameras."""
    turn = Rotation.from_matrix(a.R_world_to_cam @ b.R_world_to_cam.T).magnitude()
    return float(np.linalg.norm(a.centre_ned - b.centre_ned)), float(turn)


def compare(iterations: int = 600, stride: int = 2, pos_noise_m: float = 0.02, att_noise_deg: float = 1.0,
            seed: int = 11) -> list[dict]:
    """Both runs (pose refinement off, on) on the same misplaced keyframes; one dict of figures each."""
    scene = load_scene("room")
    rig = survey_rig(scene, noise_std_m=0.01, seed=3)
    survey = room_survey(rate_hz=2.0)

    def keyframe(i):
        return keyframe_from_rig(rig, survey.times_s[i], survey.positions_ned[i], survey.quats_wxyz[i])

    truth = [keyframe(i) for i in range(0, 24, stride)]  # the first half lap
    rng = np.random.default_rng(seed)
    filed = [_misplaced(kf, rng, pos_noise_m, math.radians(att_noise_deg)) for kf in truth]
    held_out = [TrainingView.from_keyframe(keyframe(i), 0.5) for i in range(1, 24, 4)]
    true_cameras = [TrainingView.from_keyframe(kf, 0.5).camera for kf in truth]
    samples = observed_samples(scene, rig.tof, [k.p_ned for k in truth], [k.q_body_to_ned_wxyz for k in truth])
    runs = []
    for refine_poses in (False, True):
        mapper = Mapper(MapperConfig(refine=RefineConfig(refine_poses=refine_poses)))
        for kf in filed:
            mapper.add_keyframe(kf)

        def score():
            with torch.no_grad():
                return float(np.mean([psnr(mapper.refiner.render(v.camera).rgb, v.rgb) for v in held_out]))

        seeded = score()
        t0 = time.perf_counter()
        mapper.refine(iterations)
        elapsed = time.perf_counter() - t0
        errors = np.array([_camera_error(v.pose.corrected_camera(v.camera), cam)
                           for v, cam in zip(mapper.views, true_cameras)])
        runs.append({
            "refine_poses": refine_poses, "psnr_seeded_db": seeded, "psnr_refined_db": score(),
            "quality": evaluate(scene, mapper.gaussians(), samples),
            "pose_error_cm": 100 * errors[:, 0].mean(), "pose_error_deg": math.degrees(errors[:, 1].mean()),
            "correction_cm": 100 * np.mean([v.pose.offset_m for v in mapper.views]),
            "correction_deg": math.degrees(np.mean([v.pose.angle_rad for v in mapper.views])),
            "iterations_per_s": iterations / elapsed})
    return runs


def _main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=600, help="refinement iterations (all views together)")
    ap.add_argument("--stride", type=int, default=2, help="every n-th frame of the half lap is a keyframe")
    ap.add_argument("--pos-noise", type=float, default=0.02, help="keyframe position error, 1 sigma per axis (m)")
    ap.add_argument("--att-noise-deg", type=float, default=1.0, help="keyframe attitude error, 1 sigma per axis (deg)")
    args = ap.parse_args(argv)
    runs = compare(args.iterations, args.stride, args.pos_noise, args.att_noise_deg)
    n = len(range(0, 24, args.stride))
    print(f"room, {n} keyframes off by {args.pos_noise * 100:g} cm / {args.att_noise_deg:g} deg (1 sigma per axis), "
          f"{args.iterations} iterations")
    for r in runs:
        print(f"pose refinement {'on ' if r['refine_poses'] else 'off'}: held-out PSNR seeded {r['psnr_seeded_db']:.2f} dB, "
              f"refined {r['psnr_refined_db']:.2f} dB; keyframe pose error {r['pose_error_cm']:.2f} cm "
              f"{r['pose_error_deg']:.2f} deg (correction {r['correction_cm']:.2f} cm {r['correction_deg']:.2f} deg); "
              f"{r['iterations_per_s']:.1f} it/s\n  {r['quality']}")


if __name__ == "__main__":
    _main()
