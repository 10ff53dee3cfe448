"""`safer-splat bench filter`: filter step time vs map size, pruned against `full`, on one trajectory.

For each map size a fresh process (so peak RSS is that size's own) builds the deterministic
benchmark world (`sitl_tests.splats.benchmark_world`: identical 2 m cells of flat splats on a wall, a
box, a pillar and a thin pole, tiled at fixed density, cell (0,0) at the origin), flies a PD pilot
through the pruned filter at 50 Hz from the origin at each obstacle of cell (0,0) in turn, records
every (p, v, u_des), then replays a subset of those exact states through the `full` variant. Both
are timed per step with time.perf_counter; the commands of the two are compared.

The worst case, not p99, is what bounds the vehicle's reaction: each size also times an adversarial
sweep, a state per speed in ADVERSARIAL_SPEEDS_MPS (2 m/s to 1e30 m/s: huge but finite) from each of
ADVERSARIAL_RANGES_M short of each obstacle of cell (0,0), flying at it with the pilot's demand at the
box. Such states once made one step take 4-7 s (the slack QP ran to piqp's iteration limit); the
filter's time budget (FilterConfig.time_budget_s) now ends them with braking. The report gives the
sweep's worst step and its outcomes, and the worst step of all.

A vehicle whose estimate is poor flies with the robot inflated by a margin (`companion.control.estimate_guard`, up to
~1 m on PX4's GPS set-up), and a margin that grows near a surface leaves the state deep inside the inflated
barrier, where the bounded QP is infeasible and thousands of ellipsoids meet the robot. The margin sweep times
MARGIN_STEPS consecutive steps (drifting 1 cm a step at the obstacle, at 0.3 m/s) from half of each margin of
MARGINS_M inside each obstacle of cell (0,0)'s inflated barrier, pushing at it at the box: its step times and outcomes are reported beside the rest.

With `frontier`, the map also holds the frontier of observed free space as the filter gets it with
`unseen_space: block` (`companion.control.unseen_space`): the record is the 10 cm voxels of cell (0,0)'s 4 x 4 x 2 m
box (the flight's) whose centre is more than 0.15 m from every surface, as depth carving leaves it, and its
frontier (in front of each surface and at the box's sides) joins the splats as discs.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import resource
import sys
import time
from dataclasses import asdict

import numpy as np

from filter import EllipsoidSet, FilterConfig, SafetyFilter

#: Legs of the benchmark flight: goals beyond each obstacle of cell (0,0), NED metres.
GOALS_NED = ((2.0, 0.0, -1.0), (0.3, 1.6, -1.0), (-1.6, -1.6, -1.0), (-1.6, 1.6, -1.0))
LEG_STEPS = 100
DT_S = 0.02
SPEED_MPS = 2.0
#: The adversarial sweep (module docstring): obstacles of cell (0,0), ranges short of them, speeds at them.
ADVERSARIAL_TARGETS_NED = ((1.0, 0.0, -1.0), (0.3, 1.0, -1.0), (-1.0, -1.0, -1.0), (-1.0, 1.0, -1.0))
ADVERSARIAL_RANGES_M = (0.3, 1.0, 3.0)
ADVERSARIAL_SPEEDS_MPS = (2.0, 5.0, 8.0, 20.0, 1e3, 1e6, 1e30)
#: The margin sweep (module docstring): margins (m), how deep into each the steps start (share), steps each.
MARGINS_M = (0.5, 1.0)
MARGIN_DEPTH_SHARE = 0.5
MARGIN_STEPS = 10


def adversarial_sweep(sf: SafetyFilter, accel_limit: float) -> tuple[list[float], dict[str, int]]:
    """Step times (s) and outcome counts of the adversarial states (module docstring)."""
    times, outcomes = [], {}
    for target in ADVERSARIAL_TARGETS_NED:
        goal = np.asarray(target)
        for rng in ADVERSARIAL_RANGES_M:
            for speed in ADVERSARIAL_SPEEDS_MPS:
                heading = goal - np.array([0.0, 0.0, -1.0])
                heading /= np.linalg.norm(heading)
                p = goal - rng * heading
                sf.forget_sides()  # each state is a flight of its own, not the continuation of the last
                t = time.perf_counter()
                res = sf.filter(p, speed * heading, accel_limit * heading)
                times.append(time.perf_counter() - t)
                outcomes[res.status] = outcomes.get(res.status, 0) + 1
    return times, outcomes


def margin_sweep(sf: SafetyFilter, scene, accel_limit: float, robot_m: float) -> tuple[list[float], dict[str, int]]:
    """Step times (s) and outcome counts of the margin sweep (module docstring); robot_m: the robot's radius
    and eps, m."""
    times, outcomes = [], {}
    start = np.array([0.0, 0.0, -1.0])
    for margin in MARGINS_M:
        for target in ADVERSARIAL_TARGETS_NED:
            heading = np.asarray(target) - start
            heading /= np.linalg.norm(heading)
            # On the ray to the obstacle, the point where the clearance is the robot plus half the margin.
            ray = start + np.linspace(0.0, 3.0, 3001)[:, None] * heading
            clearance = scene.signed_distance(ray)
            first = int(np.argmax(clearance <= robot_m + MARGIN_DEPTH_SHARE * margin))
            sf.forget_sides()
            for i in range(MARGIN_STEPS):
                p = ray[first] + 0.01 * i * heading
                t = time.perf_counter()
                res = sf.filter(p, 0.3 * heading, accel_limit * heading, None, False, margin)
                times.append(time.perf_counter() - t)
                outcomes[res.status] = outcomes.get(res.status, 0) + 1
    return times, outcomes


def pilot_command(p: np.ndarray, v: np.ndarray, goal: np.ndarray, speed: float, accel_limit: float) -> np.ndarray:
    """PD pilot: track a velocity of `speed` towards goal, as an acceleration demand (m/s^2 NED)."""
    to_goal = goal - p
    dist = float(np.linalg.norm(to_goal))
    v_cmd = to_goal / dist * min(speed, 2.0 * dist) if dist > 1e-9 else np.zeros(3)
    return np.clip(3.0 * (v_cmd - v), -accel_limit, accel_limit)


def frontier_of_the_flight_box(scene) -> EllipsoidSet:
    """The frontier discs of cell (0,0)'s observed space (module docstring)."""
    from mapping.free_space import FreeSpace

    from companion.control.unseen_space import UnseenSpace

    g = np.arange(-1.95, 2.0, 0.1)
    pts = np.stack(np.meshgrid(g, g, np.arange(-1.95, 0.0, 0.1)), axis=-1).reshape(-1, 3)
    record = FreeSpace(0.1)
    record.mark(pts[scene.signed_distance(pts) > 0.15])
    guard = UnseenSpace("block", 0.3, 0.35, 5.0, expect_record=True)
    guard.record = record
    return guard.compose(EllipsoidSet.empty())


def _run_size(n_gaussians: int, full_steps: int, config: FilterConfig, queue, frontier: bool = False) -> None:
    from sitl_tests.splats import benchmark_world

    scene, cloud = benchmark_world(n_gaussians)
    emap = EllipsoidSet(cloud.means, cloud.quats, cloud.scales, cloud.opacities)
    discs = frontier_of_the_flight_box(scene) if frontier else EllipsoidSet.empty()
    if frontier:
        emap = EllipsoidSet.concatenate([emap, discs])
    t0 = time.perf_counter()
    pruned = SafetyFilter(emap, config)
    build_s = time.perf_counter() - t0

    p, v = np.array([0.0, 0.0, -1.0]), np.zeros(3)
    states, times, cands, rows, statuses, outputs = [], [], [], [], [], []
    for goal in GOALS_NED:
        for _ in range(LEG_STEPS):
            u_des = pilot_command(p, v, np.asarray(goal), SPEED_MPS, config.accel_limit_mps2)
            t = time.perf_counter()
            res = pruned.filter(p, v, u_des)
            times.append(time.perf_counter() - t)
            states.append((p.copy(), v.copy(), u_des))
            cands.append(res.n_candidates)
            rows.append(res.n_constraints)
            statuses.append(res.status)
            outputs.append(res.u)
            p, v = p + v * DT_S + 0.5 * res.u * DT_S**2, v + res.u * DT_S
    rss_pruned_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    adv_times, adv_outcomes = adversarial_sweep(pruned, config.accel_limit_mps2)
    margin_times, margin_outcomes = margin_sweep(pruned, scene, config.accel_limit_mps2,
                                                 config.robot_radius_m + config.epsilon_m)

    # No time budget for the reference: its answers are compared, not flown (it takes ~100 ms a step).
    full = SafetyFilter(emap, FilterConfig(**{**asdict(config), "variant": "full", "time_budget_s": float("inf")}))
    picks = np.unique(np.linspace(0, len(states) - 1, min(full_steps, len(states))).astype(int))
    full_times, max_diff = [], 0.0
    for i in picks:
        p_i, v_i, u_i = states[i]
        t = time.perf_counter()
        res = full.filter(p_i, v_i, u_i)
        full_times.append(time.perf_counter() - t)
        max_diff = max(max_diff, float(np.abs(res.u - outputs[i]).max()))
    pruned_on_picks = np.asarray(times)[picks]
    ms = 1e3
    queue.put({
        "gaussians": len(emap) - len(discs),
        "frontier_discs": len(discs),
        "map_build_s": round(build_s, 3),
        "steps": len(times),
        "pruned_p50_ms": round(float(np.percentile(times, 50)) * ms, 4),
        "pruned_p99_ms": round(float(np.percentile(times, 99)) * ms, 4),
        "pruned_max_ms": round(float(np.max(times)) * ms, 4),
        "candidates_mean": round(float(np.mean(cands)), 1),
        "candidates_max": int(np.max(cands)),
        "constraints_mean": round(float(np.mean(rows)), 2),
        "constraints_max": int(np.max(rows)),
        "modified_share": round(float(np.mean([s != "unchanged" for s in statuses])), 3),
        "full_steps": int(picks.size),
        "full_p50_ms": round(float(np.percentile(full_times, 50)) * ms, 3),
        "pruned_p50_same_steps_ms": round(float(np.percentile(pruned_on_picks, 50)) * ms, 4),
        "speedup_p50": round(float(np.percentile(full_times, 50) / np.percentile(pruned_on_picks, 50)), 1),
        "max_abs_diff_vs_full_mps2": max_diff,
        "peak_rss_pruned_mb": round(rss_pruned_mb, 1),
        "peak_rss_with_full_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1),
        "adversarial_states": len(adv_times),
        "adversarial_max_ms": round(float(np.max(adv_times)) * ms, 3),
        "adversarial_outcomes": adv_outcomes,
        "margin_states": len(margin_times),
        "margin_p50_ms": round(float(np.percentile(margin_times, 50)) * ms, 3),
        "margin_max_ms": round(float(np.max(margin_times)) * ms, 3),
        "margin_outcomes": margin_outcomes,
        "worst_ms": round(float(max(np.max(times), np.max(adv_times), np.max(margin_times))) * ms, 3),
    })


def run(sizes: list[int], full_steps: int, config: FilterConfig, as_json: bool, frontier: bool = False) -> dict:
    ctx = mp.get_context("spawn")
    results = []
    for n in sizes:
        print(f"bench filter: {n} Gaussians ...", file=sys.stderr, flush=True)
        queue = ctx.Queue()
        proc = ctx.Process(target=_run_size, args=(n, full_steps, config, queue, frontier))
        proc.start()
        results.append(queue.get())
        proc.join()
    report = {
        "config": {k: v for k, v in asdict(config).items() if v is not None},
        "trajectory": {"dt_s": DT_S, "speed_mps": SPEED_MPS, "steps": len(GOALS_NED) * LEG_STEPS,
                       "goals_ned": GOALS_NED},
        "sizes": results,
    }
    if len(results) >= 2:
        report["p50_ratio_largest_vs_smallest"] = round(
            results[-1]["pruned_p50_ms"] / results[0]["pruned_p50_ms"], 2)
    if as_json:
        print(json.dumps(report))
    else:
        print(format_table(report))
    return report


def format_table(report: dict) -> str:
    c = report["config"]
    lines = [
        f"filter step, PD pilot at {report['trajectory']['speed_mps']} m/s, dt {report['trajectory']['dt_s']} s, "
        f"alpha={c['alpha']} beta={c['beta']} r={c['robot_radius_m']} eps={c['epsilon_m']} "
        f"a_max={c['accel_limit_mps2']}",
        f"{'gaussians':>10} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} {'cand':>7} {'rows':>6} "
        f"{'full p50':>9} {'speedup':>8} {'|du|max':>9} {'RSS MB':>7} {'build s':>8} {'adv max':>8} {'margin':>13} "
        f"{'worst':>8}",
    ]
    for r in report["sizes"]:
        lines.append(
            f"{r['gaussians']:>10} {r['pruned_p50_ms']:>8.3f} {r['pruned_p99_ms']:>8.3f} {r['pruned_max_ms']:>8.3f} "
            f"{r['candidates_mean']:>7.1f} {r['constraints_mean']:>6.2f} {r['full_p50_ms']:>9.1f} "
            f"{r['speedup_p50']:>7.0f}x {r['max_abs_diff_vs_full_mps2']:>9.1e} {r['peak_rss_pruned_mb']:>7.0f} "
            f"{r['map_build_s']:>8.2f} {r['adversarial_max_ms']:>8.2f} "
            f"{r['margin_p50_ms']:>6.2f}/{r['margin_max_ms']:>6.2f} {r['worst_ms']:>8.2f}"
        )
    if "p50_ratio_largest_vs_smallest" in report:
        lines.append(f"p50 ratio largest/smallest map: {report['p50_ratio_largest_vs_smallest']}")
    lines.append("cand = ellipsoids evaluated per step (mean), rows = QP rows per step (mean); "
                 "full = every ellipsoid, replayed on the same states")
    lines.append(f"adv = the adversarial sweep ({report['sizes'][0]['adversarial_states']} states, speeds "
                 f"{ADVERSARIAL_SPEEDS_MPS[0]:g} to {ADVERSARIAL_SPEEDS_MPS[-1]:g} m/s at each obstacle); worst = the "
                 f"slowest step of all, ms; time budget {c.get('time_budget_s', 0) * 1e3:.0f} ms")
    lines.append(f"margin = p50 / max ms of the margin sweep ({report['sizes'][0]['margin_states']} steps inside the "
                 f"barrier inflated by {', '.join(f'{m:g}' for m in MARGINS_M)} m, pushing at each obstacle)")
    for r in report["sizes"]:
        lines.append(f"  {r['gaussians']} Gaussians, adversarial outcomes: {r['adversarial_outcomes']}; "
                     f"margin sweep: {r['margin_outcomes']}")
    if report["sizes"] and report["sizes"][0].get("frontier_discs"):
        lines.append(f"each map also holds {report['sizes'][0]['frontier_discs']} frontier discs of observed space "
                     "(unseen_space block), not counted in 'gaussians'")
    return "\n".join(lines)
