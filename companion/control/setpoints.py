"""Setpoints a ground station sends: the demand each one means, and the setpoint the daemon sends.

Which messages are taken, refused or relayed is the policy table's business (companion.control.gcs_policy).

Global setpoints (companion.control.global_frame): the position is projected about GPS_GLOBAL_ORIGIN as PX4 does it
(terrain-relative altitude, a partly ignored position and unknown origin / home are refused); velocity,
acceleration and yaw fields are NED already. The result is handled as a LOCAL_NED setpoint.

Frames: MAV_FRAME_LOCAL_NED as is; MAV_FRAME_BODY_NED rotated into NED with the vehicle attitude
(body -> NED). Any other frame, the force bit, a non-finite value in a used position, velocity or
acceleration field, or a used yaw or yaw rate out of range (MAX_YAW_RAD, MAX_YAW_RATE_RPS) is refused.
Tracking laws (gains from config `control`): velocity u = k_v (v_sp - v) + a_ff; position
v_cmd = k_p (p_sp - p) + v_ff, then u = k_v (v_cmd - v) + a_ff. The control core adds the vehicle's
modelled drag c v and subtracts its estimated extra acceleration d (`ControlCore.tick`). Every
converted demand goes through the filter like an acceleration setpoint; nothing that moves the
vehicle is forwarded unfiltered unless the config says "pass" for it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from filter.ellipsoids import quat_to_matrix

# SET_POSITION_TARGET_* type_mask bits (a set bit means "ignore this field").
POS_BITS = 0b0000_0000_0111
VEL_BITS = 0b0000_0011_1000
ACC_BITS = 0b0001_1100_0000
FORCE_BIT = 0b0010_0000_0000
YAW_BIT = 0b0100_0000_0000
YAW_RATE_BIT = 0b1000_0000_0000
#: Acceleration-only mask as MAVSDK's set_acceleration_ned sends it (yaw and yaw rate ignored).
ACCEL_ONLY_MASK = POS_BITS | VEL_BITS | YAW_BIT | YAW_RATE_BIT  # 3135
#: A used yaw beyond one turn either way, or a yaw rate beyond PX4's largest (MC_YAWRATE_MAX is at most
#: 1800 deg/s), refuses the setpoint: it is a broken sender, not a heading.
MAX_YAW_RAD = 2.0 * math.pi
MAX_YAW_RATE_RPS = math.radians(1800.0)


def local_setpoint_kind(type_mask: int) -> str:
    """acceleration_setpoint / velocity_setpoint / position_setpoint / empty_setpoint."""
    if type_mask & POS_BITS != POS_BITS:
        return "position_setpoint"
    if type_mask & VEL_BITS != VEL_BITS:
        return "velocity_setpoint"
    if type_mask & ACC_BITS != ACC_BITS:
        return "acceleration_setpoint"
    return "empty_setpoint"


@dataclass(frozen=True)
class VehicleState:
    """Latest estimate, NED: position m, velocity m/s, attitude quaternion w,x,y,z (body -> NED)."""

    position_ned: np.ndarray
    velocity_ned: np.ndarray
    quat_wxyz: np.ndarray


@dataclass(frozen=True)
class Demand:
    """An acceleration demand in NED, m/s^2, with the yaw fields to carry to the vehicle."""

    accel_ned: np.ndarray
    yaw_rad: float | None
    yaw_rate_rps: float | None


def demand_from_local_setpoint(msg, state: VehicleState | None, k_vel_per_s: float, k_pos_per_s: float
                               ) -> tuple[Demand | None, str]:
    """SET_POSITION_TARGET_LOCAL_NED -> acceleration demand (NED), or (None, why it is refused)."""
    mask = msg.type_mask
    if mask & FORCE_BIT:
        return None, "force setpoints are not supported"
    frame = msg.coordinate_frame
    if frame not in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_NED):
        return None, f"frame {frame} is not supported (LOCAL_NED or BODY_NED)"
    kind = local_setpoint_kind(mask)
    if kind == "empty_setpoint":
        return None, "type mask asks for nothing the filter can check"
    if kind != "acceleration_setpoint" and state is None:
        return None, "no state estimate to track a velocity or position setpoint"
    body = frame == mavlink.MAV_FRAME_BODY_NED
    if body and state is None:
        return None, "no attitude to rotate a body-frame setpoint"
    rot = quat_to_matrix((state.quat_wxyz / np.linalg.norm(state.quat_wxyz))[None])[0] if body else None

    def field(bits: int, values) -> np.ndarray | None:
        if mask & bits == bits:
            return None
        v = np.array(values, dtype=np.float64)
        v = np.where([not (mask & b) for b in _axis_bits(bits)], v, 0.0)  # an ignored axis is 0
        return rot @ v if rot is not None else v

    acc = field(ACC_BITS, (msg.afx, msg.afy, msg.afz))
    vel = field(VEL_BITS, (msg.vx, msg.vy, msg.vz))
    pos_err = None
    if kind == "position_setpoint":
        # Position error, NED; an ignored position axis has none (it is not tracked to 0).
        used = np.array([not (mask & b) for b in _axis_bits(POS_BITS)])
        target = np.where(used, np.array((msg.x, msg.y, msg.z), dtype=np.float64), 0.0)
        if body:  # an offset from the vehicle along the body axes that are used
            pos_err = rot @ target
        else:
            pos_err = np.where(used, target - state.position_ned, 0.0)
    for v in (acc, vel, pos_err):
        if v is not None and not np.isfinite(v).all():
            return None, "non-finite value in a used field"
    a_ff = acc if acc is not None else np.zeros(3)
    if kind == "acceleration_setpoint":
        u = a_ff
    else:
        v_cmd = vel if vel is not None else np.zeros(3)
        if pos_err is not None:
            v_cmd = k_pos_per_s * pos_err + v_cmd
        u = k_vel_per_s * (v_cmd - state.velocity_ned) + a_ff
    # A NaN (or inf) yaw / yaw rate in a used field means "no yaw setpoint" to PX4 (its flight tasks
    # leave a non-finite yaw uncontrolled), and MAVSDK's velocity-with-yaw setpoints send one: it is
    # forwarded as ignored. Yaw turns the vehicle on the spot; it never moves it.
    yaw = None if mask & YAW_BIT or not math.isfinite(msg.yaw) else float(msg.yaw)
    yaw_rate = None if mask & YAW_RATE_BIT or not math.isfinite(msg.yaw_rate) else float(msg.yaw_rate)
    if yaw is not None and abs(yaw) > MAX_YAW_RAD:
        return None, f"yaw {yaw:.3g} rad is beyond +-{MAX_YAW_RAD:.2f}"
    if yaw_rate is not None and abs(yaw_rate) > MAX_YAW_RATE_RPS:
        return None, f"yaw rate {yaw_rate:.3g} rad/s is beyond +-{MAX_YAW_RATE_RPS:.2f}"
    return Demand(u, yaw, yaw_rate), ""


def acceleration_setpoint(u_ned: np.ndarray, demand: Demand | None, time_boot_ms: int, target_system: int,
                          target_component: int):
    """The SET_POSITION_TARGET_LOCAL_NED the daemon sends: acceleration only, LOCAL_NED."""
    mask = ACCEL_ONLY_MASK
    yaw = yaw_rate = 0.0
    if demand is not None and demand.yaw_rad is not None:
        mask &= ~YAW_BIT
        yaw = demand.yaw_rad
    if demand is not None and demand.yaw_rate_rps is not None:
        mask &= ~YAW_RATE_BIT
        yaw_rate = demand.yaw_rate_rps
    return mavlink.MAVLink_set_position_target_local_ned_message(
        time_boot_ms & 0xFFFFFFFF, target_system, target_component, mavlink.MAV_FRAME_LOCAL_NED, mask,
        0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(u_ned[0]), float(u_ned[1]), float(u_ned[2]), yaw, yaw_rate,
    )


def _axis_bits(bits: int) -> tuple[int, int, int]:
    low = bits & -bits
    return low, low << 1, low << 2

