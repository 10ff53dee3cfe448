"""The sensor room's settings: camera, ToF depth, replay, mounts, pairing and keyframe selection (config
section sensors; companion.sensors.intake builds from them)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from pydantic import Field, TypeAdapter, ValidationError

from companion.link.settings import link_url
from companion.link.url import LinkUrl
from companion.service.settings import SECTION, Int, Real, Section, checked, integer, num, path_or_none, section

#: R_body_to_cam of a sensor looking along body x: cam x = body y, cam y = body z, cam z = body x.
FORWARD_CAMERA = ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0))
_ROWS = TypeAdapter(tuple[tuple[Real, Real, Real], tuple[Real, Real, Real], tuple[Real, Real, Real]], config=SECTION)


def _rotation(v):
    try:
        rows = _ROWS.validate_python(v)
    except ValidationError:
        return None
    (a, b, c), (d, e, f), (g, h, i) = rows
    gram_ok = all(abs(sum(x * y for x, y in zip(ri, rj)) - (r == s)) <= 1e-6
                  for r, ri in enumerate(rows) for s, rj in enumerate(rows))
    return rows if gram_ok and a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) > 0 else None


@section
class MountConfig:
    """A sensor's pinhole intrinsics (pixels; image size) and its extrinsic on the body (FRD):
    v_cam = R_body_to_cam @ v_body, optical centre at t_cam_in_body_m (mapping.camera.SensorMount)."""

    width: Int = integer(320, 1, 8192)
    height: Int = integer(240, 1, 8192)
    fx: Real = num(160.0, 0.0, lo_open=True, unit="pixels")
    fy: Real = num(160.0, 0.0, lo_open=True, unit="pixels")
    cx: Real = num(159.5, unit="pixels")
    cy: Real = num(119.5, unit="pixels")
    R_body_to_cam: Annotated[tuple, checked(_rotation, (
        "a rotation matrix as 3 rows of 3 finite numbers (v_cam = R_body_to_cam @ v_body; orthonormal to 1e-6, "
        "determinant +1, not a mirror)"))] = FORWARD_CAMERA
    t_cam_in_body_m: tuple[Real, Real, Real] = (0.0, 0.0, 0.0)


_CAMERA_SOURCES = ("null (no camera), a device index 0..63 (a number: 0 is /dev/video0), a video file, an "
                   "rtsp:// / http(s):// URL, or a GStreamer pipeline ending in appsink")


def _camera_source(v):
    if isinstance(v, int) and not isinstance(v, bool):
        return v if 0 <= v <= 63 else None
    if isinstance(v, str) and v.strip().isdigit():
        raise ValueError(f"{v!r} is invalid: must be {_CAMERA_SOURCES}; write a device index without quotes")
    return path_or_none(v)


@section
class CameraConfig:
    """The RGB camera, read through OpenCV's cv2.VideoCapture (companion.sensors.sources)."""

    source: Annotated[int | str | None, checked(_camera_source, _CAMERA_SOURCES)] = None
    latency_s: Real = num(0.0, 0.0, 1.0, unit="s")
    reconnect_s: Real = num(1.0, 0.01, 60.0, unit="s")
    mount: Section[MountConfig] = Field(default_factory=MountConfig)


def _tof_mount() -> MountConfig:
    # 224 x 172, 100 deg horizontal field of view (the simulator's ToF, PMD Flexx2 class).
    return MountConfig(224, 172, 93.97915869185536, 93.97915869185536, 111.5, 85.5)


@section
class DepthConfig:
    """The ToF depth camera, through the sensor frame stream (README, "Sensor frame stream")."""

    stream: Annotated[LinkUrl | None, link_url("tcp")] = None
    reconnect_s: Real = num(1.0, 0.01, 60.0, unit="s")
    mount: Section[MountConfig] = Field(default_factory=_tof_mount)


@section
class KeyframesConfig:
    """Keyframe selection (mapping.keyframes.KeyframeConfig)."""

    translation_m: Real = num(0.3, 0.0, lo_open=True, unit="m")
    rotation_deg: Real = num(15.0, 0.0, 180.0, lo_open=True, unit="deg")
    interval_s: Real = num(1.0, 0.0, lo_open=True, unit="s")
    min_interval_s: Real = num(0.1, 0.0, unit="s")


def _recording(v):
    return v if path_or_none(v) is not None and Path(v).is_dir() else None


@section
class SensorsConfig:
    """Sensor intake: sources, mounts, time matching, staleness, keyframe selection. The map's geometry
    needs the depth source only: without a camera (or while it delivers nothing) keyframes are
    depth-only, mapped grey (companion.sensors.intake)."""

    camera: Section[CameraConfig] = Field(default_factory=CameraConfig)
    depth: Section[DepthConfig] = Field(default_factory=DepthConfig)
    replay_dir: Annotated[str | None, checked(_recording, (
        "null or an existing directory holding a TUM RGB-D recording (rgb.txt, depth.txt, groundtruth.txt)"))] = None
    replay_rate: Real = num(1.0, 0.0, 100.0, unit="x real time; 0 = as fast as possible")
    pairing_tolerance_s: Real = num(0.02, 0.0, 0.5, lo_open=True, unit="s")
    frame_wait_s: Real = num(0.2, 0.0, 5.0, lo_open=True, unit="s")
    pose_max_gap_s: Real = num(0.1, 0.0, 1.0, lo_open=True, unit="s")
    pose_history_size: Int = integer(512, 2, 100000)
    max_clock_error_s: Real = num(0.01, 0.0, 1.0, lo_open=True, unit="s")
    timesync_interval_s: Real = num(1.0, 0.05, 60.0, unit="s")
    timesync_max_rtt_s: Real = num(0.05, 0.0, 1.0, lo_open=True, unit="s")
    odometry_latency_s: Real = num(0.02, 0.0, 1.0, lo_open=True, unit="s")
    stale_timeout_s: Real = num(1.0, 0.0, 60.0, lo_open=True, unit="s")
    keyframes: Section[KeyframesConfig] = Field(default_factory=KeyframesConfig)


    @property
    def enabled(self) -> bool:
        """Any source configured (else the map is only what it starts from)."""
        return self.replay_dir is not None or self.camera.source is not None or self.depth.stream is not None

    @property
    def has_depth(self) -> bool:
        """A depth source configured (a replay carries depth): keyframes, so the map's growth, need one."""
        return self.replay_dir is not None or self.depth.stream is not None

    def describe(self) -> str:
        if self.replay_dir is not None:
            return f"replay {self.replay_dir} at {self.replay_rate:g}x"
        if not self.enabled:
            return "none (the map does not grow)"
        # without a camera, keyframes are depth-only (companion.sensors.intake) unless the depth stream
        # carries RGB frames, as the simulator's does
        cam = repr(self.camera.source) if self.camera.source is not None else "off (grey map unless depth carries RGB)"
        tof = "off" if self.depth.stream is None else str(self.depth.stream)
        if not self.has_depth:  # a camera alone: every keyframe needs depth
            tof += " (no depth source: the camera alone cannot map, the map does not grow)"
        return f"camera {cam}, depth {tof}, pairing {self.pairing_tolerance_s:g} s, stale after {self.stale_timeout_s:g} s"
