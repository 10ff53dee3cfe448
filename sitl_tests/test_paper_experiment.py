"""The paper's simulation study (Section VI, Fig. 3) at its --quick size, through the command.

Only the structural claims are asserted (the numbers themselves are the study's output, not a
test): `full` and `safer_splat` give the same commands; no method modifies a command far from
obstacles; the ball variant corrects at least as much as `safer_splat`; `safer_splat` never touches
the ground truth on the high-resolution scenes. Plus the pieces the study is built from: the scenes,
the low-resolution merge and the map judge.
"""
import json

import numpy as np
import pytest

from companion import cli
from filter.distance import point_ellipsoid
from loopback import paper_experiment as pe
from sitl_tests import paper_scenes as ps
from sitl_tests.splats import SplatCloud, matrices_to_quats_wxyz

HIGH_RES = ("stonehenge", "statues", "flightroom", "adirondacks")


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    assert cli.main(["experiment", "paper", "--quick", "--quiet", "--out", str(out)]) == 0
    report = json.loads((out / "results.json").read_text())
    return out, report, {s["key"]: s for s in report["scenes"]}


def _column(scene: dict, method: str, key: str) -> np.ndarray:
    return np.array([t[key] for t in scene["methods"][method]["trajectories"]], dtype=float)


def test_command_writes_table_figure_and_results_for_every_scene(study):
    out, report, scenes = study
    assert set(scenes) == set(ps.SCENE_KEYS)
    assert (out / "fig3.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = (out / "table.md").read_text()
    for key in ps.SCENE_KEYS:
        assert f"## {key} " in table
    for method in ("| safer_splat |", "| full (replayed) |", "| ball |", "| means |"):
        assert table.count(method) == len(ps.SCENE_KEYS)
    assert "alpha=3.0" in table and "NeRF-CBF" in table  # the gains and what is not reproduced
    for s in scenes.values():
        for m in pe.CLOSED_LOOP_METHODS:
            assert len(s["methods"][m]["trajectories"]) == report["config"]["trajectories"] == 3


def test_full_and_safer_splat_give_the_same_commands(study):
    _, _, scenes = study
    for key, s in scenes.items():
        full = s["full"]
        assert full["modified_states"] >= 3, key  # the comparison includes steps the filter changed
        assert full["max_abs_diff_mps2"] <= 1e-6, key


def test_no_method_modifies_commands_far_from_obstacles(study):
    _, _, scenes = study
    far_total = 0
    for key, s in scenes.items():
        for m in pe.CLOSED_LOOP_METHODS:
            assert _column(s, m, "far_modified_steps").sum() == 0, (key, m)
            far_total += _column(s, m, "far_steps").sum()
    assert far_total > 1000  # the claim is exercised, not vacuous


def test_ball_variant_corrects_at_least_as_much_as_safer_splat_on_the_same_states(study):
    _, _, scenes = study
    for key, s in scenes.items():
        ball = _column(s, "ball", "control_diff_same_states").mean()
        ours = _column(s, "safer_splat", "control_diff_same_states").mean()
        assert ball >= ours > 0.0, key


def test_safer_splat_never_touches_the_ground_truth_on_high_resolution_scenes(study):
    _, _, scenes = study
    for key in HIGH_RES:
        assert _column(scenes[key], "safer_splat", "min_dist_gt_m").min() >= 0.0, key
        assert _column(scenes[key], "safer_splat", "min_dist_map_m").min() >= 0.0, key


def test_every_start_and_goal_is_clear_of_the_obstacles():
    for key in ps.SCENE_KEYS:
        scene, radius = ps.ground_truth(key)
        fake = ps.PaperScene(key, scene, None, None, np.array([0.0, 0.0, -ps.FLIGHT_ALTITUDE_M]), radius,
                             ps.UNDULATION_M, 0.1)
        starts, goals = pe.endpoints(fake, 100)
        assert scene.signed_distance(np.vstack([starts, goals])).min() >= ps.MIN_START_CLEARANCE_M, key
        assert np.allclose(starts[:, :2], -goals[:, :2]) and np.ptp(starts[:, 2]) > ps.UNDULATION_M


def test_scenes_are_deterministic_and_the_low_resolution_map_is_sparse():
    a = ps.build_scenes(("flightroom", "flightroom_lowres"), "quick")
    b = ps.build_scene("flightroom_lowres", "quick")
    np.testing.assert_array_equal(a["flightroom_lowres"].splats.means, b.splats.means)
    np.testing.assert_array_equal(a["flightroom_lowres"].splats.scales, b.splats.scales)
    low, high = b.splats, b.judge
    assert len(high) > 4 * len(low)
    assert np.median(low.scales.max(axis=1)) > np.median(high.scales.max(axis=1))


def test_low_resolution_gaussians_are_moment_matched_merges():
    # Two flat splats in one 1 m cube, one alone in another.
    means = np.array([[0.2, 0.5, 0.5], [0.8, 0.5, 0.5], [1.5, 0.5, 0.5]])
    scales = np.array([[0.1, 0.1, 0.01], [0.2, 0.1, 0.01], [0.1, 0.1, 0.01]])
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (3, 1))
    cloud = SplatCloud(means, quats, scales, np.ones(3), np.full((3, 3), 0.5))
    merged = ps.merge_to_voxels(cloud, 1.0)
    assert len(merged) == 2
    w = np.array([0.01, 0.02])
    mu = (w[:, None] * means[:2]).sum(0) / w.sum()
    cov = sum(wi * (np.diag(s ** 2) + np.outer(m, m)) for wi, s, m in zip(w, scales[:2], means[:2])) / w.sum()
    cov -= np.outer(mu, mu)
    k = int(np.argmin(np.abs(merged.means[:, 0] - mu[0])))
    np.testing.assert_allclose(merged.means[k], mu, atol=1e-12)
    R = merged.rotations()[k]
    np.testing.assert_allclose(R @ np.diag(merged.scales[k] ** 2) @ R.T, cov, atol=1e-12)
    np.testing.assert_allclose(np.sort(merged.scales[1 - k]), np.sort(scales[2]), atol=1e-12)  # a lone one is kept


def test_map_judge_equals_brute_force_distance_to_the_nearest_ellipsoid():
    rng = np.random.default_rng(4)
    n = 400
    R = np.linalg.qr(rng.normal(size=(n, 3, 3)))[0]
    R[np.linalg.det(R) < 0, :, 0] *= -1.0
    cloud = SplatCloud(rng.uniform(-1, 1, (n, 3)), matrices_to_quats_wxyz(R), rng.uniform(0.005, 0.2, (n, 3)),
                       np.ones(n), np.zeros((n, 3)))
    judge = pe.MapJudge(cloud)
    for _ in range(20):
        points = rng.uniform(-1.3, 1.3, (15, 3))
        brute = min(float(np.min(r.phi * np.sqrt(r.sq_distance)))
                    for r in (point_ellipsoid(p, cloud.means, cloud.quats, cloud.scales) for p in points))
        assert judge.min_signed_distance(points) == pytest.approx(brute, abs=1e-9)
