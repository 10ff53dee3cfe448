"""The policy table, row by row, and the demands setpoints turn into."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.setpoints import (
    ACCEL_ONLY_MASK,
    Action,
    VehicleState,
    acceleration_setpoint,
    classify,
    demand_from_local_setpoint,
)

POLICY = SimpleNamespace(
    velocity_setpoints="convert", position_setpoints="convert", global_setpoints="refuse", attitude_targets="refuse",
    manual_control="refuse", rc_override="refuse", reposition_commands="refuse", mission_start="refuse",
    land_and_takeoff_commands="pass",
)
VEL_MASK = 0b1100_0000_0111 | 0b0001_1100_0000  # position and acceleration ignored
POS_MASK = 0b1100_0011_1000 | 0b0001_1100_0000  # velocity and acceleration ignored
STATE = VehicleState(np.array([1.0, 2.0, -1.5]), np.array([0.5, 0.0, 0.0]), np.array([1.0, 0.0, 0.0, 0.0]))


def local(mask, frame=mavlink.MAV_FRAME_LOCAL_NED, pos=(0, 0, 0), vel=(0, 0, 0), acc=(0, 0, 0), yaw=0.0):
    return mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, *pos, *vel, *acc, yaw, 0.0)


def command(cmd, p1=0.0, p2=0.0, p3=0.0):
    return mavlink.MAVLink_command_long_message(1, 1, cmd, 0, p1, p2, p3, 0, 0, 0, 0)


ROWS = [
    (local(ACCEL_ONLY_MASK), POLICY, Action.FILTER, "acceleration_setpoint"),
    (local(VEL_MASK), POLICY, Action.FILTER, "velocity_setpoint"),
    (local(VEL_MASK), SimpleNamespace(**{**vars(POLICY), "velocity_setpoints": "refuse"}), Action.REFUSE, "velocity_setpoint"),
    (local(POS_MASK), POLICY, Action.FILTER, "position_setpoint"),
    (local(POS_MASK), SimpleNamespace(**{**vars(POLICY), "position_setpoints": "refuse"}), Action.REFUSE, "position_setpoint"),
    (local(0b1101_1111_1111), POLICY, Action.REFUSE, "empty_setpoint"),
    (mavlink.MAVLink_set_position_target_global_int_message(0, 1, 1, 6, 3135, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0),
     POLICY, Action.REFUSE, "global_setpoint"),
    (mavlink.MAVLink_set_attitude_target_message(0, 1, 1, 0, [1, 0, 0, 0], 0, 0, 0, 0.5), POLICY, Action.REFUSE,
     "attitude_target"),
    (mavlink.MAVLink_set_attitude_target_message(0, 1, 1, 0, [1, 0, 0, 0], 0, 0, 0, 0.5),
     SimpleNamespace(**{**vars(POLICY), "attitude_targets": "pass"}), Action.PASS, "attitude_target"),
    (mavlink.MAVLink_manual_control_message(1, 500, 0, 500, 0, 0), POLICY, Action.REFUSE, "manual_control"),
    (mavlink.MAVLink_rc_channels_override_message(1, 1, *([1500] * 8)), POLICY, Action.REFUSE, "rc_override"),
    (command(mavlink.MAV_CMD_DO_REPOSITION), POLICY, Action.REFUSE, "reposition_command"),
    (command(mavlink.MAV_CMD_OVERRIDE_GOTO), POLICY, Action.REFUSE, "reposition_command"),
    (command(mavlink.MAV_CMD_MISSION_START), POLICY, Action.REFUSE, "mission_start"),
    (command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 4), POLICY, Action.REFUSE, "auto_mode"),  # AUTO.MISSION
    (command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 6), POLICY, Action.PASS, "land_takeoff_mode"),  # AUTO.LAND
    (command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0), POLICY, Action.PASS, "other_command"),  # OFFBOARD
    (command(mavlink.MAV_CMD_NAV_LAND), POLICY, Action.PASS, "land_takeoff_command"),
    (command(mavlink.MAV_CMD_NAV_TAKEOFF), SimpleNamespace(**{**vars(POLICY), "land_and_takeoff_commands": "refuse"}),
     Action.REFUSE, "land_takeoff_command"),
    (mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3), POLICY, Action.PASS, "other"),
]


@pytest.mark.parametrize("msg, policy, action, kind", ROWS, ids=[f"{r[3]}-{r[2].value}" for r in ROWS])
def test_every_policy_row(msg, policy, action, kind):
    v = classify(msg, policy)
    assert (v.action, v.kind) == (action, kind)


def test_acceleration_setpoint_is_the_demand_itself():
    d, why = demand_from_local_setpoint(local(ACCEL_ONLY_MASK, acc=(1.5, -2.0, 0.25)), None, 2.0, 1.0)
    assert why == "" and d.yaw_rad is None
    np.testing.assert_array_equal(d.accel_ned, [1.5, -2.0, 0.25])


def test_velocity_and_position_setpoints_follow_the_documented_tracking_laws():
    d, _ = demand_from_local_setpoint(local(VEL_MASK, vel=(2.0, 1.0, 0.0)), STATE, 2.0, 1.0)
    np.testing.assert_allclose(d.accel_ned, 2.0 * (np.array([2.0, 1.0, 0.0]) - STATE.velocity_ned))
    d, _ = demand_from_local_setpoint(local(POS_MASK, pos=(3.0, 2.0, -1.5)), STATE, 2.0, 1.0)
    v_cmd = 1.0 * (np.array([3.0, 2.0, -1.5]) - STATE.position_ned)
    np.testing.assert_allclose(d.accel_ned, 2.0 * (v_cmd - STATE.velocity_ned))


def test_velocity_setpoint_without_a_state_estimate_is_refused():
    d, why = demand_from_local_setpoint(local(VEL_MASK, vel=(1, 0, 0)), None, 2.0, 1.0)
    assert d is None and "state estimate" in why


def test_body_frame_setpoint_is_rotated_with_the_attitude():
    yaw90 = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])  # nose east
    state = VehicleState(np.zeros(3), np.zeros(3), yaw90)
    d, _ = demand_from_local_setpoint(local(ACCEL_ONLY_MASK, frame=mavlink.MAV_FRAME_BODY_NED, acc=(1.0, 0, 0)),
                                      state, 2.0, 1.0)
    np.testing.assert_allclose(d.accel_ned, [0.0, 1.0, 0.0], atol=1e-12)  # forward = east


@pytest.mark.parametrize(
    "msg, reason",
    [
        (local(ACCEL_ONLY_MASK | 0b10_0000_0000, acc=(1, 0, 0)), "force"),
        (local(ACCEL_ONLY_MASK, frame=mavlink.MAV_FRAME_GLOBAL, acc=(1, 0, 0)), "frame"),
        (local(ACCEL_ONLY_MASK, acc=(float("nan"), 0, 0)), "non-finite"),
        (local(VEL_MASK, vel=(float("inf"), 0, 0)), "non-finite"),
    ],
)
def test_malformed_setpoints_are_refused_with_a_reason(msg, reason):
    d, why = demand_from_local_setpoint(msg, STATE, 2.0, 1.0)
    assert d is None and reason in why


def test_the_outgoing_setpoint_is_acceleration_only_and_keeps_the_pilots_yaw():
    d, _ = demand_from_local_setpoint(local(ACCEL_ONLY_MASK & ~0b0100_0000_0000, acc=(1, 0, 0), yaw=0.7), None, 2, 1)
    out = acceleration_setpoint(np.array([0.5, -0.25, 0.0]), d, 1234, 1, 1)
    assert out.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED
    assert out.type_mask == ACCEL_ONLY_MASK & ~0b0100_0000_0000
    assert (out.afx, out.afy, out.afz, out.yaw) == (0.5, -0.25, 0.0, pytest.approx(0.7))
    plain = acceleration_setpoint(np.zeros(3), None, 1, 1, 1)
    assert plain.type_mask == ACCEL_ONLY_MASK == 3135


def test_a_nan_yaw_in_a_used_field_is_forwarded_as_no_yaw_setpoint_as_px4_reads_it():
    d, why = demand_from_local_setpoint(local(ACCEL_ONLY_MASK & ~0b0100_0000_0000, acc=(1, 0, 0), yaw=math.nan),
                                        None, 2, 1)
    assert why == "" and d.yaw_rad is None and d.yaw_rate_rps is None
    out = acceleration_setpoint(np.array([0.5, 0.0, 0.0]), d, 0, 1, 1)
    assert out.type_mask & 0b0100_0000_0000  # yaw marked ignored on the way to the vehicle
