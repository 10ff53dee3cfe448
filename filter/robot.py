"""The robot's shape: a sphere, or an ellipsoid through the diffeomorphism of Proposition 1.

The filter works in a "filter frame" W = psi(O) where the robot is a sphere of radius rho:
  * sphere robot: psi = I, rho = r + eps;
  * ellipsoid robot with rotation R_r (robot axes in NED) and semi-axes S_r: the margin eps is added
    to every semi-axis, psi(x) = (S_r + eps)^-1 R_r^T x maps the robot to the unit sphere (rho = 1),
    and each map ellipsoid becomes the ellipsoid with covariance psi R_i S_i^2 R_i^T psi^T, whose
    axes and rotation come from its eigendecomposition (here the SVD of psi R_i S_i).
psi is linear, so the double integrator keeps its form in W (p_W = psi p, v_W = psi v, u_W = psi u),
and a CBF row a_W^T u_W >= b becomes (psi^T a_W)^T u >= b: the QP keeps its cost ||u - u_des||^2 in
the world frame. The orientation is fixed in NED; a robot ellipsoid with equal x and y axes and
R_r = I is invariant to yaw, which suits a multirotor.
"""

from __future__ import annotations

import numpy as np

from .ellipsoids import quat_to_matrix


class RobotShape:
    """psi (3,3), its inverse-free use in rows, and rho for a sphere or an ellipsoid robot."""

    def __init__(self, radius_m: float, epsilon_m: float, semi_axes_m=None, rotation_wxyz=(1.0, 0.0, 0.0, 0.0)):
        if semi_axes_m is None:
            self.psi = np.eye(3)
            self.rho = float(radius_m + epsilon_m)
            self.is_identity = True
        else:
            axes = np.asarray(semi_axes_m, dtype=np.float64) + epsilon_m
            q = np.asarray(rotation_wxyz, dtype=np.float64)
            rot = quat_to_matrix((q / np.linalg.norm(q))[None])[0]
            self.psi = np.diag(1.0 / axes) @ rot.T
            self.rho = 1.0
            self.is_identity = False
        self.psi_inv = np.linalg.inv(self.psi)
        #: Largest and smallest stretch of psi: min_stretch |u| <= |psi u| <= stretch |u|.
        sv = np.linalg.svd(self.psi, compute_uv=False)
        self.stretch = float(sv.max())
        self.min_stretch = float(sv.min())

    def to_filter_frame(self, x: np.ndarray) -> np.ndarray:
        """Points or vectors (...,3) from NED into the filter frame."""
        return x if self.is_identity else x @ self.psi.T

    def to_world(self, x_filter: np.ndarray) -> np.ndarray:
        """Points or vectors (...,3) from the filter frame back into NED."""
        return x_filter if self.is_identity else x_filter @ self.psi_inv.T

    def rows_to_world(self, a_filter: np.ndarray) -> np.ndarray:
        """Row vectors a_W (K,3) acting on u_W -> rows acting on the world-frame command u."""
        return a_filter if self.is_identity else a_filter @ self.psi

    def transform_ellipsoids(self, means, rotations, semi_axes):
        """Map ellipsoids (semi-axes sorted descending) into the filter frame; returns means, rotations,
        semi-axes, still sorted descending."""
        if self.is_identity:
            return means, rotations, semi_axes
        lin = np.einsum("ij,kjl,kl->kil", self.psi, rotations, semi_axes)  # psi R_i S_i
        u, s, _ = np.linalg.svd(lin)  # psi R S S R^T psi^T = U s^2 U^T, s descending
        return means @ self.psi.T, u, s
