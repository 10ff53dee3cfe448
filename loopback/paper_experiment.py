"""The paper's simulation study (Section VI, Fig. 3) on the synthetic scenes of `sitl_tests.paper_scenes`.

Protocol (the paper's, in SI units):
  * Trajectories: for trajectory i of N, theta_i = 2 pi i / N; the start is
    c + (R cos theta_i, R sin theta_i, A sin(10 theta_i)) and the goal the opposite point of the circle,
    c + (R cos(theta_i + pi), R sin(theta_i + pi), A sin(10 theta_i + pi)) (NED; c, R, A per scene).
    The paper's script takes theta on linspace(0, 2 pi, N), which repeats its first trajectory at the
    end; here the N trajectories are distinct.
  * Vehicle: a double integrator, p += v dt + u dt^2 / 2, v += u dt, from rest, for a fixed number of
    steps (no early stop, so every method is measured over the same horizon); no noise.
  * Pilot: `loopback.bench_filter.pilot_command` (velocity of `speed_mps` towards the goal, slowing as
    2 m/s per m of remaining distance, D gain 3 /s, acceleration clipped to the filter's box), the same
    for every method; its command u_des goes through the safety filter and u is applied.
  * Methods, with the same FilterConfig apart from the variant: `safer_splat` (ellipsoids, certified
    pruning), `ball` (each ellipsoid's bounding sphere), `means` (its centre point), all flown closed
    loop on every trajectory; `full` (every ellipsoid, no pruning) costs tens to hundreds of ms per step
    at these sizes, so it is replayed on `full_states` states of the `safer_splat` trajectories (half of
    them steps where `safer_splat` modified the command, evenly spread, half evenly spread over all
    steps) and compared command for command, which is what its trajectories would repeat.
    NeRF-CBF is not reproduced: it needs a trained NeRF (NICE-SLAM / Nerfacto) of each scene.

Metrics, per trajectory (the table gives median and the 5th-95th percentiles over trajectories):
  * step time: wall time of `SafetyFilter.filter` per step (time.perf_counter); the table gives the
    median and p99 over all steps, the figure each trajectory's mean.
  * minimum distance to collision: min over the trajectory's states of the distance from the robot
    sphere (radius r, without the buffer eps) to the obstacles, m; negative is a collision. Judged
    (a) against the high-resolution map: the exact point-ellipsoid distance to the nearest Gaussian
    (negative inside one) minus r, with the high-resolution map also for the low-resolution scene;
    (b) against the ground truth: `Scene.signed_distance` of the primitives minus r. A violation is
    a trajectory whose minimum is below 0.
  * control difference: mean over the steps of |u - u_des|^2, m^2/s^4 (the objective of Eq. 2). In
    closed loop it also counts how long a trajectory stays stuck in front of an obstacle (the pilot
    keeps pushing, the filter keeps cancelling), which depends on where each method happens to stop;
    so it is also given on the same states: `ball` and `means` replayed on `safer_splat`'s states and
    pilot commands (`control_diff_same_states`), a like-for-like measure of how much each corrects.
  * progress to the goal: 1 - min_t |p(t) - p_goal| / |p_goal - p_start|, in [0, 1] (1: the goal was
    reached). The paper prints min_t |p(t) - p_0| / |p_f - p_0|, which is 0 at t = 0; we read it as the
    fraction of the start-goal distance closed at the best moment.
  * modified steps: steps where the filter's command differs from u_des (`FilterResult.modified`).
  * far steps: steps where no Gaussian of the map could constrain u_des: the ground-truth clearance
    of the ball B(q, rho') of (P1) in `filter.pruning` at u = u_des, and of the braking reach
    rho + |v|^2 / (2 a_max) around p, exceeds the map's margin (largest bounding radius plus largest
    distance of a Gaussian's mean from the true surface). There every method must pass u_des unchanged.
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from filter import EllipsoidSet, FilterConfig, SafetyFilter
from filter.distance import point_ellipsoid
from sitl_tests.paper_scenes import SCENE_KEYS, PaperScene, build_scenes
from sitl_tests.splats import SplatCloud

from loopback.bench_filter import pilot_command

CLOSED_LOOP_METHODS = ("safer_splat", "ball", "means")
METHODS = ("safer_splat", "full", "ball", "means")
COLOURS = {"safer_splat": "#2ca02c", "full": "#7f7f7f", "ball": "#1f77b4", "means": "#e6b800"}
UNDULATION_PERIODS = 10
NERF_CBF_NOTE = ("NeRF-CBF (the paper's red) is not reproduced: it needs a NeRF (NICE-SLAM / Nerfacto) "
                 "trained on images of each scene, which these synthetic scenes do not have.")


@dataclass(frozen=True)
class ExperimentConfig:
    """Sizes of the study. filter: the FilterConfig of every method (its variant is overridden); the
    paper's form (FilterConfig.paper), since the study's vehicle is the paper's double integrator.

    trajectories: per scene. steps, dt_s: horizon of each trajectory. speed_mps: the pilot's cruise
    speed. full_states: `safer_splat` states per scene replayed through `full`. size: scene size
    ("paper" or "quick", see `paper_scenes`).
    """

    scenes: tuple[str, ...] = SCENE_KEYS
    trajectories: int = 100
    steps: int = 300
    dt_s: float = 0.05
    speed_mps: float = 2.0
    full_states: int = 200
    size: str = "paper"
    filter: FilterConfig = field(default_factory=FilterConfig.paper)

    @staticmethod
    def quick(**overrides) -> "ExperimentConfig":
        """The size the test suite runs: small scenes, three trajectories each, few full replays."""
        return replace(ExperimentConfig(trajectories=3, full_states=12, size="quick"), **overrides)


def endpoints(ps: PaperScene, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Starts and goals (n,3) NED m of the n trajectories of scene ps (module docstring)."""
    theta = 2.0 * np.pi * np.arange(n) / n
    c, r, a = ps.centre_ned, ps.circle_radius_m, ps.undulation_m

    def ring(t, t_z):
        return c + np.stack([r * np.cos(t), r * np.sin(t), a * np.sin(t_z)], axis=1)

    return ring(theta, UNDULATION_PERIODS * theta), ring(theta + np.pi, UNDULATION_PERIODS * theta + np.pi)


# --------------------------------------------------------------------------------------------
# judges
# --------------------------------------------------------------------------------------------

class MapJudge:
    """Signed distance from points to the nearest Gaussian of a map (negative inside one), exact.

    The nearest mean bounds it from above (a mean lies inside its ellipsoid) and, less the largest
    bounding radius, from below; only points whose lower bound can beat the best upper bound are
    evaluated exactly, against the ellipsoids whose bounding sphere is within that bound.
    """

    def __init__(self, cloud: SplatCloud):
        self.cloud = cloud
        self.radii = cloud.scales.max(axis=1)
        self.r_max = float(self.radii.max())
        self.tree = cKDTree(cloud.means)

    def exact(self, point: np.ndarray, upper: float) -> float:
        idx = np.asarray(self.tree.query_ball_point(point, upper + self.r_max), dtype=np.int64)
        if idx.size == 0:
            return upper
        near = np.linalg.norm(self.cloud.means[idx] - point, axis=1) - self.radii[idx] <= upper
        idx = idx[near]
        res = point_ellipsoid(point, self.cloud.means[idx], self.cloud.quats[idx], self.cloud.scales[idx])
        return float(min(upper, np.min(res.phi * np.sqrt(res.sq_distance))))

    def min_signed_distance(self, points: np.ndarray) -> float:
        d0, _ = self.tree.query(points)
        best = float(d0.min())
        for i in np.argsort(d0 - self.r_max):
            if d0[i] - self.r_max > best:
                break
            best = min(best, self.exact(points[i], float(d0[i])))
        return best


def map_margin(ps: PaperScene) -> float:
    """Largest distance from the true surface that any point of any bounding sphere of ps's map reaches."""
    cloud = ps.splats
    off = np.abs(ps.scene.signed_distance(cloud.means))
    return float((off + cloud.scales.max(axis=1)).max())


def far_steps(ps: PaperScene, margin: float, cfg: FilterConfig, p: np.ndarray, v: np.ndarray,
              u_des: np.ndarray) -> np.ndarray:
    """Steps (bool (T,)) where no Gaussian of the map can constrain u_des (module docstring)."""
    k, rho = cfg.alpha * cfg.beta, cfg.robot_radius_m + cfg.epsilon_m
    w_over_k = (u_des + (cfg.alpha + cfg.beta) * v) / k
    q = p + w_over_k
    rho_q = np.sqrt((w_over_k ** 2).sum(axis=1) + rho * rho)
    speed2 = (v ** 2).sum(axis=1)
    reach = rho + np.maximum(speed2 - cfg.stop_speed_tolerance_mps ** 2, 0.0) / (2.0 * cfg.accel_limit_mps2)
    return ((ps.scene.signed_distance(q) - margin > rho_q)
            & (ps.scene.signed_distance(p) - margin > reach))


# --------------------------------------------------------------------------------------------
# flying
# --------------------------------------------------------------------------------------------

@dataclass
class Flight:
    """One closed-loop trajectory: states p, v (T,3) before each step, u_des, u (T,3), modified (T,),
    status (T,) strings, step_s (T,) filter wall time, final position (3,)."""

    p: np.ndarray
    v: np.ndarray
    u_des: np.ndarray
    u: np.ndarray
    modified: np.ndarray
    status: list
    step_s: np.ndarray
    p_final: np.ndarray


def fly(sf: SafetyFilter, start: np.ndarray, goal: np.ndarray, ecfg: ExperimentConfig) -> Flight:
    """Fly the pilot from rest at start towards goal through the filter for ecfg.steps steps of ecfg.dt_s."""
    n, dt, a_max = ecfg.steps, ecfg.dt_s, sf.config.accel_limit_mps2
    P, V, UD, U = (np.empty((n, 3)) for _ in range(4))
    modified, step_s, status = np.zeros(n, bool), np.empty(n), []
    p, v = start.astype(float).copy(), np.zeros(3)
    clock = time.perf_counter
    for i in range(n):
        u_des = pilot_command(p, v, goal, ecfg.speed_mps, a_max)
        t0 = clock()
        res = sf.filter(p, v, u_des)
        step_s[i] = clock() - t0
        P[i], V[i], UD[i], U[i] = p, v, u_des, res.u
        modified[i] = res.modified
        status.append(res.status)
        p, v = p + v * dt + 0.5 * dt * dt * res.u, v + dt * res.u
    return Flight(P, V, UD, U, modified, status, step_s, p)


def trajectory_metrics(flight: Flight, start, goal, ps: PaperScene, judge: MapJudge, margin: float,
                       cfg: FilterConfig) -> dict:
    """The per-trajectory metrics of the module docstring."""
    states = np.vstack([flight.p, flight.p_final[None]])
    r = cfg.robot_radius_m
    far = far_steps(ps, margin, cfg, flight.p, flight.v, flight.u_des)
    span = float(np.linalg.norm(goal - start))
    return {
        "min_dist_map_m": judge.min_signed_distance(states) - r,
        "min_dist_gt_m": float(ps.scene.signed_distance(states).min()) - r,
        "control_diff": float(((flight.u - flight.u_des) ** 2).sum(axis=1).mean()),
        "progress": 1.0 - float(np.linalg.norm(states - goal, axis=1).min()) / span,
        "modified_steps": int(flight.modified.sum()),
        "far_steps": int(far.sum()),
        "far_modified_steps": int((far & flight.modified).sum()),
        "fallback_steps": int(sum(s not in ("unchanged", "clipped", "filtered") for s in flight.status)),
        "mean_step_ms": 1e3 * float(flight.step_s.mean()),
    }


def replay_control_diff(sf: SafetyFilter, flight: Flight) -> float:
    """Mean |u - u_des|^2 (m^2/s^4) of sf's commands on the states and pilot commands of `flight`."""
    total = 0.0
    for p, v, ud in zip(flight.p, flight.v, flight.u_des):
        du = sf.filter(p, v, ud).u - ud
        total += float(du @ du)
    return total / len(flight.p)


def replay_full(emap: EllipsoidSet, cfg: FilterConfig, flights: list[Flight], n_states: int) -> dict:
    """Replay n_states `safer_splat` states through `full`: step times and the largest |u_full - u|."""
    p = np.concatenate([f.p for f in flights])
    v = np.concatenate([f.v for f in flights])
    ud = np.concatenate([f.u_des for f in flights])
    u = np.concatenate([f.u for f in flights])
    t_pruned = np.concatenate([f.step_s for f in flights])
    mod = np.flatnonzero(np.concatenate([f.modified for f in flights]))
    half = min(n_states // 2, mod.size)
    picks = np.unique(np.concatenate([
        mod[np.linspace(0, mod.size - 1, half).astype(int)] if half else np.zeros(0, int),
        np.linspace(0, len(p) - 1, max(n_states - half, 1)).astype(int)]))
    full = SafetyFilter(emap, replace(cfg, variant="full"))
    times, diffs = [], []
    for i in picks:
        t0 = time.perf_counter()
        res = full.filter(p[i], v[i], ud[i])
        times.append(time.perf_counter() - t0)
        diffs.append(float(np.abs(res.u - u[i]).max()))
    times = np.asarray(times)
    return {"states": int(picks.size), "modified_states": int(np.isin(picks, mod).sum()),
            "max_abs_diff_mps2": float(max(diffs)), "step_ms": (1e3 * times).tolist(),
            "median_ms": 1e3 * float(np.median(times)), "p99_ms": 1e3 * float(np.percentile(times, 99)),
            "safer_splat_same_states_median_ms": 1e3 * float(np.median(t_pruned[picks]))}


class Progress:
    """A one-line progress bar on stderr: done / total, elapsed, estimated time left."""

    def __init__(self, total: int, quiet: bool):
        self.total, self.quiet, self.t0, self.done = total, quiet, time.perf_counter(), 0

    def step(self, label: str, n: int = 1):
        self.done += n
        if self.quiet:
            return
        el = time.perf_counter() - self.t0
        eta = el / self.done * (self.total - self.done) if self.done else 0.0
        frac = self.done / self.total
        bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
        sys.stderr.write(f"\r[{bar}] {100 * frac:5.1f}% {label:<40.40} {el / 60:5.1f} min, {eta / 60:5.1f} min left")
        sys.stderr.flush()

    def close(self):
        if not self.quiet:
            sys.stderr.write("\n")


def run_scene(ps: PaperScene, ecfg: ExperimentConfig, progress: Progress) -> dict:
    """Every method on every trajectory of one scene; returns the scene's results (JSON-ready)."""
    emap = EllipsoidSet(ps.splats.means, ps.splats.quats, ps.splats.scales, ps.splats.opacities)
    filters = {m: SafetyFilter(emap, replace(ecfg.filter, variant=m)) for m in CLOSED_LOOP_METHODS}
    judge, margin = MapJudge(ps.judge), map_margin(ps)
    starts, goals = endpoints(ps, ecfg.trajectories)
    per = {m: [] for m in CLOSED_LOOP_METHODS}
    step_ms = {m: [] for m in CLOSED_LOOP_METHODS}
    flights_ss: list[Flight] = []
    for i, (start, goal) in enumerate(zip(starts, goals)):
        for m, sf in filters.items():
            fl = fly(sf, start, goal, ecfg)
            per[m].append(trajectory_metrics(fl, start, goal, ps, judge, margin, sf.config))
            step_ms[m].append(1e3 * fl.step_s)
            if m == "safer_splat":
                flights_ss.append(fl)
        for m, sf in filters.items():
            per[m][-1]["control_diff_same_states"] = (per[m][-1]["control_diff"] if m == "safer_splat"
                                                      else replay_control_diff(sf, flights_ss[-1]))
        progress.step(f"{ps.key} trajectory {i + 1}/{ecfg.trajectories}")
    full = replay_full(emap, ecfg.filter, flights_ss, ecfg.full_states)
    progress.step(f"{ps.key} full replay")
    methods = {}
    for m in CLOSED_LOOP_METHODS:
        t = np.concatenate(step_ms[m])
        methods[m] = {"trajectories": per[m], "step_median_ms": float(np.median(t)),
                      "step_p99_ms": float(np.percentile(t, 99)), "step_max_ms": float(t.max())}
    return {"key": ps.key, "paper_name": ps.paper_name, "gaussians": len(ps.splats), "judge_gaussians": len(ps.judge),
            "spacing_m": ps.spacing_m, "lowres_voxel_m": ps.lowres_voxel_m, "circle_radius_m": ps.circle_radius_m,
            "undulation_m": ps.undulation_m, "centre_ned": ps.centre_ned.tolist(), "map_margin_m": margin,
            "methods": methods, "full": full}


def run_experiment(ecfg: ExperimentConfig, out_dir: str | Path | None = None, quiet: bool = False) -> dict:
    """Build the scenes, fly every method, write results.json, table.md and fig3.png to out_dir."""
    t0 = time.perf_counter()
    if not quiet:
        print(f"experiment paper: building {len(ecfg.scenes)} scenes ({ecfg.size}) ...", file=sys.stderr, flush=True)
    scenes = build_scenes(ecfg.scenes, ecfg.size)
    progress = Progress(len(scenes) * (ecfg.trajectories + 1), quiet)
    results = [run_scene(ps, ecfg, progress) for ps in scenes.values()]
    progress.close()
    report = {"config": _config_dict(ecfg), "scenes": results, "wall_time_s": time.perf_counter() - t0,
              "note": NERF_CBF_NOTE}
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps(report))
        (out / "table.md").write_text(format_table(report))
        plot_figure(report, out / "fig3.png")
    return report


def main(scenes: str | None, trajectories: int | None, steps: int | None, full_states: int | None, out: str,
         quick: bool, quiet: bool) -> int:
    """`safer-splat experiment paper`: run, print the table, write the files; 2 on bad arguments."""
    keys = tuple(k.strip() for k in scenes.split(",") if k.strip()) if scenes else SCENE_KEYS
    unknown = [k for k in keys if k not in SCENE_KEYS]
    sizes = {"trajectories": trajectories, "steps": steps, "full_states": full_states}
    bad = [f"--{k.replace('_', '-')} {v}" for k, v in sizes.items() if v is not None and v < 1]
    if unknown or not keys or bad:
        why = f"unknown scenes {unknown} (known: {', '.join(SCENE_KEYS)})" if unknown or not keys else \
            f"{', '.join(bad)}: must be >= 1"
        print(f"safer-splat: experiment paper: {why}", file=sys.stderr)
        return 2
    overrides = {k: v for k, v in sizes.items() if v is not None}
    ecfg = (ExperimentConfig.quick(scenes=keys, **overrides) if quick
            else ExperimentConfig(scenes=keys, **overrides))
    report = run_experiment(ecfg, out, quiet)
    print(format_table(report))
    print(f"\nwrote {Path(out) / 'table.md'}, {Path(out) / 'fig3.png'}, {Path(out) / 'results.json'}")
    return 0


def _config_dict(ecfg: ExperimentConfig) -> dict:
    d = asdict(ecfg)
    d["filter"] = {k: v for k, v in asdict(ecfg.filter).items() if v is not None and k != "variant"}
    d["scenes"] = list(ecfg.scenes)
    d["pilot"] = {"speed_mps": ecfg.speed_mps, "position_gain_per_s": 2.0, "velocity_gain_per_s": 3.0,
                  "accel_clip_mps2": ecfg.filter.accel_limit_mps2}
    return d


# --------------------------------------------------------------------------------------------
# the table and the figure
# --------------------------------------------------------------------------------------------

def _stat(values, fmt: str) -> str:
    a = np.asarray(values, dtype=float)
    lo, med, hi = np.percentile(a, [5, 50, 95])
    return f"{med:{fmt}} [{lo:{fmt}}, {hi:{fmt}}]"


def format_table(report: dict) -> str:
    """The markdown table: per scene and method, median [p5, p95] over trajectories, violations."""
    c, f = report["config"], report["config"]["filter"]
    lines = [
        "# SAFER-Splat simulation study (paper Section VI, Fig. 3), synthetic scenes",
        "",
        f"{c['trajectories']} trajectories per scene, {c['steps']} steps of {c['dt_s']} s "
        f"({c['steps'] * c['dt_s']:.0f} s), scene size `{c['size']}`, wall time {report['wall_time_s'] / 60:.1f} min.",
        f"Filter (every method): alpha={f['alpha']} /s, beta={f['beta']} /s, robot radius r={f['robot_radius_m']} m, "
        f"buffer eps={f['epsilon_m']} m, acceleration box {f['accel_limit_mps2']} m/s^2 per axis.",
        f"Pilot (every method): PD towards the goal, cruise {c['speed_mps']} m/s (2 m/s per m of remaining distance "
        f"near the goal), D gain 3 /s, command clipped to the box; double integrator, no noise.",
        f"`full` is replayed on {c['full_states']} `safer_splat` states per scene (half of them modified steps); "
        "its trajectories are `safer_splat`'s wherever the commands agree (column `full: max |du|`).",
        report["note"],
        "",
        "Cells: median [5th, 95th percentile] over trajectories. Step time: median / p99 over all steps, ms. "
        "Distances: minimum along the trajectory of the robot sphere's (radius r) distance to the high-resolution "
        "map / to the ground-truth primitives, m (negative = collision); viol = trajectories below 0. "
        "Control difference: mean |u - u_des|^2 per trajectory, m^2/s^4, in closed loop and with each method "
        "replayed on safer_splat's states (same states). Progress: 1 - min_t |p - goal| / "
        "|goal - start|. Modified: steps the filter changed, per trajectory; far/mod: steps where no Gaussian "
        "could constrain the pilot (all methods must pass those unchanged) / those of them modified.",
        "",
    ]
    head = ("| method | step ms | min dist, high-res map (m) | viol | min dist, ground truth (m) | viol | "
            "control diff | control diff, same states | progress | modified steps | far / mod |")
    for s in report["scenes"]:
        low = f", low-resolution map merged in {s['lowres_voxel_m']} m cubes" if s["lowres_voxel_m"] else ""
        lines += [f"## {s['key']} (paper: {s['paper_name']}): {s['gaussians']:,} Gaussians{low}; "
                  f"judged on {s['judge_gaussians']:,}; circle R={s['circle_radius_m']} m",
                  "", head, "|" + " --- |" * 11]
        n = None
        for m in METHODS:
            if m == "full":
                fu = s["full"]
                lines.append(f"| full (replayed) | {fu['median_ms']:.1f} / {fu['p99_ms']:.1f} | same commands as "
                             f"safer_splat on {fu['states']} states ({fu['modified_states']} modified): max |du| = "
                             f"{fu['max_abs_diff_mps2']:.1e} m/s^2; safer_splat on the same states "
                             f"{fu['safer_splat_same_states_median_ms']:.2f} ms | | | | | | | | |")
                continue
            r = s["methods"][m]
            t = r["trajectories"]
            n = len(t)
            col = {k: [x[k] for x in t] for k in t[0]}
            lines.append(
                f"| {m} | {r['step_median_ms']:.2f} / {r['step_p99_ms']:.2f} | {_stat(col['min_dist_map_m'], '.3f')} | "
                f"{sum(x < 0 for x in col['min_dist_map_m'])}/{n} | {_stat(col['min_dist_gt_m'], '.3f')} | "
                f"{sum(x < 0 for x in col['min_dist_gt_m'])}/{n} | {_stat(col['control_diff'], '.3f')} | "
                f"{_stat(col['control_diff_same_states'], '.3f')} | "
                f"{_stat(col['progress'], '.2f')} | {_stat(col['modified_steps'], '.0f')} | "
                f"{sum(col['far_steps'])} / {sum(col['far_modified_steps'])} |")
        lines.append("")
    return "\n".join(lines)


def plot_figure(report: dict, path: str | Path) -> None:
    """Fig. 3-style PNG: one panel per metric, scenes along x, methods side by side, a dot per
    trajectory and a wedge at the mean."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("mean_step_ms", "computation time per step (ms, log)"),
              ("min_dist_map_m", "min distance to collision,\nhigh-res map (m)"),
              ("min_dist_gt_m", "min distance to collision,\nground truth (m)"),
              ("control_diff", "control difference\nmean |u - u_des|^2 (m^2/s^4)"),
              ("control_diff_same_states", "control difference on\nsafer_splat's states (m^2/s^4)"),
              ("progress", "progress to goal")]
    scenes = report["scenes"]
    fig, axes = plt.subplots(len(panels), 1, figsize=(max(7, 2.2 * len(scenes)), 3.0 * len(panels)), sharex=True)
    rng = np.random.default_rng(0)
    offsets = {"safer_splat": -0.27, "full": -0.09, "ball": 0.09, "means": 0.27}
    for ax, (key, label) in zip(axes, panels):
        for j, s in enumerate(scenes):
            for m in METHODS:
                if m == "full":
                    if key != "mean_step_ms":
                        continue
                    vals = np.asarray(s["full"]["step_ms"])
                else:
                    vals = np.asarray([t[key] for t in s["methods"][m]["trajectories"]])
                x = j + offsets[m] + rng.uniform(-0.05, 0.05, vals.size)
                ax.scatter(x, vals, s=9, alpha=0.35, color=COLOURS[m], edgecolors="none")
                ax.scatter([j + offsets[m] + 0.075], [vals.mean()], marker="<", s=60, color=COLOURS[m],
                           edgecolors="black", linewidths=0.6, zorder=3)
        if key == "mean_step_ms":
            ax.set_yscale("log")
        if key.startswith("min_dist"):
            ax.axhline(0.0, color="red", lw=0.8, ls="--")
        ax.set_ylabel(label, fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1].set_xticks(range(len(scenes)))
    axes[-1].set_xticklabels([f"{s['key']}\n{s['gaussians'] / 1000:.0f}K" for s in scenes], fontsize=8)
    handles = [plt.Line2D([], [], marker="o", ls="", color=COLOURS[m], label=m + (" (replayed)" if m == "full" else ""))
               for m in METHODS]
    c = report["config"]
    fig.suptitle(f"SAFER-Splat study, {c['trajectories']} trajectories per scene (NeRF-CBF not reproduced)",
                 fontsize=9, y=0.995)
    fig.legend(handles=handles, fontsize=8, ncol=4, loc="upper center", bbox_to_anchor=(0.5, 0.975))
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    fig.savefig(path, dpi=130)
    plt.close(fig)
