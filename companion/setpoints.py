"""Vehicle-moving MAVLink messages: which ones the daemon takes, and the demand each one means.

The policy table (config section `policy`; "filter" rows are not configurable while the filter is on):

| message                                              | default  | allowed          | what happens                                   |
| ---------------------------------------------------- | -------- | ---------------- | ---------------------------------------------- |
| SET_POSITION_TARGET_LOCAL_NED, acceleration only     | filter   | filter           | filtered, re-sent as an acceleration setpoint  |
| SET_POSITION_TARGET_LOCAL_NED, velocity              | convert  | convert, refuse  | tracking law -> acceleration demand, filtered  |
| SET_POSITION_TARGET_LOCAL_NED, position              | convert  | convert, refuse  | tracking law -> acceleration demand, filtered  |
| SET_POSITION_TARGET_GLOBAL_INT                       | convert  | convert, refuse  | projected into the local frame about the       |
|   (GLOBAL_INT, GLOBAL_RELATIVE_ALT_INT frames)       |          |                  | vehicle's GPS_GLOBAL_ORIGIN, then as the local |
|                                                      |          |                  | setpoint above; refused while the origin (or,  |
|                                                      |          |                  | for altitude above home, home) is unknown      |
| SET_ATTITUDE_TARGET                                  | refuse   | refuse, pass     | dropped (attitude bypasses the filter)         |
| MANUAL_CONTROL                                       | refuse   | refuse, pass     | dropped (stick modes bypass the filter)        |
| RC_CHANNELS_OVERRIDE                                 | refuse   | refuse, pass     | dropped                                        |
| COMMAND_LONG/INT DO_REPOSITION, OVERRIDE_GOTO        | refuse   | refuse, pass     | COMMAND_ACK denied                             |
| COMMAND_LONG/INT MISSION_START, DO_SET_MODE to AUTO  | refuse   | refuse, pass     | COMMAND_ACK denied (missions are not filtered) |
|   mission / loiter / RTL sub-modes                   |          |                  |                                                |
| COMMAND_LONG/INT NAV_LAND, NAV_TAKEOFF, DO_SET_MODE  | pass     | pass, refuse     | forwarded: PX4's own land / takeoff / hold     |
|   to LAND / TAKEOFF / LOITER                         |          |                  |                                                |

"COMMAND_ACK denied" is sent in the name of the component the command was addressed to (the autopilot
for a broadcast component 0), because MAVSDK and QGroundControl accept an ack only from that component;
the STATUSTEXT that says the daemon refused comes from the daemon's own component 191.

Global setpoints (companion.global_frame): the position is projected about GPS_GLOBAL_ORIGIN as PX4 does it
(terrain-relative altitude, a partly ignored position and unknown origin / home are refused); velocity,
acceleration and yaw fields are NED already. The result is handled as a LOCAL_NED setpoint.

Frames: MAV_FRAME_LOCAL_NED as is; MAV_FRAME_BODY_NED rotated into NED with the vehicle attitude
(body -> NED). Any other frame, the force bit, or a non-finite value in a used field is refused.
Tracking laws (gains from config `control`): velocity u = k_v (v_sp - v) + a_ff; position
v_cmd = k_p (p_sp - p) + v_ff, then u = k_v (v_cmd - v) + a_ff. The control core adds the vehicle's
modelled drag c v and subtracts its estimated extra acceleration d (`ControlCore.tick`). Every
converted demand goes through the filter like an acceleration setpoint; nothing that moves the
vehicle is forwarded unfiltered unless the config says "pass" for it.
"""

from __future__ import annotations

import enum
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

# PX4 custom main modes (px4_custom_mode.h) and AUTO sub modes.
PX4_MAIN_AUTO = 4
PX4_AUTO_TAKEOFF, PX4_AUTO_LOITER, PX4_AUTO_MISSION, PX4_AUTO_RTL, PX4_AUTO_LAND = 2, 3, 4, 5, 6

REPOSITION_COMMANDS = (mavlink.MAV_CMD_DO_REPOSITION, mavlink.MAV_CMD_OVERRIDE_GOTO)
MISSION_COMMANDS = (mavlink.MAV_CMD_MISSION_START,)
LAND_TAKEOFF_COMMANDS = (mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_CMD_NAV_TAKEOFF)


class Action(str, enum.Enum):
    FILTER = "filter"  # take it, turn it into an acceleration demand, filter, send
    REFUSE = "refuse"  # take it, drop it, tell the GCS
    PASS = "pass"  # not the daemon's business (or the config lets it through)


@dataclass(frozen=True)
class Verdict:
    action: Action
    kind: str  # the policy-table row, e.g. "velocity_setpoint"
    reason: str = ""


def classify(msg, policy) -> Verdict:
    """The policy-table row of a decoded pymavlink message; `policy` has the config's policy keys."""
    mtype = msg.get_type()
    if mtype == "SET_POSITION_TARGET_LOCAL_NED":
        kind = local_setpoint_kind(msg.type_mask)
        if kind == "acceleration_setpoint":
            return Verdict(Action.FILTER, kind)
        if kind == "velocity_setpoint":
            return Verdict(Action.FILTER if policy.velocity_setpoints == "convert" else Action.REFUSE, kind)
        if kind == "position_setpoint":
            return Verdict(Action.FILTER if policy.position_setpoints == "convert" else Action.REFUSE, kind)
        return Verdict(Action.REFUSE, kind, "type mask asks for nothing the filter can check")
    if mtype == "SET_POSITION_TARGET_GLOBAL_INT":
        if policy.global_setpoints == "convert":
            return Verdict(Action.FILTER, "global_setpoint")
        return Verdict(Action.REFUSE, "global_setpoint", "global setpoints are refused by the policy")
    if mtype == "SET_ATTITUDE_TARGET":
        return _configurable(policy.attitude_targets, "attitude_target")
    if mtype == "MANUAL_CONTROL":
        return _configurable(policy.manual_control, "manual_control")
    if mtype == "RC_CHANNELS_OVERRIDE":
        return _configurable(policy.rc_override, "rc_override")
    if mtype in ("COMMAND_LONG", "COMMAND_INT"):
        return _classify_command(msg, policy)
    return Verdict(Action.PASS, "other")


def local_setpoint_kind(type_mask: int) -> str:
    """acceleration_setpoint / velocity_setpoint / position_setpoint / empty_setpoint."""
    if type_mask & POS_BITS != POS_BITS:
        return "position_setpoint"
    if type_mask & VEL_BITS != VEL_BITS:
        return "velocity_setpoint"
    if type_mask & ACC_BITS != ACC_BITS:
        return "acceleration_setpoint"
    return "empty_setpoint"


def _configurable(setting: str, kind: str) -> Verdict:
    return Verdict(Action.PASS if setting == "pass" else Action.REFUSE, kind)


def _classify_command(msg, policy) -> Verdict:
    cmd = msg.command
    if cmd in REPOSITION_COMMANDS:
        return _configurable(policy.reposition_commands, "reposition_command")
    if cmd in MISSION_COMMANDS:
        return _configurable(policy.mission_start, "mission_start")
    if cmd in LAND_TAKEOFF_COMMANDS:
        return _configurable(policy.land_and_takeoff_commands, "land_takeoff_command")
    if cmd == mavlink.MAV_CMD_DO_SET_MODE and int(msg.param2) == PX4_MAIN_AUTO:
        sub = int(msg.param3)
        if sub in (PX4_AUTO_LAND, PX4_AUTO_TAKEOFF, PX4_AUTO_LOITER):
            return _configurable(policy.land_and_takeoff_commands, "land_takeoff_mode")
        return _configurable(policy.mission_start, "auto_mode")
    return Verdict(Action.PASS, "other_command")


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

