"""`safer-splat bench mapping`: the mapper's costs, printed.

1. Seeding time per 224x172 ToF keyframe at several map sizes (`mapping.seeding.bench`).
2. Refinement iterations per second at 160x120 with 20K and 100K Gaussians on the CPU rasterizer:
   a synthetic room's seeded map is padded (or cut) to the size, and Adam steps on one of its views
   are timed after a warm-up (which includes numba's first compilation).
3. Free-space carving per 224x172 ToF keyframe of the same room, its frontier's update, and the record's size
   (`mapping.free_space.bench`).
4. Snapshot publish -> visible latency at 300K Gaussians across processes, and the filter holding
   the new map, while a control-loop thread keeps filtering (`mapping.snapshot.bench`).
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np


def refinement_rate(n_gaussians: int, iterations: int = 10, threads: int = 2) -> dict:
    """Adam iterations/s of `mapping.refine.Refiner` at 160x120 with n_gaussians on the CPU."""
    import torch

    from mapping.camera import SensorMount
    from mapping.gaussians import Gaussians
    from mapping.refine import RefineConfig, Refiner, TrainingView
    from mapping.seeding import Seeder, _bench_keyframe, _pinhole

    torch.set_num_threads(threads)
    rng = np.random.default_rng(0)
    tof, rgb = SensorMount(_pinhole(224, 172, 100.0)), SensorMount(_pinhole(320, 240, 90.0))
    seeder, local, kfs = Seeder(), Gaussians.empty(), []
    for i in range(12):
        kf = _bench_keyframe(i, 12, tof, rgb, rng)
        kfs.append(kf)
        local = Gaussians.concatenate([local, seeder.seed(kf, local).new])
    reps = -(-n_gaussians // len(local))
    # Copies jittered by a few cm: the same view content, n_gaussians deep (more overlap per pixel).
    g = Gaussians.concatenate([Gaussians(local.means + rng.normal(0, 0.02, local.means.shape), local.log_scales,
                                         local.quats_wxyz, local.opacity_logits, local.f_dc, local.f_rest)
                               for _ in range(reps)]).subset(np.arange(n_gaussians))
    view = TrainingView.from_keyframe(kfs[0], render_scale=0.5)
    ref = Refiner(g, RefineConfig(backend="cpu", densify_every=0))
    for _ in range(2):
        ref.step(view)  # warm-up, compiles the kernels on first use
    t0 = time.perf_counter()
    for _ in range(iterations):
        ref.step(view)
    dt = time.perf_counter() - t0
    return {"gaussians": n_gaussians, "iterations": iterations, "iterations_per_s": iterations / dt,
            "ms_per_iteration": 1e3 * dt / iterations, "threads": threads}


def run(as_json: bool, refine_sizes=(20_000, 100_000), snapshot_gaussians: int = 300_000) -> dict:
    from mapping.free_space import bench as bench_free_space
    from mapping.seeding import bench as bench_seeding
    from mapping.snapshot import bench as bench_snapshot

    print("bench mapping: seeding ...", file=sys.stderr, flush=True)
    seeding = bench_seeding()
    print("bench mapping: free-space carving ...", file=sys.stderr, flush=True)
    free_space = bench_free_space()
    refine = []
    for n in refine_sizes:
        print(f"bench mapping: refinement at {n} Gaussians ...", file=sys.stderr, flush=True)
        refine.append(refinement_rate(n))
    print(f"bench mapping: snapshots at {snapshot_gaussians} Gaussians ...", file=sys.stderr, flush=True)
    snapshot = bench_snapshot(snapshot_gaussians)
    report = {"seeding": seeding, "free_space": free_space, "refinement": refine, "snapshot": snapshot}
    if as_json:
        print(json.dumps(report, default=float))
    else:
        print(format_report(report))
    return report


def format_report(r: dict) -> str:
    lines = ["seeding per ToF keyframe (224x172):",
             f"  {'map size':>10} {'median ms':>10} {'p90 ms':>8} {'max ms':>8} {'new/frame':>10}"]
    for s in r["seeding"]:
        lines.append(f"  {s['map_size']:>10} {s['median_ms']:>10.1f} {s['p90_ms']:>8.1f} {s['max_ms']:>8.1f} "
                     f"{s['mean_new']:>10.0f}")
    f = r["free_space"]
    lines.append(f"free-space carving per ToF keyframe (224x172, {f['voxel_m'] * 100:.0f} cm voxels, {f['frames']} frames): "
                 f"median {f['median_ms']:.1f} ms, max {f['max_ms']:.1f} ms; its frontier's update median "
                 f"{f['frontier_median_ms']:.1f} ms, max {f['frontier_max_ms']:.1f} ms; record {f['voxels']} voxels in "
                 f"{f['blocks']} blocks, {f['bytes'] / 1e3:.0f} KB, {f['frontier_faces']} frontier faces")
    lines.append("refinement on the CPU rasterizer (160x120, Adam step incl. forward + backward):")
    for f in r["refinement"]:
        lines.append(f"  {f['gaussians']:>10} Gaussians: {f['iterations_per_s']:.2f} it/s "
                     f"({f['ms_per_iteration']:.0f} ms/it, {f['threads']} threads)")
    s = r["snapshot"]

    def pct(name):
        d = s[name]
        return f"p50 {d.get('p50_ms', float('nan')):.1f} ms, max {d.get('max_ms', float('nan')):.1f} ms" if d.get("n") \
            else "n/a"

    lines += [f"snapshots at {s['n_gaussians']} Gaussians ({s['snapshots_seen']} published, {s['n_slots']} slots, "
              f"{s['segment_mb']:.0f} MB segment):",
              f"  publish -> visible:          {pct('publish_to_visible')}",
              f"  publish -> EllipsoidSet:     {pct('publish_to_ellipsoid_set')}",
              f"  publish -> filter holds it:  {pct('publish_to_filter')}",
              f"    after the first read of each slot: {pct('publish_to_filter_steady')}",
              f"  control step before / during updates: {pct('control_step_baseline')} / "
              f"{pct('control_step_during_updates')}; longest control gap {s['control_max_gap_ms']:.1f} ms"]
    return "\n".join(lines)
