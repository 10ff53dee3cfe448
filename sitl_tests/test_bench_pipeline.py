"""`safer-splat bench pipeline` runs end to end (three short loopback flights) and reports what it
measured. Functional only: no assertion on any time figure (benchmarks print those)."""

from __future__ import annotations

import json

import pytest

from companion import cli

pytestmark = pytest.mark.timeout(300)


def test_short_run_measures_filter_steps_ticks_and_snapshots_in_each_configuration(capfd):
    # online_unseen_ignored is online with one config key changed: left out to keep the suite short
    assert cli.main(["bench", "pipeline", "--seconds", "2", "--json", "--modes", "online,prior_ply,prior_scene"]) == 0
    rep = json.loads(capfd.readouterr().out)  # every process's stdout: one JSON document
    modes = {m["mode"]: m for m in rep["modes"]}
    assert list(modes) == ["online", "prior_ply", "prior_scene"]
    for m in modes.values():
        assert m["filter_step_ms"]["n"] > 10 and m["tick_interval_ms"]["n"] > 10, m["mode"]
        assert m["setpoints_filtered"] > 10 and m["map_size_end"] > 0, m["mode"]
        assert m["min_clearance_m"] >= 0.0, m["mode"]
    online = modes["online"]
    assert online["keyframes_mapped"] >= 1 and online["keyframe_age_s"]["n"] > 0
    # mapping off: no keyframes, no snapshots, the online run's saved map as the prior
    for name in ("prior_ply", "prior_scene"):
        assert modes[name]["keyframes_mapped"] == 0 and modes[name]["snapshots_applied_during"] == 0
    # the prior's splats, and the frontier of the observed-space record saved beside it (unseen_space block)
    prior = modes["prior_ply"]
    assert 0 < prior["map_size_end"] - prior["frontier_discs_end"] <= online["map_saved_gaussians"]
    assert prior["frontier_discs_end"] > 0 and modes["prior_scene"]["frontier_discs_end"] == 0
