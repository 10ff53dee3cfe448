"""End to end: the simulator's sensor server over TCP -> DepthStreamSource -> SensorIntake -> keyframes whose
pose is the pose the images were rendered at and whose images are the rig's. Once with a scripted flight
and pose history, once with the simulated vehicle, its true pose and its own ODOMETRY over MAVLink.
Every wait is for a condition with a generous timeout; nothing asserts on speed."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.sensors.pose_history import PoseHistory
from companion.sensors.intake import IntakeConfig, SensorIntake
from companion.sensors.sources import DepthStreamSource
from mapping.keyframes import KeyframeConfig, rotation_angle_deg
from sitl_tests import px4_protocol as px4
from sitl_tests.flights import mount_of, quat_from_euler_wxyz, survey_rig
from sitl_tests.scenes import load_scene
from sitl_tests.sensor_server import ScriptedPoses, SensorServer, SensorServerConfig
from sitl_tests.vehicle import VehicleConfig
from sitl_tests.vehicle_pose import PosedSimVehicle
from sitl_tests.vehicle_testing import RawClient

pytestmark = pytest.mark.timeout(180)

EVERY_FRAME = KeyframeConfig(translation_m=1e-6, rotation_deg=1e-6, interval_s=1e-6, min_interval_s=0.0)


def flight(t):
    """Constant velocity and yaw rate in the room: exact under linear + spherical interpolation."""
    p = np.array([-1.0, -0.5, -1.4]) + np.outer(t, [0.8, 0.4, -0.1])
    q = quat_from_euler_wxyz(np.zeros_like(t), np.full_like(t, math.radians(-5.0)), 0.2 + 0.6 * t)
    return p, q


async def _collect(intake: SensorIntake, source: DepthStreamSource, n: int) -> list:
    kfs = []
    async for kf in intake.keyframes([source]):
        kfs.append(kf)
        if len(kfs) == n:
            break
    return kfs


@pytest.mark.parametrize("depth_kind", ["depth32f_m", "depth16_mm"])
def test_scripted_flight_keyframes_carry_the_rendered_pose_and_images(depth_kind):
    scene = load_scene("room")
    rig = survey_rig(scene, noise_std_m=0.0)
    frame_t = 10.0 + 0.1 * np.arange(8)  # vehicle clock, s
    p_frames, q_frames = flight(frame_t)
    odo_t = np.arange(9.5, 11.5, 0.02)  # 50 Hz odometry around the frames
    p_odo, q_odo = flight(odo_t)
    poses = PoseHistory(capacity=len(odo_t))
    for t, p, q in zip(odo_t, p_odo, q_odo):
        poses.add(t, p, q)

    async def main():
        server = SensorServer(rig, ScriptedPoses(frame_t, p_frames, q_frames),
                              SensorServerConfig(rate_hz=20.0, depth_kind=depth_kind))
        port = await server.start()
        try:
            source = DepthStreamSource("127.0.0.1", port, reconnect_s=0.05)
            intake = SensorIntake(mount_of(rig.rgb), mount_of(rig.tof), poses, None,
                                  IntakeConfig(keyframes=EVERY_FRAME, frame_wait_s=0.5))
            kfs = await _collect(intake, source, 7)  # the last frame waits for a newer RGB frame
            return kfs, intake.counters(), source.counters()
        finally:
            await server.close()

    kfs, counters, src = asyncio.run(asyncio.wait_for(main(), 120))
    for kf, t, p, q in zip(kfs, frame_t, p_frames, q_frames):
        assert kf.t_s == pytest.approx(t, abs=1e-6)
        assert np.linalg.norm(kf.p_ned - p) < 1e-6 and rotation_angle_deg(kf.q_body_to_ned_wxyz, q) < 1e-3
        rgb, depth = rig.render_rgb(p, q), rig.render_depth(p, q)
        np.testing.assert_array_equal(kf.rgb, rgb)
        if depth_kind == "depth32f_m":
            np.testing.assert_array_equal(kf.depth_m, depth)
        else:
            np.testing.assert_allclose(kf.depth_m, depth, atol=0.5e-3 + 1e-6)
        assert kf.depth_mount.intrinsics.width == 224 and kf.rgb_mount.intrinsics.width == 320
        np.testing.assert_array_equal(kf.depth_mount.R_body_to_cam, rig.tof.R_body_to_cam)
    assert counters["selected"] == 7 and counters["dropped"]["unpaired"] == 0
    assert src["decode_errors"] == 0 and src["drops"] == 0 and src["frames_depth"] >= 7


def test_simulated_vehicle_images_match_its_odometry_through_the_intake():
    """The vehicle flies a velocity + yaw-rate setpoint; the server renders at its true pose; the intake
    times the frames against the ODOMETRY the vehicle sends over MAVLink (same clock, time_usec)."""
    scene = load_scene("room")
    rig = survey_rig(scene, noise_std_m=0.0)
    vehicle = PosedSimVehicle(VehicleConfig(mavlink_url="udpin:127.0.0.1:0", initial_position_ned_m=(-1.0, 0.0, -1.5),
                                            start_armed=True, disarm_preflight_s=0.0)).start()
    client = RawClient(vehicle.port)
    try:
        client.wait_msg("ODOMETRY")
        vel = px4.TYPEMASK_POSITION | px4.TYPEMASK_ACCELERATION | px4.TYPEMASK_YAW  # velocity + yaw rate
        client.stream(lambda: client.setpoint(vel, vel=(0.6, 0.3, 0.0), yaw_rate=0.5), 20.0)
        ack = client.set_offboard()
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED
        poses = PoseHistory(capacity=2000)

        async def main():
            server = SensorServer(rig, vehicle.true_pose, SensorServerConfig(rate_hz=10.0))
            port = await server.start()
            seen = 0

            async def feed_odometry():
                nonlocal seen
                while True:
                    msgs = client.messages("ODOMETRY", seen)
                    seen += len(msgs)
                    for m in msgs:
                        poses.add_odometry(m)
                    await asyncio.sleep(0.005)

            feeder = asyncio.create_task(feed_odometry())
            try:
                source = DepthStreamSource("127.0.0.1", port, reconnect_s=0.05)
                intake = SensorIntake(mount_of(rig.rgb), mount_of(rig.tof), poses, None,
                                      IntakeConfig(keyframes=EVERY_FRAME, frame_wait_s=1.0))
                kfs = await _collect(intake, source, 6)
                return kfs, {t_us: (p, q) for t_us, p, q in server.rendered}, intake.counters()
            finally:
                feeder.cancel()
                await server.close()

        kfs, rendered, counters = asyncio.run(asyncio.wait_for(main(), 150))
    finally:
        client.stop_stream()
        client.close()
        vehicle.stop()
    moved = np.linalg.norm(kfs[-1].p_ned - kfs[0].p_ned)
    assert moved > 0.05  # the vehicle flew while the frames were taken
    for kf in kfs:
        p_true, q_true = rendered[round(kf.t_s * 1e6)]
        # ODOMETRY at 50 Hz, interpolated: off by the curvature of 20 ms of flight at most.
        assert np.linalg.norm(kf.p_ned - p_true) < 0.005
        assert rotation_angle_deg(kf.q_body_to_ned_wxyz, q_true) < 0.5
        np.testing.assert_array_equal(kf.rgb, rig.render_rgb(p_true, q_true))
    assert counters["no_pose"] == 0
