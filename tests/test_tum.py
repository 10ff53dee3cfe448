"""mapping.tum: recordings in the TUM RGB-D layout become keyframes with the right poses and images."""

import math

import cv2
import numpy as np
import pytest

from mapping.camera import Intrinsics
from mapping.tum import RecordingError, open_recording, slerp
from sitl_tests.scenes import load_scene
from sitl_tests.sensors import SensorRig, default_tof, record_flight


def _yaw(y):
    return np.array([math.cos(y / 2), 0, 0, math.sin(y / 2)])


def test_simulator_recording_reads_back_as_the_frames_it_recorded(tmp_path):
    rig = SensorRig(load_scene("wall"), tof=default_tof(noise_std_m=0.0))
    times = [0.0, 0.1, 0.2]
    ps = [np.array([0.0, 0.1 * i, -1.0]) for i in range(3)]
    qs = [_yaw(0.1 * i) for i in range(3)]
    record_flight(rig, tmp_path, times, ps, qs)
    rec = open_recording(tmp_path)
    kfs = list(rec.keyframes())
    assert len(kfs) == 3 and rec.skipped == 0
    for kf, t, p, q in zip(kfs, times, ps, qs):
        assert kf.t_s == pytest.approx(t)
        np.testing.assert_allclose(kf.p_ned, p, atol=1e-9)
        np.testing.assert_allclose(kf.q_body_to_ned_wxyz, q, atol=1e-9)
        rgb, depth = rig.render(p, q)
        np.testing.assert_array_equal(kf.rgb, rgb)
        np.testing.assert_allclose(kf.depth_m, depth, atol=1.0 / 5000 + 1e-6)
    assert kfs[0].depth_mount.intrinsics.width == rig.tof.intrinsics.width


def _write_tum(root, rgb_t, depth_t, gt_rows):
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    with open(root / "rgb.txt", "w") as f:
        f.write("# color images\n")
        for t in rgb_t:
            cv2.imwrite(str(root / f"rgb/{t:.6f}.png"), np.full((4, 5, 3), 100, np.uint8))
            f.write(f"{t:.6f} rgb/{t:.6f}.png\n")
    with open(root / "depth.txt", "w") as f:
        for t in depth_t:
            cv2.imwrite(str(root / f"depth/{t:.6f}.png"), np.full((4, 5), 10000, np.uint16))
            f.write(f"{t:.6f} depth/{t:.6f}.png\n")
    with open(root / "groundtruth.txt", "w") as f:
        f.write("# timestamp tx ty tz qx qy qz qw\n")
        for r in gt_rows:
            f.write(" ".join(f"{x:.9f}" for x in r) + "\n")


def test_benchmark_layout_associates_depth_and_interpolates_poses(tmp_path):
    gt = [[0.0, 0, 0, 0, 0, 0, 0, 1], [1.0, 2.0, 0, 0, 0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)]]
    _write_tum(tmp_path, [0.25, 0.5, 0.9, 1.5], [0.26, 0.49, 0.95, 1.5], gt)
    with pytest.raises(RecordingError, match="intrinsics"):
        open_recording(tmp_path)
    rec = open_recording(tmp_path, intrinsics=Intrinsics(5, 5, 2, 1.5, 5, 4))
    # 0.9 has no depth within 20 ms, 1.5 is past the ground truth
    assert [t for t, _, _ in rec.frames] == [0.25, 0.5] and rec.skipped == 2
    kf = list(rec.keyframes())[1]
    np.testing.assert_allclose(kf.p_ned, [1.0, 0, 0])
    np.testing.assert_allclose(kf.q_body_to_ned_wxyz, [math.cos(math.pi / 8), 0, 0, math.sin(math.pi / 8)], atol=1e-9)
    np.testing.assert_allclose(kf.depth_m, 2.0)


def test_slerp_halfway_and_shortest_arc():
    q0, q1 = _yaw(0.0), _yaw(1.0)
    np.testing.assert_allclose(slerp(q0, q1, 0.5), _yaw(0.5), atol=1e-12)
    np.testing.assert_allclose(np.abs(slerp(q0, -q1, 0.5)), np.abs(_yaw(0.5)), atol=1e-12)


def test_malformed_files_give_clear_errors(tmp_path):
    _write_tum(tmp_path, [0.1], [0.1], [[0.0, 0, 0, 0, 0, 0, 0, 1], [1.0, 0, 0, 0, 0, 0, 0, 1]])
    (tmp_path / "groundtruth.txt").write_text("0.0 1 2 3\n")
    with pytest.raises(RecordingError, match="groundtruth.txt:1: expected 8 columns"):
        open_recording(tmp_path, intrinsics=Intrinsics(5, 5, 2, 1.5, 5, 4))
    (tmp_path / "groundtruth.txt").unlink()
    with pytest.raises(RecordingError, match="groundtruth.txt: missing"):
        open_recording(tmp_path, intrinsics=Intrinsics(5, 5, 2, 1.5, 5, 4))
