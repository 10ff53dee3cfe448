"""The simulated vehicle speaks PX4's MAVLink: raw pymavlink clients against it over UDP."""

from __future__ import annotations

import math
from contextlib import contextmanager

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl_tests import px4_protocol as px4
from sitl_tests.ground_truth import read_log
from sitl_tests.vehicle import SimVehicle, VehicleConfig
from sitl_tests.vehicle_testing import RawClient, wait_until

pytestmark = pytest.mark.timeout(90)

R = mavlink  # shorthand for enums


@contextmanager
def vehicle_and_client(tmp_path, **overrides):
    cfg = dict(mavlink_url="udpin:127.0.0.1:0", log_path=str(tmp_path / "truth.csv"),
               disarm_preflight_s=0.0)
    cfg.update(overrides)
    vehicle = SimVehicle(VehicleConfig(**cfg)).start()
    client = RawClient(vehicle.port)
    try:
        client.wait_msg("ATTITUDE")  # the vehicle has learned our address
        yield vehicle, client
    finally:
        client.close()
        vehicle.stop()


def hovering(tmp_path, **overrides):
    """A vehicle that starts armed in hold, 3 m up."""
    return vehicle_and_client(tmp_path, initial_position_ned_m=(0.0, 0.0, -3.0), start_armed=True,
                              **overrides)


def start_offboard(client: RawClient, send_one) -> None:
    client.stream(send_one, 20.0)
    wait_until(lambda: client.set_offboard().result == R.MAV_RESULT_ACCEPTED, 20.0,
               poll_s=0.2, what="offboard accepted")


def test_heartbeat_is_px4_quadrotor_with_custom_mode(tmp_path):
    with vehicle_and_client(tmp_path) as (vehicle, client):
        hb = client.wait_msg("HEARTBEAT")
        assert hb.type == R.MAV_TYPE_QUADROTOR
        assert hb.autopilot == R.MAV_AUTOPILOT_PX4
        assert hb.base_mode & R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert not hb.base_mode & R.MAV_MODE_FLAG_SAFETY_ARMED
        assert px4.decode_custom_mode(hb.custom_mode) == (px4.MainMode.AUTO, px4.AutoSubMode.LOITER)
        assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
        assert client.arm().result == R.MAV_RESULT_ACCEPTED
        since = client.mark()
        client.wait_msg("HEARTBEAT", lambda m: m.base_mode & R.MAV_MODE_FLAG_SAFETY_ARMED, since)


def test_custom_mode_encoding_matches_px4():
    assert px4.encode_custom_mode(px4.FlightMode.OFFBOARD) == 6 << 16
    assert px4.encode_custom_mode(px4.FlightMode.POSCTL) == 3 << 16
    assert px4.encode_custom_mode(px4.FlightMode.HOLD) == (4 << 16) | (3 << 24)
    assert px4.encode_custom_mode(px4.FlightMode.LAND) == (4 << 16) | (6 << 24)
    assert px4.encode_custom_mode(px4.FlightMode.TAKEOFF) == (4 << 16) | (2 << 24)


def test_command_acks_go_to_each_sender(tmp_path):
    with vehicle_and_client(tmp_path) as (vehicle, gcs):
        with RawClient(vehicle.port, sysid=200, compid=55) as other:
            other.wait_msg("HEARTBEAT")
            ack = other.command(R.MAV_CMD_REQUEST_MESSAGE, R.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            assert (ack.target_system, ack.target_component) == (200, 55)
            since = other.mark()
            ack = gcs.arm()
            assert ack.result == R.MAV_RESULT_ACCEPTED
            assert (ack.target_system, ack.target_component) == (245, 190)
            # The other client sees that ack too (one UDP port, every peer), addressed to gcs.
            seen = other.wait_msg("COMMAND_ACK", lambda a: a.command == R.MAV_CMD_COMPONENT_ARM_DISARM, since)
            assert not other.is_mine(seen)
            ack = other.command(R.MAV_CMD_DO_SET_SERVO, 1, 1500)
            assert ack.result == R.MAV_RESULT_UNSUPPORTED
            assert (ack.target_system, ack.target_component) == (200, 55)
            # A command for another system gets no ack from this vehicle.
            since = other.mark()
            other.send(lambda m: m.command_long_send(7, 1, R.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0))
            ack = other.command(R.MAV_CMD_REQUEST_MESSAGE, R.MAVLINK_MSG_ID_HOME_POSITION)
            assert all(a.command != R.MAV_CMD_COMPONENT_ARM_DISARM for a in other.messages("COMMAND_ACK", since))
            assert vehicle.armed


def test_connect_requests_are_answered(tmp_path):
    with vehicle_and_client(tmp_path) as (vehicle, c):
        since = c.mark()
        assert c.command(R.MAV_CMD_REQUEST_MESSAGE, R.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == 0
        av = c.wait_msg("AUTOPILOT_VERSION", since=since)
        for cap in (R.MAV_PROTOCOL_CAPABILITY_MAVLINK2, R.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
                    R.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED,
                    R.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE):
            assert av.capabilities & cap
        assert c.command(R.MAV_CMD_REQUEST_MESSAGE, R.MAVLINK_MSG_ID_HOME_POSITION).result == 0
        c.wait_msg("HOME_POSITION", since=since)
        assert c.command(R.MAV_CMD_REQUEST_MESSAGE, 397).result == R.MAV_RESULT_UNSUPPORTED
        # Message intervals: ODOMETRY off, then back to default.
        assert c.command(R.MAV_CMD_SET_MESSAGE_INTERVAL, R.MAVLINK_MSG_ID_ODOMETRY, -1).result == 0
        assert vehicle.streams.interval_s(R.MAVLINK_MSG_ID_ODOMETRY) is None
        assert c.command(R.MAV_CMD_SET_MESSAGE_INTERVAL, R.MAVLINK_MSG_ID_ODOMETRY, 0).result == 0
        since = c.mark()
        c.wait_msg("ODOMETRY", since=since)
        # COMMAND_INT is handled like COMMAND_LONG.
        since = c.mark()
        c.send(lambda m: m.command_int_send(1, 1, 0, R.MAV_CMD_REQUEST_MESSAGE, 0, 0,
                                            R.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0))
        c.wait_msg("COMMAND_ACK", lambda a: a.command == R.MAV_CMD_REQUEST_MESSAGE and a.result == 0, since)
        # PING and TIMESYNC.
        since = c.mark()
        c.send(lambda m: m.ping_send(123456, 42, 0, 0))
        pong = c.wait_msg("PING", lambda p: p.seq == 42, since)
        assert (pong.target_system, pong.target_component, pong.time_usec) == (245, 190, 123456)
        c.send(lambda m: m.timesync_send(0, 987654321))
        ts = c.wait_msg("TIMESYNC", lambda t: t.ts1 == 987654321, since)
        assert ts.tc1 > 0
        # Health and state messages MAVSDK reads.
        ss = c.wait_msg("SYS_STATUS")
        for bit in (R.MAV_SYS_STATUS_SENSOR_3D_GYRO, R.MAV_SYS_STATUS_SENSOR_3D_ACCEL,
                    R.MAV_SYS_STATUS_SENSOR_3D_MAG, R.MAV_SYS_STATUS_SENSOR_GPS, R.MAV_SYS_STATUS_PREARM_CHECK):
            assert ss.onboard_control_sensors_health & bit
        assert c.wait_msg("EXTENDED_SYS_STATE").landed_state == R.MAV_LANDED_STATE_ON_GROUND
        for kind in ("ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "ALTITUDE"):
            c.wait_msg(kind)
        odo = c.wait_msg("ODOMETRY")
        assert (odo.frame_id, odo.child_frame_id) == (R.MAV_FRAME_LOCAL_NED, R.MAV_FRAME_LOCAL_NED)
        assert odo.estimator_type == R.MAV_ESTIMATOR_TYPE_AUTOPILOT


def test_params_list_read_and_set_take_effect(tmp_path):
    with vehicle_and_client(tmp_path) as (vehicle, c):
        since = c.mark()
        c.send(lambda m: m.param_request_list_send(1, 1))
        n = len(vehicle.params)
        wait_until(lambda: len(c.messages("PARAM_VALUE", since)) >= n, what="all params")
        names = {p.param_id for p in c.messages("PARAM_VALUE", since)}
        assert "COM_OF_LOSS_T" in names and "SYS_HITL" in names
        since = c.mark()
        c.send(lambda m: m.param_set_send(1, 1, b"COM_OF_LOSS_T", 0.5, R.MAV_PARAM_TYPE_REAL32))
        pv = c.wait_msg("PARAM_VALUE", lambda p: p.param_id == "COM_OF_LOSS_T", since)
        assert pv.param_value == pytest.approx(0.5)
        assert vehicle.params.value("COM_OF_LOSS_T") == pytest.approx(0.5)
        c.send(lambda m: m.param_request_read_send(1, 1, b"SYS_HITL", -1))
        hitl = c.wait_msg("PARAM_VALUE", lambda p: p.param_id == "SYS_HITL", since)
        assert hitl.param_type == R.MAV_PARAM_TYPE_INT32


def test_offboard_is_refused_without_a_recent_setpoint(tmp_path):
    with hovering(tmp_path, offboard_loss_timeout_s=0.3) as (vehicle, c):
        ack = c.set_offboard()
        assert ack.result == R.MAV_RESULT_TEMPORARILY_REJECTED
        assert (ack.target_system, ack.target_component) == (245, 190)
        # A setpoint older than COM_OF_LOSS_T is no offboard signal.
        c.setpoint(px4.TYPEMASK_ACCEL_ONLY)
        wait_until(lambda: vehicle.counters().get("setpoints", 0) >= 1)
        arrival = vehicle.monitor.last_s()
        wait_until(lambda: vehicle.truth().t_s > arrival + 0.35, what="setpoint gone stale")
        assert c.set_offboard().result == R.MAV_RESULT_TEMPORARILY_REJECTED
        assert vehicle.truth().mode == "AUTO.LOITER"
        start_offboard(c, lambda: c.setpoint(px4.TYPEMASK_ACCEL_ONLY))
        since = c.mark()
        c.wait_msg("HEARTBEAT", lambda h: px4.decode_custom_mode(h.custom_mode)[0] == px4.MainMode.OFFBOARD, since)


def test_offboard_can_demand_a_stream_rather_than_one_setpoint(tmp_path):
    with hovering(tmp_path, offboard_min_setpoints=3) as (vehicle, c):
        c.setpoint(px4.TYPEMASK_ACCEL_ONLY)
        wait_until(lambda: vehicle.counters().get("setpoints", 0) >= 1)
        assert c.set_offboard().result == R.MAV_RESULT_TEMPORARILY_REJECTED
        start_offboard(c, lambda: c.setpoint(px4.TYPEMASK_ACCEL_ONLY))
        assert vehicle.counters()["setpoints"] >= 3


def test_acceleration_setpoint_is_kinematic_and_lagged(tmp_path):
    with hovering(tmp_path) as (vehicle, c):
        accel = (1.0, -0.5, 0.0)
        start_offboard(c, lambda: c.setpoint(px4.TYPEMASK_ACCEL_ONLY, acc=accel))
        wait_until(lambda: vehicle.truth().v_ned[0] > 2.0, what="speed up")
        c.stop_stream()
        log = read_log(vehicle.config.log_path)
        off = log["mode"] == "OFFBOARD"
        t = log["t_s"][off]
        ax, ay = log["aact_x_mps2"][off], log["aact_y_mps2"][off]
        # First-order lag, tau = 0.1 s: within a step or two of 1 - exp(-t / tau) after entry.
        tau = vehicle.config.dynamics.accel_time_constant_s
        k = np.searchsorted(t, t[0] + 3 * tau)
        assert ax[k] == pytest.approx(1.0 * (1 - math.exp(-(t[k] - t[0] + 0.004) / tau)), abs=0.05)
        assert ax[-1] == pytest.approx(1.0, abs=1e-3) and ay[-1] == pytest.approx(-0.5, abs=1e-3)
        # No gravity term: a zero down-acceleration setpoint holds altitude exactly.
        assert np.ptp(log["z_m"][off]) < 1e-6
        # The velocity is the integral of the actual acceleration.
        vx = log["vx_mps"][off]
        assert vx[-1] - vx[0] == pytest.approx(np.sum(ax[1:]) * vehicle.config.dynamics.dt_s, abs=1e-3)


def test_velocity_setpoint_is_tracked(tmp_path):
    with hovering(tmp_path) as (vehicle, c):
        start_offboard(c, lambda: c.setpoint(px4.TYPEMASK_VEL_ONLY, vel=(1.0, -0.5, -0.3)))
        wait_until(lambda: np.allclose(vehicle.truth().v_ned, (1.0, -0.5, -0.3), atol=0.02),
                   what="velocity reached")


def test_position_setpoint_is_reached_and_held(tmp_path):
    with hovering(tmp_path) as (vehicle, c):
        target = (1.5, 1.0, -2.0)
        start_offboard(c, lambda: c.setpoint(px4.TYPEMASK_POS_ONLY, pos=target))
        wait_until(lambda: np.allclose(vehicle.truth().p_ned, target, atol=0.03)
                   and np.linalg.norm(vehicle.truth().v_ned) < 0.05, 30.0, what="position reached")
        log = read_log(vehicle.config.log_path)
        acc = np.stack([log["acmd_x_mps2"], log["acmd_y_mps2"], log["acmd_z_mps2"]], axis=1)
        assert np.linalg.norm(acc, axis=1).max() <= vehicle.config.dynamics.accel_limit_mps2 + 1e-4  # CSV keeps 5 decimals


def test_body_ned_velocity_is_rotated_by_attitude(tmp_path):
    with hovering(tmp_path, initial_yaw_rad=math.pi / 2) as (vehicle, c):
        mask = px4.TYPEMASK_VEL_ONLY | px4.TYPEMASK_YAW
        start_offboard(c, lambda: c.setpoint(mask, vel=(1.0, 0.0, 0.0), frame=R.MAV_FRAME_BODY_NED))
        # Facing east, body-forward is east.
        wait_until(lambda: vehicle.truth().v_ned[1] > 0.97 and abs(vehicle.truth().v_ned[0]) < 0.05,
                   what="eastward velocity")


def test_offboard_loss_holds_within_timeout_and_brakes(tmp_path):
    with hovering(tmp_path, offboard_loss_timeout_s=0.5) as (vehicle, c):
        start_offboard(c, lambda: c.setpoint(px4.TYPEMASK_VEL_ONLY, vel=(2.0, 0.0, 0.0)))
        wait_until(lambda: vehicle.truth().v_ned[0] > 1.9, what="cruise")
        c.stop_stream()
        wait_until(lambda: vehicle.truth().mode == "AUTO.LOITER", what="hold")
        last = vehicle.monitor.last_s()  # no setpoint can still be in flight now
        wait_until(lambda: np.linalg.norm(vehicle.truth().v_ned) < 0.02, 20.0, what="stopped")
        log = read_log(vehicle.config.log_path)
        t_hold = log["t_s"][np.argmax((log["t_s"] > last) & (log["mode"] == "AUTO.LOITER"))]
        assert 0.5 <= t_hold - last <= 0.5 + 2 * vehicle.config.dynamics.dt_s
        # Once stopped it holds there.
        p_stop = vehicle.truth().p_ned
        t_stop = vehicle.truth().t_s
        wait_until(lambda: vehicle.truth().t_s > t_stop + 1.0, what="one more second")
        assert np.linalg.norm(vehicle.truth().p_ned - p_stop) < 0.05
        # Back in offboard only on request.
        assert vehicle.truth().mode == "AUTO.LOITER"


def test_force_bit_and_wrong_targets_are_ignored(tmp_path):
    with hovering(tmp_path) as (vehicle, c):
        force = px4.TYPEMASK_ACCEL_ONLY | px4.TYPEMASK_FORCE
        for label, send in (
            ("force", lambda: c.setpoint(force, acc=(3.0, 0, 0))),
            ("system", lambda: c.setpoint(px4.TYPEMASK_ACCEL_ONLY, acc=(3.0, 0, 0), target=(2, 1))),
            ("component", lambda: c.setpoint(px4.TYPEMASK_ACCEL_ONLY, acc=(3.0, 0, 0), target=(1, 191))),
            ("frame", lambda: c.setpoint(px4.TYPEMASK_ACCEL_ONLY, acc=(3.0, 0, 0), frame=R.MAV_FRAME_LOCAL_ENU)),
        ):
            before = vehicle.counters()
            c.stream(send, 20.0)
            key = {"force": "setpoint_force_not_supported", "system": "setpoint_wrong_target",
                   "component": "setpoint_wrong_target", "frame": "setpoint_frame_4_unsupported"}[label]
            wait_until(lambda: vehicle.counters().get(key, 0) >= before.get(key, 0) + 10, what=label)
            assert c.set_offboard().result == R.MAV_RESULT_TEMPORARILY_REJECTED, label
            c.stop_stream()
            assert vehicle.counters().get("setpoints", 0) == 0, label
        assert np.linalg.norm(vehicle.truth().v_ned) < 0.05
        # Broadcast targets (0, 0) are accepted, as PX4 does.
        start_offboard(c, lambda: c.setpoint(px4.TYPEMASK_ACCEL_ONLY, acc=(0.5, 0, 0), target=(0, 0)))


def test_force_bit_while_in_offboard_counts_as_stream_loss(tmp_path):
    with hovering(tmp_path) as (vehicle, c):
        start_offboard(c, lambda: c.setpoint(px4.TYPEMASK_ACCEL_ONLY, acc=(0.5, 0, 0)))
        c.stream(lambda: c.setpoint(px4.TYPEMASK_ACCEL_ONLY | px4.TYPEMASK_FORCE, acc=(5.0, 0, 0)))
        wait_until(lambda: vehicle.truth().mode == "AUTO.LOITER", what="hold after loss")
        c.stop_stream()
        assert vehicle.truth().a_cmd_ned[0] < 0.6


def test_attitude_target_is_flown_minimally(tmp_path):
    with hovering(tmp_path) as (vehicle, c):
        hover = vehicle.config.dynamics.hover_thrust
        q_level = [1.0, 0.0, 0.0, 0.0]
        start_offboard(c, lambda: c.send(lambda m: m.set_attitude_target_send(0, 1, 1, 0x07, q_level, 0, 0, 0, hover)))
        wait_until(lambda: vehicle.truth().t_s > 0, what="running")
        assert np.linalg.norm(vehicle.truth().a_cmd_ned) < 1e-6  # hover thrust, level: no acceleration
        c.stream(lambda: c.send(lambda m: m.set_attitude_target_send(0, 1, 1, 0x07, q_level, 0, 0, 0, 1.2 * hover)))
        wait_until(lambda: vehicle.truth().v_ned[2] < -0.5, what="climb")


def test_arming_rules_and_forced_disarm_in_air(tmp_path):
    with hovering(tmp_path) as (vehicle, c):
        ack = c.disarm()
        assert ack.result == R.MAV_RESULT_TEMPORARILY_REJECTED and vehicle.armed
        assert c.disarm(force=True).result == R.MAV_RESULT_ACCEPTED
        wait_until(lambda: vehicle.truth().landed, what="fell to the ground")
        assert vehicle.truth().p_ned[2] == 0.0 and not vehicle.armed


def test_takeoff_land_and_auto_disarm(tmp_path):
    with vehicle_and_client(tmp_path, takeoff_alt_m=1.0, disarm_land_s=0.5) as (vehicle, c):
        assert c.command(R.MAV_CMD_NAV_TAKEOFF).result == R.MAV_RESULT_TEMPORARILY_REJECTED  # disarmed
        assert c.arm().result == R.MAV_RESULT_ACCEPTED
        assert c.command(R.MAV_CMD_NAV_TAKEOFF).result == R.MAV_RESULT_ACCEPTED
        wait_until(lambda: vehicle.truth().mode == "AUTO.LOITER", what="takeoff complete")
        assert vehicle.truth().p_ned[2] == pytest.approx(-1.0, abs=0.1)
        since = c.mark()
        c.wait_msg("EXTENDED_SYS_STATE", lambda m: m.landed_state == R.MAV_LANDED_STATE_IN_AIR, since)
        assert c.command(R.MAV_CMD_NAV_LAND).result == R.MAV_RESULT_ACCEPTED
        wait_until(lambda: not vehicle.armed, what="landed and disarmed")
        assert vehicle.truth().landed


def test_ground_stops_descent_and_disarmed_vehicle_does_not_move(tmp_path):
    with vehicle_and_client(tmp_path) as (vehicle, c):
        c.stream(lambda: c.setpoint(px4.TYPEMASK_ACCEL_ONLY, acc=(2.0, 0.0, 2.0)))
        wait_until(lambda: vehicle.counters().get("setpoints", 0) > 5)
        assert c.set_offboard().result == R.MAV_RESULT_ACCEPTED  # allowed on the ground, disarmed
        t0 = vehicle.truth().t_s
        wait_until(lambda: vehicle.truth().t_s > t0 + 0.5)
        assert np.all(vehicle.truth().p_ned == 0.0)  # disarmed: no motion
        assert c.arm().result == R.MAV_RESULT_ACCEPTED
        t0 = vehicle.truth().t_s
        wait_until(lambda: vehicle.truth().t_s > t0 + 0.5)
        assert np.all(vehicle.truth().p_ned == 0.0)  # pushing down into the ground: no motion
        c.stop_stream()


def test_clearance_is_logged_against_a_scene(tmp_path):
    class Wall:
        """A wall at x = 2 m (free space is x < 2)."""

        def signed_distance(self, points_ned):
            return 2.0 - np.asarray(points_ned)[:, 0]

    with hovering(tmp_path, scene=Wall(), vehicle_radius_m=0.25) as (vehicle, c):
        start_offboard(c, lambda: c.setpoint(px4.TYPEMASK_VEL_ONLY, vel=(1.0, 0.0, 0.0)))
        wait_until(lambda: vehicle.truth().p_ned[0] > 2.0, what="through the wall")
        c.stop_stream()
        log = read_log(vehicle.config.log_path)
        assert np.allclose(log["clearance_m"], 2.0 - log["x_m"] - 0.25, atol=1e-6)
        assert np.allclose(log["min_clearance_m"], np.minimum.accumulate(log["clearance_m"]), atol=1e-6)
        assert (log["clearance_m"] < 0).any()
        assert vehicle.clearance.collision_ticks > 0


def test_global_int_setpoint_is_projected_and_flown(tmp_path):
    from sitl_tests.px4_telemetry import ned_to_global

    with hovering(tmp_path) as (vehicle, c):
        target = (2.0, -1.0, -4.0)
        lat, lon, _ = ned_to_global(target)
        mask = px4.TYPEMASK_VELOCITY | px4.TYPEMASK_ACCELERATION | px4.TYPEMASK_YAW_RATE

        def send():
            c.send(lambda m: m.set_position_target_global_int_send(
                0, 1, 1, R.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mask, int(round(lat * 1e7)),
                int(round(lon * 1e7)), 4.0, 0, 0, 0, 0, 0, 0, 0, 0))

        start_offboard(c, send)
        wait_until(lambda: np.allclose(vehicle.truth().p_ned, target, atol=0.05), 30.0,
                   what="global target reached")


def test_position_mode_flies_manual_control_sticks_and_holds_on_loss(tmp_path):
    with hovering(tmp_path) as (vehicle, c):
        # No sticks yet: POSCTL is not available.
        assert c.set_mode(px4.MainMode.POSCTL).result == R.MAV_RESULT_TEMPORARILY_REJECTED
        c.stream(lambda: c.send(lambda m: m.manual_control_send(1, 200, 0, 500, 0, 0)), 20.0)
        wait_until(lambda: c.set_mode(px4.MainMode.POSCTL).result == R.MAV_RESULT_ACCEPTED,
                   poll_s=0.2, what="POSCTL accepted")
        # Forward stick 20 % of MPC_VEL_MANUAL (10 m/s): 2 m/s north, altitude held.
        wait_until(lambda: abs(vehicle.truth().v_ned[0] - 2.0) < 0.02, what="2 m/s forward")
        assert abs(vehicle.truth().p_ned[2] + 3.0) < 0.05
        c.stop_stream()
        wait_until(lambda: vehicle.truth().mode == "AUTO.LOITER", what="hold on manual loss")
        wait_until(lambda: np.linalg.norm(vehicle.truth().v_ned) < 0.02, what="braked")


def test_offboard_loss_reports_critical_until_the_user_picks_a_mode(tmp_path):
    with hovering(tmp_path, offboard_loss_timeout_s=0.3) as (vehicle, c):
        start_offboard(c, lambda: c.setpoint(px4.TYPEMASK_VEL_ONLY))
        c.stop_stream()
        since = c.mark()
        c.wait_msg("HEARTBEAT", lambda h: h.system_status == R.MAV_STATE_CRITICAL, since)
        assert c.set_mode(px4.MainMode.AUTO, px4.AutoSubMode.LOITER).result == R.MAV_RESULT_ACCEPTED
        since = c.mark()
        c.wait_msg("HEARTBEAT", lambda h: h.system_status == R.MAV_STATE_ACTIVE, since)


def test_reposition_flies_to_the_global_target_in_hold(tmp_path):
    from sitl_tests.px4_telemetry import HOME_ALT_AMSL_M, ned_to_global

    with hovering(tmp_path) as (vehicle, c):
        lat, lon, _ = ned_to_global((2.0, -1.0, 0.0))
        since = c.mark()
        c.send(lambda m: m.command_int_send(1, 1, R.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, R.MAV_CMD_DO_REPOSITION,
                                            0, 0, -1, 1, 0, math.nan, int(round(lat * 1e7)),
                                            int(round(lon * 1e7)), 2.0))
        ack = c.wait_msg("COMMAND_ACK", lambda a: a.command == R.MAV_CMD_DO_REPOSITION, since)
        assert ack.result == R.MAV_RESULT_ACCEPTED
        wait_until(lambda: np.allclose(vehicle.truth().p_ned, (2.0, -1.0, -2.0), atol=0.05), 30.0,
                   what="reposition target")
        # COMMAND_LONG form: degrees (float32, ~0.4 m resolution) and AMSL altitude.
        ack = c.command(R.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.nan, lat, lon, HOME_ALT_AMSL_M + 3.0)
        assert ack.result == R.MAV_RESULT_ACCEPTED
        wait_until(lambda: abs(vehicle.truth().p_ned[2] + 3.0) < 0.05, 30.0, what="new altitude")
        assert vehicle.truth().mode == "AUTO.LOITER"


def test_return_to_launch_climbs_flies_home_and_lands(tmp_path):
    from sitl_tests.px4_telemetry import HOME_ALT_AMSL_M, ned_to_global

    with vehicle_and_client(tmp_path, initial_position_ned_m=(0.0, 0.0, -2.0), start_armed=True,
                            disarm_land_s=0.5) as (vehicle, c):
        lat, lon, _ = ned_to_global((2.0, 1.0, 0.0))  # home is below the start point
        since = c.mark()
        c.send(lambda m: m.command_int_send(1, 1, R.MAV_FRAME_GLOBAL_INT, R.MAV_CMD_DO_REPOSITION, 0, 0,
                                            -1, 1, 0, math.nan, int(round(lat * 1e7)),
                                            int(round(lon * 1e7)), HOME_ALT_AMSL_M + 2.0))
        c.wait_msg("COMMAND_ACK", lambda a: a.command == R.MAV_CMD_DO_REPOSITION and a.result == 0, since)
        wait_until(lambda: np.allclose(vehicle.truth().p_ned, (2.0, 1.0, -2.0), atol=0.05), 30.0,
                   what="away from home")
        vehicle.params.set("RTL_RETURN_ALT", 2.5)
        vehicle.params.set("MPC_LAND_SPEED", 1.5)
        assert c.command(R.MAV_CMD_NAV_RETURN_TO_LAUNCH).result == R.MAV_RESULT_ACCEPTED
        wait_until(lambda: not vehicle.armed, 40.0, what="landed at home and disarmed")
        log = read_log(vehicle.config.log_path)
        rtl = log["mode"] == "AUTO.RTL"
        assert log["z_m"][rtl].min() == pytest.approx(-2.5, abs=0.1)
        assert np.allclose(vehicle.truth().p_ned, (0.0, 0.0, 0.0), atol=0.1)


@pytest.mark.parametrize("body_velocity", [False, True])
def test_odometry_velocity_frame_follows_child_frame_id(tmp_path, body_velocity):
    with hovering(tmp_path, initial_yaw_rad=math.pi / 2, odometry_body_velocity=body_velocity) as (vehicle, c):
        start_offboard(c, lambda: c.setpoint(px4.TYPEMASK_VEL_ONLY | px4.TYPEMASK_YAW, vel=(1.0, 0.0, 0.0)))
        wait_until(lambda: abs(vehicle.truth().v_ned[0] - 1.0) < 0.01 and abs(vehicle.truth().a_act_ned[0]) < 1e-3)
        since = c.mark()
        odo = c.wait_msg("ODOMETRY", since=since)
        if body_velocity:
            # Facing east while flying north: north is body-left (-y).
            assert odo.child_frame_id == R.MAV_FRAME_BODY_FRD
            assert (odo.vx, odo.vy) == (pytest.approx(0.0, abs=0.02), pytest.approx(-1.0, abs=0.02))
        else:
            assert odo.child_frame_id == R.MAV_FRAME_LOCAL_NED
            assert (odo.vx, odo.vy) == (pytest.approx(1.0, abs=0.02), pytest.approx(0.0, abs=0.02))
