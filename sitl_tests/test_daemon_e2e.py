"""End to end through real sockets: GCS client -> daemon -> simulated vehicle, judged on ground truth."""

from __future__ import annotations

import asyncio
import hashlib
import socket
import threading
import time
from contextlib import contextmanager

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.config import config_from_dict
from companion.daemon import Daemon
from companion.perception.map_source import load_map
from companion.control.setpoints import ACCEL_ONLY_MASK
from sitl_tests.ground_truth import read_log
from sitl_tests.vehicle import SimVehicle, VehicleConfig
from sitl_tests.vehicle_testing import RawClient, wait_until

pytestmark = pytest.mark.timeout(120)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def daemon_running(cfg, start_map):
    daemon = Daemon(cfg, start_map)
    loop = asyncio.new_event_loop()
    stop = asyncio.Event()
    errors = []

    def runner():
        asyncio.set_event_loop(loop)
        try:
            loop.run_until_complete(daemon.run(stop))
        except Exception as exc:  # surfaced by the test below
            errors.append(exc)

    thread = threading.Thread(target=runner, daemon=True)
    thread.start()
    try:
        yield daemon
    finally:
        loop.call_soon_threadsafe(stop.set)
        thread.join(10)
        assert not errors, errors
        assert not thread.is_alive()


@contextmanager
def loopback(tmp_path, scene="wall", gcs_signing=None, client_key=None, vehicle_params=None, **daemon_overrides):
    """Simulated vehicle + daemon + a RawClient on the daemon's GCS port. gcs_signing: the GCS
    endpoint's `signing` section; client_key: the client signs (and checks signatures) with it;
    vehicle_params: PX4 parameter values the vehicle has before the daemon starts."""
    vehicle = SimVehicle(VehicleConfig(
        mavlink_url="udpin:127.0.0.1:0", log_path=str(tmp_path / "truth.csv"), scene_name=scene,
        initial_position_ned_m=(0.0, 0.0, -1.5), start_armed=True, disarm_preflight_s=0.0,
    )).start()
    for name, value in (vehicle_params or {}).items():
        vehicle.params.set(name, value)
    gcs_port = _free_udp_port()
    cfg = config_from_dict({
        "vehicle": {"url": f"udpout:127.0.0.1:{vehicle.port}"},
        "ground_stations": [{"name": "gcs", "url": f"udpin:127.0.0.1:{gcs_port}",
                             **({"signing": gcs_signing} if gcs_signing else {})}],
        "map": {"source": "scene", "scene": scene},
        **daemon_overrides,
    })
    with daemon_running(cfg, load_map("scene", scene=scene)) as daemon:
        wait_until(lambda: daemon.links_up, timeout_s=30)
        client = RawClient(gcs_port, signing_key=client_key, link_id=3)
        try:
            client.wait_msg("ATTITUDE", timeout_s=30)  # relayed from the vehicle through the daemon
            yield vehicle, daemon, client
        finally:
            client.stop_stream()
            client.close()
            vehicle.stop()


def _offboard_with(client, daemon, acc):
    client.stream(lambda: client.setpoint(ACCEL_ONLY_MASK, acc=acc), rate_hz=20)
    wait_until(lambda: daemon.counters.setpoints_filtered > 2, timeout_s=20)  # PX4 wants a recent setpoint
    ack = client.set_offboard()
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED, ack


def test_pilot_pushing_at_a_wall_never_collides_on_ground_truth(tmp_path):
    with loopback(tmp_path) as (vehicle, daemon, client):
        _offboard_with(client, daemon, (3.0, 0.0, 0.0))  # full push north, at the wall 3 m ahead
        wait_until(lambda: vehicle.truth().t_s > 0 and daemon.counters.setpoints_modified > 20, timeout_s=30)
        t_end = vehicle.truth().t_s + 4.0
        wait_until(lambda: vehicle.truth().t_s >= t_end, timeout_s=60)
        assert daemon.counters.setpoints_filtered > 50
    log = read_log(tmp_path / "truth.csv")
    assert np.nanmin(log["clearance_m"]) >= 0.0  # no collision on any physics tick
    assert log["x_m"].max() > 2.0  # and the pilot did get close (wall face at 3 m): not stopped far away


def test_far_from_obstacles_the_vehicle_gets_the_setpoint_field_for_field(tmp_path):
    with loopback(tmp_path) as (vehicle, daemon, client):
        _offboard_with(client, daemon, (0.0, 0.25, -0.125))
        wait_until(lambda: vehicle.setpoint is not None and vehicle.setpoint.accel_ned[1] != 0.0, timeout_s=30)
        sp = vehicle.setpoint
        assert tuple(sp.accel_ned) == (0.0, 0.25, -0.125)


def test_arming_and_mode_commands_pass_and_acks_come_back_through_the_daemon(tmp_path):
    with loopback(tmp_path) as (vehicle, daemon, client):
        ack = client.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 3)  # AUTO.LOITER
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED
        hb = client.wait_msg("HEARTBEAT", lambda m: m.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER, timeout_s=10)
        assert hb.get_srcComponent() == 191


def test_refused_commands_are_denied_and_never_reach_the_vehicle(tmp_path):
    with loopback(tmp_path) as (vehicle, daemon, client):
        before = vehicle.counters().get("command_192", 0)
        ack = client.command(mavlink.MAV_CMD_DO_REPOSITION, -1, 0, 0, 0, 0, 0, 0, target=(1, 1))
        assert ack.result == mavlink.MAV_RESULT_DENIED
        assert daemon.counters.refused.get("reposition_command") == 1
        assert vehicle.counters().get("command_192", 0) == before
        # The ack comes from the component the command was for (a GCS ignores one from elsewhere);
        # a command to every component (0) is answered by the autopilot; the STATUSTEXT from 191.
        assert (ack.get_srcSystem(), ack.get_srcComponent()) == (1, 1)
        ack = client.command(mavlink.MAV_CMD_DO_REPOSITION, -1, 0, 0, 0, 0, 0, 0, target=(1, 0))
        assert ack.result == mavlink.MAV_RESULT_DENIED and (ack.get_srcSystem(), ack.get_srcComponent()) == (1, 1)
        ack = client.command(mavlink.MAV_CMD_MISSION_START, 0, 0, target=(1, 100))
        assert ack.result == mavlink.MAV_RESULT_DENIED and (ack.get_srcSystem(), ack.get_srcComponent()) == (1, 100)
        text = client.wait_msg("STATUSTEXT", lambda m: m.text.startswith("SafeSplat refused reposition"))
        assert text.get_srcComponent() == 191
        assert vehicle.counters().get("command_192", 0) == before


VEL_ONLY_MASK = 0b1101_1100_0111  # velocity used; position, acceleration, yaw ignored


def test_velocity_setpoints_are_turned_into_filtered_acceleration_setpoints(tmp_path):
    with loopback(tmp_path) as (vehicle, daemon, client):
        client.stream(lambda: client.setpoint(VEL_ONLY_MASK, vel=(3.0, 0.0, 0.0)), rate_hz=20)
        wait_until(lambda: daemon.counters.setpoints_filtered > 2, timeout_s=20)
        assert client.set_offboard().result == mavlink.MAV_RESULT_ACCEPTED
        t_end = vehicle.truth().t_s + 4.0
        wait_until(lambda: vehicle.truth().t_s >= t_end, timeout_s=60)
        sp = vehicle.setpoint
        assert all(np.isnan(sp.velocity_ned)) and all(np.isfinite(sp.accel_ned))  # never the raw velocity
    log = read_log(tmp_path / "truth.csv")
    assert np.nanmin(log["clearance_m"]) >= 0.0
    assert log["x_m"].max() > 2.0


def test_setpoints_at_two_hz_cannot_carry_the_vehicle_into_the_wall(tmp_path):
    # The GCS sends one setpoint every 0.5 s (within the 0.6 s timeout); the safety tick re-filters
    # the held demand against the newest state at 50 Hz in between.
    with loopback(tmp_path, control={"setpoint_timeout_s": 0.6}) as (vehicle, daemon, client):
        client.stream(lambda: client.setpoint(ACCEL_ONLY_MASK, acc=(3.0, 0.0, 0.0)), rate_hz=2)
        wait_until(lambda: daemon.counters.setpoints_filtered >= 1, timeout_s=20)
        assert client.set_offboard().result == mavlink.MAV_RESULT_ACCEPTED
        t_end = vehicle.truth().t_s + 5.0
        wait_until(lambda: vehicle.truth().t_s >= t_end, timeout_s=60)
        assert daemon.counters.commands_sent > 5 * daemon.counters.setpoints_filtered
    log = read_log(tmp_path / "truth.csv")
    assert np.nanmin(log["clearance_m"]) >= 0.0
    assert log["x_m"].max() > 2.0


def test_gcs_silence_brakes_to_hover_then_hands_over_to_px4_failsafe(tmp_path):
    with loopback(tmp_path, control={"brake_hover_s": 1.0}) as (vehicle, daemon, client):
        _offboard_with(client, daemon, (1.0, 0.0, 0.0))
        wait_until(lambda: vehicle.truth().v_ned[0] > 0.3, timeout_s=30)
        since = client.mark()
        client.stop_stream()
        braking = client.wait_msg("STATUSTEXT", lambda m: m.text.startswith("SafeSplat braking"), since, 20)
        idle = client.wait_msg("STATUSTEXT", lambda m: m.text.startswith("SafeSplat idle"), since, 20)
        assert braking and idle
        # The daemon went silent; PX4's offboard-loss failsafe leaves OFFBOARD for hold.
        wait_until(lambda: vehicle.truth().mode != "OFFBOARD", timeout_s=20)
        assert abs(vehicle.truth().v_ned[0]) < 0.3  # it had braked to (near) hover


def test_tlog_records_the_traffic_in_the_format_pymavlink_reads(tmp_path):
    from pymavlink import mavutil

    tlog = tmp_path / "flight.tlog"
    with loopback(tmp_path, telemetry={"tlog_path": str(tlog)}) as (vehicle, daemon, client):
        _offboard_with(client, daemon, (0.0, 0.2, 0.0))
        wait_until(lambda: daemon.counters.commands_sent > 20, timeout_s=20)
    reader = mavutil.mavlink_connection(str(tlog))
    seen = {}
    while (m := reader.recv_match()) is not None:
        seen.setdefault((m.get_type(), m.get_srcComponent()), 0)
        seen[(m.get_type(), m.get_srcComponent())] += 1
    assert seen.get(("ODOMETRY", 1), 0) > 10  # the vehicle's telemetry
    assert seen.get(("SET_POSITION_TARGET_LOCAL_NED", 191), 0) > 10  # the daemon's filtered setpoints
    assert seen.get(("HEARTBEAT", 191), 0) >= 1


PASSPHRASE = "a loopback passphrase, only for this test"


def test_a_signed_gcs_flies_and_an_unsigned_injector_never_reaches_the_vehicle(tmp_path):
    key = hashlib.sha256(PASSPHRASE.encode()).digest()  # what QGroundControl / MAVProxy derive
    ts_path = tmp_path / "signing-timestamp"
    with loopback(tmp_path, gcs_signing={"passphrase": PASSPHRASE}, client_key=key,
                  companion={"signing_timestamp_path": str(ts_path)}) as (vehicle, daemon, client):
        # The vehicle link is unsigned; the client accepts only correctly signed frames, so the
        # telemetry it got (ATTITUDE, waited for by the harness) was signed by the daemon for this link.
        hb = client.wait_msg("HEARTBEAT", lambda m: m.get_srcComponent() == 191, timeout_s=10)
        assert hb.get_signed() and hb.get_link_id() == 200 and client.refused == 0
        assert int(ts_path.read_text()) > 0  # the signing clock reserved its timestamps
        gcs = daemon.signing["gcs"].counters

        with RawClient(_gcs_port(daemon), sysid=66, compid=190) as injector:
            injector.stream(lambda: injector.setpoint(ACCEL_ONLY_MASK, acc=(3.0, 0.0, 0.0)), rate_hz=20)
            _offboard_with(client, daemon, (0.0, 0.25, -0.125))  # signed setpoints and a signed mode command
            land_before = vehicle.counters().get("command_21", 0)
            for _ in range(5):
                injector.send(lambda m: m.command_long_send(1, 1, mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0))
            wait_until(lambda: gcs.unsigned_rejected > 40, timeout_s=20, what="injected frames refused")
            t_end = vehicle.truth().t_s + 2.0
            while vehicle.truth().t_s < t_end:  # the vehicle only ever gets the signed pilot's setpoint
                sp = vehicle.setpoint
                assert sp is None or sp.accel_ned[0] == 0.0, sp
                time.sleep(0.05)
            assert tuple(vehicle.setpoint.accel_ned) == (0.0, 0.25, -0.125)
            assert vehicle.counters().get("command_21", 0) == land_before
            assert not daemon.relay.table.carries_system("gcs", 66)

            # A signed frame captured on the link and sent again is a replay.
            replays = gcs.replays
            raw = client.mav.set_position_target_local_ned_encode(
                0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, ACCEL_ONLY_MASK, 0, 0, 0, 0, 0, 0, 3.0, 0, 0, 0, 0).pack(client.mav)
            with client._send_lock:
                client.link.write(raw)
            injector.link.write(raw)
            wait_until(lambda: gcs.replays > replays, timeout_s=10, what="replay refused")

            # A refused command is answered DENIED, signed, by the component it was addressed to.
            ack = client.command(mavlink.MAV_CMD_DO_REPOSITION, -1, 0, 0, 0, 0, 0, 0, target=(1, 1))
            assert ack.result == mavlink.MAV_RESULT_DENIED and ack.get_signed()
            assert (ack.get_srcSystem(), ack.get_srcComponent()) == (1, 1)
        assert gcs.signature_errors == 0 and client.refused == 0
        assert daemon.relay.counters.intercept_errors == 0
    log = read_log(tmp_path / "truth.csv")
    assert np.abs(log["x_m"]).max() < 0.1  # the injector's 3 m/s^2 north never moved it
    assert log["y_m"].max() > 0.1  # the signed pilot's east push did


def _gcs_port(daemon) -> int:
    return daemon.relay.endpoints["gcs"].local_address[1]


REFUSED_ROWS = {
    "manual_control": (lambda m: m.manual_control_send(1, 500, 0, 500, 0, 0), "manual_control"),
    "attitude_target": (lambda m: m.set_attitude_target_send(0, 1, 1, 0, [1, 0, 0, 0], 0, 0, 0, 0.6), "setpoints"),
    "rc_override": (lambda m: m.rc_channels_override_send(1, 1, *([1600] * 8)), "ignored_rc_channels_override"),
    # converted by default, but never with a terrain-relative altitude (the daemon knows no terrain)
    "global_setpoint": (lambda m: m.set_position_target_global_int_send(
        0, 1, 1, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, 3135, 0, 0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0), "setpoints"),
    "autonomous_command": (lambda m: m.command_long_send(1, 1, mavlink.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0,
                                                         0), "command_300"),
    "mode_autonomous": (lambda m: m.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 4, 4, 0, 0, 0, 0),
                        "command_176"),
}


def test_every_refused_row_of_the_policy_table_never_reaches_the_vehicle(tmp_path):
    with loopback(tmp_path) as (vehicle, daemon, client):
        for kind, (send, vehicle_counter) in REFUSED_ROWS.items():
            before = vehicle.counters().get(vehicle_counter, 0)
            for _ in range(5):
                client.send(send)
            wait_until(lambda kind=kind: daemon.counters.refused.get(kind, 0) >= 5, timeout_s=20, what=kind)
            # A command the daemon passes, sent after: once its ack is back, the refused ones would have
            # arrived too if they had been forwarded.
            assert client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION).result == 0
            assert vehicle.counters().get(vehicle_counter, 0) == before, kind
        land = client.command(mavlink.MAV_CMD_NAV_LAND)  # PX4's own land passes
        assert land.result == mavlink.MAV_RESULT_ACCEPTED


def test_a_qgc_like_client_cannot_write_a_protected_parameter_and_hears_it_failed(tmp_path):
    """PARAM_SET of COM_OF_LOSS_T (the offboard-loss failsafe the daemon relies on) never reaches the vehicle;
    the client hears the unchanged value, as the parameter protocol reports a failed write, and a parameter
    that is not protected is written as usual."""
    with loopback(tmp_path) as (vehicle, daemon, client):
        mark = client.mark()
        client.send(lambda m: m.param_set_send(1, 1, b"COM_OF_LOSS_T", 60.0, mavlink.MAV_PARAM_TYPE_REAL32))
        answer = client.wait_msg("PARAM_VALUE", lambda m: m.param_id == "COM_OF_LOSS_T", since=mark, timeout_s=10)
        assert answer.param_value == pytest.approx(1.0)  # unchanged
        assert vehicle.params.value("COM_OF_LOSS_T") == pytest.approx(1.0)
        assert daemon.counters.refused.get("protected_parameter") == 1
        client.send(lambda m: m.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 1.5, mavlink.MAV_PARAM_TYPE_REAL32))
        written = client.wait_msg("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT", since=mark, timeout_s=10)
        assert written.param_value == pytest.approx(1.5) and vehicle.params.value("MIS_TAKEOFF_ALT") == pytest.approx(1.5)


POS_ONLY_MASK = 0b1101_1111_1000  # position used; velocity, acceleration, yaw ignored


def test_a_global_position_setpoint_flies_to_the_place_it_names_through_the_filter(tmp_path):
    from sitl_tests.px4_telemetry import ned_to_global

    target = np.array([0.0, 1.0, -1.5])  # 1 m east of the start, same height
    lat, lon, alt = ned_to_global(target)
    with loopback(tmp_path) as (vehicle, daemon, client):
        # the daemon asked the vehicle for its origin and home
        wait_until(lambda: daemon.global_ref.origin is not None and daemon.global_ref.home_down_m is not None,
                   timeout_s=20, what="GPS_GLOBAL_ORIGIN and HOME_POSITION")
        client.stream(lambda: client.send(lambda m: m.set_position_target_global_int_send(
            0, 1, 1, mavlink.MAV_FRAME_GLOBAL_INT, POS_ONLY_MASK, round(lat * 1e7), round(lon * 1e7), alt,
            0, 0, 0, 0, 0, 0, 0, 0)), rate_hz=10)
        wait_until(lambda: daemon.counters.setpoints_filtered > 2, timeout_s=20)
        assert client.set_offboard().result == mavlink.MAV_RESULT_ACCEPTED
        wait_until(lambda: np.linalg.norm(vehicle.truth().p_ned - target) < 0.05
                   and np.linalg.norm(vehicle.truth().v_ned) < 0.05, timeout_s=60, what="arrival")
        sp = vehicle.setpoint
        assert all(np.isnan(sp.position_ned)) and all(np.isnan(sp.velocity_ned))  # only filtered accelerations
        assert daemon.counters.refused.get("global_setpoint", 0) == 0
    log = read_log(tmp_path / "truth.csv")
    assert np.nanmin(log["clearance_m"]) >= 0.0


def test_the_daemon_reads_back_the_autopilot_set_up_and_says_what_differs(tmp_path):
    """PX4's parameters the margins rest on: as assumed, one info line; a tilt limit that cuts the braking the
    filter plans with and PX4's default EKF2 horizon, one warning each, counted, said again at arming; nothing
    written."""
    def armed_again(client, daemon):
        since = client.mark()
        assert client.disarm(force=True).result == mavlink.MAV_RESULT_ACCEPTED
        wait_until(lambda: daemon.vehicle_armed is False, timeout_s=5)  # its HEARTBEAT said so
        wait_until(lambda: client.arm().result == mavlink.MAV_RESULT_ACCEPTED, timeout_s=10)  # once it has landed
        return since

    with loopback(tmp_path) as (vehicle, daemon, client):
        wait_until(lambda: daemon.autopilot_setup.outcome is not None, timeout_s=20)
        since = armed_again(client, daemon)
        client.wait_msg("STATUSTEXT", lambda m: m.text == "SafeSplat: autopilot set-up as assumed", since, 10)
        assert daemon.counters.autopilot_setup_differs == 0 and daemon.counters.autopilot_setup_unread == 0
    with loopback(tmp_path, vehicle_params={"MPC_TILTMAX_AIR": 20.0, "EKF2_DELAY_MAX": 200.0}) as (vehicle, daemon,
                                                                                                  client):
        wait_until(lambda: daemon.autopilot_setup.outcome is not None, timeout_s=20)
        assert daemon.counters.autopilot_setup_differs == 2
        since = armed_again(client, daemon)
        tilt = client.wait_msg("STATUSTEXT", lambda m: m.text == "SafeSplat: MPC_TILTMAX_AIR 20 cuts braking", since, 10)
        assert tilt.severity == mavlink.MAV_SEVERITY_WARNING
        client.wait_msg("STATUSTEXT", lambda m: m.text == "SafeSplat: EKF2_DELAY_MAX 200 > 20 ms", since, 10)
        assert not any(m.text.startswith("SafeSplat: autopilot set-up") for m in client.messages("STATUSTEXT"))
        assert vehicle.params.value("MPC_TILTMAX_AIR") == 20.0
