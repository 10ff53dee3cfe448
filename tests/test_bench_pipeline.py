"""`safer-splat bench pipeline`'s measurement points and table (the run itself: sitl_tests).

Functional only: no assertion on any time figure (benchmarks print those; tests never judge speed).
"""

from __future__ import annotations

import json
import time
from types import SimpleNamespace

import pytest

from loopback.bench_pipeline import _Probe, _stats, format_table
from companion.perception.online_map import STAGES, keyframe_stages


class _Core:
    def __init__(self, sf):
        self.sf = sf
        self.ticks = 0

    def tick(self, now_s):
        self.ticks += 1
        return self.sf.filter(None, None, None)

    def accept(self, msg, now_s):
        return ""  # as ControlCore: stored; the daemon then decides at once through tick


class _Filter:
    def filter(self, p, v, u, d=None, resting=True, margin=0.0):
        return SimpleNamespace(n_candidates=7)


def _daemon():
    sf = _Filter()
    return SimpleNamespace(safety_filter=sf, core=_Core(sf), clock=time.monotonic, _map_time=time.monotonic(),
                           perception=SimpleNamespace(online=None, timesync=None))


def test_probe_times_every_filter_step_but_counts_only_safety_ticks_as_ticks():
    d = _daemon()
    probe = _Probe(d)
    d.core.tick(0.0)  # not recording yet
    probe.recording = True
    for _ in range(3):
        d.core.tick(0.0)
        d.core.accept(object(), 0.0)
        d.core.tick(0.0)  # the decision the accepted setpoint asks for
    probe.close()
    d.core.tick(0.0)
    assert d.core.ticks == 8  # the wrapped methods still run
    assert len(probe.steps_ms) == 6 and all(t >= 0 for t in probe.steps_ms)
    assert len(probe.tick_times) == 3  # the setpoint's decision is not a periodic safety tick
    assert probe.candidates == [7] * 6 and len(probe.map_age_s) == 6 and probe.keyframe_age_s == []


def test_probe_records_garbage_collections_only_while_recording():
    import gc

    probe = _Probe(_daemon())
    gc.collect()
    assert probe.gc_pauses == []
    probe.recording = True
    gc.collect()
    probe.close()
    gc.collect()
    assert [g for g, _ in probe.gc_pauses] == [2] and probe.gc_pauses[0][1] >= 0


def test_stats_and_table_cover_every_mode_and_missing_figures():
    assert _stats([]) == {"n": 0}
    s = _stats([1.0, 2.0, 3.0], 1e3)
    assert s["n"] == 3 and s["p50"] == 2000.0 and s["max"] == 3000.0

    def mode(name, online):
        some = _stats([1.0, 2.0])
        return {"mode": name, "seconds": 1.0, "filter_step_ms": some, "candidates_mean": 3.0, "tick_period_ms": 20.0,
                "tick_interval_ms": some, "tick_jitter_abs_ms": some, "ticks_late_over_period": 0, "decision_overruns": 4,
                "loop_late_max_ms": 7.5, "loop_blocks": 0,
                "gc_collections": 3, "gc_full_collections": 1 if online else 0, "gc_max_pause_ms": 2.0,
                "gc_full_max_pause_ms": 2.0 if online else 0.0,
                "map_age_s": some, "keyframe_age_s": some if online else _stats([]),
                "keyframe_to_filter_s": some if online else _stats([]),
                "snapshot_publish_to_filter_ms": some if online else _stats([]), "snapshots_applied_during": 2,
                "map_size_end": 10, "frontier_discs_end": 0, "keyframes_mapped_during": 1, "keyframes_mapped": 1, "keyframes_dropped": 0,
                "setpoints_filtered": 5, "setpoints_modified": 1, "min_clearance_m": 0.1, "first_map_wait_s": 0.5,
                "keyframe_captured_to_filter_s": some if online else _stats([]),
                "keyframe_stages_ms": {name: some if online else _stats([]) for name, _, _ in STAGES},
                "keyframes_not_applied": 0,
                "filter": {"alpha": 3.0, "beta": 3.0, "robot_radius_m": 0.25, "epsilon_m": 0.05,
                           "accel_limit_mps2": 5.0, "variant": "safer_splat"}}

    report = {"scene": "room", "cpus": 2, "pilot": {"setpoint_hz": 20.0, "push_mps2": 2.0, "lateral_mps2": 1.5,
                                                    "lateral_hz": 0.25},
              "modes": [mode("online", True), mode("prior_ply", False), mode("prior_scene", False)]}
    text = format_table(report)
    assert "online" in text and "prior_ply" in text and "prior_scene" in text
    assert "filter step p99 ms" in text and "tick |jitter| p99 ms" in text and "n/a" in text
    assert "GC longest pause ms" in text
    assert "decision overruns (braked)" in text and "loop timer late max ms" in text
    assert "kf captured->filter p50 s" in text and all(name in text for name, _, _ in STAGES)


def test_keyframe_stages_follow_each_keyframe_to_the_first_applied_snapshot_that_holds_it():
    intake = [(5.0, 100.10, 100.12), (6.0, 101.10, 101.15), (7.0, 102.10, 102.11)]
    worker = [
        {"t_s": 4.0, "submitted": 99.0, "sent": 99.0, "received": 99.1, "seeded": 99.2, "published": 99.3,
         "version": 1},  # before the window
        {"t_s": 5.0, "submitted": 100.12, "sent": 100.12, "received": 100.2, "seeded": 100.25, "published": 100.3,
         "version": 2},
        {"t_s": 6.0, "submitted": 101.15, "sent": 101.3, "received": 101.4, "seeded": 101.45, "published": 101.5,
         "version": 4},
        {"t_s": 7.0, "submitted": 102.11, "sent": 102.11},  # not mapped (yet)
    ]
    # Version 4 was lapped by the follower: the first snapshot applied with it is version 5.
    history = [(2, 5.0, 100.3, 100.31, 100.33, 100.36), (3, 5.0, 100.8, 100.8, 100.82, 100.84),
               (5, 6.0, 101.7, 101.7, 101.72, 101.75)]
    got = keyframe_stages(intake, worker, history, lambda vehicle_s: vehicle_s + 95.0, since_s=100.0)
    assert set(got) == {name for name, _, _ in STAGES} | {"total", "not_applied"}
    assert got["not_applied"] == 1
    assert got["total"] == pytest.approx([0.36, 0.75])  # captured at 100.0 and 101.0 (monotonic)
    assert got["capture -> daemon"] == pytest.approx([0.10, 0.10])
    assert got["pairing / pose wait"] == pytest.approx([0.02, 0.05])
    assert got["daemon queue"] == pytest.approx([0.0, 0.15])
    assert got["follower notices"] == pytest.approx([0.01, 0.2])
    assert got["update_map"] == pytest.approx([0.03, 0.03])
    for name, _, _ in STAGES:  # the stages add up to the total
        assert len(got[name]) == 2
    assert [sum(got[name][i] for name, _, _ in STAGES) for i in range(2)] == pytest.approx(got["total"])


def _measure_that_writes_to_stdout(mode, seconds, seed, out, prior_ply):
    """Stands in for a flight: writes to stdout as any of its processes might (a library's print, a
    process whose structlog is not configured: `rasterizer_backend` on stdout), itself and from a
    process of its own."""
    import multiprocessing as mp
    import os

    print("a stray line from the mode's process", flush=True)
    os.write(1, b"raw bytes on file descriptor 1\n")
    child = mp.get_context("spawn").Process(target=_log_like_an_unconfigured_worker)
    child.start()
    child.join()
    return {"mode": mode, "seconds": seconds}


def _log_like_an_unconfigured_worker():
    import structlog

    structlog.get_logger().info("rasterizer_backend", backend="cpu", reason="cuda not available")


def test_json_output_is_exactly_one_json_document_whatever_the_flights_processes_print(capfd):
    from loopback.bench_pipeline import run

    report = run(0.1, as_json=True, modes=("prior_scene",), measure=_measure_that_writes_to_stdout)
    out, err = capfd.readouterr()  # file descriptor 1 of this process and of every process it started
    assert json.loads(out) == report and out.count("\n") == 1
    assert report["modes"] == [{"mode": "prior_scene", "seconds": 0.1}]
    assert "a stray line" in err and "raw bytes" in err and "rasterizer_backend" in err  # not lost: on stderr
    assert "bench pipeline: prior_scene" in err  # the progress line
