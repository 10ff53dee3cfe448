"""Recordings in the TUM RGB-D layout, read as mapper keyframes.

Layout (https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats):

    <root>/rgb.txt          '# ...' header lines, then 'timestamp rgb/<t>.png'
    <root>/depth.txt        '# ...' header lines, then 'timestamp depth/<t>.png' (16-bit, value / factor = m)
    <root>/groundtruth.txt  '# ...' header lines, then 't tx ty tz qx qy qz qw'
    <root>/intrinsics.yaml  optional: camera / ToF intrinsics and extrinsics (the simulator writes it)

Without intrinsics.yaml (a recording from the TUM benchmark itself) pass the intrinsics: then the
ground-truth pose is the camera's own (optical frame, TUM's convention) and depth is registered to the
RGB image; the map lives in the recording's world frame. With it (the simulator's recordings), the
pose is the body pose in NED and the yaml carries each sensor's mount (see sitl_tests/sensors.py).

Frames are associated as TUM's associate.py does: each RGB image takes the depth image nearest in
time (within `max_dt_s`), and the pose is interpolated at the RGB timestamp (linear position,
spherical-linear attitude); frames outside the ground-truth time span are skipped and counted.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
import yaml

from mapping.camera import Intrinsics, Keyframe, SensorMount

TUM_DEPTH_FACTOR = 5000.0


class RecordingError(ValueError):
    """A recording that cannot be read; the message names the file and what is wrong."""


@dataclass(frozen=True)
class Recording:
    """An opened recording: its frames' timestamps and files, the poses, the mounts."""

    root: Path
    frames: list[tuple[float, str, str]]  # (t_s, rgb file, depth file), in time order
    pose_t: np.ndarray  # (N,) s
    pose_p: np.ndarray  # (N,3) m
    pose_q: np.ndarray  # (N,4) w,x,y,z
    rgb_mount: SensorMount
    depth_mount: SensorMount
    depth_factor: float
    meta: dict
    skipped: int  # RGB frames without a depth partner or outside the pose span

    def __len__(self) -> int:
        return len(self.frames)

    def pose_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Interpolated pose (p (3,), q w,x,y,z) at time t_s, which must lie in the pose span."""
        i = int(np.clip(np.searchsorted(self.pose_t, t_s), 1, len(self.pose_t) - 1))
        t0, t1 = self.pose_t[i - 1], self.pose_t[i]
        f = 0.0 if t1 <= t0 else float(np.clip((t_s - t0) / (t1 - t0), 0.0, 1.0))
        p = (1 - f) * self.pose_p[i - 1] + f * self.pose_p[i]
        return p, slerp(self.pose_q[i - 1], self.pose_q[i], f)

    def keyframes(self) -> Iterator[Keyframe]:
        for t, rgb_file, depth_file in self.frames:
            colour = cv2.imread(str(self.root / rgb_file), cv2.IMREAD_COLOR)
            d16 = cv2.imread(str(self.root / depth_file), cv2.IMREAD_UNCHANGED)
            if colour is None:
                raise RecordingError(f"{self.root / rgb_file}: missing or not an image")
            if d16 is None or d16.dtype != np.uint16 or d16.ndim != 2:
                raise RecordingError(f"{self.root / depth_file}: missing or not a 16-bit depth image")
            p, q = self.pose_at(t)
            yield Keyframe(t, p, q, cv2.cvtColor(colour, cv2.COLOR_BGR2RGB), self.rgb_mount,
                           d16.astype(np.float32) / self.depth_factor, self.depth_mount)


def slerp(q0: np.ndarray, q1: np.ndarray, f: float) -> np.ndarray:
    """Spherical-linear interpolation of unit quaternions (w,x,y,z), shortest arc."""
    q0, q1 = q0 / np.linalg.norm(q0), q1 / np.linalg.norm(q1)
    dot = float(q0 @ q1)
    if dot < 0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + f * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(dot)
    return (np.sin((1 - f) * theta) * q0 + np.sin(f * theta) * q1) / np.sin(theta)


def _rows(path: Path, columns: int) -> list[list[str]]:
    if not path.is_file():
        raise RecordingError(f"{path}: missing")
    rows = []
    with open(path) as f:
        for n, line in enumerate(f, 1):
            if not line.strip() or line.startswith("#"):
                continue
            words = line.split()
            if len(words) != columns:
                raise RecordingError(f"{path}:{n}: expected {columns} columns, got {len(words)}")
            rows.append(words)
    return rows


def _mount(d: dict, what: str) -> SensorMount:
    try:
        k = Intrinsics(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]), int(d["width"]),
                       int(d["height"]))
        return SensorMount(k, np.array(d.get("R_body_to_cam", np.eye(3)), float).reshape(3, 3),
                           np.array(d.get("t_cam_in_body_m", np.zeros(3)), float).reshape(3))
    except (KeyError, TypeError, ValueError) as exc:
        raise RecordingError(f"{what}: bad intrinsics ({type(exc).__name__}: {exc})") from None


def open_recording(root, intrinsics: Intrinsics | None = None, max_dt_s: float = 0.02) -> Recording:
    """Open a TUM-layout recording (module docstring); `intrinsics` is needed only without a yaml."""
    root = Path(root)
    meta_path = root / "intrinsics.yaml"
    if meta_path.is_file():
        try:
            meta = yaml.safe_load(meta_path.read_text())
            rgb_mount, depth_mount = _mount(meta["rgb"], f"{meta_path} rgb"), _mount(meta["tof"], f"{meta_path} tof")
            factor = float(meta.get("depth_factor", TUM_DEPTH_FACTOR))
        except (yaml.YAMLError, KeyError, TypeError) as exc:
            raise RecordingError(f"{meta_path}: unreadable ({type(exc).__name__}: {exc})") from None
    elif intrinsics is not None:
        meta, factor = {}, TUM_DEPTH_FACTOR
        rgb_mount = depth_mount = SensorMount(intrinsics, np.eye(3), np.zeros(3))
    else:
        raise RecordingError(f"{root}: no intrinsics.yaml; give the camera intrinsics")
    rgb = [(float(t), f) for t, f in _rows(root / "rgb.txt", 2)]
    depth = [(float(t), f) for t, f in _rows(root / "depth.txt", 2)]
    gt = np.array([[float(x) for x in r] for r in _rows(root / "groundtruth.txt", 8)]).reshape(-1, 8)
    if not rgb or not depth or len(gt) < 1:
        raise RecordingError(f"{root}: needs at least one rgb, depth and ground-truth line")
    order = np.argsort(gt[:, 0], kind="stable")
    gt = gt[order]
    pose_q = gt[:, [7, 4, 5, 6]]  # TUM stores qx qy qz qw
    norms = np.linalg.norm(pose_q, axis=1)
    if not (np.isfinite(gt).all() and (norms > 0.5).all()):
        raise RecordingError(f"{root / 'groundtruth.txt'}: non-finite values or non-unit quaternions")
    d_t = np.array([t for t, _ in depth])
    frames, skipped = [], 0
    for t, f in sorted(rgb):
        j = int(np.argmin(np.abs(d_t - t)))
        if abs(d_t[j] - t) > max_dt_s or not (gt[0, 0] <= t <= gt[-1, 0]):
            skipped += 1
            continue
        frames.append((t, f, depth[j][1]))
    return Recording(root, frames, gt[:, 0], gt[:, 1:4], pose_q / norms[:, None], rgb_mount, depth_mount, factor,
                     meta, skipped)
