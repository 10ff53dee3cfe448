"""Cameras and keyframes: the pinhole model, sensor mounts and the frames the mapper works in.

Frames (SPEC.md section 3):

- world: local NED (x north, y east, z down), metres; the map lives here.
- body: FRD; the vehicle attitude is a unit quaternion (w, x, y, z) rotating body vectors into NED.
- camera: OpenCV (x right, y down, z forward along the optical axis). A mount is
  ``R_body_to_cam`` (v_cam = R_body_to_cam @ v_body) and ``t_cam_in_body_m`` (optical centre in body).

Pixel (u, v) = (column, row) has its centre at integer coordinates (OpenCV convention), so a pixel's
ray in the camera frame is ((u - cx) / fx, (v - cy) / fy, 1). Depth images hold z-depth (the camera
z of the surface point) in metres, 0 where invalid.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from filter.ellipsoids import quat_to_matrix

# Camera looking along body x (forward): cam x = body y, cam y = body z, cam z = body x.
R_FORWARD_CAMERA = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


def quat_wxyz_to_matrix(q_wxyz) -> np.ndarray:
    """Rotation matrix (3,3) of a quaternion (w, x, y, z); normalised first."""
    q = np.asarray(q_wxyz, dtype=float)
    return quat_to_matrix((q / np.linalg.norm(q))[None])[0]


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics: focal lengths fx, fy and principal point cx, cy in pixels; image size."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def scaled(self, factor: float) -> "Intrinsics":
        """The same camera at `factor` times the resolution (pixel centres stay consistent)."""
        w, h = max(1, round(self.width * factor)), max(1, round(self.height * factor))
        sx, sy = w / self.width, h / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5,
                          (self.cy + 0.5) * sy - 0.5, w, h)

    def pixel_rays(self) -> np.ndarray:
        """Rays (H*W, 3) in the camera frame with z = 1, row-major (v, u) order."""
        u, v = np.meshgrid(np.arange(self.width), np.arange(self.height))
        return np.stack([(u.ravel() - self.cx) / self.fx, (v.ravel() - self.cy) / self.fy,
                         np.ones(u.size)], axis=1)


@dataclass(frozen=True)
class SensorMount:
    """A sensor's intrinsics and its extrinsic on the body (see the module docstring)."""

    intrinsics: Intrinsics
    R_body_to_cam: np.ndarray = field(default_factory=lambda: R_FORWARD_CAMERA.copy())
    t_cam_in_body_m: np.ndarray = field(default_factory=lambda: np.zeros(3))


@dataclass(frozen=True)
class Camera:
    """A posed pinhole camera: x_cam = R_world_to_cam @ x_ned + t_world_to_cam."""

    intrinsics: Intrinsics
    R_world_to_cam: np.ndarray
    t_world_to_cam: np.ndarray

    @classmethod
    def from_body_pose(cls, mount: SensorMount, p_ned, q_body_to_ned_wxyz) -> "Camera":
        """The camera of `mount` on a body at position p_ned (m) with attitude q (w, x, y, z)."""
        R_body_to_ned = quat_wxyz_to_matrix(q_body_to_ned_wxyz)
        R_cam_to_ned = R_body_to_ned @ np.asarray(mount.R_body_to_cam, float).T
        centre_ned = np.asarray(p_ned, float) + R_body_to_ned @ np.asarray(mount.t_cam_in_body_m, float)
        R = R_cam_to_ned.T
        return cls(mount.intrinsics, R, -R @ centre_ned)

    @property
    def centre_ned(self) -> np.ndarray:
        """Optical centre in the world frame (m)."""
        return -self.R_world_to_cam.T @ self.t_world_to_cam

    def world_to_cam(self, x_ned: np.ndarray) -> np.ndarray:
        """Points (N,3) from NED to the camera frame."""
        return np.asarray(x_ned, float) @ self.R_world_to_cam.T + self.t_world_to_cam

    def backproject(self, depth_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """NED points (M,3) of the valid (> 0, finite) pixels of a z-depth image and their flat
        pixel indices (M,), row-major: X_cam = z ((u - cx) / fx, (v - cy) / fy, 1)."""
        z = np.asarray(depth_m, dtype=float).reshape(-1)
        idx = np.flatnonzero(np.isfinite(z) & (z > 0))
        x_cam = self.intrinsics.pixel_rays()[idx] * z[idx, None]
        return (x_cam - self.t_world_to_cam) @ self.R_world_to_cam, idx


@dataclass(frozen=True)
class Keyframe:
    """One frame for the mapper: time (s), body pose (p_ned m, q_body_to_ned w,x,y,z), an RGB image
    (H,W,3 uint8, RGB order) with its mount and a ToF z-depth image (h,w float32 m, 0 invalid) with
    its mount. Plain arrays and frozen dataclasses: it pickles across the worker's queue.

    A depth-only keyframe (no camera, or no camera image near the depth frame's instant) has
    ``rgb`` None, and ``rgb_mount`` None or the camera's: its geometry is mapped (grey), its colour
    is not, and refinement uses it for the depth term only."""

    t_s: float
    p_ned: np.ndarray
    q_body_to_ned_wxyz: np.ndarray
    rgb: np.ndarray | None
    rgb_mount: SensorMount | None
    depth_m: np.ndarray
    depth_mount: SensorMount

    @property
    def has_rgb(self) -> bool:
        return self.rgb is not None

    @property
    def rgb_camera(self) -> Camera | None:
        """The posed RGB camera, None for a depth-only keyframe."""
        if self.rgb is None or self.rgb_mount is None:
            return None
        return Camera.from_body_pose(self.rgb_mount, self.p_ned, self.q_body_to_ned_wxyz)

    @property
    def depth_camera(self) -> Camera:
        return Camera.from_body_pose(self.depth_mount, self.p_ned, self.q_body_to_ned_wxyz)
