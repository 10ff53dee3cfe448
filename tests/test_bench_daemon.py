"""`safer-splat bench daemon` runs end to end at low rates and reports what it measured.

Functional only: no assertion on any time figure (benchmarks print those; tests never judge speed).
"""

from __future__ import annotations

import json

import pytest

from companion import cli
from loopback.bench_daemon import run, setpoint_accel

pytestmark = pytest.mark.timeout(60)


def test_setpoint_accelerations_are_unique_float32_exact_and_never_zero():
    keys = [setpoint_accel(i) for i in range(5000)]
    assert len(set(keys)) == len(keys)
    assert all(0.5 <= a < 1.5 and 0.5 <= b < 1.5 for a, b in keys)
    assert all((a * 1024).is_integer() and (b * 1024).is_integer() for a, b in keys)


def test_short_run_relays_everything_and_the_daemon_forwards_the_accelerations_exactly(capsys):
    rep = run(seconds=1.0, other_rate_hz=100.0, rounds=1, as_json=True)
    printed = json.loads(capsys.readouterr().out)
    assert printed["parameters"] == rep["parameters"]
    assert rep["parameters"]["seconds"] == 1.0 and rep["parameters"]["other_rate_hz"] == 100.0
    for key in ("added_p50_ms", "added_p99_ms", "target", "vehicle_telemetry"):
        assert key in rep
    for name in ("daemon", "relay"):
        path = rep[name]
        for key in ("p50_ms", "p99_ms", "max_ms", "seconds", "setpoints", "other", "other_gcs_to_vehicle",
                    "other_vehicle_to_gcs"):
            assert key in path, (name, key)
        sp = path["setpoints"]
        assert sp["sent"] > 10 and sp["lost"] == 0 and sp["received"] == sp["sent"], (name, sp)
        assert sp["exact_accel"] == sp["sent"] and sp["unmatched"] == 0, (name, sp)
        for stream in ("other_gcs_to_vehicle", "other_vehicle_to_gcs"):
            assert path[stream]["sent"] > 10 and path[stream]["lost"] == 0, (name, stream, path[stream])
        assert path["p50_ms"] is not None and path["max_ms"] >= path["p99_ms"] >= path["p50_ms"] > 0
    d, r = rep["daemon"], rep["relay"]
    # The daemon path really intercepted, filtered and re-sent (component 191), unchanged far from the wall;
    # the plain relay path forwarded the GCS's own frames and the filter never ran.
    assert d["setpoints"]["from_daemon"] == d["setpoints"]["sent"] and d["setpoints"]["from_gcs"] == 0
    assert d["daemon_counters"]["setpoints_filtered"] == d["setpoints"]["sent"]
    assert d["daemon_counters"]["setpoints_modified"] == 0
    assert r["setpoints"]["from_gcs"] == r["setpoints"]["sent"] and r["setpoints"]["from_daemon"] == 0
    assert r["daemon_counters"]["setpoints_filtered"] == 0 and r["relay_counters"]["intercepted"] == 0
    assert r["daemon_counters"]["commands_sent"] == 0  # the daemon was idle during the baseline
    tel = rep["vehicle_telemetry"]
    assert tel["odometry_sent"] > 0 and tel["odometry_lost"] == 0


def test_cli_rejects_bad_parameters(capsys):
    assert cli.main(["bench", "daemon", "--seconds", "0"]) == 2
    assert "--seconds" in capsys.readouterr().err
