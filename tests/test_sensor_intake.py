"""companion.sensors.intake: depth frames are paired with RGB, timed against the odometry (through the clock
offset for companion-stamped frames), selected and turned into keyframes with the configured mounts;
without a camera, or once it stops, depth frames alone make (depth-only) keyframes; everything dropped is
counted by reason; silent sources are reported stale. Also the `sensors:` config."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from companion.config import ConfigError, DaemonConfig, LinkUrl, config_from_dict
from companion.sensors.pose_history import PoseHistory
from companion.sensors.intake import (IntakeConfig, SensorIntake, build_pose_history, build_sensor_intake,
                                     build_sources, build_timesync, intake_config)
from companion.sensors.sources import DepthStreamSource, FrameSource, SensorFrame, TumReplaySource, VideoCaptureSource
from mapping.camera import Intrinsics, SensorMount, quat_wxyz_to_matrix
from mapping.keyframes import KeyframeConfig
from mapping.tum import open_recording
from sitl_tests.flights import tilted_mount_rotation
from sitl_tests.scenes import load_scene
from sitl_tests.sensors import SensorRig, default_tof, record_flight
from tests.perception_settings import online_map_settings

pytestmark = pytest.mark.timeout(120)

RGB_MOUNT = SensorMount(Intrinsics(4.0, 4.0, 2.5, 1.5, 6, 4))
DEPTH_MOUNT = SensorMount(Intrinsics(3.0, 3.0, 1.5, 1.0, 4, 3), tilted_mount_rotation(10.0, 3.0),
                          np.array([0.07, 0.04, 0.02]))
EVERY_FRAME = KeyframeConfig(translation_m=1e-6, rotation_deg=1e-6, interval_s=1e-6, min_interval_s=0.0)


def rgb(t, clock="vehicle", source="cam", value=None):
    img = np.full((4, 6, 3), int(t * 1000) % 256 if value is None else value, np.uint8)
    return SensorFrame("rgb", t, clock, img, source)


def depth(t, clock="vehicle", source="tof"):
    return SensorFrame("depth", t, clock, np.full((3, 4), 1.0 + t, np.float32), source)


def poses(t0=0.0, t1=2.0, dt=0.02):
    hist = PoseHistory(capacity=1000)
    for t in np.arange(t0, t1 + 1e-9, dt):
        hist.add(t, [t, 0.0, -1.0], [math.cos(0.1 * t), 0.0, 0.0, math.sin(0.1 * t)])
    return hist


def intake(hist=None, timesync=None, **cfg):
    cfg.setdefault("keyframes", EVERY_FRAME)
    return SensorIntake(RGB_MOUNT, DEPTH_MOUNT, hist if hist is not None else poses(), timesync,
                        IntakeConfig(**cfg), clock=lambda: 0.0)


def test_depth_frame_takes_the_nearest_rgb_and_the_interpolated_pose():
    si = intake()
    assert si.add(rgb(0.49, value=1), now_s=0.0) == []
    assert si.add(rgb(0.497, value=2), now_s=0.0) == []
    assert si.add(depth(0.50), now_s=0.0) == []  # an RGB frame closer than 0.003 s may still come
    kfs = si.add(rgb(0.55, value=3), now_s=0.01)  # now nothing closer can come
    assert len(kfs) == 1
    kf = kfs[0]
    assert kf.t_s == 0.50 and kf.rgb[0, 0, 0] == 2 and kf.depth_m[0, 0] == pytest.approx(1.5)
    np.testing.assert_allclose(kf.p_ned, [0.5, 0.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(kf.q_body_to_ned_wxyz, [math.cos(0.05), 0, 0, math.sin(0.05)], atol=1e-9)
    assert kf.rgb_mount is RGB_MOUNT and kf.depth_mount is DEPTH_MOUNT
    # The mount is applied: the ToF's optical centre sits at its offset, rotated with the body.
    np.testing.assert_allclose(kf.depth_camera.centre_ned,
                               kf.p_ned + quat_wxyz_to_matrix(kf.q_body_to_ned_wxyz) @ DEPTH_MOUNT.t_cam_in_body_m,
                               atol=1e-12)
    c = si.counters()
    assert (c["frames"], c["frames_rgb"], c["frames_depth"], c["paired"], c["selected"]) == (4, 3, 1, 1, 1)


def test_each_keyframe_keeps_when_its_depth_frame_arrived_and_when_it_was_selected():
    si = intake()
    si.add(rgb(0.49), now_s=10.0)
    si.add(depth(0.50), now_s=10.02)
    assert si.add(rgb(0.55), now_s=10.05) != []
    assert si.recent_keyframe_times() == [(0.50, 10.02, 10.05)]


def test_an_rgb_frame_of_the_depth_frames_instant_pairs_at_once_without_waiting_for_the_next():
    si = intake(pairing_tolerance_s=0.02, frame_wait_s=0.2)
    si.add(rgb(0.30), now_s=10.0)
    assert si.add(depth(0.50), now_s=10.0) == []  # its partner may still come
    kfs = si.add(rgb(0.50, value=7), now_s=10.001)  # the same instant: nothing closer can come
    assert len(kfs) == 1 and kfs[0].rgb[0, 0, 0] == 7
    # Before one: the nearest waits only until a later frame is farther than it, not for the tolerance.
    si.add(rgb(0.698, value=8), now_s=10.2)
    assert si.add(depth(0.70), now_s=10.2) == []  # one at 0.700-0.702 would be nearer
    kfs = si.add(rgb(0.703, value=9), now_s=10.201)
    assert len(kfs) == 1 and kfs[0].t_s == 0.70 and kfs[0].rgb[0, 0, 0] == 8
    assert si.counters()["pending"] == 0


def _body_pose(t):
    """The pose `poses()` samples, at any t: the interpolation's reference (linear in position, a constant
    yaw rate, so slerp between samples is exact)."""
    return np.array([t, 0.0, -1.0]), np.array([math.cos(0.1 * t), 0.0, 0.0, math.sin(0.1 * t)])


def _assert_pose(kf):
    p, q = _body_pose(kf.t_s)
    np.testing.assert_allclose(kf.p_ned, p, atol=1e-9)
    np.testing.assert_allclose(kf.q_body_to_ned_wxyz, q, atol=1e-9)


def test_a_depth_frame_with_no_rgb_within_the_tolerance_becomes_a_depth_only_keyframe():
    si = intake(pairing_tolerance_s=0.02)
    si.add(rgb(0.40))
    si.add(depth(0.50))
    [kf] = si.add(rgb(0.60))  # nothing closer can come: no partner
    assert kf.rgb is None and kf.rgb_mount is None and not kf.has_rgb and kf.rgb_camera is None
    assert kf.t_s == 0.50 and kf.depth_m[0, 0] == pytest.approx(1.5) and kf.depth_mount is DEPTH_MOUNT
    _assert_pose(kf)
    c = si.counters()
    assert (c["paired"], c["depth_only"], c["selected"], c["keyframes_rgb"], c["keyframes_depth_only"]) == (0, 1, 1, 0, 1)
    assert c["dropped"]["unpaired"] == 0 and c["pending"] == 0


def test_while_depth_frames_find_partners_one_without_is_dropped_as_unpaired():
    # A paired frame (and an RGB keyframe) is a frame or two away: a grey keyframe would take its place.
    si = intake(pairing_tolerance_s=0.02, stale_timeout_s=1.0)
    si.add(rgb(0.40), now_s=0.0)
    si.add(rgb(0.45), now_s=0.0)
    assert len(si.add(depth(0.40), now_s=0.0)) == 1 and si.pairing_rgb(0.0)
    si.add(depth(0.50), now_s=0.1)
    assert si.add(rgb(0.60), now_s=0.2) == []
    c = si.counters()
    assert c["dropped"]["unpaired"] == 1 and c["keyframes_rgb"] == 1 and c["keyframes_depth_only"] == 0
    assert not si.pairing_rgb(1.01)  # no partner for stale_timeout_s: depth frames alone make keyframes


def test_a_frame_newer_than_the_odometry_waits_for_the_next_pose():
    hist = poses(0.0, 1.0)
    si = intake(hist, frame_wait_s=0.2)
    si.add(rgb(1.01), now_s=10.0)
    si.add(rgb(1.05), now_s=10.0)
    assert si.add(depth(1.01), now_s=10.0) == [] and si.counters()["pending"] == 1
    assert si.poll(now_s=10.1) == []  # still no pose after 1.01
    hist.add(1.02, [1.02, 0, -1], [1, 0, 0, 0])
    kfs = si.poll(now_s=10.1)
    assert len(kfs) == 1 and kfs[0].p_ned[0] == pytest.approx(1.01)


def test_a_frame_whose_pose_never_comes_is_dropped_after_the_wait():
    si = intake(poses(0.0, 1.0), frame_wait_s=0.2)
    si.add(rgb(1.5), now_s=10.0)
    si.add(rgb(1.6), now_s=10.0)
    si.add(depth(1.5), now_s=10.0)
    assert si.poll(now_s=10.19) == [] and si.poll(now_s=10.21) == []
    c = si.counters()
    assert c["no_pose"] == 1 and c["no_pose_reasons"] == {"after_end": 1} and c["pending"] == 0


def test_a_gap_in_the_odometry_drops_the_frame_at_once():
    hist = PoseHistory(max_gap_s=0.1)
    hist.add(0.0, [0, 0, 0], [1, 0, 0, 0])
    hist.add(1.0, [1, 0, 0], [1, 0, 0, 0])
    si = intake(hist)
    si.add(rgb(0.5))
    si.add(rgb(0.6))
    si.add(depth(0.5))
    assert si.counters()["no_pose_reasons"] == {"gap": 1} and si.counters()["pending"] == 0


class FakeTimesync:
    def __init__(self, offset_s=None, bound_s=0.001):
        self.offset_s, self.bound_s = offset_s, bound_s

    def vehicle_time_s(self, c):
        return None if self.offset_s is None else c + self.offset_s

    def error_bound_s(self, c):
        return self.bound_s


def test_companion_stamped_frames_go_to_the_vehicle_clock_through_the_offset():
    ts = FakeTimesync(offset_s=-100.0)
    si = intake(timesync=ts)
    si.add(rgb(100.5, "companion"))
    si.add(rgb(100.6, "companion"))
    kfs = si.add(depth(100.5, "companion"))
    assert len(kfs) == 1 and kfs[0].t_s == pytest.approx(0.5) and kfs[0].p_ned[0] == pytest.approx(0.5)


def test_companion_stamped_frames_wait_for_the_offset_and_refuse_an_uncertain_one():
    ts = FakeTimesync(offset_s=None)
    si = intake(timesync=ts, frame_wait_s=0.2, max_clock_error_s=0.01)
    si.add(rgb(100.5, "companion"), now_s=0.0)
    si.add(rgb(100.6, "companion"), now_s=0.0)
    si.add(depth(100.5, "companion"), now_s=0.0)
    assert si.poll(now_s=0.1) == [] and si.counters()["pending"] == 1
    si.poll(now_s=0.3)
    assert si.counters()["dropped"]["no_clock"] == 1
    ts.offset_s, ts.bound_s = -100.0, 0.05  # known, but not to 10 ms
    si.add(depth(100.55, "companion"), now_s=1.0)
    assert si.counters()["dropped"]["clock_uncertain"] == 1
    assert intake(timesync=None).add(depth(1.0, "companion"), now_s=0.0) == []


def test_images_that_do_not_match_the_mounts_are_refused():
    si = intake()
    si.add(SensorFrame("rgb", 0.5, "vehicle", np.zeros((240, 320, 3), np.uint8), "cam"))
    si.add(SensorFrame("depth", 0.5, "vehicle", np.zeros((4, 3), np.float32), "tof"))
    si.add(SensorFrame("depth", 0.5, "vehicle", np.zeros((3, 4), np.float64), "tof"))
    assert si.counters()["dropped"]["size_mismatch"] == 3


def test_the_selector_decides_which_paired_frames_become_keyframes():
    si = intake(keyframes=KeyframeConfig(translation_m=0.29, rotation_deg=90.0, interval_s=10.0, min_interval_s=0.0))
    made = []
    for k in range(50):  # 1 m/s for 1 s at 50 Hz: a keyframe once 0.29 m is covered, i.e. every 0.3 m
        t = 0.5 + 0.02 * k
        made += si.add(rgb(t))
        made += si.add(depth(t))
    made += si.poll(math.inf)
    c = si.counters()
    assert c["paired"] == 50 and c["offered"] == 50 and c["selected"] == len(made)
    assert [round(kf.t_s, 2) for kf in made] == [0.5, 0.8, 1.1, 1.4]


def test_pending_frames_are_bounded():
    si = intake(poses(0.0, 0.1), max_pending=4, frame_wait_s=100.0)
    for k in range(10):
        si.add(depth(1.0 + 0.01 * k), now_s=0.0)
    c = si.counters()
    assert c["pending"] == 4 and c["dropped"]["pending_overflow"] == 6


def test_sources_that_go_quiet_are_stale():
    si = intake(stale_timeout_s=1.0)
    si.register_source("cam", now_s=0.0)
    si.register_source("tof", now_s=0.0)
    assert si.stale_sources(0.5) == []
    si.add(rgb(0.5, source="cam"), now_s=0.9)
    assert si.stale_sources(1.5) == ["tof"]  # never delivered
    assert si.stale_sources(2.5) == ["cam", "tof"]  # the camera stopped too
    si.add(rgb(0.6, source="cam"), now_s=2.6)
    assert si.stale_sources(2.7) == ["tof"] and si.last_frame_age_s("cam", 2.7) == pytest.approx(0.1)
    assert si.counters()["per_source"] == {"cam": 2}


class Clock:
    def __init__(self, t=0.0):
        self.t = t

    def __call__(self):
        return self.t


def test_with_only_a_depth_source_every_depth_frame_makes_a_keyframe_at_its_interpolated_pose():
    clock = Clock(100.0)
    si = SensorIntake(RGB_MOUNT, DEPTH_MOUNT, poses(0.0, 4.0), None,
                      IntakeConfig(keyframes=EVERY_FRAME, frame_wait_s=0.2, stale_timeout_s=1.0), clock=clock)
    si.register_source("tof")  # at the start (the async driver registers every source)
    made, late = [], []
    for k in range(31):  # 10 Hz for 3 s, no RGB ever
        t = 0.5 + 0.1 * k
        clock.t = 100.0 + 0.1 * k
        ready = si.add(depth(t))
        made += ready
        if clock.t > 101.0 + 1e-9:  # RGB no longer expected: nothing waits for a partner
            late.append(bool(ready) and ready[-1].t_s == t)
    made += si.poll(math.inf)
    assert [round(kf.t_s, 6) for kf in made] == [round(0.5 + 0.1 * k, 6) for k in range(31)]
    for kf in made:
        assert kf.rgb is None and kf.rgb_mount is None and kf.depth_mount is DEPTH_MOUNT
        assert kf.depth_m[0, 0] == pytest.approx(1.0 + kf.t_s)
        _assert_pose(kf)
    assert late and all(late)
    c = si.counters()
    assert c["keyframes_depth_only"] == c["selected"] == 31 and c["keyframes_rgb"] == 0
    assert sum(c["dropped"].values()) == 0 and c["pairing_rgb"] is False


def test_the_async_driver_makes_keyframes_from_a_depth_only_source():
    class DepthOnly(FrameSource):
        async def frames(self):
            for k in range(5):
                yield depth(0.5 + 0.1 * k)

    async def main():
        si = intake()
        return [kf async for kf in si.keyframes([DepthOnly("tof")])], si.counters()

    kfs, c = asyncio.run(asyncio.wait_for(main(), 30))
    assert [round(kf.t_s, 6) for kf in kfs] == [0.5, 0.6, 0.7, 0.8, 0.9]
    assert all(kf.rgb is None for kf in kfs) and c["keyframes_depth_only"] == 5
    for kf in kfs:
        _assert_pose(kf)


def test_when_the_camera_stops_mid_flight_depth_frames_go_on_making_keyframes_and_rgb_ones_resume_with_it():
    clock = Clock()
    si = SensorIntake(RGB_MOUNT, DEPTH_MOUNT, poses(0.0, 6.0), None,
                      IntakeConfig(keyframes=EVERY_FRAME, frame_wait_s=0.2, stale_timeout_s=1.0), clock=clock)
    made = []
    for k in range(101):  # 20 Hz from t = 0.5 s to 5.5 s; the camera is off from 1.5 s to 3.5 s
        t = 0.5 + 0.05 * k
        clock.t = 100.0 + t
        if not 1.5 < t < 3.5 - 1e-9:
            made += si.add(rgb(t, value=7))
        made += si.add(depth(t))
    made += si.poll(math.inf)
    times = np.array([kf.t_s for kf in made])
    with_rgb = np.array([kf.rgb is not None for kf in made])
    assert np.all(np.diff(times) > 0)
    for kf in made:
        _assert_pose(kf)
        if kf.rgb is not None:
            assert kf.rgb[0, 0, 0] == 7 and kf.rgb_mount is RGB_MOUNT
    before, during, after = times <= 1.5 + 1e-9, (times > 1.5 + 1e-9) & (times < 3.5 - 1e-9), times >= 3.5 - 1e-9
    assert with_rgb[before].all() and before.sum() == 21  # every frame while the camera ran
    assert not with_rgb[during].any()
    # Depth-only keyframes from at most stale_timeout_s + frame_wait_s after the last pairing on, then
    # every frame: the map's geometry keeps growing without the camera.
    first_grey = times[during].min()
    assert first_grey <= 1.5 + 1.0 + 0.2 + 0.05 + 1e-9
    np.testing.assert_allclose(times[during & (times >= first_grey)], np.arange(first_grey, 3.5 - 1e-9, 0.05), atol=1e-9)
    assert with_rgb[after].all() and after.sum() == 41  # the camera is back: RGB keyframes again
    c = si.counters()
    assert c["keyframes_rgb"] == with_rgb.sum() and c["keyframes_depth_only"] == (~with_rgb).sum()
    assert c["keyframes_rgb"] + c["keyframes_depth_only"] == c["selected"] == len(made)
    assert c["dropped"]["unpaired"] == 101 - len(made)  # the frames in between, counted


def test_a_stale_camera_beside_the_tof_is_reported_as_mapping_without_colour_a_stale_tof_as_no_growth():
    from companion.perception.pipeline import stale_report

    both = build_sources(config_from_dict({"sensors": {"camera": {"source": "rtsp://10.0.0.2/stream"},
                                                       "depth": {"stream": "tcp:127.0.0.1:5600"}}}).sensors)
    text, fields = stale_report("camera", both)
    assert text == "camera stream stopped: depth only, no colour" and len(text) <= 50  # one STATUSTEXT
    assert fields["missing"] == "camera images" and "depth only" in fields["effect"]
    assert stale_report("tof", both) == ("tof stream stopped: map not growing", {})
    alone = build_sources(config_from_dict({"sensors": {"camera": {"source": 0}}}).sensors)
    assert stale_report("camera", alone)[0] == "camera stream stopped: map not growing"  # no depth to map from


class _IdleOnlineMap:
    """Stands in for the mapping worker: nothing is started, nothing ever happens."""

    class worker:
        snapshot_name = "test"

    @classmethod
    def from_settings(cls, on_map, **settings):
        return cls()

    def start(self) -> None: ...

    def poll(self) -> list:
        return []

    def stop(self, save_path=None) -> None: ...


def _start_perception(monkeypatch, sensors: dict) -> tuple[list, list]:
    """Perception.run for a moment on `sensors` with an idle worker and no frames: (log lines, STATUSTEXTs)."""
    import companion.perception.pipeline as perception_module
    from structlog.testing import capture_logs

    monkeypatch.setattr(perception_module, "OnlineMap", _IdleOnlineMap)
    p = perception_module.Perception(config_from_dict({"map": {"source": "none"}, "sensors": sensors}),
                                     on_map=lambda m: None)
    assert p.enabled

    async def no_keyframes(sources):
        await asyncio.sleep(3600)
        yield

    monkeypatch.setattr(p.intake, "keyframes", no_keyframes)
    monkeypatch.setattr(p.intake, "stale_sources", lambda *a: [])
    said = []

    async def main():
        task = asyncio.create_task(p.run(lambda text, severity: said.append((text, severity)), lambda msg: None))
        await asyncio.sleep(0.05)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)

    with capture_logs() as lines:
        asyncio.run(main())
    return lines, said


def test_a_camera_without_a_depth_source_is_reported_at_start_as_a_map_that_cannot_grow(monkeypatch):
    lines, said = _start_perception(monkeypatch, {"camera": {"source": 0}})
    warned = [e for e in lines if e["event"] == "sensor_no_depth"]
    assert len(warned) == 1 and warned[0]["log_level"] == "warning" and warned[0]["sources"] == ["camera"]
    assert "cannot map" in warned[0]["effect"] and "will not grow" in warned[0]["effect"]
    text = "no depth source: camera alone, map not growing"
    assert said == [("online mapping started", "info"), (text, "warning")] and len(text) <= 50  # one STATUSTEXT


def test_a_depth_source_with_or_without_a_camera_gives_no_such_warning(monkeypatch):
    for sensors in ({"depth": {"stream": "tcp:127.0.0.1:5600"}},
                    {"camera": {"source": 0}, "depth": {"stream": "tcp:127.0.0.1:5600"}}):
        lines, said = _start_perception(monkeypatch, sensors)
        assert not [e for e in lines if e["event"] == "sensor_no_depth"]
        assert said == [("online mapping started", "info")]


@pytest.mark.parametrize("refine_poses", [False, True])
def test_the_workers_mapper_refines_keyframe_poses_as_configured(monkeypatch, refine_poses):
    settings = online_map_settings(monkeypatch, {"map": {"source": "none"},
                                                 "sensors": {"depth": {"stream": "tcp:127.0.0.1:5600"}},
                                                 "mapping": {"refine_keyframe_poses": refine_poses}})
    assert settings["mapper_config"].refine.refine_poses is refine_poses


def test_replay_through_the_intake_gives_the_recordings_keyframes(tmp_path):
    rig = SensorRig(load_scene("wall"), tof=default_tof(noise_std_m=0.0))
    times = [0.0, 0.1, 0.2, 0.3, 0.4]
    ps = [np.array([0.1 * i, 0.0, -1.0]) for i in range(5)]
    qs = [np.array([math.cos(0.1 * i), 0, 0, math.sin(0.1 * i)]) for i in range(5)]
    root = record_flight(rig, tmp_path / "rec", times, ps, qs)

    async def main():
        src = TumReplaySource(root, rate=0.0)
        si = SensorIntake(src.rgb_mount, src.depth_mount, src.pose_history(), None,
                          IntakeConfig(keyframes=EVERY_FRAME))
        kfs = [kf async for kf in si.keyframes([src])]
        return kfs, si.counters()

    kfs, c = asyncio.run(asyncio.wait_for(main(), 60))
    expected = list(open_recording(root).keyframes())
    assert len(kfs) == len(expected) == 5 and c["selected"] == 5
    for a, b in zip(kfs, expected):
        assert a.t_s == pytest.approx(b.t_s)
        np.testing.assert_allclose(a.p_ned, b.p_ned, atol=1e-9)
        np.testing.assert_allclose(a.q_body_to_ned_wxyz, b.q_body_to_ned_wxyz, atol=1e-9)
        np.testing.assert_array_equal(a.rgb, b.rgb)
        np.testing.assert_array_equal(a.depth_m, b.depth_m)


def test_a_failing_source_does_not_stop_the_others(tmp_path):
    class Broken(DepthStreamSource):
        async def frames(self):
            raise RuntimeError("driver crashed")
            yield  # noqa: unreachable - makes this an async generator

    rig = SensorRig(load_scene("wall"), tof=default_tof(noise_std_m=0.0))
    root = record_flight(rig, tmp_path / "rec", [0.0, 0.1], [np.zeros(3) - [0, 0, 1]] * 2, [np.array([1.0, 0, 0, 0])] * 2)

    async def main():
        src = TumReplaySource(root, rate=0.0)
        si = SensorIntake(src.rgb_mount, src.depth_mount, src.pose_history(), None, IntakeConfig(keyframes=EVERY_FRAME))
        kfs = [kf async for kf in si.keyframes([src, Broken("127.0.0.1", 9, name="broken")])]
        return kfs, si

    kfs, si = asyncio.run(asyncio.wait_for(main(), 60))
    assert len(kfs) == 2 and "broken" in si.stale_sources(math.inf)


def test_a_cancelled_intake_stops_and_closes_its_sources_even_when_the_cancel_comes_with_a_frame():
    # The daemon's shutdown cancels the keyframe loop at any moment, sooner or later in the loop
    # iteration in which a frame reaches it; a live source never ends on its own.
    consumer = []

    class Live(FrameSource):
        async def frames(self):
            t = 0.0
            while not self._closed:
                yield rgb(t, source="cam")
                if consumer:  # the intake has just queued that frame: its wait for one is over
                    consumer.pop().cancel()
                t += 0.01
                await asyncio.sleep(0.01)

    async def main():
        si, src = intake(), Live("cam")

        async def consume():
            async for _ in si.keyframes([src]):
                pass

        task = asyncio.create_task(consume())
        consumer.append(task)
        done, _ = await asyncio.wait({task}, timeout=5.0)
        if not done:
            await src.close()
            await asyncio.wait({task}, timeout=5.0)
        return bool(done), task, src, si

    ended, task, src, si = asyncio.run(main())
    assert ended and task.cancelled() and src._closed
    assert si.counters()["frames"] == 0  # the frame that came with the cancel was not taken


# --- the sensors: config section ------------------------------------------------------------------------


def _error(d) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        config_from_dict(d)
    return info.value


def test_sensors_default_to_none_and_the_simulators_mounts():
    s = DaemonConfig.defaults().sensors
    assert not s.enabled and s.camera.source is None and s.depth.stream is None and s.replay_dir is None
    assert (s.camera.mount.width, s.camera.mount.height, s.depth.mount.width, s.depth.mount.height) == (320, 240, 224, 172)
    tof = default_tof().intrinsics
    assert s.depth.mount.fx == pytest.approx(tof.fx) and s.depth.mount.cx == tof.cx
    ic = intake_config(s)
    assert ic.keyframes == KeyframeConfig() and ic.pairing_tolerance_s == 0.02
    assert build_sources(s) == []


def test_sensors_sources_are_built_from_the_config():
    cfg = config_from_dict({"sensors": {"camera": {"source": "rtsp://10.0.0.2/stream", "latency_s": 0.04},
                                        "depth": {"stream": "tcp:127.0.0.1:5600"}}})
    assert cfg.sensors.depth.stream == LinkUrl("tcp", "127.0.0.1", 5600)
    cam, tof = build_sources(cfg.sensors)
    assert isinstance(cam, VideoCaptureSource) and cam.source == "rtsp://10.0.0.2/stream" and cam.latency_s == 0.04
    assert isinstance(tof, DepthStreamSource) and (tof.host, tof.port) == ("127.0.0.1", 5600)
    si = build_sensor_intake(cfg.sensors, build_pose_history(cfg.sensors), build_timesync(cfg.sensors))
    assert si.poses.capacity == 512 and si.poses.max_gap_s == 0.1 and si.timesync.config.max_rtt_s == 0.05
    assert si.rgb_mount.intrinsics.width == 320 and si.depth_mount.intrinsics.width == 224
    np.testing.assert_array_equal(si.depth_mount.R_body_to_cam, [[0, 1, 0], [0, 0, 1], [1, 0, 0]])
    assert any(line.startswith("sensors: camera 'rtsp://10.0.0.2/stream', depth tcp:127.0.0.1:5600")
               for line in cfg.summary())
    assert config_from_dict({"sensors": {"camera": {"source": 0}}}).sensors.camera.source == 0


def test_a_depth_stream_alone_is_a_sensor_setup_and_its_summary_says_the_map_is_grey():
    cfg = config_from_dict({"sensors": {"depth": {"stream": "tcp:127.0.0.1:5600"}}})
    assert cfg.sensors.enabled
    (tof,) = build_sources(cfg.sensors)
    assert isinstance(tof, DepthStreamSource) and "depth" in tof.kinds
    assert VideoCaptureSource.kinds == ("rgb",)
    assert any(line.startswith("sensors: camera off (grey map unless depth carries RGB), depth tcp:127.0.0.1:5600")
               for line in cfg.summary())


@pytest.mark.parametrize("sensors,key,allowed", [
    ({"camera": {"source": "0"}}, "sensors.camera.source", "without quotes"),
    ({"camera": {"source": 64}}, "sensors.camera.source", "device index 0..63"),
    ({"camera": {"source": 1.5}}, "sensors.camera.source", "device index"),
    ({"depth": {"stream": "udpin:0.0.0.0:5600"}}, "sensors.depth.stream", "tcp:HOST:PORT"),
    ({"depth": {"mount": {"R_body_to_cam": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]}}}, "sensors.depth.mount.R_body_to_cam",
     "not a mirror"),
    ({"camera": {"mount": {"R_body_to_cam": [[1, 0, 0], [0, 1, 0]]}}}, "sensors.camera.mount.R_body_to_cam", "3 rows"),
    ({"camera": {"mount": {"R_body_to_cam": [[1, 0.1, 0], [0, 1, 0], [0, 0, 1]]}}},
     "sensors.camera.mount.R_body_to_cam", "orthonormal"),
    ({"camera": {"mount": {"cx": 400.0}}}, "sensors.camera.mount.cx", "inside the image"),
    ({"camera": {"mount": {"fx": 0}}}, "sensors.camera.mount.fx", "> 0"),
    ({"keyframes": {"min_interval_s": 2.0}}, "sensors.keyframes.min_interval_s", "<= sensors.keyframes.interval_s"),
    ({"keyframes": {"rotation_deg": 200}}, "sensors.keyframes.rotation_deg", "<= 180"),
    ({"pairing_tolerance_s": 0}, "sensors.pairing_tolerance_s", "> 0"),
    ({"stale_timeout_s": math.inf}, "sensors.stale_timeout_s", "finite"),
    ({"replay_dir": "/nonexistent/recording"}, "sensors.replay_dir", "existing directory"),
    ({"camera": {"sorce": 0}}, "sensors.camera.sorce", "did you mean 'source'"),
])
def test_bad_sensor_settings_name_their_key_and_what_is_allowed(sensors, key, allowed):
    e = _error({"sensors": sensors})
    assert e.key == key and allowed in str(e), str(e)


def test_a_replay_replaces_the_live_sensors(tmp_path):
    e = _error({"sensors": {"replay_dir": str(tmp_path), "camera": {"source": 0}}})
    assert e.key == "sensors.replay_dir" and "sensors.camera.source" in str(e)
    rig = SensorRig(load_scene("wall"), tof=default_tof(noise_std_m=0.0))
    root = record_flight(rig, tmp_path / "rec", [0.0], [np.array([0.0, 0, -1])], [np.array([1.0, 0, 0, 0])])
    cfg = config_from_dict({"sensors": {"replay_dir": str(root), "replay_rate": 0}})
    (src,) = build_sources(cfg.sensors)
    assert isinstance(src, TumReplaySource) and src.rate == 0.0
    si = build_sensor_intake(cfg.sensors, src.pose_history(), sources=[src])
    assert si.depth_mount is src.depth_mount and "replay" in cfg.sensors.describe()
