"""The brute-force rasterizer: the definition the fast backends are tested against.

Plain torch, autograd for the gradients, no tiling, no custom backward: every pixel visits every
Gaussian in front of the near plane, front to back by camera z (ties by index), with the rules of
`mapping.rasterize` written out one line each. It is O(H W N) in time and memory traffic: meant for
images of a few hundred pixels and tens of Gaussians.
"""

from __future__ import annotations

import torch

from mapping.camera import Camera
from mapping.rasterize import (ALPHA_MAX, ALPHA_MIN, CUTOFF_M, EPS2D_PX2, NEAR_PLANE_M,
                               T_STOP, Render, fov_clamp)


def _rotation(q_wxyz: torch.Tensor) -> torch.Tensor:
    """Rotation matrix (3,3) of one quaternion (w, x, y, z), normalised first."""
    w, x, y, z = torch.nn.functional.normalize(q_wxyz, dim=0)
    return torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
    ])


def render_reference(means: torch.Tensor, quats_wxyz: torch.Tensor, log_scales: torch.Tensor,
                     opacity_logits: torch.Tensor, colours: torch.Tensor, camera: Camera,
                     background: torch.Tensor) -> Render:
    """Same arguments and result as `mapping.rasterize.rasterize`."""
    k = camera.intrinsics
    dtype, device = means.dtype, means.device
    W = torch.as_tensor(camera.R_world_to_cam, dtype=dtype, device=device)
    w = torch.as_tensor(camera.t_world_to_cam, dtype=dtype, device=device)
    left, right, top, bottom = fov_clamp(k)

    v_px, u_px = torch.meshgrid(torch.arange(k.height, dtype=dtype, device=device),
                                torch.arange(k.width, dtype=dtype, device=device), indexing="ij")
    rgb = torch.zeros((k.height, k.width, 3), dtype=dtype, device=device)
    depth = torch.zeros((k.height, k.width), dtype=dtype, device=device)
    alpha = torch.zeros_like(depth)
    T = torch.ones_like(depth)
    done = torch.zeros((k.height, k.width), dtype=torch.bool, device=device)

    t_cam = means @ W.T + w
    order = torch.argsort(t_cam[:, 2].detach(), stable=True)
    for i in order.tolist():
        tx, ty, tz = t_cam[i]
        if not tz > NEAR_PLANE_M:
            continue
        R = _rotation(quats_wxyz[i])
        S = torch.diag(torch.exp(log_scales[i]))
        sigma_cam = W @ R @ S @ S.T @ R.T @ W.T
        txc = tz * torch.clamp(tx / tz, -left, right)
        tyc = tz * torch.clamp(ty / tz, -top, bottom)
        zero = torch.zeros((), dtype=dtype, device=device)
        J = torch.stack([torch.stack([k.fx / tz, zero, -k.fx * txc / tz ** 2]),
                         torch.stack([zero, k.fy / tz, -k.fy * tyc / tz ** 2])])
        sigma_2d = J @ sigma_cam @ J.T + EPS2D_PX2 * torch.eye(2, dtype=dtype, device=device)
        conic = torch.linalg.inv(sigma_2d)
        mean_2d = torch.stack([k.fx * tx / tz + k.cx, k.fy * ty / tz + k.cy])

        d = torch.stack([u_px - mean_2d[0], v_px - mean_2d[1]], dim=-1)
        m = torch.einsum("hwi,ij,hwj->hw", d, conic, d)
        a = torch.clamp(torch.sigmoid(opacity_logits[i]) * torch.exp(-0.5 * m), max=ALPHA_MAX)
        a = torch.where((m <= CUTOFF_M) & (a >= ALPHA_MIN), a, 0.0)
        done = done | (T * (1 - a) < T_STOP)
        a = torch.where(done, 0.0, a)
        weight = a * T
        rgb = rgb + weight[..., None] * colours[i]
        depth = depth + weight * tz
        alpha = alpha + weight
        T = T * (1 - a)
    rgb = rgb + T[..., None] * background
    return Render(rgb, depth, alpha, "reference")
