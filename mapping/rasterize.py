"""The differentiable Gaussian rasterizer: one entry point, `rasterize()`, in front of three backends.

The image model (3DGS, Kerbl et al. 2023, Eqs. (2)-(3), with the EWA projection of Zwicker et al. as
gsplat implements it), shared by every backend:

- Sigma = R S S^T R^T, R from the normalised quaternion (w, x, y, z), S = diag(exp(log_scales)).
- Camera-frame mean t = W mu + w (``Camera.R_world_to_cam``, ``t_world_to_cam``), OpenCV axes.
- J = [[fx/tz, 0, -fx tx/tz^2], [0, fy/tz, -fy ty/tz^2]], where, as in 3DGS and gsplat, tx/tz and
  ty/tz are clamped to the field of view widened by 0.3 tan(half-fov) on each side (`fov_clamp`: the
  image's edges, half a pixel beyond the outer pixel centres; only J sees the clamp, the projected
  mean does not). Sigma2D = J W Sigma W^T J^T + 0.3 I (the 3DGS dilation),
  conic = Sigma2D^-1, projected mean (fx tx/tz + cx, fy ty/tz + cy).
- Pixel (u, v) has its centre at integer coordinates (``mapping.camera``); d = (u, v) - mean2d,
  m = d^T conic d. A Gaussian touches a pixel only where m <= 9 (inside its 3-sigma ellipse, the same
  ellipse whose bounding box decides tiles and off-screen culling), with
  alpha = min(0.99, sigmoid(opacity_logit) exp(-m/2)), and only if alpha >= 1/255.
- Gaussians with tz <= 0.01 m (the near plane) are culled. The rest are composited front to back in
  order of tz (ties by index): T_i = prod_{j<i} (1 - alpha_j); a pixel stops at the first Gaussian
  that would bring T below 1e-4, and that Gaussian is not composited (the 3DGS rule).
- rgb = sum_i c_i alpha_i T_i + T_final background; alpha = sum_i alpha_i T_i = 1 - T_final;
  depth = sum_i tz_i alpha_i T_i: the ACCUMULATED camera z of the means, not normalised (gsplat's
  "RGB+D"). For a surface depth divide by alpha, see `expected_depth()`.

Gradients flow to means, quats, log_scales, opacity_logits and colours (and the background); never
to the camera.

Backends: ``"cpu"`` (`mapping.raster_cpu`, tiled, numba kernels with an analytic backward),
``"gsplat"`` (`mapping.raster_gsplat`, CUDA), ``"reference"`` (`mapping.raster_reference`, brute
force, the test oracle). ``"auto"`` picks gsplat when CUDA is available and gsplat imports, else cpu,
and logs the choice once (event ``rasterizer_backend``).

Known difference: gsplat clamps alpha at 0.999 and cuts Gaussians by tile rather than by the 3-sigma
ellipse, so its images differ from the cpu backend's in the far tails and in near-opaque layers;
the cpu backend and the reference agree to rounding.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import structlog
import torch

from mapping.camera import Camera

NEAR_PLANE_M = 0.01
EPS2D_PX2 = 0.3  # dilation added to the 2D covariance (pixels^2)
ALPHA_MAX = 0.99
ALPHA_MIN = 1.0 / 255.0
T_STOP = 1e-4  # transmittance below which a pixel stops compositing
CUTOFF_M = 9.0  # squared Mahalanobis radius of the footprint (3 sigma)
FOV_MARGIN = 0.3  # J's clamp: field of view widened by this fraction of tan(half-fov)

BACKENDS = ("auto", "cpu", "gsplat", "reference")


@dataclass(frozen=True)
class Render:
    """One rendered view: rgb (H,W,3) composited over the background, depth (H,W) accumulated
    camera z in metres (NOT divided by alpha), alpha (H,W) accumulated opacity; the backend's name."""

    rgb: torch.Tensor
    depth: torch.Tensor
    alpha: torch.Tensor
    backend: str


def fov_clamp(k) -> tuple[float, float, float, float]:
    """J's limits on tx/tz and ty/tz for intrinsics `k`: (left, right, top, bottom), each >= 0, the
    clamp being [-left, right] x [-top, bottom]. The image spans u in [-0.5, width - 0.5] (pixel
    centres at integers), widened by FOV_MARGIN tan(half-fov) = FOV_MARGIN width / (2 fx) on each side:
    gsplat's limits, whose pixel centres sit at +0.5."""
    wx, wy = FOV_MARGIN * 0.5 * k.width / k.fx, FOV_MARGIN * 0.5 * k.height / k.fy
    return ((k.cx + 0.5) / k.fx + wx, (k.width - 0.5 - k.cx) / k.fx + wx,
            (k.cy + 0.5) / k.fy + wy, (k.height - 0.5 - k.cy) / k.fy + wy)


def expected_depth(render: Render, eps: float = 1e-4) -> torch.Tensor:
    """Expected z-depth (H,W) in metres, depth / alpha where alpha > eps, else 0 (like a ToF image's
    invalid pixels)."""
    ok = render.alpha > eps
    return torch.where(ok, render.depth / torch.where(ok, render.alpha, 1.0), 0.0)


@functools.lru_cache(maxsize=1)
def auto_backend() -> tuple[str, str]:
    """The backend "auto" resolves to and why; decided and logged once per process."""
    if not torch.cuda.is_available():
        choice = ("cpu", "cuda not available")
    else:
        try:
            import gsplat  # noqa: F401
        except Exception as exc:  # a broken install is as good as none
            choice = ("cpu", f"gsplat not importable: {type(exc).__name__}: {exc}")
        else:
            choice = ("gsplat", "cuda available and gsplat imports")
    structlog.get_logger().info("rasterizer_backend", backend=choice[0], reason=choice[1])
    return choice


def rasterize(means: torch.Tensor, quats_wxyz: torch.Tensor, log_scales: torch.Tensor,
              opacity_logits: torch.Tensor, colours: torch.Tensor, camera: Camera,
              background: torch.Tensor, backend: str = "auto") -> Render:
    """Render N Gaussians into `camera` (see the module docstring for the model).

    means (N,3) m NED, quats_wxyz (N,4) any norm, log_scales (N,3), opacity_logits (N,), colours
    (N,3) activated RGB, background (3,); one floating dtype. ``backend``: "auto", "cpu", "gsplat"
    (raises RuntimeError without CUDA or gsplat) or "reference" (slow; small images only).
    """
    n = means.shape[0]
    shapes = {"means": (means, (n, 3)), "quats_wxyz": (quats_wxyz, (n, 4)),
              "log_scales": (log_scales, (n, 3)), "opacity_logits": (opacity_logits, (n,)),
              "colours": (colours, (n, 3)), "background": (background, (3,))}
    for name, (tensor, shape) in shapes.items():
        if tuple(tensor.shape) != shape:
            raise ValueError(f"{name} has shape {tuple(tensor.shape)}, expected {shape}")
    if backend not in BACKENDS:
        raise ValueError(f"unknown rasterizer backend {backend!r}; one of {BACKENDS}")
    if backend == "auto":
        backend = auto_backend()[0]
    args = (means, quats_wxyz, log_scales, opacity_logits, colours, camera, background)
    if backend == "cpu":
        from mapping.raster_cpu import render_cpu
        return render_cpu(*args)
    if backend == "gsplat":
        from mapping.raster_gsplat import render_gsplat
        return render_gsplat(*args)
    from mapping.raster_reference import render_reference
    return render_reference(*args)
