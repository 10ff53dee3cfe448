"""Simulated RGB camera and ToF depth sensor, rendered by CPU ray casting against a ground-truth Scene.

Frames:

- world: local NED (x north, y east, z down), metres.
- body: FRD (x forward, y right, z down); the vehicle attitude is a unit quaternion (w, x, y, z)
  rotating body vectors into NED.
- camera / ToF: OpenCV (x right, y down, z forward along the optical axis). A sensor's extrinsic is
  ``R_body_to_cam`` (v_cam = R_body_to_cam @ v_body) and ``t_cam_in_body_m`` (the optical centre in
  the body frame). The default mount looks straight ahead from the vehicle centre.

Pixel (u, v) = (column, row) has its centre at integer coordinates (OpenCV), so a pixel's ray in
the camera frame is ((u - cx) / fx, (v - cy) / fy, 1).

Depth is z-depth along the optical axis (the cam-frame z of the hit point), as real depth cameras
report it, not the range along the ray. Invalid ToF pixels (no return within ``max_range_m`` or a
return closer than ``min_range_m``, both measured as range along the ray) are 0.

Timing (prints ms per render of both sensors)::

    .venv/bin/python -m sitl_tests.sensors --scene room

The recording layout (``TumWriter`` / ``read_tum``) is the TUM RGB-D layout::

    <root>/
      rgb/<t>.png        8-bit colour (written BGR by OpenCV, read back as RGB)
      depth/<t>.png      16-bit, value / 5000 = z-depth in metres, 0 = invalid
      rgb.txt            '# ...' header lines, then 'timestamp rgb/<t>.png'
      depth.txt          '# ...' header lines, then 'timestamp depth/<t>.png'
      groundtruth.txt    '# ...' header lines, then 't tx ty tz qx qy qz qw': the BODY pose in
                         NED (position of the body origin, quaternion body -> NED in TUM's
                         x y z w order); apply the extrinsics in intrinsics.yaml for the sensors
      intrinsics.yaml    camera and ToF intrinsics, extrinsics, depth factor, frame conventions

Timestamps are seconds of simulated time, written with 6 decimals.
"""
from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

from mapping.camera import Intrinsics

from .scenes import Scene, load_scene, quat_wxyz_to_matrix

DEPTH_FACTOR = 5000.0  # TUM: png value / 5000 = metres
R_FORWARD_CAMERA = np.array([[0.0, 1.0, 0.0],   # cam x = body y (right)
                             [0.0, 0.0, 1.0],   # cam y = body z (down)
                             [1.0, 0.0, 0.0]])  # cam z = body x (forward)
SUN_DIRECTION_NED = np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0])  # light travels


@dataclass(frozen=True)
class PinholeIntrinsics(Intrinsics):
    """mapping.camera.Intrinsics (fx, fy, cx, cy in pixels; image size) with the simulator's helpers."""

    @classmethod
    def from_hfov(cls, width: int, height: int, hfov_deg: float) -> "PinholeIntrinsics":
        """Square pixels, centred principal point, the given horizontal field of view."""
        f = 0.5 * width / math.tan(math.radians(hfov_deg) / 2)
        return cls(f, f, (width - 1) / 2, (height - 1) / 2, width, height)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def pixel_rays_cam(self) -> np.ndarray:
        """Rays (H*W, 3) in the camera frame with z = 1, row-major (v, u) order."""
        return self.pixel_rays()


@dataclass(frozen=True)
class SensorModel:
    """One sensor: intrinsics, extrinsic (R_body_to_cam, t_cam_in_body_m) and, for depth,
    range limits (m) and Gaussian noise on the depth (1 sigma, m)."""

    intrinsics: PinholeIntrinsics
    R_body_to_cam: np.ndarray = field(default_factory=lambda: R_FORWARD_CAMERA.copy())
    t_cam_in_body_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    max_range_m: float = 4.0
    min_range_m: float = 0.1
    noise_std_m: float = 0.0

    def to_dict(self) -> dict:
        k = self.intrinsics
        return {"width": k.width, "height": k.height, "fx": k.fx, "fy": k.fy, "cx": k.cx,
                "cy": k.cy, "R_body_to_cam": np.asarray(self.R_body_to_cam).tolist(),
                "t_cam_in_body_m": np.asarray(self.t_cam_in_body_m, dtype=float).tolist(),
                "max_range_m": self.max_range_m, "min_range_m": self.min_range_m,
                "noise_std_m": self.noise_std_m}

    @classmethod
    def from_dict(cls, d: dict) -> "SensorModel":
        k = PinholeIntrinsics(d["fx"], d["fy"], d["cx"], d["cy"], int(d["width"]), int(d["height"]))
        return cls(k, np.array(d["R_body_to_cam"], float), np.array(d["t_cam_in_body_m"], float),
                   d["max_range_m"], d["min_range_m"], d["noise_std_m"])


def default_tof(noise_std_m: float = 0.01) -> SensorModel:
    """A ToF like the PMD Flexx2 class: 224 x 172, 100 deg horizontal FOV, 0.1-4 m."""
    return SensorModel(PinholeIntrinsics.from_hfov(224, 172, 100.0), max_range_m=4.0,
                       min_range_m=0.1, noise_std_m=noise_std_m)


def default_rgb() -> SensorModel:
    """A small RGB camera: 320 x 240, 90 deg horizontal FOV; max range is the draw distance."""
    return SensorModel(PinholeIntrinsics.from_hfov(320, 240, 90.0), max_range_m=30.0,
                       min_range_m=0.0)


class SensorRig:
    """The vehicle's sensors over a ground-truth scene.

    ``render(position_ned, quat_wxyz)`` takes the body pose (position m NED, attitude w,x,y,z body
    -> NED) and returns (rgb uint8 HxWx3 in RGB order, depth float32 HxW z-depth m, 0 invalid).
    """

    def __init__(self, scene: Scene, rgb: SensorModel | None = None,
                 tof: SensorModel | None = None, seed: int = 0):
        self.scene = scene
        self.rgb = rgb if rgb is not None else default_rgb()
        self.tof = tof if tof is not None else default_tof()
        self._rng = np.random.default_rng(seed)
        self._rays = {}

    def _unit_rays(self, sensor: SensorModel):
        """Cached unit rays in the camera frame and the z component of each (depth per metre)."""
        key = sensor.intrinsics
        if key not in self._rays:
            r = sensor.intrinsics.pixel_rays_cam()
            n = np.linalg.norm(r, axis=1)
            self._rays[key] = (r / n[:, None], 1.0 / n)
        return self._rays[key]

    def cast(self, sensor: SensorModel, position_ned, quat_wxyz):
        """Cast every pixel's ray: returns origin (3,), unit NED directions (H*W,3), range along
        the ray (H*W,) m (inf if none), primitive index (H*W,), and z per metre of range."""
        R_body_to_ned = quat_wxyz_to_matrix(quat_wxyz)
        R_cam_to_ned = R_body_to_ned @ np.asarray(sensor.R_body_to_cam).T
        origin = np.asarray(position_ned, float) + R_body_to_ned @ sensor.t_cam_in_body_m
        rays_cam, z_per_m = self._unit_rays(sensor)
        dirs = rays_cam @ np.ascontiguousarray(R_cam_to_ned.T)
        t, idx = self.scene.raycast(origin[None], dirs, sensor.max_range_m)
        return origin, dirs, t, idx, z_per_m

    def render_depth(self, position_ned, quat_wxyz) -> np.ndarray:
        """ToF z-depth image (H, W) float32 in metres, 0 where invalid."""
        s = self.tof
        _, _, t, _, z_per_m = self.cast(s, position_ned, quat_wxyz)
        depth = t * z_per_m
        if s.noise_std_m > 0:
            depth = depth + self._rng.normal(0.0, s.noise_std_m, size=depth.shape)
        valid = np.isfinite(t) & (t >= s.min_range_m) & (depth > 0)
        depth = np.where(valid, depth, 0.0)
        k = s.intrinsics
        return depth.reshape(k.height, k.width).astype(np.float32)

    def render_rgb(self, position_ned, quat_wxyz) -> np.ndarray:
        """Colour image (H, W, 3) uint8 RGB: textured primitive colour with Lambert shading
        (ambient + sun from SUN_DIRECTION_NED + a headlight along the view ray)."""
        origin, dirs, t, idx, _ = self.cast(self.rgb, position_ned, quat_wxyz)
        hit = idx >= 0
        pts = origin + np.where(hit, t, 0.0)[:, None] * dirs
        colour, n = self.scene.surface_at(pts, idx)
        sun = np.maximum(0.0, -(n @ SUN_DIRECTION_NED))
        head = np.abs(n[:, 0] * dirs[:, 0] + n[:, 1] * dirs[:, 1] + n[:, 2] * dirs[:, 2])
        colour *= np.where(hit, 0.25 + 0.45 * sun + 0.3 * head, 1.0)[:, None]
        k = self.rgb.intrinsics
        return (np.clip(colour, 0, 1) * 255.0 + 0.5).astype(np.uint8).reshape(k.height, k.width, 3)

    def render(self, position_ned, quat_wxyz) -> tuple[np.ndarray, np.ndarray]:
        """(rgb uint8 HxWx3, depth float32 HxW m) at the body pose (NED m, quaternion w,x,y,z)."""
        return self.render_rgb(position_ned, quat_wxyz), self.render_depth(position_ned, quat_wxyz)


def backproject_depth(depth_m: np.ndarray, sensor: SensorModel, position_ned, quat_wxyz
                      ) -> np.ndarray:
    """NED points (M,3) m of the valid (non-zero) pixels of a z-depth image, row-major order:
    X_cam = z ((u - cx) / fx, (v - cy) / fy, 1); X_body = R_body_to_cam^T X_cam + t_cam_in_body;
    X_ned = p + R_body_to_ned X_body."""
    k = sensor.intrinsics
    z = np.asarray(depth_m, dtype=float).reshape(-1)
    valid = z > 0
    x_cam = k.pixel_rays_cam()[valid] * z[valid, None]
    x_body = x_cam @ np.asarray(sensor.R_body_to_cam) + sensor.t_cam_in_body_m
    return np.asarray(position_ned, float) + x_body @ quat_wxyz_to_matrix(quat_wxyz).T


# --------------------------------------------------------------------------------------------
# TUM RGB-D recording
# --------------------------------------------------------------------------------------------

def _header(what: str, columns: str) -> str:
    return (f"# {what}\n# SAFER-Splat simulated loopback, world frame NED, body frame FRD\n"
            f"# {columns}\n")


class TumWriter:
    """Records frames of a flight into the TUM RGB-D layout (see the module docstring)."""

    def __init__(self, root, rig: SensorRig):
        self.root = Path(root)
        (self.root / "rgb").mkdir(parents=True, exist_ok=True)
        (self.root / "depth").mkdir(parents=True, exist_ok=True)
        meta = {
            "frames": {"world": "NED (x north, y east, z down), m",
                       "body": "FRD (x forward, y right, z down)",
                       "camera": "OpenCV (x right, y down, z forward along the optical axis)",
                       "extrinsic": "v_cam = R_body_to_cam @ v_body; t_cam_in_body_m is the "
                                    "optical centre in the body frame",
                       "groundtruth": "body pose in NED, quaternion body -> NED as qx qy qz qw"},
            "depth_factor": DEPTH_FACTOR,
            "depth_kind": "z-depth along the optical axis, m; 0 = invalid",
            "scene": rig.scene.name,
            "rgb": rig.rgb.to_dict(),
            "tof": rig.tof.to_dict(),
        }
        with open(self.root / "intrinsics.yaml", "w") as f:
            yaml.safe_dump(meta, f, sort_keys=False)
        self._rgb = open(self.root / "rgb.txt", "w")
        self._depth = open(self.root / "depth.txt", "w")
        self._gt = open(self.root / "groundtruth.txt", "w")
        self._rgb.write(_header("color images", "timestamp filename"))
        self._depth.write(_header("depth images (png / 5000 = m, z-depth)", "timestamp filename"))
        self._gt.write(_header("ground truth trajectory", "timestamp tx ty tz qx qy qz qw"))

    def write(self, t_s: float, position_ned, quat_wxyz, rgb: np.ndarray, depth_m: np.ndarray):
        stamp = f"{t_s:.6f}"
        cv2.imwrite(str(self.root / "rgb" / f"{stamp}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        d16 = np.clip(np.round(np.asarray(depth_m, np.float64) * DEPTH_FACTOR), 0, 65535)
        cv2.imwrite(str(self.root / "depth" / f"{stamp}.png"), d16.astype(np.uint16))
        self._rgb.write(f"{stamp} rgb/{stamp}.png\n")
        self._depth.write(f"{stamp} depth/{stamp}.png\n")
        p = np.asarray(position_ned, float)
        w, x, y, z = np.asarray(quat_wxyz, float) / np.linalg.norm(quat_wxyz)
        self._gt.write(f"{stamp} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} {x:.9f} {y:.9f} {z:.9f} {w:.9f}\n")

    def close(self):
        for f in (self._rgb, self._depth, self._gt):
            f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def record_flight(rig: SensorRig, root, times_s, positions_ned, quats_wxyz) -> Path:
    """Render and record one frame per pose; returns the recording root."""
    with TumWriter(root, rig) as w:
        for t, p, q in zip(times_s, positions_ned, quats_wxyz):
            rgb, depth = rig.render(p, q)
            w.write(t, p, q, rgb, depth)
    return Path(root)


@dataclass
class TumFrame:
    """One recorded frame: time s, rgb uint8 HxWx3 RGB, depth float32 HxW m, body pose NED."""

    t_s: float
    rgb: np.ndarray
    depth_m: np.ndarray
    position_ned: np.ndarray
    quat_wxyz: np.ndarray


def _read_list(path: Path) -> list[list[str]]:
    with open(path) as f:
        return [ln.split() for ln in f if ln.strip() and not ln.startswith("#")]


def read_tum(root) -> tuple[list[TumFrame], dict]:
    """Load a recording: frames (in time order) and the parsed intrinsics.yaml (with 'rgb' and
    'tof' also as SensorModel under 'rgb_model' and 'tof_model')."""
    root = Path(root)
    with open(root / "intrinsics.yaml") as f:
        meta = yaml.safe_load(f)
    meta["rgb_model"] = SensorModel.from_dict(meta["rgb"])
    meta["tof_model"] = SensorModel.from_dict(meta["tof"])
    factor = float(meta["depth_factor"])
    rgb = {r[0]: r[1] for r in _read_list(root / "rgb.txt")}
    depth = {r[0]: r[1] for r in _read_list(root / "depth.txt")}
    frames = []
    for row in _read_list(root / "groundtruth.txt"):
        stamp, vals = row[0], np.array(row[1:], float)
        colour = cv2.imread(str(root / rgb[stamp]), cv2.IMREAD_UNCHANGED)
        d16 = cv2.imread(str(root / depth[stamp]), cv2.IMREAD_UNCHANGED)
        if colour is None or d16 is None or d16.dtype != np.uint16:
            raise ValueError(f"{root}: missing or malformed images for t={stamp}")
        frames.append(TumFrame(float(stamp), cv2.cvtColor(colour, cv2.COLOR_BGR2RGB),
                               (d16.astype(np.float32) / factor), vals[:3],
                               np.array([vals[6], vals[3], vals[4], vals[5]])))
    frames.sort(key=lambda fr: fr.t_s)
    return frames, meta


# --------------------------------------------------------------------------------------------
# timing print
# --------------------------------------------------------------------------------------------

def _bench(scene_name: str, n: int):
    """Print wall-clock median and best, and process CPU time, per render (ms)."""
    scene = load_scene(scene_name)
    rig = SensorRig(scene)
    rig.render(scene.spawn_ned, np.array([1.0, 0.0, 0.0, 0.0]))  # warm the ray caches
    for label, fn in (("rgb", rig.render_rgb), ("tof", rig.render_depth), ("both", rig.render)):
        wall, cpu = [], 0.0
        c0 = time.process_time()
        for k in range(n):
            yaw = 2 * math.pi * k / n
            t0 = time.perf_counter()
            fn(scene.spawn_ned, np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]))
            wall.append(time.perf_counter() - t0)
        cpu = 1000 * (time.process_time() - c0) / n
        med, best = 1000 * np.median(wall), 1000 * min(wall)
        k = rig.rgb.intrinsics if label == "rgb" else rig.tof.intrinsics
        size = f"{k.width}x{k.height}" if label != "both" else "rgb+tof"
        print(f"{scene_name:8s} {label:4s} {size:8s} wall median {med:6.1f} ms ({1000 / med:5.1f} Hz)"
              f"  best {best:6.1f} ms  cpu {cpu:6.1f} ms/frame")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description="Print simulated sensor render timings.")
    ap.add_argument("--scene", default="room")
    ap.add_argument("-n", type=int, default=20)
    args = ap.parse_args()
    _bench(args.scene, args.n)
