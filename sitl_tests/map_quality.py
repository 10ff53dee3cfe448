"""Geometry quality of a Gaussian map, judged against the ground-truth scene.

Two figures (issue 5):

- completeness: the share of observed ground-truth surface samples within ``tolerance_m`` (5 cm)
  of the union of the map's ellipsoids. Observed samples are the noise-free ray-cast hits of the ToF
  rays at the keyframe poses (every ``stride_px``-th pixel in each direction, within the sensor's
  range), so only surface the sensor has actually seen counts. The distance of a sample to the
  union is 0 inside an ellipsoid and otherwise the smallest exact point-to-ellipsoid distance
  (``filter.distance.point_ellipsoid``) over the ellipsoids that can be nearest: the 8 nearest
  means give an upper bound d, then every ellipsoid with |p - mu| - (largest semi-axis) < d is
  evaluated too (k-d tree ball query), so the minimum is exact, up to ``cap_m``.
- floaters: the share of Gaussians whose centre is farther than ``floater_m`` (10 cm) from every
  surface, |Scene.signed_distance(centre)| > floater_m.

The ellipsoids are the map's as the filter gets them: ``filter.EllipsoidSet`` of the 1-sigma
semi-axes times ``confidence_scale`` (SPEC.md section 3).

Figures for the scripted fly-through of ``room`` (prints both figures with the flying-pixel test on
and off)::

    .venv/bin/python -m sitl_tests.map_quality --scene room
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from filter import EllipsoidSet
from filter.distance import point_ellipsoid
from mapping.gaussians import Gaussians

from .scenes import Scene, quat_wxyz_to_matrix
from .sensors import SensorModel


@dataclass(frozen=True)
class ObservedSamples:
    """Ground-truth surface points the ToF saw: points_ned (N,3) m and the keyframe index (N,)."""

    points_ned: np.ndarray
    keyframe: np.ndarray

    def __len__(self) -> int:
        return len(self.points_ned)

    def of_keyframes(self, which) -> "ObservedSamples":
        sel = np.isin(self.keyframe, np.atleast_1d(which))
        return ObservedSamples(self.points_ned[sel], self.keyframe[sel])


def observed_samples(scene: Scene, tof: SensorModel, positions_ned, quats_wxyz, stride_px: int = 4
                     ) -> ObservedSamples:
    """Noise-free hits of every stride_px-th ToF ray (both directions) at each body pose, within the
    sensor's [min_range_m, max_range_m] range along the ray."""
    k = tof.intrinsics
    u, v = np.meshgrid(np.arange(stride_px // 2, k.width, stride_px), np.arange(stride_px // 2, k.height, stride_px))
    rays = np.stack([(u.ravel() - k.cx) / k.fx, (v.ravel() - k.cy) / k.fy, np.ones(u.size)], axis=1)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    R_b2c = np.asarray(tof.R_body_to_cam, float)
    points, frame = [], []
    for i, (p, q) in enumerate(zip(positions_ned, quats_wxyz)):
        R_b2n = quat_wxyz_to_matrix(q)
        origin = np.asarray(p, float) + R_b2n @ np.asarray(tof.t_cam_in_body_m, float)
        dirs = rays @ (R_b2n @ R_b2c.T).T
        t, _ = scene.raycast(origin[None], dirs, tof.max_range_m)
        hit = np.isfinite(t) & (t >= tof.min_range_m)
        points.append(origin + t[hit, None] * dirs[hit])
        frame.append(np.full(int(hit.sum()), i))
    if not points:
        return ObservedSamples(np.zeros((0, 3)), np.zeros(0, dtype=int))
    return ObservedSamples(np.concatenate(points), np.concatenate(frame))


def ellipsoids_of(gaussians: Gaussians, confidence_scale: float = 1.0) -> EllipsoidSet:
    """The map as the filter sees it (sanitised, semi-axes times the confidence factor)."""
    return EllipsoidSet(gaussians.means, gaussians.quats_wxyz, gaussians.semi_axes(confidence_scale),
                        gaussians.opacities())


def _exact_distances(points, ell: EllipsoidSet, rows, cols) -> np.ndarray:
    res = point_ellipsoid(points[rows], ell.means[cols], ell.quats[cols], ell.scales[cols])
    return np.where(res.phi < 0, 0.0, np.sqrt(res.sq_distance))


def distance_to_union(points_ned: np.ndarray, ell: EllipsoidSet, cap_m: float = 0.25, k: int = 8) -> np.ndarray:
    """Distance (N,) m of each point to the union of the ellipsoids: 0 inside, exact below cap_m,
    cap_m where it is at least that (see the module docstring)."""
    p = np.asarray(points_ned, float).reshape(-1, 3)
    out = np.full(len(p), float(cap_m))
    if len(ell) == 0 or len(p) == 0:
        return out
    tree = cKDTree(ell.means)
    a_max = ell.scales.max(axis=1)
    kk = min(k, len(ell))
    _, idx = tree.query(p, k=kk)
    idx = idx.reshape(len(p), kk)
    rows = np.repeat(np.arange(len(p)), kk)
    d = _exact_distances(p, ell, rows, idx.ravel())
    np.minimum.at(out, rows, d)
    # every ellipsoid that could be nearer than the bound found so far
    todo = np.flatnonzero(out > 0)
    if len(todo):
        lists = tree.query_ball_point(p[todo], out[todo] + a_max.max())
        r2 = np.repeat(todo, [len(x) for x in lists])
        c2 = np.fromiter((j for x in lists for j in x), dtype=np.int64, count=len(r2))
        gap = np.linalg.norm(p[r2] - ell.means[c2], axis=1) - a_max[c2]
        near = gap < out[r2]
        if near.any():
            np.minimum.at(out, r2[near], _exact_distances(p, ell, r2[near], c2[near]))
    return np.minimum(out, cap_m)


@dataclass(frozen=True)
class MapQuality:
    """The two figures and what they were measured on."""

    completeness: float        # share of observed samples within tolerance_m of the union
    floaters: float            # share of Gaussians farther than floater_m from every surface
    n_samples: int
    n_gaussians: int
    n_floaters: int
    distance_p99_m: float      # 99th percentile of the sample distances (capped at cap_m)
    tolerance_m: float
    floater_m: float

    def __str__(self) -> str:
        return (f"completeness {self.completeness:.4f} ({self.n_samples} samples within {self.tolerance_m * 100:g} cm, "
                f"p99 distance {self.distance_p99_m * 100:.1f} cm), floaters {self.floaters:.4f} "
                f"({self.n_floaters} of {self.n_gaussians} Gaussians > {self.floater_m * 100:g} cm from every surface)")


def floater_mask(scene: Scene, means_ned: np.ndarray, floater_m: float = 0.10) -> np.ndarray:
    """Bool (K,): the centre is farther than floater_m from every surface of the scene."""
    return np.abs(scene.signed_distance(means_ned)) > floater_m


def evaluate(scene: Scene, gaussians: Gaussians, samples: ObservedSamples, tolerance_m: float = 0.05,
             floater_m: float = 0.10, confidence_scale: float = 1.0) -> MapQuality:
    """Completeness and floaters of a map (see the module docstring)."""
    ell = ellipsoids_of(gaussians, confidence_scale)
    d = distance_to_union(samples.points_ned, ell, cap_m=max(0.25, 2 * tolerance_m))
    fl = floater_mask(scene, ell.means, floater_m) if len(ell) else np.zeros(0, dtype=bool)
    return MapQuality(completeness=float(np.mean(d <= tolerance_m)) if len(d) else 1.0,
                      floaters=float(fl.mean()) if len(fl) else 0.0, n_samples=len(d), n_gaussians=len(ell),
                      n_floaters=int(fl.sum()), distance_p99_m=float(np.percentile(d, 99)) if len(d) else 0.0,
                      tolerance_m=tolerance_m, floater_m=floater_m)


def completeness_after_each_keyframe(samples: ObservedSamples, gaussians: Gaussians, sizes, tolerance_m: float = 0.05,
                                     confidence_scale: float = 1.0) -> np.ndarray:
    """For a map built by appending (the first sizes[i] Gaussians are the map right after keyframe
    i): the completeness of keyframe i's own samples against the map right after keyframe i (NaN
    where it saw nothing). "Usable within one keyframe" means these are all high."""
    out = np.full(len(sizes), np.nan)
    for i, n in enumerate(sizes):
        own = samples.of_keyframes(i)
        if len(own):
            ell = ellipsoids_of(gaussians.subset(np.arange(n)), confidence_scale)
            out[i] = float(np.mean(distance_to_union(own.points_ned, ell, cap_m=2 * tolerance_m) <= tolerance_m))
    return out


def _main(argv=None) -> None:
    from mapping.keyframes import KeyframeConfig
    from mapping.seeding import SeedingConfig

    from .flights import SURVEYS, fly_survey, map_keyframes, survey_rig
    from .scenes import load_scene

    ap = argparse.ArgumentParser(description="Map a scripted fly-through from ToF seeding and judge its geometry.")
    ap.add_argument("--scene", default="room", choices=sorted(SURVEYS))
    ap.add_argument("--noise", type=float, default=0.01, help="ToF depth noise, 1 sigma (m)")
    ap.add_argument("--no-mixed-pixels", action="store_true", help="render ToF without flying pixels")
    args = ap.parse_args(argv)
    scene = load_scene(args.scene)
    rig = survey_rig(scene, noise_std_m=args.noise)
    survey = SURVEYS[args.scene]()
    kfs = fly_survey(rig, survey, KeyframeConfig(), mixed_pixels=not args.no_mixed_pixels)
    samples = observed_samples(scene, rig.tof, [k.p_ned for k in kfs], [k.q_body_to_ned_wxyz for k in kfs])
    print(f"{args.scene}: {len(kfs)} keyframes of {len(survey)} frames, ToF noise {args.noise * 100:g} cm, "
          f"flying pixels {'off' if args.no_mixed_pixels else 'on'}")
    for reject in (True, False):
        cfg = SeedingConfig(depth_noise_m=max(args.noise, 1e-3), reject_flying_pixels=reject)
        gs, stats, sizes = map_keyframes(kfs, cfg)
        ms = np.array([s.elapsed_s for s in stats]) * 1e3
        q = evaluate(scene, gs, samples)
        print(f"flying-pixel test {'on ' if reject else 'off'}: {q}; seeding median {np.median(ms):.1f} ms/keyframe")
        q1 = evaluate(scene, gs.subset(np.arange(sizes[0])), samples.of_keyframes(0))
        print(f"  after the first keyframe alone: {q1}")
        each = completeness_after_each_keyframe(samples, gs, sizes)
        print(f"  each keyframe's view right after it is seeded: completeness min {np.nanmin(each):.4f}, "
              f"median {np.nanmedian(each):.4f}")


if __name__ == "__main__":
    _main()
