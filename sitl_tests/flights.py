"""Scripted survey flights over the ground-truth scenes, and mapper keyframes from the simulated sensors.

A ``Survey`` is a densely sampled body trajectory (times s, positions NED m, attitudes as unit
quaternions body -> NED, w, x, y, z). ``room_survey`` flies two laps of the ``room`` scene at two
heights, yawing between the nearby wall and the room's centre and pitching up and down, so that
walls, floor, ceiling and the clutter are all seen from several sides. ``select_keyframes`` runs
the product's ``KeyframeSelector`` over it; ``keyframe_from_rig`` renders one pose with a
``SensorRig`` into a ``mapping.camera.Keyframe``.

``survey_rig`` is the rig these flights use: the RGB camera on the nose, the ToF beside it,
offset and tilted down 10 deg with a small yaw, so that any mix-up of extrinsics or frames puts the
map in the wrong place.

Flying pixels: a real ToF pixel whose footprint straddles a depth discontinuity reports a depth
between the two surfaces. ``render_tof(..., mixed_pixels=True)`` models it by casting
``supersample`` x ``supersample`` sub-rays per pixel and returning the return-amplitude-weighted
(1/r^2) mean range of the sub-rays that hit something, converted to z-depth on the pixel's own ray,
plus the rig's Gaussian noise.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mapping.camera import Intrinsics, Keyframe, SensorMount
from mapping.gaussians import Gaussians
from mapping.keyframes import KeyframeConfig, KeyframeSelector
from mapping.seeding import Seeder, SeedingConfig, SeedStats

from .scenes import Scene
from .sensors import R_FORWARD_CAMERA, PinholeIntrinsics, SensorModel, SensorRig, default_rgb, default_tof


@dataclass(frozen=True)
class Survey:
    """A body trajectory: times_s (N,) s, positions_ned (N,3) m, quats_wxyz (N,4) body -> NED."""

    times_s: np.ndarray
    positions_ned: np.ndarray
    quats_wxyz: np.ndarray

    def __len__(self) -> int:
        return len(self.times_s)

    def subset(self, index) -> "Survey":
        return Survey(self.times_s[index], self.positions_ned[index], self.quats_wxyz[index])


def quat_from_euler_wxyz(roll_rad, pitch_rad, yaw_rad) -> np.ndarray:
    """Unit quaternions (..., 4) w, x, y, z of aerospace Z-Y-X Euler angles (yaw, then pitch, then
    roll; FRD body to NED): positive yaw turns the nose east of north, positive pitch lifts it."""
    r, p, y = (np.asarray(a, dtype=float) / 2 for a in (roll_rad, pitch_rad, yaw_rad))
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], axis=-1)


def room_survey(rate_hz: float = 10.0, lap_s: float = 24.0) -> Survey:
    """Two laps of an ellipse (2.0 m x 1.7 m semi-axes) round the ``room`` scene, starting at its
    spawn point (-2, 0, -1.5): the first at 1.5 m above the floor, the second at 2.1 m. The yaw
    sweeps +-80 deg about the direction of travel (from the nearby wall to the room's centre) with
    an 8 s period and the pitch swings between looking at the floor and at the ceiling. The path
    keeps >= 0.5 m from every wall and obstacle."""
    t = np.arange(0.0, 2 * lap_s, 1.0 / rate_hz)
    theta = math.pi + 2 * math.pi * t / lap_s
    pos = np.stack([2.0 * np.cos(theta), 1.7 * np.sin(theta), np.where(t < lap_s, -1.5, -2.1)], axis=1)
    heading = np.arctan2(1.7 * np.cos(theta), -2.0 * np.sin(theta))
    yaw = heading + math.radians(80.0) * np.sin(2 * math.pi * t / 8.0)
    pitch = np.where(t < lap_s, 0.0, math.radians(-10.0)) + math.radians(20.0) * np.sin(2 * math.pi * t / 11.0)
    return Survey(t, pos, quat_from_euler_wxyz(np.zeros_like(t), pitch, yaw))


def select_keyframes(survey: Survey, config: KeyframeConfig | None = None) -> np.ndarray:
    """Indices into the survey of the frames the product's keyframe selector accepts."""
    selector = KeyframeSelector(config)
    return np.array([i for i in range(len(survey)) if selector.offer(survey.times_s[i], survey.positions_ned[i],
                                                                      survey.quats_wxyz[i])], dtype=int)


def tilted_mount_rotation(pitch_down_deg: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    """R_body_to_cam of a camera looking forward, turned yaw_deg to the right and then tilted
    pitch_down_deg towards the ground."""
    a, b = math.radians(yaw_deg), math.radians(pitch_down_deg)
    axis = np.array([math.cos(b) * math.cos(a), math.cos(b) * math.sin(a), math.sin(b)])  # optical axis, body
    right = np.array([-math.sin(a), math.cos(a), 0.0])
    down = np.cross(axis, right)
    return np.stack([right, down, axis])  # rows: cam x, y, z in body


def survey_rig(scene: Scene, noise_std_m: float = 0.01, seed: int = 0, rgb_scale: float = 1.0) -> SensorRig:
    """The rig of the scripted flights: RGB on the nose (8 cm ahead, level), ToF 4 cm to its right
    and 2 cm lower, tilted 10 deg down and yawed 3 deg right; default sensors otherwise. rgb_scale
    shrinks the RGB image (same field of view) where only geometry is judged."""
    rgb, tof = default_rgb(), default_tof(noise_std_m)
    k = rgb.intrinsics
    if rgb_scale != 1.0:
        k = PinholeIntrinsics.from_hfov(max(1, round(k.width * rgb_scale)), max(1, round(k.height * rgb_scale)), 90.0)
    rgb = SensorModel(k, R_FORWARD_CAMERA.copy(), np.array([0.08, 0.0, 0.0]),
                      rgb.max_range_m, rgb.min_range_m, rgb.noise_std_m)
    tof = SensorModel(tof.intrinsics, tilted_mount_rotation(10.0, 3.0), np.array([0.07, 0.04, 0.02]),
                      tof.max_range_m, tof.min_range_m, tof.noise_std_m)
    return SensorRig(scene, rgb=rgb, tof=tof, seed=seed)


def mount_of(sensor: SensorModel) -> SensorMount:
    """The mapper's SensorMount of a simulated sensor (same intrinsics and extrinsic)."""
    k = sensor.intrinsics
    return SensorMount(Intrinsics(k.fx, k.fy, k.cx, k.cy, k.width, k.height),
                       np.asarray(sensor.R_body_to_cam, float).copy(), np.asarray(sensor.t_cam_in_body_m, float).copy())


def render_tof(rig: SensorRig, p_ned, q_wxyz, mixed_pixels: bool = False, supersample: int = 2,
               rng: np.random.Generator | None = None) -> np.ndarray:
    """ToF z-depth (h, w) float32 m, 0 invalid. Without mixed pixels this is ``rig.render_depth``;
    with them, see the module docstring (noise from `rng`)."""
    if not mixed_pixels:
        return rig.render_depth(p_ned, q_wxyz)
    s, k = rig.tof, rig.tof.intrinsics
    n = int(supersample)
    fine = SensorModel(PinholeIntrinsics(k.fx * n, k.fy * n, (k.cx + 0.5) * n - 0.5, (k.cy + 0.5) * n - 0.5,
                                         k.width * n, k.height * n),
                       s.R_body_to_cam, s.t_cam_in_body_m, s.max_range_m, s.min_range_m, 0.0)
    _, _, t, _, _ = rig.cast(fine, p_ned, q_wxyz)
    t = t.reshape(k.height, n, k.width, n)
    hit = np.isfinite(t)
    w = np.where(hit, 1.0 / np.where(hit, t, 1.0) ** 2, 0.0)
    wsum = w.sum(axis=(1, 3))
    rng_m = np.where(wsum > 0, (w * np.where(hit, t, 0.0)).sum(axis=(1, 3)) / np.where(wsum > 0, wsum, 1.0), np.inf)
    z_per_m = 1.0 / np.linalg.norm(k.pixel_rays_cam(), axis=1).reshape(k.height, k.width)
    depth = rng_m * z_per_m
    rng = rng if rng is not None else np.random.default_rng(0)
    if s.noise_std_m > 0:
        depth = depth + rng.normal(0.0, s.noise_std_m, size=depth.shape)
    valid = np.isfinite(rng_m) & (rng_m >= s.min_range_m) & (depth > 0)
    return np.where(valid, depth, 0.0).astype(np.float32)


def keyframe_from_rig(rig: SensorRig, t_s: float, p_ned, q_wxyz, mixed_pixels: bool = False,
                      rng: np.random.Generator | None = None) -> Keyframe:
    """Render the rig at the body pose (NED m, w,x,y,z) into a mapper Keyframe."""
    p, q = np.asarray(p_ned, float), np.asarray(q_wxyz, float)
    return Keyframe(float(t_s), p.copy(), q.copy(), rig.render_rgb(p, q), mount_of(rig.rgb),
                    render_tof(rig, p, q, mixed_pixels=mixed_pixels, rng=rng), mount_of(rig.tof))


def fly_survey(rig: SensorRig, survey: Survey, keyframe_config: KeyframeConfig | None = None,
               mixed_pixels: bool = False, seed: int = 0) -> list[Keyframe]:
    """The keyframes of a survey: selected by the product's selector, rendered by the rig."""
    rng = np.random.default_rng(seed)
    return [keyframe_from_rig(rig, survey.times_s[i], survey.positions_ned[i], survey.quats_wxyz[i],
                              mixed_pixels=mixed_pixels, rng=rng) for i in select_keyframes(survey, keyframe_config)]


def map_keyframes(keyframes: list[Keyframe], config: SeedingConfig | None = None
                  ) -> tuple[Gaussians, list[SeedStats], list[int]]:
    """Seed the keyframes in order into an empty map: the map, the stats per keyframe and the map
    size after each keyframe."""
    seeder = Seeder(config)
    current, stats, sizes = Gaussians.empty(), [], []
    for kf in keyframes:
        res = seeder.seed(kf, current)
        current = Gaussians.concatenate([current, res.new])
        stats.append(res.stats)
        sizes.append(len(current))
    return current, stats, sizes


#: Scripted surveys by scene name.
SURVEYS = {"room": room_survey}
