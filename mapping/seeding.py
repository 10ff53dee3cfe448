"""Seeding: new Gaussians from a keyframe's ToF depth where the map does not explain it yet.

This is tier 1 of the online map (SPEC.md section 5): geometry straight from the depth sensor, so
the safety filter has an obstacle map within one keyframe of a surface coming into view; the
optimiser refines it later. One entry point, ``seed_keyframe(keyframe, existing, config)``, and the
``Seeder`` behind it (which also returns counts of what was dropped and why).

Per keyframe:

1. Check the inputs: depth (h, w) float metres matching the ToF intrinsics, RGB (H, W, 3) matching
   the camera's or None (a depth-only keyframe), a finite pose and proper rotations; anything else
   raises ``ValueError``. Non-finite, zero and negative depths are invalid pixels, never points.
2. Flying pixels (``consistent_pixels``): a ToF pixel that straddles a depth discontinuity reports a
   depth between the foreground and the background, a point in free space. They are rejected with a
   neighbour-consistency test in inverse depth, which is affine in the pixel coordinates on any
   plane: along each of the four image directions a pixel must either continue a smooth surface to
   one side (second difference of 1/z within ``edge_sigmas`` of its noise) or be in front of both
   neighbours (a thin object such as a pole, one pixel wide). A mixed pixel lies behind its
   foreground neighbour and off the background's surface, so it fails both; surfaces seen at
   grazing incidence are planes in 1/z and pass. The remaining depth is then smoothed over 3x3
   pixels in 1/z without crossing edges (``smooth_inverse_depth``), which is exact on planes.
3. Range gate on the range along the ray, back-projection (pose x extrinsics x intrinsics,
   ``Camera.backproject``), one point per world-aligned voxel of ``voxel_m`` (the mean).
4. Explained points are dropped: a point is explained if it lies inside some existing Gaussian's
   ellipsoid scaled by ``explained_sigmas`` with every axis widened in quadrature by
   ``explained_tolerance_m`` (the ToF noise would otherwise put a re-observed surface "outside" a
   thin splat). Candidates are the ``explained_candidates`` nearest existing means within
   ``explained_search_m``, after cropping the map to the frame's bounding box, so the cost per frame
   is one vectorised comparison over the map plus work proportional to the local density; no index
   of the map is kept between frames, so the optimiser may move, split or prune Gaussians freely.
   Ellipsoid membership rather than distance to a mean: it stays right when Gaussians grow.
5. Neighbours of each remaining point among all of this frame's voxel points (k-d tree, radius
   ``neighbour_radius_m``): fewer than ``min_neighbours`` -> an outlier, dropped. Local PCA gives the
   normal (least-variance direction, facing the sensor; for line-like neighbourhoods, a pole, the
   normal is the view direction made perpendicular to the line); the distance to the
   ``spacing_neighbour``-th neighbour is the local sample spacing. The point then moves along its
   normal onto the plane through its neighbours' centroid (at most ``snap_max_m``) and is tested
   against the map once more: without this, every keyframe would seed the few voxel means its
   noise pushed off an already mapped surface, and the map would collect the tails of the noise.
6. New Gaussians: mean = the snapped voxel mean; rotation maps local (x, y, z) to (tangent1, tangent2, normal),
   as a unit quaternion w, x, y, z; tangential semi-axes ``tangential_factor`` x spacing (>= 1/sqrt(2)
   of the spacing covers a square grid without holes), normal semi-axis ``normal_semi_axis_m``;
   opacity ``opacity``; colour bilinearly sampled where the mean projects into the RGB camera,
   ``neutral_rgb`` elsewhere. At most ``max_new_per_frame``, nearest first.

Depth-only keyframes (``rgb`` None: no camera, or no camera image near the depth frame) seed exactly
the geometry the same depth frame seeds with an image: steps 2-6 read only the depth, the pose and the
ToF mount. Only the colour differs: every Gaussian of such a keyframe is ``neutral_rgb`` (grey by
default), for refinement to colour from the RGB keyframes that see it later, if any.

Timing (per ToF frame at several map sizes)::

    .venv/bin/python -m mapping.seeding
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, fields
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from .camera import Camera, Intrinsics, Keyframe, SensorMount
from .gaussians import Gaussians


@dataclass(frozen=True)
class SeedingConfig:
    """How a keyframe's depth becomes new Gaussians (see the module docstring for the steps).

    Attributes:
        voxel_m: edge of the world-aligned voxel grid (m); one point per voxel. Default 0.04.
        min_range_m, max_range_m: depth pixels whose range along the ray is outside this (m) are
            ignored. Defaults 0.1 and 5.0 (the sensor's own range limit usually comes first).
        depth_noise_m: expected 1-sigma ToF depth noise at zero range (m), and
        depth_noise_per_m: its growth per metre of depth; sigma(z) = depth_noise_m +
            depth_noise_per_m * z. Sets the flying-pixel tolerances. Defaults 0.01 and 0.0.
        reject_flying_pixels: apply the flying-pixel test (step 2). Default True.
        smooth_depth: edge-preserving 3x3 smoothing of the depth, exact on planes (step 2). Default True.
        edge_sigmas: tolerance of the flying-pixel test and of the smoothing's collinearity test, in
            sigmas of the quantity tested. Default 3.
        neighbour_radius_m: neighbourhood radius for normals and spacing (m), at least 2 voxels.
            Default 0.12 (3 voxels).
        max_neighbours: neighbours used per point (k of the k-d tree query). Default 8.
        min_neighbours: fewer neighbours within the radius -> outlier, not seeded. Default 2.
        spacing_neighbour: the spacing is the distance to this neighbour (1 = nearest). Default 4:
            on a grid, the 4th neighbour is one grid step away along the sparser direction.
        tangential_factor: tangential semi-axis / spacing. Default 0.9.
        min_tangential_m, max_tangential_m: clip of the tangential semi-axes (m). Defaults 0.01, 0.1.
        normal_semi_axis_m: semi-axis along the surface normal (m): thin, but about the noise of a
            voxel mean so it is never degenerate. Default 0.01.
        snap_max_m: a new mean moves along its normal onto the plane of its neighbours' centroid
            by at most this (m); 0 keeps the voxel mean. Default 0.03 (3 sigma of the default noise).
        explained_sigmas: an existing Gaussian explains the points inside its ellipsoid scaled by
            this factor. Default 1.0 (the 1-sigma ellipsoid the filter avoids, SPEC.md section 3).
        explained_tolerance_m: every axis of that ellipsoid widened by this in quadrature (m).
            Default 0.03 (3 sigma of the default noise).
        explained_search_m: candidate Gaussians are those whose mean is within this of the point (m).
            Default 0.25; larger Gaussians further away are missed, which only costs a redundant seed.
        explained_candidates: at most this many nearest candidates per point. Default 8.
        explained_min_opacity: Gaussians more transparent than this explain nothing. Default 0.05.
        opacity: opacity of new Gaussians, in (0, 1). Default 0.9.
        neutral_rgb: colour (RGB in [0, 1]) of points outside the RGB camera's view, and of every
            Gaussian of a depth-only keyframe. Default grey (0.5, 0.5, 0.5).
        max_new_per_frame: cap on new Gaussians per keyframe, nearest kept. Default 20000.
    """

    voxel_m: float = 0.04
    min_range_m: float = 0.1
    max_range_m: float = 5.0
    depth_noise_m: float = 0.01
    depth_noise_per_m: float = 0.0
    reject_flying_pixels: bool = True
    smooth_depth: bool = True
    edge_sigmas: float = 3.0
    neighbour_radius_m: float = 0.12
    max_neighbours: int = 8
    min_neighbours: int = 2
    spacing_neighbour: int = 4
    tangential_factor: float = 0.9
    min_tangential_m: float = 0.01
    max_tangential_m: float = 0.1
    normal_semi_axis_m: float = 0.01
    snap_max_m: float = 0.03
    explained_sigmas: float = 1.0
    explained_tolerance_m: float = 0.03
    explained_search_m: float = 0.25
    explained_candidates: int = 8
    explained_min_opacity: float = 0.05
    opacity: float = 0.9
    neutral_rgb: tuple = (0.5, 0.5, 0.5)
    max_new_per_frame: int = 20000

    def __post_init__(self):
        positive = ("voxel_m", "max_range_m", "edge_sigmas", "neighbour_radius_m", "tangential_factor",
                    "min_tangential_m", "max_tangential_m", "normal_semi_axis_m", "explained_sigmas",
                    "explained_search_m")
        non_negative = ("min_range_m", "depth_noise_m", "depth_noise_per_m", "explained_tolerance_m",
                        "explained_min_opacity", "snap_max_m")
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in positive + non_negative:
                if not _is_number(v) or not math.isfinite(v):
                    raise ValueError(f"SeedingConfig.{f.name} must be a finite number, got {v!r}")
                if f.name in positive and v <= 0:
                    raise ValueError(f"SeedingConfig.{f.name} must be > 0, got {v!r}")
                if v < 0:
                    raise ValueError(f"SeedingConfig.{f.name} must be >= 0, got {v!r}")
        for name in ("max_neighbours", "min_neighbours", "spacing_neighbour", "explained_candidates",
                     "max_new_per_frame"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < (0 if name == "min_neighbours" else 1):
                raise ValueError(f"SeedingConfig.{name} must be an integer >= "
                                 f"{0 if name == 'min_neighbours' else 1}, got {v!r}")
        for name in ("reject_flying_pixels", "smooth_depth"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"SeedingConfig.{name} must be true or false, got {getattr(self, name)!r}")
        if self.min_range_m >= self.max_range_m:
            raise ValueError(f"SeedingConfig.min_range_m ({self.min_range_m!r}) must be < max_range_m ({self.max_range_m!r})")
        if self.neighbour_radius_m < 2 * self.voxel_m:
            raise ValueError(f"SeedingConfig.neighbour_radius_m ({self.neighbour_radius_m!r}) must be >= 2 * voxel_m "
                             f"({2 * self.voxel_m!r}): with fewer than a voxel's neighbours in reach every point is an outlier")
        if self.min_tangential_m > self.max_tangential_m:
            raise ValueError(f"SeedingConfig.min_tangential_m ({self.min_tangential_m!r}) must be <= "
                             f"max_tangential_m ({self.max_tangential_m!r})")
        if self.min_neighbours > self.max_neighbours or self.spacing_neighbour > self.max_neighbours:
            raise ValueError(f"SeedingConfig.min_neighbours ({self.min_neighbours!r}) and spacing_neighbour "
                             f"({self.spacing_neighbour!r}) must be <= max_neighbours ({self.max_neighbours!r})")
        if not 0 < self.opacity < 1:
            raise ValueError(f"SeedingConfig.opacity must lie in (0, 1), got {self.opacity!r}")
        rgb = np.asarray(self.neutral_rgb, dtype=float) if _all_numbers(self.neutral_rgb) else None
        if rgb is None or rgb.shape != (3,) or not np.all((rgb >= 0) & (rgb <= 1)):
            raise ValueError(f"SeedingConfig.neutral_rgb must be 3 numbers in [0, 1], got {self.neutral_rgb!r}")


def _is_number(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)


def _all_numbers(v) -> bool:
    try:
        return all(_is_number(x) for x in v)
    except TypeError:
        return False


@dataclass(frozen=True)
class SeedStats:
    """What happened to one keyframe's pixels (counts) and how long it took (s)."""

    n_pixels: int = 0
    n_invalid: int = 0          # non-finite, zero or negative depth
    n_flying: int = 0           # rejected by the flying-pixel test
    n_out_of_range: int = 0     # outside [min_range_m, max_range_m]
    n_points: int = 0           # back-projected points
    n_voxels: int = 0           # after voxel downsampling
    n_isolated: int = 0         # too few neighbours
    n_explained: int = 0        # already explained by the map
    n_capped: int = 0           # over max_new_per_frame
    n_new: int = 0
    elapsed_s: float = 0.0


@dataclass(frozen=True)
class SeedResult:
    """New Gaussians of one keyframe (to append to the map) and the counts behind them."""

    new: Gaussians
    stats: SeedStats = field(default_factory=SeedStats)


def seed_keyframe(keyframe: Keyframe, existing: Gaussians | None = None,
                  config: SeedingConfig | None = None) -> Gaussians:
    """The new Gaussians (to append to ``existing``) that keyframe's ToF depth calls for."""
    return Seeder(config).seed(keyframe, existing).new


class Seeder:
    """Seeds keyframes with one configuration (see the module docstring). Keeps only caches of
    pixel geometry per intrinsics, never the map: every call gets the current map."""

    def __init__(self, config: SeedingConfig | None = None):
        self.config = config if config is not None else SeedingConfig()
        self._pixel_cache: dict[Intrinsics, np.ndarray] = {}

    def seed(self, keyframe: Keyframe, existing: Gaussians | None = None) -> SeedResult:
        t0 = time.perf_counter()
        c = self.config
        depth, rgb = _checked_inputs(keyframe)
        cam = keyframe.depth_camera
        k = cam.intrinsics
        ray_norm = self._ray_norms(k)
        stats = {"n_pixels": depth.size}

        valid = np.isfinite(depth) & (depth > 0)
        z = np.where(valid, depth, 0.0)
        stats["n_invalid"] = int(depth.size - valid.sum())
        if c.reject_flying_pixels:
            flying = valid & ~consistent_pixels(z, self._sigma(z), c.edge_sigmas)
            z[flying] = 0.0
            stats["n_flying"] = int(flying.sum())
        if c.smooth_depth:
            z = smooth_inverse_depth(z, self._sigma(z), c.edge_sigmas)
        r = z.reshape(-1) * ray_norm
        out = (z.reshape(-1) > 0) & ((r < c.min_range_m) | (r > c.max_range_m))
        stats["n_out_of_range"] = int(out.sum())
        z.reshape(-1)[out] = 0.0
        pts, _ = cam.backproject(z)
        stats["n_points"] = len(pts)
        if len(pts) == 0:
            return _result(Gaussians.empty(), stats, t0)

        vox = voxel_downsample(pts, c.voxel_m)
        stats["n_voxels"] = len(vox)
        stats["n_explained"] = 0
        cand = np.arange(len(vox))
        index = None
        if existing is not None and len(existing):
            # snapping below moves points by at most snap_max_m: one crop serves both tests
            index = ExplainedIndex(existing, vox.min(axis=0), vox.max(axis=0), c, margin_m=c.snap_max_m)
            explained = index.explains(vox)
            cand = np.flatnonzero(~explained)
            stats["n_explained"] = int(explained.sum())
        # neighbours among all of this frame's points, frames only for the candidates
        lf = local_frames(vox, cand, cam.centre_ned, c)
        keep = lf.n_neighbours >= c.min_neighbours
        stats["n_isolated"] = int((~keep).sum())
        idx, lf = cand[keep], lf.subset(keep)
        # onto the neighbours' plane: a voxel mean the noise pushed off a surface the map already
        # has would otherwise be unexplained and seed a second, noisier layer
        off = np.clip(((lf.centroid - vox[idx]) * lf.normal).sum(axis=1), -c.snap_max_m, c.snap_max_m)
        means = vox[idx] + off[:, None] * lf.normal
        if index is not None and len(idx):
            again = index.explains(means)
            idx, lf, means = idx[~again], lf.subset(~again), means[~again]
            stats["n_explained"] += int(again.sum())
        if len(idx) > c.max_new_per_frame:
            dist = np.linalg.norm(means - cam.centre_ned, axis=1)
            sel = np.sort(np.argsort(dist, kind="stable")[: c.max_new_per_frame])
            stats["n_capped"] = int(len(idx) - len(sel))
            idx, lf, means = idx[sel], lf.subset(sel), means[sel]
        if len(idx) == 0:
            return _result(Gaussians.empty(), stats, t0)

        R = np.stack([lf.tangent, _cross(lf.normal, lf.tangent), lf.normal], axis=2)  # columns: local x, y, z
        a_t = np.clip(c.tangential_factor * lf.spacing, c.min_tangential_m, c.max_tangential_m)
        semi = np.stack([a_t, a_t, np.full(len(idx), c.normal_semi_axis_m)], axis=1)
        # a depth-only keyframe (rgb None) has no camera to sample: neutral grey throughout
        colours = sample_colours(rgb, keyframe.rgb_camera if rgb is not None else None, means,
                                 np.asarray(c.neutral_rgb, float))
        new = Gaussians.from_geometry(means, matrix_to_quat_wxyz(R), semi, np.full(len(idx), c.opacity),
                                      colours)
        stats["n_new"] = len(new)
        return _result(new, stats, t0)

    def _sigma(self, z: np.ndarray) -> np.ndarray:
        return self.config.depth_noise_m + self.config.depth_noise_per_m * z

    def _ray_norms(self, k: Intrinsics) -> np.ndarray:
        """Range per metre of z-depth of every pixel (H*W,), row-major."""
        if k not in self._pixel_cache:
            self._pixel_cache[k] = np.linalg.norm(k.pixel_rays(), axis=1)
        return self._pixel_cache[k]


def _result(new: Gaussians, stats: dict, t0: float) -> SeedResult:
    return SeedResult(new, SeedStats(**stats, elapsed_s=time.perf_counter() - t0))


# --------------------------------------------------------------------------------------------
# input checks
# --------------------------------------------------------------------------------------------

def _check_mount(mount: SensorMount, what: str) -> None:
    k = mount.intrinsics
    if not all(math.isfinite(v) for v in (k.fx, k.fy, k.cx, k.cy)) or k.fx <= 0 or k.fy <= 0:
        raise ValueError(f"{what} intrinsics must have finite fx, fy > 0, cx, cy; got {k}")
    R = np.asarray(mount.R_body_to_cam, dtype=float)
    if (R.shape != (3, 3) or not np.isfinite(R).all() or not np.allclose(R @ R.T, np.eye(3), atol=1e-6)
            or np.linalg.det(R) < 0):
        raise ValueError(f"{what} R_body_to_cam must be a proper rotation matrix (3,3), got {R.tolist()}")
    t = np.asarray(mount.t_cam_in_body_m, dtype=float)
    if t.shape != (3,) or not np.isfinite(t).all():
        raise ValueError(f"{what} t_cam_in_body_m must be 3 finite numbers (m), got {t.tolist()}")


def _checked_inputs(kf: Keyframe) -> tuple[np.ndarray, np.ndarray | None]:
    """(depth float64 (h, w) m, rgb float (H, W, 3) in [0, 1] or None); ValueError naming what
    is wrong otherwise."""
    p = np.asarray(kf.p_ned, dtype=float).reshape(-1)
    q = np.asarray(kf.q_body_to_ned_wxyz, dtype=float).reshape(-1)
    if p.shape != (3,) or not np.isfinite(p).all():
        raise ValueError(f"keyframe t={kf.t_s}: p_ned must be 3 finite numbers (m), got {p.tolist()}")
    if q.shape != (4,) or not np.isfinite(q).all() or np.linalg.norm(q) < 1e-9:
        raise ValueError(f"keyframe t={kf.t_s}: q_body_to_ned_wxyz must be a non-zero finite quaternion "
                         f"(w, x, y, z), got {q.tolist()}")
    _check_mount(kf.depth_mount, "depth_mount")
    depth = np.asarray(kf.depth_m)
    k = kf.depth_mount.intrinsics
    if depth.ndim != 2 or depth.shape != (k.height, k.width):
        raise ValueError(f"keyframe t={kf.t_s}: depth image has shape {depth.shape} but the ToF intrinsics "
                         f"are {k.width}x{k.height} (expected ({k.height}, {k.width}))")
    if not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(f"keyframe t={kf.t_s}: depth_m must be float metres, got dtype {depth.dtype} "
                         "(convert integer depth with its depth factor first)")
    rgb = kf.rgb
    if rgb is not None:
        if kf.rgb_mount is None:
            raise ValueError(f"keyframe t={kf.t_s}: an RGB image needs its rgb_mount (None is for depth-only "
                             "keyframes, whose rgb is None)")
        _check_mount(kf.rgb_mount, "rgb_mount")
        rgb = np.asarray(rgb)
        kc = kf.rgb_mount.intrinsics
        if rgb.shape != (kc.height, kc.width, 3):
            raise ValueError(f"keyframe t={kf.t_s}: RGB image has shape {rgb.shape} but the camera intrinsics "
                             f"are {kc.width}x{kc.height} (expected ({kc.height}, {kc.width}, 3))")
        if rgb.dtype == np.uint8:
            rgb = rgb.astype(np.float32) / 255.0
        elif np.issubdtype(rgb.dtype, np.floating):
            rgb = np.clip(np.nan_to_num(rgb.astype(np.float32), nan=0.5), 0.0, 1.0)
        else:
            raise ValueError(f"keyframe t={kf.t_s}: RGB must be uint8 or float in [0, 1], got dtype {rgb.dtype}")
    return depth.astype(np.float64), rgb


# --------------------------------------------------------------------------------------------
# the steps
# --------------------------------------------------------------------------------------------

_DIRECTIONS = ((0, 1), (1, 0), (1, 1), (1, -1))  # (dv, du): rows, columns, both diagonals


def _shift(a: np.ndarray, dv: int, du: int, fill: float) -> np.ndarray:
    """out[v, u] = a[v + dv, u + du], `fill` outside the image."""
    h, w = a.shape
    out = np.full_like(a, fill)
    out[max(0, -dv):h - max(0, dv), max(0, -du):w - max(0, du)] = \
        a[max(0, dv):h - max(0, -dv), max(0, du):w - max(0, -du)]
    return out


def consistent_pixels(z: np.ndarray, sigma: np.ndarray, n_sigmas: float) -> np.ndarray:
    """Valid pixels of a z-depth image (h, w; 0 = invalid) that are not flying pixels.

    Along each direction d of the four image directions, pixel p passes if
      * one side continues a smooth surface: |w(p) - 2 w(p+s) + w(p+2s)| <= n_sigmas * noise, with
        w = 1/z (affine in (u, v) on any plane, so grazing planes pass) and the noise of that second
        difference propagated from sigma (the 1-sigma depth noise per pixel), for s = +d or -d; or
      * it is in front of both neighbours, z(p) <= min(z(p-d), z(p+d)) + n_sigmas * sqrt(2) sigma,
        with invalid neighbours counting as far (a thin object seen against the background).
    A pixel that fails in any direction is a flying pixel.
    """
    valid = z > 0
    w = np.where(valid, 1.0 / np.where(valid, z, 1.0), 0.0)
    sw2 = np.where(valid, (sigma * w * w) ** 2, 0.0)  # variance of 1/z
    far = np.where(valid, z, np.inf)
    tol_z = n_sigmas * math.sqrt(2.0) * sigma
    ok = valid.copy()
    for dv, du in _DIRECTIONS:
        passed = np.zeros_like(valid)
        for s in (1, -1):
            v1, v2 = _shift(valid, s * dv, s * du, False), _shift(valid, 2 * s * dv, 2 * s * du, False)
            w1, w2 = _shift(w, s * dv, s * du, 0.0), _shift(w, 2 * s * dv, 2 * s * du, 0.0)
            var = sw2 + 4.0 * _shift(sw2, s * dv, s * du, 0.0) + _shift(sw2, 2 * s * dv, 2 * s * du, 0.0)
            second = w - 2.0 * w1 + w2
            passed |= v1 & v2 & (second * second <= n_sigmas * n_sigmas * var)
        nearest = np.minimum(_shift(far, dv, du, np.inf), _shift(far, -dv, -du, np.inf))
        passed |= z <= nearest + tol_z
        ok &= passed
    return ok


def smooth_inverse_depth(z: np.ndarray, sigma: np.ndarray, n_sigmas: float) -> np.ndarray:
    """Edge-preserving 3x3 smoothing of a z-depth image (h, w; 0 = invalid), exact on planes.

    Each valid pixel's 1/z becomes the mean of itself and those pairs of opposite neighbours (along
    the rows, the columns and both diagonals) that are valid and collinear with it in 1/z, i.e.
    whose second difference is within n_sigmas of its noise. 1/z is affine on a plane, so any such
    symmetric pair averages to the centre's true value whatever the plane's slope; pairs across a
    crease or a depth step are left out. Up to 9 pixels: the noise drops to about a third.
    """
    valid = z > 0
    w = np.where(valid, 1.0 / np.where(valid, z, 1.0), 0.0)
    sw2 = np.where(valid, (sigma * w * w) ** 2, 0.0)
    acc, cnt = w.copy(), valid.astype(float)
    for dv, du in _DIRECTIONS:
        wa, wb = _shift(w, dv, du, 0.0), _shift(w, -dv, -du, 0.0)
        va, vb = _shift(valid, dv, du, False), _shift(valid, -dv, -du, False)
        var = 4.0 * sw2 + _shift(sw2, dv, du, 0.0) + _shift(sw2, -dv, -du, 0.0)
        second = wa + wb - 2.0 * w
        pair = valid & va & vb & (second * second <= n_sigmas * n_sigmas * var)
        acc += np.where(pair, wa + wb, 0.0)
        cnt += 2.0 * pair
    return np.where(valid, 1.0 / np.where(valid, acc / np.maximum(cnt, 1.0), 1.0), 0.0)


def voxel_downsample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """One point per occupied world-aligned voxel of edge voxel_m (m): the mean of its points."""
    key = np.floor(points / voxel_m).astype(np.int64)
    key -= key.min(axis=0)
    span = key.max(axis=0) + 1
    flat = (key[:, 0] * span[1] + key[:, 1]) * span[2] + key[:, 2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    out = np.empty((len(counts), 3))
    for i in range(3):
        out[:, i] = np.bincount(inverse, weights=points[:, i], minlength=len(counts)) / counts
    return out


class LocalFrames(NamedTuple):
    """Per query point: unit normal (M,3) facing the sensor, unit first tangent (M,3), sample
    spacing (M,) m, number of neighbours (M,) and the centroid of those neighbours (M,3) NED m."""

    normal: np.ndarray
    tangent: np.ndarray
    spacing: np.ndarray
    n_neighbours: np.ndarray
    centroid: np.ndarray

    def subset(self, index) -> "LocalFrames":
        return LocalFrames(*(a[index] for a in self))


def local_frames(points: np.ndarray, which: np.ndarray, centre_ned: np.ndarray, c: SeedingConfig) -> LocalFrames:
    """Local surface frames of points[which] among all `points` (N,3), neighbours within
    c.neighbour_radius_m (see the module docstring)."""
    n_pts, m = len(points), len(which)
    query = points[which]
    k = min(c.max_neighbours, max(n_pts - 1, 0))
    if k == 0 or m == 0:
        return LocalFrames(np.tile([0.0, 0.0, 1.0], (m, 1)), np.tile([1.0, 0.0, 0.0], (m, 1)),
                           np.full(m, c.neighbour_radius_m), np.zeros(m, dtype=int), query.copy())
    dist, idx = cKDTree(points, balanced_tree=False, compact_nodes=False).query(
        query, k=k + 1, distance_upper_bound=c.neighbour_radius_m)
    dist, idx = dist[:, 1:], idx[:, 1:]  # column 0 is the point itself
    has = idx < n_pts
    n_nb = has.sum(axis=1)
    j = min(c.spacing_neighbour, k) - 1
    last = np.where(n_nb > 0, dist[np.arange(m), np.maximum(n_nb - 1, 0)], c.neighbour_radius_m)
    spacing = np.where(has[:, j], dist[:, j], last)

    # covariance of the point and its neighbours, relative to the point (shift-invariant)
    d = np.where(has[..., None], points[np.where(has, idx, 0)] - query[:, None, :], 0.0)
    cnt = (n_nb + 1.0)[:, None]
    mean = d.sum(axis=1) / cnt
    cov = np.einsum("nki,nkj->nij", d, d) / cnt[:, :, None] - mean[:, :, None] * mean[:, None, :]
    lam, normal = _smallest_eigen(cov)
    view = centre_ned - query
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    # line-like neighbourhoods (a pole seen edge-on, a wire): the least-variance direction is
    # arbitrary around the line; face the sensor instead
    tr = np.trace(cov, axis1=1, axis2=2)
    lam_mid = _middle_eigen(cov, lam, tr)
    line = (n_nb >= 2) & (lam_mid < 0.1 * (tr - lam - lam_mid))
    tangent = _any_perpendicular(normal)
    if line.any():
        ev, vec = np.linalg.eigh(cov[line])
        axis = vec[:, :, 2]
        perp = view[line] - (view[line] * axis).sum(axis=1, keepdims=True) * axis
        norm = np.linalg.norm(perp, axis=1, keepdims=True)
        ok = norm[:, 0] > 1e-6
        nl, tl = normal[line], tangent[line]
        nl[ok] = perp[ok] / norm[ok]
        tl[ok] = axis[ok]
        normal[line], tangent[line] = nl, tl
    flip = (normal * view).sum(axis=1) < 0
    normal[flip] *= -1.0
    centroid = query + d.sum(axis=1) / np.maximum(n_nb, 1)[:, None]
    return LocalFrames(normal, tangent, spacing, n_nb, centroid)


def _middle_eigen(cov: np.ndarray, lam_min: np.ndarray, tr: np.ndarray) -> np.ndarray:
    """The middle eigenvalue of symmetric 3x3 matrices given the smallest one and the trace: the
    other two are the roots of x^2 - s x + p with s = tr - lam_min and p = (sum of the principal 2x2
    minors) - lam_min s."""
    c2 = (cov[:, 0, 0] * cov[:, 1, 1] - cov[:, 0, 1] ** 2 + cov[:, 0, 0] * cov[:, 2, 2] - cov[:, 0, 2] ** 2
          + cov[:, 1, 1] * cov[:, 2, 2] - cov[:, 1, 2] ** 2)
    s = tr - lam_min               # lam_mid + lam_max
    p = c2 - lam_min * s           # lam_mid * lam_max
    disc = np.sqrt(np.maximum(s * s - 4 * p, 0.0))
    return 0.5 * (s - disc)


def _smallest_eigen(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smallest eigenvalue (N,) and its unit eigenvector (N,3) of symmetric 3x3 matrices (N,3,3),
    in closed form (the trigonometric solution of the characteristic cubic, then the null vector
    of A - lam I as the largest cross product of its rows). Where that is ill-conditioned (the two
    smallest eigenvalues nearly equal, or A ~ a multiple of I) np.linalg.eigh decides."""
    a00, a11, a22 = a[:, 0, 0], a[:, 1, 1], a[:, 2, 2]
    a01, a02, a12 = a[:, 0, 1], a[:, 0, 2], a[:, 1, 2]
    q = (a00 + a11 + a22) / 3.0
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    p2 = (a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2.0 * p1
    p = np.sqrt(p2 / 6.0)
    ps = np.where(p > 0, p, 1.0)
    b00, b11, b22, b01, b02, b12 = (a00 - q) / ps, (a11 - q) / ps, (a22 - q) / ps, a01 / ps, a02 / ps, a12 / ps
    det_b = (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02))
    phi = np.arccos(np.clip(det_b / 2.0, -1.0, 1.0)) / 3.0
    lam = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    r0 = np.stack([a00 - lam, a01, a02], axis=1)
    r1 = np.stack([a01, a11 - lam, a12], axis=1)
    r2 = np.stack([a02, a12, a22 - lam], axis=1)
    cands = np.stack([_cross(r0, r1), _cross(r0, r2), _cross(r1, r2)], axis=1)
    n2 = (cands * cands).sum(axis=2)
    best = np.argmax(n2, axis=1)
    vec = cands[np.arange(len(a)), best]
    norm = np.sqrt(n2[np.arange(len(a)), best])
    scale = np.maximum(p2, 1e-300)  # |rows|^2 ~ p2; a null vector this short is ill-conditioned
    bad = (p <= 0) | (norm * norm < 1e-8 * scale * scale)
    vec = vec / np.where(norm > 0, norm, 1.0)[:, None]
    if bad.any():
        ev, evec = np.linalg.eigh(a[bad])
        lam[bad], vec[bad] = ev[:, 0], evec[:, :, 0]
    return lam, vec


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (..., 3) arrays (np.cross is several times slower on small rows)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def _any_perpendicular(n: np.ndarray) -> np.ndarray:
    """A unit vector (N,3) perpendicular to each unit vector of n (N,3)."""
    axis = np.zeros_like(n)
    axis[np.arange(len(n)), np.argmin(np.abs(n), axis=1)] = 1.0
    t = _cross(n, axis)
    return t / np.linalg.norm(t, axis=1, keepdims=True)


class ExplainedIndex:
    """The part of the map near one keyframe's points, ready for "is this point explained?" (see
    the module docstring): the map cropped to the points' bounding box grown by `margin_m` plus
    c.explained_search_m, with a k-d tree over the cropped means. Built once per keyframe."""

    def __init__(self, existing: Gaussians, lo: np.ndarray, hi: np.ndarray, c: SeedingConfig, margin_m: float = 0.0):
        self.config = c
        lo, hi = lo - (c.explained_search_m + margin_m), hi + (c.explained_search_m + margin_m)
        m = existing.means
        near = ((m[:, 0] >= lo[0]) & (m[:, 0] <= hi[0]) & (m[:, 1] >= lo[1]) & (m[:, 1] <= hi[1])
                & (m[:, 2] >= lo[2]) & (m[:, 2] <= hi[2]))
        near &= existing.opacity_logits >= _logit(c.explained_min_opacity)
        near = np.flatnonzero(near)  # NaN means and opacities fail the comparisons above
        # a corrupt entry (what the filter would drop) must not hide a surface from seeding
        qn = np.linalg.norm(existing.quats_wxyz[near], axis=1)
        sound = np.isfinite(existing.log_scales[near]).all(axis=1) & np.isfinite(qn) & (qn > 1e-12)
        near, qn = near[sound], qn[sound]
        self.means = m[near]
        self.quats = existing.quats_wxyz[near] / qn[:, None]
        self.axes2 = (c.explained_sigmas * np.exp(existing.log_scales[near])) ** 2 + c.explained_tolerance_m ** 2
        self.tree = cKDTree(self.means, balanced_tree=False, compact_nodes=False) if len(near) else None

    def __len__(self) -> int:
        return len(self.means)

    def explains(self, points: np.ndarray) -> np.ndarray:
        """Bool (N,): the point lies inside a cropped Gaussian's widened ellipsoid. The nearest mean
        is tried first; only points it does not explain look at more candidates."""
        out = np.zeros(len(points), dtype=bool)
        n = len(self.means)
        if n == 0 or len(points) == 0:
            return out
        todo = np.arange(len(points))
        for k in (1, self.config.explained_candidates):
            k = min(k, n)
            _, idx = self.tree.query(points[todo], k=k, distance_upper_bound=self.config.explained_search_m)
            idx = idx.reshape(len(todo), k)
            rows, cols = np.nonzero(idx < n)
            g = idx[rows, cols]
            local = _rotate_inverse(self.quats[g], points[todo[rows]] - self.means[g])
            inside = (local * local / self.axes2[g]).sum(axis=1) <= 1.0
            out[todo[rows[inside]]] = True
            todo = todo[~out[todo]]
            if len(todo) == 0 or k == n:
                break
        return out


def explained_by(points: np.ndarray, existing: Gaussians, c: SeedingConfig) -> np.ndarray:
    """Bool (N,): the point lies inside an existing Gaussian's ellipsoid, scaled by
    c.explained_sigmas and widened by c.explained_tolerance_m (see the module docstring)."""
    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    return ExplainedIndex(existing, points.min(axis=0), points.max(axis=0), c).explains(points)


def _rotate_inverse(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """R(q)^T v for unit quaternions q (N,4) w,x,y,z and vectors v (N,3), without forming R:
    v' = v + w t + u x t with u = -(x, y, z), t = 2 u x v."""
    u = -q[:, 1:]
    t = 2.0 * _cross(u, v)
    return v + q[:, :1] * t + _cross(u, t)


def _logit(p: float) -> float:
    p = min(max(p, 1e-6), 1 - 1e-6)
    return math.log(p / (1 - p))


def sample_colours(rgb: np.ndarray | None, cam: Camera | None, points: np.ndarray, neutral: np.ndarray) -> np.ndarray:
    """Colours (N,3) in [0,1]: the RGB image (H,W,3 float [0,1]) sampled bilinearly where the points
    project inside it (in front of the camera), `neutral` elsewhere, and everywhere without an image
    (rgb None, a depth-only keyframe; cam is then unused). No occlusion test: a point the ToF sees but
    the RGB camera does not takes the colour of what is in front of it, for the optimiser to correct."""
    out = np.tile(neutral, (len(points), 1))
    if rgb is None or len(points) == 0:
        return out
    k = cam.intrinsics
    x = cam.world_to_cam(points)
    zc = x[:, 2]
    front = zc > 1e-6
    u = np.where(front, k.fx * x[:, 0] / np.where(front, zc, 1.0) + k.cx, -1.0)
    v = np.where(front, k.fy * x[:, 1] / np.where(front, zc, 1.0) + k.cy, -1.0)
    inside = front & (u >= 0) & (u <= k.width - 1) & (v >= 0) & (v <= k.height - 1)
    u, v = u[inside], v[inside]
    u0 = np.minimum(np.floor(u).astype(int), k.width - 2) if k.width > 1 else np.zeros(len(u), int)
    v0 = np.minimum(np.floor(v).astype(int), k.height - 2) if k.height > 1 else np.zeros(len(v), int)
    fu, fv = (u - u0)[:, None], (v - v0)[:, None]
    u1, v1 = np.minimum(u0 + 1, k.width - 1), np.minimum(v0 + 1, k.height - 1)
    out[inside] = ((1 - fv) * ((1 - fu) * rgb[v0, u0] + fu * rgb[v0, u1])
                   + fv * ((1 - fu) * rgb[v1, u0] + fu * rgb[v1, u1]))
    return out


# --------------------------------------------------------------------------------------------
# rotations
# --------------------------------------------------------------------------------------------

def quat_wxyz_to_matrices(q: np.ndarray) -> np.ndarray:
    """(N,3,3) rotation matrices of unit quaternions (N,4) w, x, y, z (same as camera.quat_wxyz_to_matrix)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=1),
    ], axis=1)


def matrix_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (N,4) w, x, y, z (w >= 0) of rotation matrices (N,3,3) (Shepperd's method:
    the largest of w, x, y, z is taken from the diagonal, the rest from the off-diagonal terms)."""
    R = np.asarray(R, dtype=float).reshape(-1, 3, 3)
    m00, m11, m22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    cand = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], 1)
    case = np.argmax(cand, axis=1)
    s = 0.5 * np.sqrt(np.maximum(cand[np.arange(len(R)), case], 1e-300))  # the largest component
    f = 0.25 / s
    d21, d02, d10 = R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]
    s01, s02, s12 = R[:, 0, 1] + R[:, 1, 0], R[:, 0, 2] + R[:, 2, 0], R[:, 1, 2] + R[:, 2, 1]
    q = np.select([case[:, None] == i for i in range(4)], [
        np.stack([s, d21 * f, d02 * f, d10 * f], 1),
        np.stack([d21 * f, s, s01 * f, s02 * f], 1),
        np.stack([d02 * f, s01 * f, s, s12 * f], 1),
        np.stack([d10 * f, s02 * f, s12 * f, s], 1)])
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.where(q[:, :1] < 0, -q, q)


# --------------------------------------------------------------------------------------------
# timing
# --------------------------------------------------------------------------------------------

_BENCH_ROOM = (np.array([-3.0, -2.5, -3.0]), np.array([3.0, 2.5, 0.0]))   # interior, NED m
_BENCH_BOX = (np.array([0.4, -0.7, -1.2]), np.array([1.0, -0.1, 0.0]))    # a solid box on the floor


def _bench_depth(cam: Camera, rng: np.random.Generator, noise_m: float) -> np.ndarray:
    """z-depth (h, w) of the inside of an axis-aligned room with one box in it, with noise."""
    k = cam.intrinsics
    rays_cam = k.pixel_rays()
    d = rays_cam @ cam.R_world_to_cam  # NED directions, z_cam = 1
    o = cam.centre_ned
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        lo, hi = (_BENCH_ROOM[0] - o) * inv, (_BENCH_ROOM[1] - o) * inv
        t = np.nanmin(np.maximum(lo, hi), axis=1)
        blo, bhi = (_BENCH_BOX[0] - o) * inv, (_BENCH_BOX[1] - o) * inv
        t_in = np.nanmax(np.minimum(blo, bhi), axis=1)
        t_out = np.nanmin(np.maximum(blo, bhi), axis=1)
    hit_box = (t_in <= t_out) & (t_in > 0)
    t = np.where(hit_box, np.minimum(t, t_in), t)  # t is already z (rays have z_cam = 1)
    r = t * np.linalg.norm(rays_cam, axis=1)
    z = t + rng.normal(0.0, noise_m, size=t.shape)
    return np.where((r > 0.1) & (r < 4.0), z, 0.0).reshape(k.height, k.width).astype(np.float32)


def _bench_keyframe(i: int, n: int, tof: SensorMount, rgb: SensorMount, rng) -> Keyframe:
    a = 2 * math.pi * i / n
    p = np.array([1.8 * math.cos(a), 1.5 * math.sin(a), -1.5])
    yaw = a + math.pi / 2 + 0.8 * math.sin(3 * a)
    q = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    image = np.full((rgb.intrinsics.height, rgb.intrinsics.width, 3), 128, np.uint8)
    kf = Keyframe(float(i), p, q, image, rgb, np.zeros((tof.intrinsics.height, tof.intrinsics.width), np.float32), tof)
    return Keyframe(kf.t_s, p, q, image, rgb, _bench_depth(kf.depth_camera, rng, 0.01), tof)


def _pinhole(width: int, height: int, hfov_deg: float) -> Intrinsics:
    f = 0.5 * width / math.tan(math.radians(hfov_deg) / 2)
    return Intrinsics(f, f, (width - 1) / 2, (height - 1) / 2, width, height)


def bench(map_sizes=(0, 30_000, 100_000, 300_000), n_frames: int = 10, warmup_frames: int = 24,
          config: SeedingConfig | None = None, seed: int = 0) -> list[dict]:
    """Wall time of ``Seeder.seed`` per 224x172 ToF keyframe at several map sizes.

    A synthetic room (6 x 5 x 3 m with a box, 1 cm depth noise) is first mapped from
    ``warmup_frames`` poses on a loop; that local map is then padded to each size with copies of
    itself 25 m apart (a building: the map grows, the local density stays), and ``n_frames`` new poses
    between the warm-up ones are seeded against it (steady state: most of the view is explained).
    Size 0 seeds into an empty map (the first keyframe: everything is new). Returns one dict per
    size: map_size, local_size, median_ms, p90_ms, max_ms (wall time), cpu_median_ms (process CPU
    time, less sensitive to other load on the machine) and mean_new (new Gaussians per keyframe).
    """
    rng = np.random.default_rng(seed)
    seeder = Seeder(config)
    tof = SensorMount(_pinhole(224, 172, 100.0))
    rgb = SensorMount(_pinhole(320, 240, 90.0))
    local = Gaussians.empty()
    for i in range(warmup_frames):
        kf = _bench_keyframe(i, warmup_frames, tof, rgb, rng)
        local = Gaussians.concatenate([local, seeder.seed(kf, local).new])
    frames = [_bench_keyframe(i + 0.5, warmup_frames, tof, rgb, rng) for i in
              np.linspace(0, warmup_frames, n_frames, endpoint=False)]
    rows = []
    for size in map_sizes:
        if size == 0:
            existing = Gaussians.empty()
        elif size <= len(local):
            existing = local.subset(np.sort(rng.choice(len(local), size, replace=False)))
        else:
            copies = [local]
            for j in range(1, -(-size // len(local))):
                off = local.means + np.array([25.0 * j, 0.0, 0.0])
                copies.append(Gaussians(off, local.log_scales, local.quats_wxyz, local.opacity_logits,
                                        local.f_dc, local.f_rest))
            existing = Gaussians.concatenate(copies).subset(np.arange(size))
        times, cpu, new = [], [], []
        for kf in frames:
            t0, c0 = time.perf_counter(), time.process_time()
            res = seeder.seed(kf, existing)
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
            new.append(len(res.new))
        ms = np.array(times) * 1e3
        rows.append({"map_size": size, "local_size": len(local), "median_ms": float(np.median(ms)),
                     "p90_ms": float(np.percentile(ms, 90)), "max_ms": float(ms.max()),
                     "cpu_median_ms": float(np.median(cpu) * 1e3), "mean_new": float(np.mean(new))})
    return rows


def _main(argv=None) -> None:
    import argparse
    ap = argparse.ArgumentParser(description="Time ToF seeding per keyframe at several map sizes.")
    ap.add_argument("--sizes", type=int, nargs="+", default=[0, 30_000, 100_000, 300_000])
    ap.add_argument("--frames", type=int, default=10)
    args = ap.parse_args(argv)
    rows = bench(args.sizes, args.frames)
    print(f"ToF 224x172, local map {rows[0]['local_size']} Gaussians, {args.frames} keyframes per size")
    for r in rows:
        print(f"map {r['map_size']:>8d}  seeding median {r['median_ms']:6.1f} ms  p90 {r['p90_ms']:6.1f} ms"
              f"  max {r['max_ms']:6.1f} ms  cpu median {r['cpu_median_ms']:6.1f} ms  new/keyframe {r['mean_new']:7.0f}")


if __name__ == "__main__":
    _main()
