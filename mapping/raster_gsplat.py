"""The CUDA rasterizer: `gsplat.rasterization` behind `mapping.rasterize`'s signature.

gsplat is imported inside `render_gsplat` only, so this module imports anywhere; calling it without
CUDA or without gsplat raises RuntimeError saying which is missing.

Conventions bridged here:
- gsplat puts pixel centres at (u + 0.5, v + 0.5), ours (`mapping.camera`) are at integers, so K
  carries cx + 0.5, cy + 0.5.
- gsplat takes activated scales and opacities; it normalises the quaternions (w, x, y, z) itself.
- Not yet run on a GPU. The keyword arguments follow gsplat 1.5's `rasterization` (render_mode,
  backgrounds, rasterize_mode), read from its source; the camera bridge and the projection
  conventions are tested on the CPU against gsplat's pure-torch implementation of its projection
  (`gsplat.cuda._torch_impl`); the CUDA path itself only where a GPU is present.
- render_mode "RGB+D" gives the accumulated camera z as a fourth channel (the background is
  extended with a zero for it), the same depth as the other backends; alphas are returned apart.

Differences from the cpu backend (see `mapping.rasterize`): alpha is clamped at 0.999, not 0.99, and
footprints are cut by tile, not by the 3-sigma ellipse.
"""

from __future__ import annotations

import torch

from mapping.camera import Camera
from mapping.rasterize import EPS2D_PX2, NEAR_PLANE_M, Render


def gsplat_camera(camera: Camera, dtype=torch.float32, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """gsplat's viewmat (4,4), world to camera, and K (3,3) with its +0.5 pixel-centre shift."""
    k = camera.intrinsics
    viewmat = torch.eye(4, dtype=dtype, device=device)
    viewmat[:3, :3] = torch.as_tensor(camera.R_world_to_cam, dtype=dtype, device=device)
    viewmat[:3, 3] = torch.as_tensor(camera.t_world_to_cam, dtype=dtype, device=device)
    K = torch.tensor([[k.fx, 0.0, k.cx + 0.5], [0.0, k.fy, k.cy + 0.5], [0.0, 0.0, 1.0]],
                     dtype=dtype, device=device)
    return viewmat, K


def render_gsplat(means: torch.Tensor, quats_wxyz: torch.Tensor, log_scales: torch.Tensor,
                  opacity_logits: torch.Tensor, colours: torch.Tensor, camera: Camera,
                  background: torch.Tensor) -> Render:
    """Same arguments and result as `mapping.rasterize.rasterize`; tensors not on a CUDA device are
    moved to the current one and the result moved back, in float32 there and the inputs' dtype
    back."""
    if not torch.cuda.is_available():
        raise RuntimeError("rasterizer backend 'gsplat' needs CUDA, and torch.cuda.is_available() is False")
    try:
        import gsplat
    except Exception as exc:
        raise RuntimeError(f"rasterizer backend 'gsplat' needs the gsplat package: {exc}") from exc

    home, home_dtype = means.device, means.dtype
    device = home if home.type == "cuda" else torch.device("cuda")
    dtype = torch.float32  # gsplat's kernels are float32 only

    def dev(x: torch.Tensor) -> torch.Tensor:
        return x.to(device=device, dtype=dtype)

    k = camera.intrinsics
    viewmat, K = gsplat_camera(camera, dtype, device)
    colors, alphas, _meta = gsplat.rasterization(
        dev(means), dev(quats_wxyz), torch.exp(dev(log_scales)), torch.sigmoid(dev(opacity_logits)),
        dev(colours), viewmat[None], K[None], k.width, k.height, near_plane=NEAR_PLANE_M, eps2d=EPS2D_PX2,
        render_mode="RGB+D", backgrounds=dev(background)[None], rasterize_mode="classic")
    colors = colors[0].to(device=home, dtype=home_dtype)
    alphas = alphas[0, ..., 0].to(device=home, dtype=home_dtype)
    return Render(colors[..., 0:3], colors[..., 3], alphas, "gsplat")
