"""The demands setpoints turn into, and the setpoint the daemon sends."""

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.control.setpoints import ACCEL_ONLY_MASK, VehicleState, acceleration_setpoint, demand_from_local_setpoint

VEL_MASK = 0b1100_0000_0111 | 0b0001_1100_0000  # position and acceleration ignored
POS_MASK = 0b1100_0011_1000 | 0b0001_1100_0000  # velocity and acceleration ignored
STATE = VehicleState(np.array([1.0, 2.0, -1.5]), np.array([0.5, 0.0, 0.0]), np.array([1.0, 0.0, 0.0, 0.0]))


def local(mask, frame=mavlink.MAV_FRAME_LOCAL_NED, pos=(0, 0, 0), vel=(0, 0, 0), acc=(0, 0, 0), yaw=0.0):
    return mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, *pos, *vel, *acc, yaw, 0.0)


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
        (local(ACCEL_ONLY_MASK & ~0b0100_0000_0000, acc=(1, 0, 0), yaw=7.0), "yaw 7 rad is beyond"),
        (mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, ACCEL_ONLY_MASK & ~0b1000_0000_0000,
                                                               0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 3.4e38),
         "yaw rate 3.4e+38 rad/s is beyond"),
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
