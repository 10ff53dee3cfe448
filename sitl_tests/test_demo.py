"""`safer-splat demo` end to end, short: the report is judged on ground truth and the plots are written."""

import json

import pytest

from companion.cli import main

pytestmark = pytest.mark.timeout(240)


def _run(tmp_path, capsys, *extra):
    rc = main(["demo", "--scene", "wall", "--quiet", "--out", str(tmp_path), *extra])
    out = capsys.readouterr().out
    report = json.loads((tmp_path / "report.json").read_text())
    assert rc == 0 and report["collision_ticks"] == 0 and "NO COLLISION" in out
    assert report["min_ground_truth_clearance_m"] >= 0.0
    assert report["interventions"] > 0  # the pilot pushed at the wall and the filter acted
    assert report["setpoints_from_pilot"] > 50
    assert (tmp_path / "demo.png").stat().st_size > 10_000
    return report


def test_short_online_demo_maps_from_empty_and_reports_no_collision(tmp_path, capsys):
    report = _run(tmp_path, capsys, "--duration", "35")  # look around, face, approach, look, then push
    m = report["mapping"]
    assert report["map"].startswith("online") and m["keyframes_mapped"] >= 1 and m["snapshots_applied"] >= 1
    assert report["map_ellipsoids"] > 1000
    assert (tmp_path / "map.ply").exists() and (tmp_path / "map_render.png").stat().st_size > 10_000


def test_short_demo_with_the_prior_map_reports_no_collision(tmp_path, capsys):
    report = _run(tmp_path, capsys, "--duration", "8", "--prior-map")
    assert report["mapping"] is None and not (tmp_path / "map.ply").exists()
