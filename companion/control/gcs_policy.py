"""What a ground station may send to the vehicle: one table, by message, by command and by PX4 mode.

Fail closed. Every frame from a ground station that the router would deliver to the vehicle link is
looked up here (`verdict`); a message, a command or a mode without a row is refused, counted and logged.
`python -m companion.control.gcs_policy` prints the table below from the rows themselves (`table_markdown`).

Each row is one of: **filter** (the daemon takes it, turns it into an acceleration demand, filters and
sends it), **relay** (forwarded unchanged: it does not move the vehicle, or the row's config key says so),
**refuse** (dropped, counted, logged at most once a second per kind, a STATUSTEXT to the sender; a
command gets COMMAND_ACK DENIED, a PARAM_SET an answer with the unchanged value, an FTP write a NAK), or
a **rule** that looks inside the message (its doc says how). A config key (`policy.<key>`) decides the
rows that name it.

Messages are decoded with the daemon's dialect (pymavlink's ardupilotmega, a superset of common); a frame
that does not decode is refused unless OUTSIDE_THE_DIALECT relays its id.

Modes are decoded as PX4's commander decodes them (Commander.cpp, DO_SET_MODE): param1 the base mode,
param2 / param3 the custom main / sub mode, each cast to uint8 (so 260 is 4, AUTO); without the custom-mode
bit, a base mode with AUTO is AUTO.MISSION and one with MANUAL_INPUT is POSCTL, STABILIZED or MANUAL. The
SET_MODE message becomes the same command inside PX4 (custom_mode: main mode in bits 16-23, sub mode in
24-31), and DO_SET_STANDARD_MODE names a standard mode. A non-finite parameter that decides the mode is
refused (PX4's cast of it is undefined); one the mode does not read (a sub mode of OFFBOARD, MAVSDK's NaN
in unused parameters) is not looked at.

The vehicle counts as armed until its autopilot's HEARTBEAT says otherwise (`Context.armed` None).
"""

from __future__ import annotations

import enum
import math
import re
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from companion.control.setpoints import local_setpoint_kind


class Action(str, enum.Enum):
    FILTER = "filter"  # take it, turn it into an acceleration demand, filter, send
    REFUSE = "refuse"  # take it, drop it, tell the GCS
    PASS = "pass"  # relay it unchanged


@dataclass(frozen=True)
class Verdict:
    action: Action
    kind: str  # the row, e.g. "velocity_setpoint": counters, logs and the GCS's STATUSTEXT name it
    reason: str = ""


@dataclass(frozen=True)
class Context:
    """What a rule may look at besides the message: the config's policy section and the vehicle's arming."""

    policy: object  # config.PolicyConfig (or anything with its keys)
    armed: bool | None = None  # from the autopilot's HEARTBEAT; None: not heard yet (taken as armed)

    @property
    def maybe_armed(self) -> bool:
        return self.armed is not False


Rule = Callable[[object, Context], Verdict]


@dataclass(frozen=True)
class Row:
    """One row: its kind, what decides it (a fixed Action, the name of a policy key, or a Rule) and why."""

    kind: str
    decide: Action | str | Rule
    why: str

    def verdict(self, msg, ctx: Context) -> Verdict:
        if isinstance(self.decide, Action):
            return Verdict(self.decide, self.kind)
        if isinstance(self.decide, str):
            setting = getattr(ctx.policy, self.decide)
            action = {"pass": Action.PASS, "refuse": Action.REFUSE, "convert": Action.FILTER}[setting]
            return Verdict(action, self.kind, f"policy.{self.decide} is {setting}" if action is Action.REFUSE else "")
        return self.decide(msg, ctx)

    @property
    def decided_by(self) -> str:
        if isinstance(self.decide, Action):
            return "relay" if self.decide is Action.PASS else self.decide.value
        if isinstance(self.decide, str):
            return f"policy.{self.decide}"
        return "rule"


def _refuse(kind: str, reason: str) -> Verdict:
    return Verdict(Action.REFUSE, kind, reason)


def _setting(ctx: Context, key: str, kind: str) -> Verdict:
    """The verdict policy.<key> gives a row of this kind."""
    return Row(kind, key, "").verdict(None, ctx)


# -- rules ------------------------------------------------------------------------------------------

def _local_setpoint(msg, ctx: Context) -> Verdict:
    """Acceleration: filter; velocity / position: policy.velocity_setpoints / position_setpoints; a mask that
    asks for nothing: refused."""
    kind = local_setpoint_kind(msg.type_mask)
    if kind == "acceleration_setpoint":
        return Verdict(Action.FILTER, kind)
    if kind == "velocity_setpoint":
        return _setting(ctx, "velocity_setpoints", kind)
    if kind == "position_setpoint":
        return _setting(ctx, "position_setpoints", kind)
    return _refuse(kind, "type mask asks for nothing the filter can check")


#: PX4 parameters the safety case rests on, refused always (by prefix): their value
#: holds into the next flight and the daemon reads back only a few of them (companion.control.autopilot_setup),
#: so a value set on the ground is as dangerous as one set in the air. Set them over a direct link (USB) or in the airframe file.
PROTECTED_PARAMETERS = (
    "COM_",  # commander: offboard / data-link / RC loss failsafes and their timeouts, arming checks, modes
    "NAV_",  # navigator: failsafe actions (NAV_DLL_ACT, NAV_RCL_ACT)
    "EKF2_",  # the estimator the filter's state comes from: sources, delays, noise (its error is a margin)
    "SENS_",  # sensor selection and board rotation
    "CAL_",  # sensor calibration
    "CBRK_",  # circuit breakers: each disables a safety check
    "MPC_",  # multicopter position control: velocity, acceleration and tilt limits, hover thrust
    "MC_",  # attitude and rate control
    "CA_",  # control allocation: the motor geometry
    "GF_",  # geofence
    "CP_",  # PX4's collision prevention
    "BAT",  # battery failsafe thresholds (BAT_*, BAT1_*, ...)
    "MAV_",  # MAVLink identity and links (MAV_SYS_ID: the daemon would lose its vehicle)
    "SYS_",  # airframe and estimator selection
)


def protected_parameter(name: str) -> bool:
    return name.startswith(PROTECTED_PARAMETERS)


def _param_set(msg, ctx: Context) -> Verdict:
    """Refused for a PROTECTED_PARAMETERS name (answered with the unchanged value), relayed otherwise."""
    name = _param_name(msg.param_id)
    if name is None:
        return _refuse("parameter_name", "the parameter name is not printable ASCII")
    if protected_parameter(name):
        return _refuse("protected_parameter", f"{name} is a protected parameter: set it over a direct link")
    return Verdict(Action.PASS, "parameter_set")


def _param_name(raw) -> str | None:
    name = raw.decode("ascii", "replace") if isinstance(raw, bytes) else str(raw)
    name = name.split("\x00", 1)[0]
    return name if re.fullmatch(r"[\x20-\x7e]{1,16}", name) else None


#: FILE_TRANSFER_PROTOCOL opcodes (MAVLink FTP) that only read or manage sessions.
FTP_READ_OPCODES = frozenset({0, 1, 2, 3, 4, 5, 14, 15})  # None, Terminate, Reset, List, OpenRO, Read, CRC32, Burst


def _ftp(msg, ctx: Context) -> Verdict:
    """Reads relayed (parameter metadata, logs, listing); writes, removals, renames refused (answered with a
    NAK): a file written to the vehicle's storage outlives the flight (parameters, mixers, start-up scripts)."""
    payload = bytes(msg.payload)
    opcode = payload[3] if len(payload) > 3 else None
    if opcode in FTP_READ_OPCODES:
        return Verdict(Action.PASS, "ftp_read")
    return _refuse("ftp_write", f"FTP opcode {opcode} writes to the vehicle's storage")


def _commands(msg, ctx: Context) -> Verdict:
    """COMMAND_LONG / COMMAND_INT: the row of its command (COMMANDS); a command without one is refused."""
    row = COMMANDS.get(int(msg.command))
    if row is None:
        return _refuse("command_unlisted", f"command {msg.command} has no row in the policy table")
    return row.verdict(msg, ctx)


# PX4's modes (px4_custom_mode.h) by (main mode, sub mode); sub mode None: any.
_PX4_MAIN = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED",
             11: "ALTITUDE_CRUISE"}
_PX4_AUTO = {2: "AUTO.TAKEOFF", 3: "AUTO.LOITER", 4: "AUTO.MISSION", 5: "AUTO.RTL", 6: "AUTO.LAND",
             8: "AUTO.FOLLOW_TARGET", 9: "AUTO.PRECLAND", **{11 + i: f"EXTERNAL{i + 1}" for i in range(8)}}
_BASE_CUSTOM, _BASE_AUTO, _BASE_GUIDED, _BASE_STABILIZE, _BASE_MANUAL = 1, 4, 8, 16, 64


def px4_mode(base_mode: int, main_mode: int, sub_mode: int) -> str | None:
    """The PX4 mode commander switches to for DO_SET_MODE(base_mode, main_mode, sub_mode) (uint8 each), or
    None where it would refuse (module docstring)."""
    if base_mode & _BASE_CUSTOM:
        main = _PX4_MAIN.get(main_mode)
        if main == "AUTO":
            return _PX4_AUTO.get(sub_mode) if sub_mode > 0 else "AUTO.MISSION"
        return main
    if base_mode & _BASE_AUTO:
        return "AUTO.MISSION"
    if base_mode & _BASE_MANUAL:
        return "POSCTL" if base_mode & _BASE_GUIDED else "STABILIZED" if base_mode & _BASE_STABILIZE else "MANUAL"
    return None


def _px4_uint8(x: float) -> int | None:
    """PX4's (uint8_t) cast of a float parameter; None where C leaves it undefined."""
    if not math.isfinite(x) or abs(x) >= 2.0 ** 31:
        return None
    return int(x) & 0xFF


#: What each PX4 mode may be switched to by a ground station through the daemon.
MODES = {
    "OFFBOARD": Row("mode_offboard", Action.PASS, "the filter's own mode: setpoints come from the daemon"),
    **{m: Row("mode_land_takeoff_hold", "land_and_takeoff_commands", "PX4's own land, take-off and hold")
       for m in ("AUTO.LAND", "AUTO.TAKEOFF", "AUTO.LOITER")},
    **{m: Row("mode_manual", "manual_modes", "leaves the filter: the sticks fly it (an RC transmitter's "
                                             "own mode switch does not pass through the daemon)")
       for m in ("MANUAL", "ALTCTL", "POSCTL", "ALTITUDE_CRUISE", "STABILIZED", "ACRO")},
    **{m: Row("mode_autonomous", "autonomous_flight", "PX4 flies a path of its own, unfiltered")
       for m in ("AUTO.MISSION", "AUTO.RTL", "AUTO.FOLLOW_TARGET", "AUTO.PRECLAND",
                 *(f"EXTERNAL{i}" for i in range(1, 9)))},
}


def _mode(mode: str | None, ctx: Context, what: str) -> Verdict:
    row = MODES.get(mode) if mode is not None else None
    if row is None:
        return _refuse("mode_unknown", f"{what} names no mode the policy table has")
    v = row.verdict(None, ctx)
    return Verdict(v.action, v.kind, v.reason or mode)


def _do_set_mode(msg, ctx: Context) -> Verdict:
    """The PX4 mode it names (module docstring), by MODES."""
    base, main, sub = (_px4_uint8(float(p)) for p in (msg.param1, msg.param2, msg.param3))
    if base is None or main is None or sub is None and base & _BASE_CUSTOM and main in (3, 4):
        return _refuse("mode_unknown", "a non-finite or out-of-range mode parameter")
    return _mode(px4_mode(base, main, sub or 0), ctx, f"DO_SET_MODE {base}/{main}/{sub}")


def _set_mode_message(msg, ctx: Context) -> Verdict:
    """SET_MODE (id 11): PX4 turns it into DO_SET_MODE; the same rows."""
    cm = int(msg.custom_mode)
    return _mode(px4_mode(int(msg.base_mode) & 0xFF, (cm >> 16) & 0xFF, (cm >> 24) & 0xFF), ctx,
                 f"SET_MODE {msg.base_mode}/{cm}")


_STANDARD_MODES = {1: "POSCTL", 2: "AUTO.MISSION", 3: "ALTITUDE_CRUISE", 4: "ALTCTL", 5: "AUTO.RTL",
                   6: "AUTO.MISSION", 7: "AUTO.LAND", 8: "AUTO.TAKEOFF"}  # orbit (2) is PX4's orbit: its own path


def _standard_mode(msg, ctx: Context) -> Verdict:
    """DO_SET_STANDARD_MODE: position / altitude hold and cruise are manual modes, land and take-off
    PX4's own, orbit, safe recovery and mission autonomous."""
    p = float(msg.param1)
    mode = _STANDARD_MODES.get(int(round(p))) if math.isfinite(p) else None
    return _mode(mode, ctx, f"standard mode {p}")


_FORCE = 21196  # PX4's magic param2 that skips the arming checks / disarms in the air


def _arm_disarm(msg, ctx: Context) -> Verdict:
    """Arm (param1 1) and a normal disarm pass (PX4 disarms only on the ground); a forced arm (param2 21196)
    is refused: it skips PX4's preflight checks; a forced disarm is the operator's emergency stop
    (policy.emergency_commands)."""
    p1, p2 = float(msg.param1), float(msg.param2)
    if not math.isfinite(p1):
        return _refuse("arm_disarm", "a non-finite arm / disarm parameter")
    forced = math.isfinite(p2) and round(p2) == _FORCE  # MAVSDK sends NaN for the parameters it does not use
    if p1 > 0.5:
        return _refuse("force_arm", "a forced arm skips PX4's preflight checks") if forced \
            else Verdict(Action.PASS, "arm")
    if forced:
        return _setting(ctx, "emergency_commands", "forced_disarm")
    return Verdict(Action.PASS, "disarm")


def _disarmed_only(kind: str) -> Rule:
    def rule(msg, ctx: Context) -> Verdict:
        if ctx.maybe_armed:
            return _refuse(kind, "refused while the vehicle is (or may be) armed")
        return Verdict(Action.PASS, kind)
    rule.__doc__ = "relayed while the vehicle is disarmed, refused while it is (or may be) armed"
    return rule


def _preflight_storage(msg, ctx: Context) -> Verdict:
    """Reading / writing the parameters to storage (param1 0, 1) while disarmed passes; a reset to defaults
    (param1 2-4) is refused always (it resets the protected parameters too)."""
    p1 = float(msg.param1)
    if not math.isfinite(p1) or round(p1) not in (0, 1):
        return _refuse("parameter_reset", "resetting parameters to their defaults resets the protected ones")
    return _disarmed_only("parameter_storage")(msg, ctx)


def _pause_continue(msg, ctx: Context) -> Verdict:
    """Pause (param1 0) is PX4's hold (policy.land_and_takeoff_commands); continue resumes a mission or a goto
    (policy.autonomous_flight)."""
    p1 = float(msg.param1)
    if math.isfinite(p1) and round(p1) == 0:
        return _setting(ctx, "land_and_takeoff_commands", "pause")
    return _setting(ctx, "autonomous_flight", "continue")


_C = mavlink
_RELAY = Action.PASS
_REFUSED = Action.REFUSE

#: COMMAND_LONG / COMMAND_INT rows, by MAV_CMD.
COMMANDS: dict[int, Row] = {
    # Connecting, configuring and streaming (QGC, MAVSDK, MAVProxy).
    **{c: Row("request", _RELAY, "asks the vehicle for information or a stream") for c in (
        _C.MAV_CMD_REQUEST_MESSAGE, _C.MAV_CMD_SET_MESSAGE_INTERVAL, _C.MAV_CMD_GET_MESSAGE_INTERVAL,
        _C.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, _C.MAV_CMD_REQUEST_PROTOCOL_VERSION,
        _C.MAV_CMD_REQUEST_CAMERA_INFORMATION, _C.MAV_CMD_REQUEST_CAMERA_SETTINGS,
        _C.MAV_CMD_REQUEST_STORAGE_INFORMATION, _C.MAV_CMD_REQUEST_CAMERA_CAPTURE_STATUS,
        _C.MAV_CMD_REQUEST_FLIGHT_INFORMATION, _C.MAV_CMD_REQUEST_VIDEO_STREAM_INFORMATION,
        _C.MAV_CMD_REQUEST_VIDEO_STREAM_STATUS, _C.MAV_CMD_RUN_PREARM_CHECKS)},
    **{c: Row("camera_gimbal", _RELAY, "moves or triggers the camera, not the vehicle") for c in (
        _C.MAV_CMD_IMAGE_START_CAPTURE, _C.MAV_CMD_IMAGE_STOP_CAPTURE, _C.MAV_CMD_VIDEO_START_CAPTURE,
        _C.MAV_CMD_VIDEO_STOP_CAPTURE, _C.MAV_CMD_VIDEO_START_STREAMING, _C.MAV_CMD_VIDEO_STOP_STREAMING,
        _C.MAV_CMD_SET_CAMERA_MODE, _C.MAV_CMD_SET_CAMERA_ZOOM, _C.MAV_CMD_SET_CAMERA_FOCUS,
        _C.MAV_CMD_DO_DIGICAM_CONTROL, _C.MAV_CMD_DO_DIGICAM_CONFIGURE, _C.MAV_CMD_DO_TRIGGER_CONTROL,
        _C.MAV_CMD_DO_SET_CAM_TRIGG_DIST, _C.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL,
        _C.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, _C.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE)},
    **{c: Row("logging", _RELAY, "starts or stops log streaming") for c in (
        _C.MAV_CMD_LOGGING_START, _C.MAV_CMD_LOGGING_STOP)},
    _C.MAV_CMD_DO_SET_MISSION_CURRENT: Row("mission_current", _RELAY,
                                           "picks a mission item; missions themselves are refused"),
    # Arming, PX4's own land / take-off / hold, and the operator's emergency functions.
    _C.MAV_CMD_COMPONENT_ARM_DISARM: Row("arm_disarm", _arm_disarm, _arm_disarm.__doc__),
    _C.MAV_CMD_NAV_TAKEOFF: Row("land_takeoff_command", "land_and_takeoff_commands", "PX4's own take-off"),
    _C.MAV_CMD_NAV_LAND: Row("land_takeoff_command", "land_and_takeoff_commands", "PX4's own landing"),
    _C.MAV_CMD_DO_PAUSE_CONTINUE: Row("pause_continue", _pause_continue, _pause_continue.__doc__),
    _C.MAV_CMD_DO_FLIGHTTERMINATION: Row("flight_termination", "emergency_commands",
                                         "the operator's last resort: stops the motors, moves nothing"),
    # Modes, by the PX4 mode they name (MODES).
    _C.MAV_CMD_DO_SET_MODE: Row("mode", _do_set_mode, _do_set_mode.__doc__),
    _C.MAV_CMD_DO_SET_STANDARD_MODE: Row("mode", _standard_mode, _standard_mode.__doc__),
    # Ground set-up while disarmed.
    _C.MAV_CMD_PREFLIGHT_CALIBRATION: Row("calibration", _disarmed_only("calibration"),
                                          "sensor calibration: relayed while disarmed, refused while armed"),
    _C.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: Row("reboot", _disarmed_only("reboot"),
                                              "reboot / shutdown: relayed while disarmed, refused while armed"),
    _C.MAV_CMD_PREFLIGHT_STORAGE: Row("parameter_storage", _preflight_storage, _preflight_storage.__doc__),
    # Fly somewhere PX4 chooses the path to: unfiltered.
    **{c: Row("reposition_command", "reposition_commands", "PX4 flies to a point, unfiltered") for c in (
        _C.MAV_CMD_DO_REPOSITION, _C.MAV_CMD_OVERRIDE_GOTO, _C.MAV_CMD_NAV_WAYPOINT, _C.MAV_CMD_DO_CHANGE_ALTITUDE,
        _C.MAV_CMD_DO_ORBIT, _C.MAV_CMD_NAV_LOITER_UNLIM, _C.MAV_CMD_NAV_LOITER_TURNS, _C.MAV_CMD_NAV_LOITER_TIME,
        _C.MAV_CMD_NAV_LOITER_TO_ALT, _C.MAV_CMD_DO_FOLLOW, _C.MAV_CMD_DO_FOLLOW_REPOSITION,
        _C.MAV_CMD_NAV_LAND_LOCAL, _C.MAV_CMD_NAV_TAKEOFF_LOCAL)},
    **{c: Row("autonomous_command", "autonomous_flight", "PX4 flies a path of its own, unfiltered") for c in (
        _C.MAV_CMD_MISSION_START, _C.MAV_CMD_NAV_RETURN_TO_LAUNCH, _C.MAV_CMD_DO_LAND_START,
        _C.MAV_CMD_DO_GO_AROUND, _C.MAV_CMD_NAV_GUIDED_ENABLE, _C.MAV_CMD_DO_AUTOTUNE_ENABLE,
        _C.MAV_CMD_NAV_VTOL_TAKEOFF, _C.MAV_CMD_NAV_VTOL_LAND, _C.MAV_CMD_NAV_PAYLOAD_PLACE)},
    # Named here so the reason is on record (an unlisted command is refused as well).
    **{c: Row("changes_the_vehicle", _REFUSED, "changes a parameter, home, the geofence, the estimate or the "
                                               "actuators behind the filter's back") for c in (
        _C.MAV_CMD_DO_SET_PARAMETER, _C.MAV_CMD_DO_SET_HOME, _C.MAV_CMD_DO_FENCE_ENABLE, _C.MAV_CMD_INJECT_FAILURE,
        _C.MAV_CMD_DO_MOTOR_TEST, _C.MAV_CMD_DO_SET_ACTUATOR, _C.MAV_CMD_DO_SET_SERVO, _C.MAV_CMD_DO_REPEAT_SERVO,
        _C.MAV_CMD_DO_SET_RELAY, _C.MAV_CMD_DO_PARACHUTE, _C.MAV_CMD_DO_VTOL_TRANSITION,
        _C.MAV_CMD_EXTERNAL_POSITION_ESTIMATE)},
}

#: Messages, by name (pymavlink's common dialect).
MESSAGES: dict[str, Row] = {
    "SET_POSITION_TARGET_LOCAL_NED": Row("local_setpoint", _local_setpoint, _local_setpoint.__doc__),
    "SET_POSITION_TARGET_GLOBAL_INT": Row("global_setpoint", "global_setpoints",
                                          "projected about GPS_GLOBAL_ORIGIN, then as a local setpoint"),
    "SET_ATTITUDE_TARGET": Row("attitude_target", "attitude_targets", "attitude bypasses the filter"),
    "MANUAL_CONTROL": Row("manual_control", "manual_control", "stick modes bypass the filter"),
    "RC_CHANNELS_OVERRIDE": Row("rc_override", "rc_override", "RC input bypasses the filter"),
    "COMMAND_LONG": Row("command", _commands, _commands.__doc__),
    "COMMAND_INT": Row("command", _commands, _commands.__doc__),
    "SET_MODE": Row("mode", _set_mode_message, _set_mode_message.__doc__),
    "PARAM_SET": Row("parameter_set", _param_set, _param_set.__doc__),
    "PARAM_EXT_SET": Row("parameter_set", _param_set, _param_set.__doc__),
    "FILE_TRANSFER_PROTOCOL": Row("ftp", _ftp, _ftp.__doc__),
    "GPS_RTCM_DATA": Row("rtk_corrections", "rtk_corrections", "RTK corrections for the GPS"),
    "GPS_INJECT_DATA": Row("rtk_corrections", "rtk_corrections", "RTK corrections for the GPS (older message)"),
    **{m: Row("link", _RELAY, "the link itself: heartbeats, time, pings, acks, radio status") for m in (
        "HEARTBEAT", "SYSTEM_TIME", "TIMESYNC", "PING", "COMMAND_ACK", "RADIO_STATUS", "REQUEST_DATA_STREAM",
        "LOGGING_ACK")},
    **{m: Row("parameters_read", _RELAY, "reads parameters") for m in (
        "PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "PARAM_EXT_REQUEST_READ", "PARAM_EXT_REQUEST_LIST")},
    **{m: Row("mission_transfer", _RELAY, "mission, fence and rally upload / download; flying them is refused")
       for m in ("MISSION_REQUEST_LIST", "MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_COUNT", "MISSION_ITEM",
                 "MISSION_ITEM_INT", "MISSION_ACK", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT",
                 "MISSION_REQUEST_PARTIAL_LIST", "MISSION_WRITE_PARTIAL_LIST")},
    **{m: Row("log_transfer", _RELAY, "flight log listing and download") for m in (
        "LOG_REQUEST_LIST", "LOG_REQUEST_DATA", "LOG_REQUEST_END", "LOG_ERASE")},
    **{m: Row("camera_gimbal", _RELAY, "moves the camera, not the vehicle") for m in (
        "GIMBAL_MANAGER_SET_ATTITUDE", "GIMBAL_MANAGER_SET_MANUAL_CONTROL", "GIMBAL_MANAGER_SET_PITCHYAW")},
    **{m: Row("remote_id", _RELAY, "the operator's Remote ID data") for m in (
        "OPEN_DRONE_ID_OPERATOR_ID", "OPEN_DRONE_ID_SELF_ID", "OPEN_DRONE_ID_SYSTEM",
        "OPEN_DRONE_ID_SYSTEM_UPDATE", "OPEN_DRONE_ID_BASIC_ID")},
    **{m: Row("debug_values", _RELAY, "named debug values: PX4 publishes them to debug topics no flight code "
                                      "reads") for m in (
        "NAMED_VALUE_FLOAT", "NAMED_VALUE_INT", "DEBUG", "DEBUG_VECT", "DEBUG_FLOAT_ARRAY")},
    "PLAY_TUNE": Row("tune", _RELAY, "plays a tune on the buzzer"),
    # Named here so the reason is on record (an unlisted message is refused as well).
    **{m: Row("estimate_input", _REFUSED, "changes what the vehicle believes: position, velocity, home, origin, "
                                          "ranges, battery or traffic") for m in (
        "VISION_POSITION_ESTIMATE", "VISION_SPEED_ESTIMATE", "GLOBAL_VISION_POSITION_ESTIMATE", "ODOMETRY",
        "ATT_POS_MOCAP", "SET_GPS_GLOBAL_ORIGIN", "SET_HOME_POSITION", "DISTANCE_SENSOR", "OPTICAL_FLOW",
        "OPTICAL_FLOW_RAD", "OBSTACLE_DISTANCE", "BATTERY_STATUS", "ADSB_VEHICLE", "GPS_INPUT", "HIL_GPS",
        "HIL_SENSOR", "HIL_STATE_QUATERNION", "HIL_OPTICAL_FLOW", "LANDING_TARGET", "FOLLOW_TARGET")},
    "SERIAL_CONTROL": Row("mavlink_shell", _REFUSED, "PX4's shell runs any command (param set, commander "
                                                     "takeoff): use a direct link"),
    "PARAM_MAP_RC": Row("changes_the_vehicle", _REFUSED, "maps an RC channel onto a parameter"),
}


#: Relayed messages the daemon's dialect (pymavlink's ardupilotmega) does not know, by id: the frame is not
#: decoded, and no other undecodable frame reaches the vehicle.
OUTSIDE_THE_DIALECT: dict[int, tuple[str, Row]] = {
    80: ("COMMAND_CANCEL", Row("link", _RELAY, "cancels a long-running command")),
    400: ("PLAY_TUNE_V2", Row("tune", _RELAY, "plays a tune on the buzzer")),
    412: ("REQUEST_EVENT", Row("link", _RELAY, "asks for missed events (PX4's events protocol, QGC)")),
}


def undecoded_verdict(msgid: int) -> Verdict:
    """The row of a frame that did not decode: relayed only if OUTSIDE_THE_DIALECT lists its id."""
    known = OUTSIDE_THE_DIALECT.get(msgid)
    if known is None:
        return _refuse("undecodable", f"message id {msgid} did not decode")
    return Verdict(known[1].decide, known[1].kind)


def verdict(msg, ctx: Context) -> Verdict:
    """The row of a decoded pymavlink message a ground station sends towards the vehicle (fail closed)."""
    row = MESSAGES.get(msg.get_type())
    if row is None:
        return _refuse("message_unlisted", f"{msg.get_type()} has no row in the policy table")
    return row.verdict(msg, ctx)


def table_markdown() -> str:
    """The policy table, from the rows: messages, commands, modes."""
    def rule_text(row: Row) -> str:
        return " ".join(row.why.split())

    lines = ["| message | row | decided by | why |", "| --- | --- | --- | --- |"]
    rows = {**MESSAGES, **{f"{name} ({i}, not decoded)": r for i, (name, r) in OUTSIDE_THE_DIALECT.items()}}
    lines += [f"| {m} | {r.kind} | {r.decided_by} | {rule_text(r)} |" for m, r in sorted(rows.items())]
    lines += ["", "| command | row | decided by | why |", "| --- | --- | --- | --- |"]
    names = {v: k for k, v in vars(mavlink).items() if k.startswith("MAV_CMD_") and isinstance(v, int)}
    lines += [f"| {names.get(c, c)} ({c}) | {r.kind} | {r.decided_by} | {rule_text(r)} |"
              for c, r in sorted(COMMANDS.items())]
    lines += ["", "| PX4 mode | row | decided by | why |", "| --- | --- | --- | --- |"]
    lines += [f"| {m} | {r.kind} | {r.decided_by} | {rule_text(r)} |" for m, r in MODES.items()]
    lines += ["", "Anything else: refused (message_unlisted, command_unlisted, mode_unknown)."]
    return "\n".join(lines)


if __name__ == "__main__":
    print(table_markdown())
