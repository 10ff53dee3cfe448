"""Keyframe pose refinement: a small rigid correction of each training view's camera, optimised
with the map (the paper's SplatBridge optimises the keyframe poses, initialised at the VIO
estimates, with the Gaussians; Sec. VI).

The correction moves a camera rigidly about its own optical centre c: a rotation R_d and a
translation t_d (m, NED), so the centre goes to c + t_d and the camera-to-world rotation R_cw to
R_d R_cw (`corrected_camera`). Rendering the map through the corrected camera is rendering the map
moved by the inverse motion, x -> R_d^T (x - c - t_d) + c and q -> conj(q_d) q (`move_map`), through
the camera as it was: so the rasterizers need no camera gradient, the correction's reaches it
through the means and quaternions.

R_d is parameterised by w (3,): q_d = (1, w/2) / |(1, w/2)|, a rotation by 2 atan(|w|/2) about w
(|w| for small angles), smooth at w = 0 where the correction starts.

Every step ends with the correction clamped to `max_m` and `max_rad`: refinement may straighten
the map's views, never carry them far from the odometry frame the filter flies in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from mapping.camera import Camera


def quat_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a b of quaternions (..., 4), w, x, y, z; broadcasts."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz,
                        aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw], dim=-1)


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4), w, x, y, z."""
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(q.shape[:-1] + (3, 3))


@dataclass(eq=False)
class PoseCorrection:
    """One view's correction: rotation parameter w (3,) and translation t_d (3,) m, both trainable,
    zero (no correction) at the start; its Adam state once it has been stepped."""

    rotation: torch.Tensor = field(default_factory=lambda: torch.zeros(3, requires_grad=True))
    translation_m: torch.Tensor = field(default_factory=lambda: torch.zeros(3, requires_grad=True))
    _adam: torch.optim.Adam | None = field(default=None, repr=False)

    def quat_wxyz(self) -> torch.Tensor:
        """q_d (4,), unit."""
        q = torch.cat([torch.ones(1, dtype=self.rotation.dtype), 0.5 * self.rotation])
        return q / q.norm()

    @property
    def angle_rad(self) -> float:
        return 2.0 * math.atan(0.5 * float(self.rotation.detach().norm()))

    @property
    def offset_m(self) -> float:
        return float(self.translation_m.detach().norm())

    def move_map(self, means: torch.Tensor, quats_wxyz: torch.Tensor,
                 centre_ned: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """The map moved by the inverse correction (module docstring), differentiable in the map
        and the correction; `centre_ned` is the uncorrected camera's optical centre (m)."""
        q_d = self.quat_wxyz().to(means.dtype)
        R_d = quat_to_matrix(q_d)
        c = torch.as_tensor(centre_ned, dtype=means.dtype)
        moved = (means - c - self.translation_m.to(means.dtype)) @ R_d + c  # rows: R_d^T (x - c - t_d)
        conj = q_d * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=means.dtype)
        return moved, quat_multiply(conj, quats_wxyz)

    def size2(self, scale_m: float, scale_rad: float) -> torch.Tensor:
        """(|t_d| / scale_m)^2 + (|w| / scale_rad)^2, differentiable (|w| is the angle for small ones)."""
        return (self.translation_m ** 2).sum() / scale_m ** 2 + (self.rotation ** 2).sum() / scale_rad ** 2

    def zero_grad(self) -> None:
        self.rotation.grad = None
        self.translation_m.grad = None

    def step(self, lr: float, max_m: float, max_rad: float) -> None:
        """One Adam step (learning rate in m and in units of w per step) on the gradient the last
        backward left, then the clamp."""
        if self._adam is None:
            self._adam = torch.optim.Adam([self.rotation, self.translation_m], lr=lr, eps=1e-15)
        self._adam.step()
        with torch.no_grad():
            _clamp_norm(self.translation_m, max_m)
            _clamp_norm(self.rotation, 2.0 * math.tan(0.5 * max_rad))

    def corrected_camera(self, camera: Camera) -> Camera:
        """The camera the correction describes (see the module docstring)."""
        with torch.no_grad():
            R_d = quat_to_matrix(self.quat_wxyz().double()).numpy()
            t_d = self.translation_m.detach().double().numpy()
        R = camera.R_world_to_cam @ R_d.T  # world-to-cam of R_d R_cw
        return Camera(camera.intrinsics, R, -R @ (camera.centre_ned + t_d))


def _clamp_norm(x: torch.Tensor, limit: float) -> None:
    n = float(x.norm())
    if n > limit:
        x.mul_(limit / n)
