"""Photometric and depth losses of the refinement (3DGS, Kerbl et al. 2023, Eq. (7), plus a ToF term).

    L = (1 - lambda) L1(I, I*) + lambda (1 - SSIM(I, I*)) + w_d L1_valid(D, D*)

with lambda = 0.2 (3DGS), SSIM over an 11x11 Gaussian window with sigma 1.5 and the usual
C1 = 0.01^2, C2 = 0.03^2 for images in [0, 1] (Wang et al. 2004). The depth term compares rendered
expected z-depth with ToF z-depth (metres) on the pixels where the ToF reading is valid (> 0) and
the render covers the pixel.

A depth-only view (its keyframe had no camera image, `mapping.camera.Keyframe`) has no I*: its loss
is the depth term alone, w_d L1_valid(D, D*), so it shapes the geometry and says nothing about colour
(`view_loss`).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
SSIM_C1 = 0.01 ** 2
SSIM_C2 = 0.03 ** 2


def _window(channels: int, dtype, device) -> torch.Tensor:
    x = torch.arange(SSIM_WINDOW, dtype=dtype, device=device) - (SSIM_WINDOW - 1) / 2
    g = torch.exp(-x * x / (2 * SSIM_SIGMA ** 2))
    g = g / g.sum()
    return (g[:, None] * g[None, :]).expand(channels, 1, SSIM_WINDOW, SSIM_WINDOW).contiguous()


def ssim(img: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Mean SSIM of two images (H,W,C) in [0,1]; windows are zero-padded at the border (3DGS)."""
    if img.shape != ref.shape or img.dim() != 3:
        raise ValueError(f"ssim needs two (H,W,C) images of one shape, got {tuple(img.shape)}, {tuple(ref.shape)}")
    c = img.shape[2]
    x, y = img.permute(2, 0, 1)[None], ref.permute(2, 0, 1)[None]
    w = _window(c, img.dtype, img.device)
    pad = SSIM_WINDOW // 2

    def blur(t):
        return F.conv2d(t, w, padding=pad, groups=c)

    mx, my = blur(x), blur(y)
    sxx = blur(x * x) - mx * mx
    syy = blur(y * y) - my * my
    sxy = blur(x * y) - mx * my
    num = (2 * mx * my + SSIM_C1) * (2 * sxy + SSIM_C2)
    den = (mx * mx + my * my + SSIM_C1) * (sxx + syy + SSIM_C2)
    return (num / den).mean()


def photometric_loss(img: torch.Tensor, ref: torch.Tensor, ssim_weight: float = 0.2) -> torch.Tensor:
    """(1 - lambda) L1 + lambda (1 - SSIM), images (H,W,3) in [0,1]."""
    return (1 - ssim_weight) * (img - ref).abs().mean() + ssim_weight * (1 - ssim(img, ref))


def depth_loss(depth_m: torch.Tensor, alpha: torch.Tensor, tof_depth_m: torch.Tensor,
               min_alpha: float = 0.5) -> torch.Tensor:
    """Mean |expected depth - ToF depth| (m) over pixels with a valid ToF reading; pixels the render
    leaves (nearly) empty compare the accumulated depth to alpha * ToF, which pulls the map towards
    covering them. Zero when no pixel is valid."""
    valid = tof_depth_m > 0
    if not bool(valid.any()):
        return depth_m.sum() * 0.0
    covered = alpha > min_alpha
    expected = depth_m / torch.where(covered, alpha, torch.ones_like(alpha))
    err = torch.where(covered, expected - tof_depth_m, depth_m - alpha * tof_depth_m)
    return err[valid].abs().mean()


def view_loss(rgb: torch.Tensor, depth_m: torch.Tensor, alpha: torch.Tensor, target_rgb: torch.Tensor | None,
              tof_depth_m: torch.Tensor, ssim_weight: float = 0.2, depth_weight: float = 0.5) -> torch.Tensor:
    """L of the module docstring for one training view: a render's rgb (H,W,3), accumulated depth and
    alpha (H,W) against the view's image (H,W,3 in [0,1], or None for a depth-only view: no L1 and no
    D-SSIM term) and its ToF depth (H,W m, 0 unknown). A depth-only view with depth_weight 0 gives a
    zero loss (still part of the graph)."""
    if target_rgb is not None:
        loss = photometric_loss(rgb, target_rgb, ssim_weight)
        if depth_weight > 0:
            loss = loss + depth_weight * depth_loss(depth_m, alpha, tof_depth_m)
        return loss
    if depth_weight > 0:
        return depth_weight * depth_loss(depth_m, alpha, tof_depth_m)
    return depth_m.sum() * 0.0


def psnr(img: torch.Tensor, ref: torch.Tensor) -> float:
    """Peak signal-to-noise ratio (dB) of images in [0,1]."""
    mse = float(((img - ref) ** 2).mean())
    return math.inf if mse == 0 else 10.0 * math.log10(1.0 / mse)
