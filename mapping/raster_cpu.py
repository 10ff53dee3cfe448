"""The CPU rasterizer: tiled, depth-sorted, front-to-back, with the analytic 3DGS backward pass.

Two stages, as in gsplat:

1. Projection (`project`), vectorised torch with autograd: camera-frame means, 2D means, conics,
   depths; culling at the near plane and of footprints off the image; the 3-sigma bounding box.
2. Compositing (`_RasterizeTiles`), a ``torch.autograd.Function`` over numba kernels. Gaussians are
   binned into 16x16 tiles in depth order (a counting sort, O(N + intersections)). The forward
   kernel walks each tile's list front to back, Gaussian by Gaussian over the pixels of its box,
   and stops pixels at T < 1e-4 (a tile stops when all its pixels have). The backward kernel walks
   the same list back to front with the 3DGS recurrence (Kerbl et al. 2023, supplementary;
   ``renderCUDA`` backward): T_i recovered as T_{i+1} / (1 - alpha_i), the colour behind i as
   accum <- alpha_{i+1} c_{i+1} + (1 - alpha_{i+1}) accum, so dL/dalpha_i =
   T_i sum_ch (c_i - accum) dL/dC - T_final / (1 - alpha_i) bg . dL/dC. Each (tile, Gaussian)
   intersection owns a row of the gradient buffer, so tiles run in parallel without atomics; the
   rows are summed per Gaussian afterwards. Depth and alpha are two more channels of the same
   composite (feature z_i, resp. 1, background 0), so they get exact gradients for free.

Kernels compile on first use for the dtype they see (float32 in production, float64 in the tests'
gradcheck), ~10 s per dtype here, and are cached on disk (numba's cache, beside this file or in
NUMBA_CACHE_DIR). At most 2 threads (``MAX_THREADS``) for the kernels; the projection runs on
torch's own intra-op threads, which the process that owns torch sets.

Why numba, measured on this 2-core machine, ``python -m mapping.raster_cpu`` (random Gaussians
filling a 160x120 view, footprints sized so that the image is covered ~3 times over, or 30 times;
median of 5; forward = projection + binning + compositing, backward = loss.backward() to the leaves;
2 threads, other jobs running on the machine, load ~2.5):

    Gaussians  coverage  intersections  forward ms  backward ms
       2 000       3          5 864          7.2         12.1
       2 000      30         20 300         20.0         37.5
      20 000       3         30 856         23.5         40.2
      20 000      30         58 305         37.1         50.5
     100 000       3        134 188         96.5        100.2

against ~1000 ms forward + ~1600 ms backward for a naive pure-torch tiled rasterizer at 2 000
Gaussians, 160x120 (>100x). At 100K about 40 % of the time is the torch projection and its
autograd, and the binning's argsort, not the kernels. Under heavier load the same command has
printed up to ~3x these figures. A vectorised-torch compositor was not built: it would have to
materialise dense per-tile [pixels x Gaussians] alpha matrices (cumprod for T) several times over,
forward and backward, and could not stop early; the kernels here visit only the pixels inside each
footprint's box, once each way. Tiles of 8, 16 and 32 px measured
within noise of each other except 8 (more intersections, slower); 16 is gsplat's.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

import numba
import numpy as np
import torch

from mapping.camera import Camera
from mapping.rasterize import (ALPHA_MAX, ALPHA_MIN, CUTOFF_M, EPS2D_PX2, NEAR_PLANE_M,
                               T_STOP, Render, fov_clamp)

TILE_PX = 16
MAX_THREADS = 2
_N_FEATURES = 5  # r, g, b, camera z, 1 (-> rgb, depth, alpha)
_GRAD_COLS = 6 + _N_FEATURES  # d mean2d (2), d conic a b c (3), d opacity (1), d features


# --------------------------------------------------------------------------------------------------
# numba kernels


@numba.njit(cache=True)
def _bin_tiles(order, bbox, tile, tiles_x, n_tiles):
    """Tile lists of the Gaussians `order` (already depth-sorted) by their pixel boxes bbox (N,4)
    = (u_lo, u_hi, v_lo, v_hi) inclusive: offsets (n_tiles+1,) into gids (n_intersections,)."""
    counts = np.zeros(n_tiles + 1, np.int64)
    for g in order:
        for ty in range(bbox[g, 2] // tile, bbox[g, 3] // tile + 1):
            for tx in range(bbox[g, 0] // tile, bbox[g, 1] // tile + 1):
                counts[ty * tiles_x + tx + 1] += 1
    offsets = np.cumsum(counts)
    fill = offsets[:-1].copy()
    gids = np.empty(offsets[-1], np.int32)
    for g in order:
        for ty in range(bbox[g, 2] // tile, bbox[g, 3] // tile + 1):
            for tx in range(bbox[g, 0] // tile, bbox[g, 1] // tile + 1):
                t = ty * tiles_x + tx
                gids[fill[t]] = g
                fill[t] += 1
    return offsets, gids


@numba.njit(parallel=True, cache=True, error_model="numpy")
def _forward_kernel(mean2d, conic, opac, feat, bg, bbox, offsets, gids, tile, tiles_x, width, height,
                    out, t_final, n_contrib):
    n_feat = feat.shape[1]
    n_tiles = offsets.shape[0] - 1
    for t in numba.prange(n_tiles):
        u0 = (t % tiles_x) * tile
        v0 = (t // tiles_x) * tile
        tw = min(tile, width - u0)
        th = min(tile, height - v0)
        npix = tw * th
        T = np.ones(npix)
        acc = np.zeros((npix, n_feat))
        last = np.full(npix, offsets[t])
        done = np.zeros(npix, np.bool_)
        n_done = 0
        for k in range(offsets[t], offsets[t + 1]):
            if n_done == npix:
                break
            g = gids[k]
            mx, my = mean2d[g, 0], mean2d[g, 1]
            ca, cb, cc = conic[g, 0], conic[g, 1], conic[g, 2]
            o = opac[g]
            for v in range(max(bbox[g, 2], v0), min(bbox[g, 3], v0 + th - 1) + 1):
                dy = v - my
                for u in range(max(bbox[g, 0], u0), min(bbox[g, 1], u0 + tw - 1) + 1):
                    p = (v - v0) * tw + (u - u0)
                    if done[p]:
                        continue
                    dx = u - mx
                    m = ca * dx * dx + 2.0 * cb * dx * dy + cc * dy * dy
                    if m > CUTOFF_M:
                        continue
                    a = min(ALPHA_MAX, o * np.exp(-0.5 * m))
                    if a < ALPHA_MIN:
                        continue
                    test_T = T[p] * (1.0 - a)
                    if test_T < T_STOP:
                        done[p] = True
                        n_done += 1
                        continue
                    w = a * T[p]
                    for f in range(n_feat):
                        acc[p, f] += feat[g, f] * w
                    T[p] = test_T
                    last[p] = k + 1
        for p in range(npix):
            v = v0 + p // tw
            u = u0 + p % tw
            for f in range(n_feat):
                out[v, u, f] = acc[p, f] + T[p] * bg[f]
            t_final[v, u] = T[p]
            n_contrib[v, u] = last[p]


@numba.njit(parallel=True, cache=True, error_model="numpy")
def _backward_kernel(mean2d, conic, opac, feat, bg, bbox, offsets, gids, tile, tiles_x, width, height,
                     t_final, n_contrib, grad_out, buf):
    n_feat = feat.shape[1]
    n_tiles = offsets.shape[0] - 1
    for t in numba.prange(n_tiles):
        u0 = (t % tiles_x) * tile
        v0 = (t // tiles_x) * tile
        tw = min(tile, width - u0)
        th = min(tile, height - v0)
        npix = tw * th
        T = np.empty(npix)
        t_fin = np.empty(npix)
        n_c = np.empty(npix, np.int64)
        gout = np.empty((npix, n_feat))
        bg_dot = np.zeros(npix)
        accum = np.zeros((npix, n_feat))
        last_f = np.zeros((npix, n_feat))
        last_a = np.zeros(npix)
        for p in range(npix):
            v = v0 + p // tw
            u = u0 + p % tw
            T[p] = t_final[v, u]
            t_fin[p] = t_final[v, u]
            n_c[p] = n_contrib[v, u]
            for f in range(n_feat):
                gout[p, f] = grad_out[v, u, f]
                bg_dot[p] += bg[f] * grad_out[v, u, f]
        for k in range(offsets[t + 1] - 1, offsets[t] - 1, -1):
            g = gids[k]
            mx, my = mean2d[g, 0], mean2d[g, 1]
            ca, cb, cc = conic[g, 0], conic[g, 1], conic[g, 2]
            o = opac[g]
            for v in range(max(bbox[g, 2], v0), min(bbox[g, 3], v0 + th - 1) + 1):
                dy = v - my
                for u in range(max(bbox[g, 0], u0), min(bbox[g, 1], u0 + tw - 1) + 1):
                    p = (v - v0) * tw + (u - u0)
                    if k >= n_c[p]:
                        continue
                    dx = u - mx
                    m = ca * dx * dx + 2.0 * cb * dx * dy + cc * dy * dy
                    if m > CUTOFF_M:
                        continue
                    G = np.exp(-0.5 * m)
                    a_raw = o * G
                    a = min(ALPHA_MAX, a_raw)
                    if a < ALPHA_MIN:
                        continue
                    one_minus_a = 1.0 - a
                    T[p] /= one_minus_a
                    w = a * T[p]
                    la = last_a[p]
                    dL_da = 0.0
                    for f in range(n_feat):
                        accum[p, f] = la * last_f[p, f] + (1.0 - la) * accum[p, f]
                        last_f[p, f] = feat[g, f]
                        dL_da += (feat[g, f] - accum[p, f]) * gout[p, f]
                        buf[k, 6 + f] += w * gout[p, f]
                    dL_da *= T[p]
                    last_a[p] = a
                    dL_da -= t_fin[p] / one_minus_a * bg_dot[p]
                    if a_raw <= ALPHA_MAX:  # the clamp passes no gradient
                        buf[k, 5] += G * dL_da
                        dL_dm = -0.5 * o * G * dL_da
                        buf[k, 2] += dL_dm * dx * dx
                        buf[k, 3] += dL_dm * 2.0 * dx * dy
                        buf[k, 4] += dL_dm * dy * dy
                        # d = pixel - mean: dm/dmean = -2 conic d
                        buf[k, 0] -= 2.0 * dL_dm * (ca * dx + cb * dy)
                        buf[k, 1] -= 2.0 * dL_dm * (cb * dx + cc * dy)


@numba.njit(cache=True)
def _sum_rows(buf, gids, n):
    out = np.zeros((n, buf.shape[1]))
    for k in range(gids.shape[0]):
        out[gids[k]] += buf[k]
    return out


# --------------------------------------------------------------------------------------------------
# torch side


@dataclass(frozen=True)
class _Tiles:
    """The binning of one view: pixel boxes, tile lists, image and tile geometry."""

    bbox: np.ndarray  # (N,4) int64 u_lo, u_hi, v_lo, v_hi, inclusive, inside the image
    offsets: np.ndarray  # (n_tiles+1,) int64
    gids: np.ndarray  # (n_intersections,) int32, depth order within each tile
    width: int
    height: int
    tiles_x: int


# numba's threading layers differ in whether two Python threads may launch parallel kernels at once
# (workqueue may not); one render at a time per process is what the mapper does anyway.
_KERNEL_LOCK = threading.Lock()


def _threads() -> None:
    numba.set_num_threads(min(MAX_THREADS, numba.config.NUMBA_NUM_THREADS))


class _RasterizeTiles(torch.autograd.Function):
    """(mean2d (N,2), conic (N,3), opacity (N,), features (N,F), background (F,)) -> (H,W,F)."""

    @staticmethod
    def forward(ctx, mean2d, conic, opac, feat, bg, tiles: _Tiles):
        arrays = [x.detach().contiguous().numpy() for x in (mean2d, conic, opac, feat, bg)]
        out = np.empty((tiles.height, tiles.width, feat.shape[1]), dtype=arrays[3].dtype)
        t_final = np.empty((tiles.height, tiles.width))
        n_contrib = np.empty((tiles.height, tiles.width), np.int64)
        with _KERNEL_LOCK:
            _threads()
            _forward_kernel(*arrays, tiles.bbox, tiles.offsets, tiles.gids, TILE_PX, tiles.tiles_x,
                            tiles.width, tiles.height, out, t_final, n_contrib)
        ctx.save_for_backward(mean2d, conic, opac, feat, bg)
        ctx.tiles, ctx.t_final, ctx.n_contrib = tiles, t_final, n_contrib
        return torch.from_numpy(out)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        tiles = ctx.tiles
        mean2d, conic, opac, feat, bg = ctx.saved_tensors
        arrays = [x.detach().contiguous().numpy() for x in (mean2d, conic, opac, feat, bg)]
        g_out = grad_out.detach().to(torch.float64).contiguous().numpy()
        buf = np.zeros((tiles.gids.shape[0], _GRAD_COLS))
        with _KERNEL_LOCK:
            _threads()
            _backward_kernel(*arrays, tiles.bbox, tiles.offsets, tiles.gids, TILE_PX, tiles.tiles_x,
                             tiles.width, tiles.height, ctx.t_final, ctx.n_contrib, g_out, buf)
        grads = torch.from_numpy(_sum_rows(buf, tiles.gids, mean2d.shape[0])).to(mean2d.dtype)
        g_bg = torch.from_numpy(np.einsum("hw,hwf->f", ctx.t_final, g_out)).to(bg.dtype)
        return grads[:, 0:2], grads[:, 2:5], grads[:, 5], grads[:, 6:], g_bg, None


@dataclass(frozen=True)
class Projection:
    """Projected Gaussians, only those kept (in front of the near plane, footprint on the image):
    index (K,) into the input, mean2d (K,2) px, conic (K,3) = (a, b, c) of [[a, b], [b, c]] in
    px^-2, depth (K,) camera z m, opacity (K,), bbox (K,4) pixel box (u_lo, u_hi, v_lo, v_hi)."""

    index: torch.Tensor
    mean2d: torch.Tensor
    conic: torch.Tensor
    depth: torch.Tensor
    opacity: torch.Tensor
    bbox: np.ndarray


def _rotations(q_wxyz: torch.Tensor) -> torch.Tensor:
    w, x, y, z = torch.nn.functional.normalize(q_wxyz, dim=1).unbind(1)
    return torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
                       dim=1).reshape(-1, 3, 3)


def project(means, quats_wxyz, log_scales, opacity_logits, camera: Camera) -> Projection:
    """EWA projection of `mapping.rasterize`'s model, culled; differentiable in every input."""
    k = camera.intrinsics
    dtype = means.dtype
    W = torch.as_tensor(camera.R_world_to_cam, dtype=dtype)
    w = torch.as_tensor(camera.t_world_to_cam, dtype=dtype)
    t_cam = means @ W.T + w
    with torch.no_grad():
        keep = (t_cam[:, 2] > NEAR_PLANE_M) & torch.isfinite(t_cam).all(1) \
            & torch.isfinite(quats_wxyz).all(1) & torch.isfinite(log_scales).all(1) \
            & torch.isfinite(opacity_logits)
    index = torch.nonzero(keep).reshape(-1)
    t_cam = t_cam[index]
    tx, ty, tz = t_cam.unbind(1)
    # camera-frame R S: Sigma_cam = M M^T
    M = (W @ _rotations(quats_wxyz[index])) * torch.exp(log_scales[index])[:, None, :]
    left, right, top, bottom = fov_clamp(k)
    x_over_z = torch.clamp(tx / tz, -left, right)
    y_over_z = torch.clamp(ty / tz, -top, bottom)
    JM0 = (k.fx / tz)[:, None] * (M[:, 0, :] - x_over_z[:, None] * M[:, 2, :])
    JM1 = (k.fy / tz)[:, None] * (M[:, 1, :] - y_over_z[:, None] * M[:, 2, :])
    cxx = (JM0 * JM0).sum(1) + EPS2D_PX2
    cxy = (JM0 * JM1).sum(1)
    cyy = (JM1 * JM1).sum(1) + EPS2D_PX2
    det = cxx * cyy - cxy * cxy
    conic = torch.stack([cyy / det, -cxy / det, cxx / det], dim=1)
    mean2d = torch.stack([k.fx * tx / tz + k.cx, k.fy * ty / tz + k.cy], dim=1)

    with torch.no_grad():  # the pixel box of the 3-sigma ellipse, slightly padded
        c = mean2d.to(torch.float64).numpy()
        ext = np.sqrt(CUTOFF_M * np.stack([cxx.to(torch.float64).numpy(),
                                           cyy.to(torch.float64).numpy()], 1)) * (1 + 1e-6) + 1e-6
        lo = np.ceil(c - ext)
        hi = np.floor(c + ext)
        size = np.array([k.width - 1, k.height - 1], dtype=np.float64)
        ok = np.isfinite(lo).all(1) & np.isfinite(hi).all(1) & (hi >= 0).all(1) & (lo <= size).all(1)
        lo = np.clip(np.nan_to_num(lo), 0, size)
        hi = np.clip(np.nan_to_num(hi), 0, size)
        ok &= (lo <= hi).all(1) & np.isfinite(det.numpy()) & (det.numpy() > 0)
    on = torch.from_numpy(np.flatnonzero(ok))
    bbox = np.stack([lo[ok, 0], hi[ok, 0], lo[ok, 1], hi[ok, 1]], 1).astype(np.int64)
    return Projection(index[on], mean2d[on], conic[on], tz[on],
                      torch.sigmoid(opacity_logits[index[on]]), bbox)


def bin_tiles(proj: Projection, width: int, height: int) -> _Tiles:
    """Depth-sorted tile lists of a projection (ties in depth keep the input order)."""
    tiles_x, tiles_y = math.ceil(width / TILE_PX), math.ceil(height / TILE_PX)
    order = np.argsort(proj.depth.detach().to(torch.float64).numpy(), kind="stable").astype(np.int64)
    offsets, gids = _bin_tiles(order, proj.bbox, TILE_PX, tiles_x, tiles_x * tiles_y)
    return _Tiles(proj.bbox, offsets, gids, width, height, tiles_x)


def render_cpu(means: torch.Tensor, quats_wxyz: torch.Tensor, log_scales: torch.Tensor,
               opacity_logits: torch.Tensor, colours: torch.Tensor, camera: Camera,
               background: torch.Tensor) -> Render:
    """Same arguments and result as `mapping.rasterize.rasterize`; tensors on another device are
    rendered on the CPU and the result moved back."""
    device = means.device
    if device.type != "cpu":
        means, quats_wxyz, log_scales, opacity_logits, colours, background = (
            x.cpu() for x in (means, quats_wxyz, log_scales, opacity_logits, colours, background))
    k = camera.intrinsics
    proj = project(means, quats_wxyz, log_scales, opacity_logits, camera)
    tiles = bin_tiles(proj, k.width, k.height)
    ones = torch.ones_like(proj.depth)[:, None]
    feat = torch.cat([colours[proj.index], proj.depth[:, None], ones], dim=1)
    bg = torch.cat([background, torch.zeros(2, dtype=background.dtype)])
    out = _RasterizeTiles.apply(proj.mean2d, proj.conic, proj.opacity, feat, bg, tiles)
    if device.type != "cpu":
        out = out.to(device)
    return Render(out[..., 0:3], out[..., 3], out[..., 4], "cpu")


# --------------------------------------------------------------------------------------------------
# benchmark


def bench_scene(n_gaussians: int, width: int, height: int, depth_complexity: float = 3.0, seed: int = 0):
    """A random map filling the view of a forward camera, float32: means uniform in the frustum at
    2-6 m, footprints sized so that the image is covered about `depth_complexity` times (a seeded
    map's Gaussians shrink as their number grows), random orientations, opacity ~0.1-0.9."""
    from mapping.camera import R_FORWARD_CAMERA, Intrinsics

    rng = np.random.default_rng(seed)
    f = 0.8 * width
    intr = Intrinsics(f, f, (width - 1) / 2, (height - 1) / 2, width, height)
    cam = Camera(intr, R_FORWARD_CAMERA.copy(), np.zeros(3))
    z = rng.uniform(2.0, 6.0, n_gaussians)
    u = rng.uniform(0, width - 1, n_gaussians)
    v = rng.uniform(0, height - 1, n_gaussians)
    cam_xyz = np.stack([(u - intr.cx) / f * z, (v - intr.cy) / f * z, z], 1)
    means = (cam_xyz - cam.t_world_to_cam) @ cam.R_world_to_cam
    sigma_px = math.sqrt(depth_complexity * width * height / (n_gaussians * math.pi * CUTOFF_M / 4))
    scale = sigma_px * z / f
    log_scales = np.log(scale[:, None] * rng.uniform(0.5, 1.5, (n_gaussians, 3)))
    quats = rng.normal(size=(n_gaussians, 4))
    opacity_logits = rng.uniform(-2.2, 2.2, n_gaussians)
    colours = rng.uniform(0, 1, (n_gaussians, 3))
    tensors = [torch.tensor(x, dtype=torch.float32) for x in (means, quats, log_scales, opacity_logits, colours)]
    return tensors, cam


def bench(n_gaussians: int, width: int = 160, height: int = 120, repeats: int = 5,
          depth_complexity: float = 3.0) -> dict:
    """Forward and backward wall time (median ms over `repeats`, after one warm-up that also
    compiles) of the cpu backend on `bench_scene`, loss = the three outputs weighted and summed.
    Forward covers projection, binning and compositing; backward, loss.backward() to the leaves."""
    tensors, cam = bench_scene(n_gaussians, width, height, depth_complexity)
    for t in tensors:
        t.requires_grad_(True)
    bg = torch.tensor([0.2, 0.3, 0.4])
    weights = torch.rand(height, width, 5, generator=torch.Generator().manual_seed(1))
    fwd, bwd = [], []
    for i in range(repeats + 1):
        t0 = time.perf_counter()
        r = render_cpu(*tensors, cam, bg)
        t1 = time.perf_counter()
        loss = (r.rgb * weights[..., :3]).sum() + (r.depth * weights[..., 3]).sum() \
            + (r.alpha * weights[..., 4]).sum()
        loss.backward()
        t2 = time.perf_counter()
        if i:
            fwd.append(1e3 * (t1 - t0))
            bwd.append(1e3 * (t2 - t1))
    proj = project(*tensors[:4], cam)
    n_isect = int(bin_tiles(proj, width, height).gids.shape[0])
    return {"n_gaussians": n_gaussians, "width": width, "height": height, "depth_complexity": depth_complexity,
            "visible": int(proj.index.numel()),
            "intersections": n_isect, "forward_ms": float(np.median(fwd)), "backward_ms": float(np.median(bwd)),
            "threads": min(MAX_THREADS, numba.config.NUMBA_NUM_THREADS)}


if __name__ == "__main__":
    for n, dc in ((2_000, 3.0), (2_000, 30.0), (20_000, 3.0), (20_000, 30.0), (100_000, 3.0)):
        r = bench(n, 160, 120, repeats=5, depth_complexity=dc)
        print(f"{n:>7} Gaussians  160x120  depth complexity {dc:>4}: {r['intersections']:>7} tile "
              f"intersections  forward {r['forward_ms']:6.1f} ms  backward {r['backward_ms']:6.1f} ms")
