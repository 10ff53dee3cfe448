"""`safer-splat bench pipeline`: what online mapping costs the control loop, in one run.

The simulated loopback (`sitl_tests.online_loopback`: simulated vehicle, simulator sensor server,
the real `Daemon`) on the `room` scene, three times, each in a fresh spawned process:

* **online**: the daemon starts with no map; the ToF + RGB stream feeds its keyframe intake and the
  mapping worker process seeds and trains the map while the pilot flies; snapshots are swapped into
  the filter as they come; the map is saved (PLY) when the daemon stops;
* **prior, same map**: mapping off: the map the online run saved, loaded at start as a prior map
  (what `map.source: ply` loads), no sensor source, no mapping worker, and the sensor server
  stopped before the flight (nothing renders). The same map density as online, so the difference
  is what mapping costs the control loop;
* **prior, scene map**: the same with the scene's synthetic splat map (`map.source: scene`), a far
  denser map (3 cm spacing on every surface) than the online one: more candidates per step.

The pilot (a raw pymavlink GCS, 20 Hz acceleration setpoints, as in the end-to-end tests) waits for
the first map, switches to offboard and pushes at the far wall (+x, 2 m/s^2) with a lateral
sinusoid (1.5 m/s^2 at 0.25 Hz), so the filter holds the vehicle off the wall and slides it along for
most of `--seconds`; then it retreats at a walking pace (`sitl_tests.online_loopback.back_off`: what
is behind it may never have been seen) before it stops. Measured during those seconds, in the
daemon process, with no change to the daemon: its `SafetyFilter.filter`, `ControlCore.tick` and
`ControlCore.accept` are wrapped on the instance (one `time.perf_counter` pair per call):

* filter step: the time of each `filter` call (safety tick and setpoint path alike), ms;
* safety tick: the intervals between successive periodic safety-tick evaluations (`tick` calls other
  than the one a newly accepted setpoint asks for at once) against the configured period; jitter =
  interval - period. A tick whose decision did not come within the budget braked without one and is
  not among them: those are counted as decision overruns;
* snapshot age at the filter, at each filter step: seconds since the map it filters against was
  swapped in (`Daemon._map_time`), and for the online map the age of its newest keyframe (vehicle
  clock through the TIMESYNC offset) at that moment;
* per applied snapshot: publish -> held by the filter (the follower's latency), and the age of its
  newest keyframe when the filter took it (refinement-only snapshots included: they carry the newest
  keyframe of their map, so between keyframes this figure grows with the keyframe interval);
* per keyframe submitted during the flight: captured (its time, vehicle clock) -> the filter holds the
  first snapshot that includes it, and where that time goes (`companion.perception.online_map.STAGES`);
* the daemon's own loop watch (`Daemon._watch_loop`): the latest its 5 ms timer fired during the flight (a
  block of the event loop of B ms shows as B - 5 .. B) and how many timers were 15 ms or more late (a
  block of up to 20 ms);
* Python's garbage collections in the daemon's process (`gc.callbacks`): how many, how many of the
  full (generation 2) kind, and the longest pause. A collection stops every thread of the process,
  the safety tick included; the long tick intervals line up with the full collections.

Caveat: in this loopback the vehicle simulator, the sensor server and the pilot share the daemon's
interpreter (threads, one GIL); on a drone they do not. Both configurations carry the vehicle and the
pilot; only the online one renders sensors, and on a drone that load is not on the companion at all.
The mapping worker is a separate process (nice'd, `mapping.torch_threads` threads) in both the
loopback and a deployment.
"""

from __future__ import annotations

import gc
import json
import math
import multiprocessing as mp
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from companion.perception.online_map import STAGES

SCENE = "room"
SETPOINT_HZ = 20.0
PUSH_MPS2 = 2.0
LATERAL_MPS2 = 1.5
LATERAL_HZ = 0.25
BACK_OFF_S = 1.5
FIRST_MAP_GAUSSIANS = 1000
MODES = ("online", "online_unseen_ignored", "prior_ply", "prior_scene")


class _Probe:
    """Timing wrappers on one daemon's filter and control core (instance attributes; the classes
    are untouched). Records only while `recording` is set. All calls come from the daemon's loop
    thread, except the follower's snapshot swaps (read here, never written)."""

    def __init__(self, daemon):
        self.daemon = daemon
        self.recording = False
        self.steps_ms: list[float] = []
        self.candidates: list[int] = []
        self.map_age_s: list[float] = []
        self.keyframe_age_s: list[float] = []
        self.tick_times: list[float] = []
        self._setpoint_waiting = False
        online = daemon.perception.online
        self._applied = online.applied if online is not None else None
        self._timesync = daemon.perception.timesync
        self._follower = online.follower if online is not None else None
        self._seen_version = self._follower.applied_version if online is not None else 0
        self.publish_to_filter_s: list[float] = []
        self.gc_pauses: list[tuple[int, float]] = []  # (generation, ms) of the collections while recording
        self._gc_start = 0.0

        def on_gc(phase, info):
            if phase == "start":
                self._gc_start = time.perf_counter()
            elif self.recording:
                self.gc_pauses.append((info["generation"], (time.perf_counter() - self._gc_start) * 1e3))

        self._on_gc = on_gc
        gc.callbacks.append(on_gc)
        sf, core = daemon.safety_filter, daemon.core
        filter_fn, tick_fn, accept_fn = sf.filter, core.tick, core.accept

        def filter_timed(*args, **kwargs):
            t0 = time.perf_counter()
            res = filter_fn(*args, **kwargs)
            dt = time.perf_counter() - t0
            if self.recording:
                self.steps_ms.append(dt * 1e3)
                self.candidates.append(res.n_candidates)
                now = daemon.clock()
                self.map_age_s.append(now - daemon._map_time)
                if self._applied:
                    vt = self._timesync.vehicle_time_s(now)
                    map_time = self._applied[-1][1]
                    if vt is not None and map_time > 0:
                        self.keyframe_age_s.append(vt - map_time)
                if self._follower is not None and self._follower.applied_version != self._seen_version:
                    self._seen_version = self._follower.applied_version
                    self.publish_to_filter_s.append(self._follower.last_latency_s)
            return res

        def tick_timed(now_s):
            if self._setpoint_waiting:  # the decision a setpoint asked for, not a periodic tick
                self._setpoint_waiting = False
            elif self.recording:
                self.tick_times.append(time.perf_counter())
            return tick_fn(now_s)

        def accept_timed(msg, now_s):
            why = accept_fn(msg, now_s)
            self._setpoint_waiting = self._setpoint_waiting or not why
            return why

        sf.filter, core.tick, core.accept = filter_timed, tick_timed, accept_timed

    def close(self) -> None:
        """Stop watching the garbage collector (the wrappers stay, recording nothing)."""
        self.recording = False
        if self._on_gc in gc.callbacks:
            gc.callbacks.remove(self._on_gc)


def _pilot_accel(t_s: float) -> tuple[float, float, float]:
    return PUSH_MPS2, LATERAL_MPS2 * math.sin(2.0 * math.pi * LATERAL_HZ * t_s), 0.0


def _stats(values, scale: float = 1.0) -> dict:
    a = np.asarray(values, dtype=float) * scale
    if a.size == 0:
        return {"n": 0}
    return {"n": int(a.size), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}


def _run_mode(mode: str, seconds: float, seed: int, out_dir: str, prior_ply: str | None, queue,
              measure=None) -> None:
    # This process reports through `queue` only. Whatever it or a process it starts writes to stdout
    # goes to stderr, so the parent's stdout holds the report alone: with --json, exactly one JSON
    # document. (The mapping worker's structlog lines follow `_measure`'s configure_logging to stderr
    # by themselves, `worker_log_setup`; this catches what anything else prints to fd 1.)
    if sys.stdout is not None:
        sys.stdout.flush()
    os.dup2(2, 1)
    try:
        queue.put((measure or _measure)(mode, seconds, seed, Path(out_dir), prior_ply))
    except BaseException as exc:  # noqa: BLE001 - reported to the parent, which exits non-zero
        queue.put({"mode": mode, "error": f"{type(exc).__name__}: {exc}"})
        raise


def _measure(mode: str, seconds: float, seed: int, out: Path, prior_ply: str | None) -> dict:
    from pymavlink.dialects.v20 import common as mavlink

    from sitl_tests.ground_truth import read_log
    from sitl_tests.online_loopback import back_off, online_loopback, stop_sensor_server, wait_for_map
    from sitl_tests.vehicle_testing import RawClient, wait_until

    from companion.control.setpoints import ACCEL_ONLY_MASK
    from companion.perception.map_source import load_map
    from companion.service.logging_setup import configure_logging

    configure_logging("error", stream=sys.stderr)  # keep the figures' stdout clean
    overrides = {"online": {}, "online_unseen_ignored": {"unseen_space": {"mode": "ignore"}}, "prior_ply": {"map": {"source": "ply", "ply_path": prior_ply}, "sensors": {}},
                 "prior_scene": {"map": {"source": "scene", "scene": SCENE}, "sensors": {}}}[mode]
    t_setup = time.monotonic()
    with online_loopback(out, SCENE, seed=seed, **overrides) as (vehicle, daemon, gcs_port, server):
        if not mode.startswith("online"):
            # online_loopback always starts the daemon with an empty map: load the prior the way
            # `safer-splat run` does (map_source.load_map from the map section) and swap it in.
            stop_sensor_server(server)  # no sensors: nothing renders in this process
            m = daemon.cfg.map
            daemon.update_map(load_map(m.source, m.scene, m.ply_path, m.confidence_scale))
        probe = _Probe(daemon)
        client = RawClient(gcs_port)
        try:
            client.wait_msg("ATTITUDE", timeout_s=60)
            first_map_s = wait_for_map(daemon, FIRST_MAP_GAUSSIANS, timeout_s=180)
            t0 = time.monotonic()
            client.stream(lambda: client.setpoint(ACCEL_ONLY_MASK, acc=_pilot_accel(time.monotonic() - t0)),
                          rate_hz=SETPOINT_HZ)
            wait_until(lambda: daemon.counters.setpoints_filtered > 2, timeout_s=30, what="setpoints filtered")
            if client.set_offboard().result != mavlink.MAV_RESULT_ACCEPTED:
                raise RuntimeError("the vehicle refused offboard")
            mapping_before = daemon.perception.counters().get("mapping", {})
            overruns_before = daemon.counters.decision_overruns
            loop_blocks_before = daemon.counters.loop_blocks
            daemon.counters.loop_late_max_ms = 0.0  # the flight's own worst, not the start-up's
            probe.recording = True
            time.sleep(seconds)
            probe.close()
            overruns = daemon.counters.decision_overruns - overruns_before
            loop_blocks = daemon.counters.loop_blocks - loop_blocks_before
            loop_late_max_ms = daemon.counters.loop_late_max_ms
            mapping_after = daemon.perception.counters().get("mapping", {})
            map_size = daemon.safety_filter.map_size
            frontier_discs = daemon.unseen.frontier_size()
            back_off(client, vehicle, (-1.0, 0.0, 0.0), seconds=BACK_OFF_S)
            modified, filtered = daemon.counters.setpoints_modified, daemon.counters.setpoints_filtered
        finally:
            client.stop_stream()
            client.close()
        applied = list(daemon.perception.online.applied) if daemon.perception.online is not None else []
        timesync = daemon.perception.timesync
        stages = daemon.perception.keyframe_stages(t0) if daemon.perception.online is not None else None
    truth = read_log(out / "truth.csv")
    period_s = 1.0 / daemon.cfg.control.safety_tick_hz
    intervals = np.diff(np.asarray(probe.tick_times))
    kf_lat = []  # snapshots applied during the flight: their newest keyframe -> held by the filter
    for applied_mono, map_time_s, _ in applied:
        if applied_mono >= t0:
            vt = timesync.vehicle_time_s(applied_mono)
            if vt is not None and map_time_s > 0:
                kf_lat.append(vt - map_time_s)
    c = daemon.perception.counters()
    fc = daemon.cfg.filter
    report = {
        "mode": mode,
        "seconds": seconds,
        "setup_s": round(t0 - t_setup, 1),
        "first_map_wait_s": round(first_map_s, 2),
        "filter_step_ms": _stats(probe.steps_ms),
        "candidates_mean": float(np.mean(probe.candidates)) if probe.candidates else 0.0,
        "tick_period_ms": period_s * 1e3,
        "tick_interval_ms": _stats(intervals, 1e3),
        "tick_jitter_abs_ms": _stats(np.abs(intervals - period_s), 1e3),
        "ticks_late_over_period": int(np.sum(intervals > 2.0 * period_s)),
        "decision_overruns": int(overruns),
        "loop_late_max_ms": float(loop_late_max_ms),
        "loop_blocks": int(loop_blocks),
        "gc_collections": len(probe.gc_pauses),
        "gc_full_collections": sum(1 for g, _ in probe.gc_pauses if g == 2),
        "gc_max_pause_ms": max((ms for _, ms in probe.gc_pauses), default=0.0),
        "gc_full_max_pause_ms": max((ms for g, ms in probe.gc_pauses if g == 2), default=0.0),
        "map_age_s": _stats(probe.map_age_s),
        "keyframe_age_s": _stats(probe.keyframe_age_s),
        "keyframe_to_filter_s": _stats(kf_lat),
        "snapshot_publish_to_filter_ms": _stats(probe.publish_to_filter_s, 1e3),
        "keyframe_captured_to_filter_s": _stats(stages["total"] if stages else []),
        "keyframe_stages_ms": {name: _stats(stages[name] if stages else [], 1e3) for name, _, _ in STAGES},
        "keyframes_not_applied": stages["not_applied"] if stages else 0,
        "map_size_end": int(map_size),
        "frontier_discs_end": int(frontier_discs),
        "keyframes_mapped": int(mapping_after.get("keyframes_mapped", 0)),
        "keyframes_mapped_during": int(mapping_after.get("keyframes_mapped", 0)
                                       - mapping_before.get("keyframes_mapped", 0)),
        "keyframes_dropped": int(mapping_after.get("dropped", 0)),
        "snapshots_applied_during": int(mapping_after.get("snapshots_applied", 0)
                                        - mapping_before.get("snapshots_applied", 0)),
        "setpoints_filtered": int(filtered),
        "setpoints_modified": int(modified),
        "min_clearance_m": float(np.nanmin(truth["clearance_m"])),
        "filter": {"alpha": fc.alpha, "beta": fc.beta, "robot_radius_m": fc.robot_radius_m,
                   "epsilon_m": fc.epsilon_m, "accel_limit_mps2": fc.accel_limit_mps2, "variant": fc.variant},
        "mapping": {"torch_threads": daemon.cfg.mapping.torch_threads, "nice": daemon.cfg.mapping.nice,
                    "refine_iterations": daemon.cfg.mapping.refine_iterations},
    }
    if mode == "online":
        report["map_ply"] = str(out / "map.ply")
    return report


def run(seconds: float, as_json: bool, seed: int = 0, modes=MODES, measure=None) -> dict:
    """Fly `modes` (a subset of MODES, in that order; prior_ply needs online) and print the report
    on stdout, alone (progress goes to stderr). `measure`: a module-level stand-in for `_measure`,
    run in each mode's process (tests)."""
    modes = [m for m in MODES if m in modes]
    if "prior_ply" in modes and "online" not in modes:
        raise ValueError("bench pipeline: prior_ply flies the map the online run saved; it needs online")
    ctx = mp.get_context("spawn")
    results = []
    with tempfile.TemporaryDirectory(prefix="bench_pipeline_") as tmp:
        prior_ply = None
        for mode in modes:
            print(f"bench pipeline: {mode} ({seconds:g} s of flight) ...", file=sys.stderr, flush=True)
            out = Path(tmp) / mode
            out.mkdir()
            queue = ctx.Queue()
            proc = ctx.Process(target=_run_mode, args=(mode, seconds, seed, str(out), prior_ply, queue, measure),
                               name=f"bench-pipeline-{mode}")
            proc.start()
            result = queue.get()
            proc.join()
            if "error" in result:
                raise RuntimeError(f"bench pipeline {mode}: {result['error']}")
            if mode == "online":
                if not Path(result["map_ply"]).exists():
                    raise RuntimeError("bench pipeline: the online run saved no map")
                prior_ply = result.pop("map_ply")
                from mapping.ply import read_ply

                result["map_saved_gaussians"] = len(read_ply(prior_ply))
            results.append(result)
    report = {"scene": SCENE, "cpus": os.cpu_count(), "pilot": {
        "setpoint_hz": SETPOINT_HZ, "push_mps2": PUSH_MPS2, "lateral_mps2": LATERAL_MPS2, "lateral_hz": LATERAL_HZ},
        "modes": results}
    if as_json:
        print(json.dumps(report))
    else:
        print(format_table(report))
    return report


def _f(d: dict, key: str, fmt: str = "{:.3f}") -> str:
    return fmt.format(d[key]) if d.get("n") else "n/a"


def _p50_max(d: dict) -> str:
    return f"{d['p50']:.0f} / {d['max']:.0f}" if d.get("n") else "n/a"


def format_table(report: dict) -> str:
    m0 = report["modes"][0]
    f = m0["filter"]
    lines = [
        f"bench pipeline: scene {report['scene']}, {m0['seconds']:g} s of flight per mode, {report['cpus']} CPUs; "
        f"pilot {report['pilot']['push_mps2']:g} m/s^2 at the far wall + {report['pilot']['lateral_mps2']:g} m/s^2 "
        f"lateral at {report['pilot']['lateral_hz']:g} Hz, {report['pilot']['setpoint_hz']:g} Hz setpoints",
        f"filter {f['variant']} alpha={f['alpha']:g} beta={f['beta']:g} r={f['robot_radius_m']:g} "
        f"eps={f['epsilon_m']:g} a_max={f['accel_limit_mps2']:g}; safety tick period {m0['tick_period_ms']:g} ms",
        "",
        f"{'':<28}" + "".join(f"{r['mode']:>16}" for r in report["modes"]),
    ]

    def row(label: str, fn) -> None:
        lines.append(f"{label:<28}" + "".join(f"{fn(r):>16}" for r in report["modes"]))

    row("filter steps", lambda r: str(r["filter_step_ms"]["n"]))
    for k in ("p50", "p99", "max"):
        row(f"filter step {k} ms", lambda r, k=k: _f(r["filter_step_ms"], k))
    row("candidates / step (mean)", lambda r: f"{r['candidates_mean']:.1f}")
    row("safety ticks", lambda r: str(r["tick_interval_ms"]["n"] + 1 if r["tick_interval_ms"]["n"] else 0))
    for k in ("p50", "p99", "max"):
        row(f"tick interval {k} ms", lambda r, k=k: _f(r["tick_interval_ms"], k, "{:.2f}"))
    for k in ("p50", "p99", "max"):
        row(f"tick |jitter| {k} ms", lambda r, k=k: _f(r["tick_jitter_abs_ms"], k, "{:.2f}"))
    row("ticks > 2 periods apart", lambda r: str(r["ticks_late_over_period"]))
    row("decision overruns (braked)", lambda r: f"{r['decision_overruns']}")
    row("loop timer late max ms", lambda r: f"{r['loop_late_max_ms']:.1f}")
    row("loop timers >= 15 ms late", lambda r: f"{r['loop_blocks']}")
    row("GC runs / full (gen 2)", lambda r: f"{r['gc_collections']} / {r['gc_full_collections']}")
    row("GC longest pause ms", lambda r: f"{r['gc_max_pause_ms']:.1f}")
    row("GC longest full pause ms", lambda r: f"{r['gc_full_max_pause_ms']:.1f}" if r["gc_full_collections"] else "n/a")
    row("map age at filter p50 s", lambda r: _f(r["map_age_s"], "p50", "{:.2f}"))
    row("map age at filter max s", lambda r: _f(r["map_age_s"], "max", "{:.2f}"))
    row("newest keyframe age p50 s", lambda r: _f(r["keyframe_age_s"], "p50", "{:.2f}"))
    row("newest keyframe age max s", lambda r: _f(r["keyframe_age_s"], "max", "{:.2f}"))
    row("newest kf -> filter p50 s", lambda r: _f(r["keyframe_to_filter_s"], "p50", "{:.2f}"))
    row("newest kf -> filter max s", lambda r: _f(r["keyframe_to_filter_s"], "max", "{:.2f}"))
    row("keyframes (stages below)", lambda r: str(r.get("keyframe_captured_to_filter_s", {}).get("n", 0)))
    row("kf captured->filter p50 s", lambda r: _f(r.get("keyframe_captured_to_filter_s", {}), "p50", "{:.2f}"))
    row("kf captured->filter max s", lambda r: _f(r.get("keyframe_captured_to_filter_s", {}), "max", "{:.2f}"))
    row("kf stages p50 / max ms", lambda r: "")
    for name, _, _ in STAGES:
        row(f"  {name}", lambda r, name=name: _p50_max(r.get("keyframe_stages_ms", {}).get(name, {})))
    row("kf submitted, not applied", lambda r: str(r.get("keyframes_not_applied", 0)))
    row("publish -> filter p50 ms", lambda r: _f(r["snapshot_publish_to_filter_ms"], "p50", "{:.1f}"))
    row("publish -> filter max ms", lambda r: _f(r["snapshot_publish_to_filter_ms"], "max", "{:.1f}"))
    row("snapshots applied (flight)", lambda r: str(r["snapshots_applied_during"]))
    row("map size at the end", lambda r: str(r["map_size_end"]))
    row("  of which frontier discs", lambda r: str(r["frontier_discs_end"]))
    row("keyframes mapped (flight)", lambda r: str(r["keyframes_mapped_during"]))
    row("keyframes mapped / dropped", lambda r: f"{r['keyframes_mapped']} / {r['keyframes_dropped']}")
    row("setpoints filtered / mod.", lambda r: f"{r['setpoints_filtered']} / {r['setpoints_modified']}")
    row("min clearance (truth) m", lambda r: f"{r['min_clearance_m']:.3f}")
    row("first map after s", lambda r: f"{r['first_map_wait_s']:.1f}")
    lines += [
        "",
        "online: empty map at start, sensors on, the mapping worker seeds and trains during the flight (map saved "
        f"at the end: {report['modes'][0].get('map_saved_gaussians', '?')} Gaussians), the frontier of observed space "
        "in the filter's map (unseen_space block); online_unseen_ignored: the same with unseen_space ignore (the "
        "frontier's share of the cost); prior_ply: that saved map "
        "at start, prior_scene: the scene's splat map at start; both with no sensors and no worker.",
        "map age = since the filter's map was swapped in (prior: since load); newest keyframe age = vehicle time "
        "minus the newest keyframe in the filter's map; newest kf -> filter: that age at each snapshot swapped in "
        "(refinement-only ones included); kf captured -> filter: per keyframe, until the filter holds a map with it, "
        "and its stages; jitter = tick interval - period.",
        "vehicle simulator, pilot (and, online, the sensor renderer) share the daemon's process in this loopback.",
    ]
    return "\n".join(lines)
