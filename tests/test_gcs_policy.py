"""The ground-station policy table, row by row, against what PX4 does with each message, command and mode."""

import dataclasses
import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as dialect
from pymavlink.dialects.v20 import common as mavlink

from companion.control import gcs_policy
from companion.config import PolicyConfig
from companion.control.gcs_policy import COMMANDS, MESSAGES, Action, Context, px4_mode, verdict
from companion.control.setpoints import ACCEL_ONLY_MASK

POLICY = PolicyConfig()
ARMED = Context(POLICY, armed=True)
VEL_MASK = 0b1100_0000_0111 | 0b0001_1100_0000  # position and acceleration ignored
POS_MASK = 0b1100_0011_1000 | 0b0001_1100_0000  # velocity and acceleration ignored


def policy(**changes) -> Context:
    return Context(dataclasses.replace(POLICY, **changes), armed=True)


def local(mask):
    return mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, mask, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)


def command(cmd, *params, as_int=False):
    p = [*params, *[0.0] * (7 - len(params))]
    if as_int:
        return mavlink.MAVLink_command_int_message(1, 1, 0, cmd, 0, 0, *p[:4], int(p[4]), int(p[5]), p[6])
    return mavlink.MAVLink_command_long_message(1, 1, cmd, 0, *p)


def set_mode(base_mode, main, sub=0):
    return mavlink.MAVLink_set_mode_message(1, base_mode, (main << 16) | (sub << 24))


def param_set(name, value=1.0):
    return mavlink.MAVLink_param_set_message(1, 1, name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32)


def ftp(opcode):
    return mavlink.MAVLink_file_transfer_protocol_message(0, 1, 1, [0, 0, 0, opcode] + [0] * 247)


def decide(msg, ctx=ARMED):
    v = verdict(msg, ctx)
    return v.action, v.kind


# (message, context, action, row kind). The attack list is here case by case.
ROWS = [
    (local(ACCEL_ONLY_MASK), ARMED, Action.FILTER, "acceleration_setpoint"),
    (local(VEL_MASK), ARMED, Action.FILTER, "velocity_setpoint"),
    (local(VEL_MASK), policy(velocity_setpoints="refuse"), Action.REFUSE, "velocity_setpoint"),
    (local(POS_MASK), ARMED, Action.FILTER, "position_setpoint"),
    (local(POS_MASK), policy(position_setpoints="refuse"), Action.REFUSE, "position_setpoint"),
    (local(0b1101_1111_1111), ARMED, Action.REFUSE, "empty_setpoint"),
    (mavlink.MAVLink_set_position_target_global_int_message(0, 1, 1, 6, 3135, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0),
     ARMED, Action.FILTER, "global_setpoint"),
    (mavlink.MAVLink_set_position_target_global_int_message(0, 1, 1, 6, 3135, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0),
     policy(global_setpoints="refuse"), Action.REFUSE, "global_setpoint"),
    (mavlink.MAVLink_set_attitude_target_message(0, 1, 1, 0, [1, 0, 0, 0], 0, 0, 0, 0.5), ARMED, Action.REFUSE,
     "attitude_target"),
    (mavlink.MAVLink_set_attitude_target_message(0, 1, 1, 0, [1, 0, 0, 0], 0, 0, 0, 0.5),
     policy(attitude_targets="pass"), Action.PASS, "attitude_target"),
    (mavlink.MAVLink_manual_control_message(1, 500, 0, 500, 0, 0), ARMED, Action.REFUSE, "manual_control"),
    (mavlink.MAVLink_rc_channels_override_message(1, 1, *([1500] * 8)), ARMED, Action.REFUSE, "rc_override"),
    # Goto commands PX4 flies unfiltered.
    *[(command(c), ARMED, Action.REFUSE, "reposition_command") for c in (
        mavlink.MAV_CMD_DO_REPOSITION, mavlink.MAV_CMD_OVERRIDE_GOTO, mavlink.MAV_CMD_NAV_WAYPOINT,
        mavlink.MAV_CMD_DO_ORBIT, mavlink.MAV_CMD_DO_CHANGE_ALTITUDE, mavlink.MAV_CMD_NAV_LAND_LOCAL)],
    (command(mavlink.MAV_CMD_NAV_WAYPOINT), policy(reposition_commands="pass"), Action.PASS, "reposition_command"),
    # Paths of PX4's own.
    *[(command(c), ARMED, Action.REFUSE, "autonomous_command") for c in (
        mavlink.MAV_CMD_MISSION_START, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, mavlink.MAV_CMD_DO_LAND_START,
        mavlink.MAV_CMD_DO_AUTOTUNE_ENABLE)],
    (command(mavlink.MAV_CMD_DO_PAUSE_CONTINUE, 1), ARMED, Action.REFUSE, "continue"),
    (command(mavlink.MAV_CMD_DO_PAUSE_CONTINUE, 0), ARMED, Action.PASS, "pause"),
    # Modes: DO_SET_MODE as PX4 reads it, the SET_MODE message, standard modes.
    (command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6), ARMED, Action.PASS, "mode_offboard"),
    (command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 4), ARMED, Action.REFUSE, "mode_autonomous"),  # AUTO.MISSION
    (command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 5), ARMED, Action.REFUSE, "mode_autonomous"),  # AUTO.RTL
    (command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 0), ARMED, Action.REFUSE, "mode_autonomous"),  # AUTO, no sub
    (command(mavlink.MAV_CMD_DO_SET_MODE, 4), ARMED, Action.REFUSE, "mode_autonomous"),  # base AUTO, no custom
    (command(mavlink.MAV_CMD_DO_SET_MODE, 1, 260, 4), ARMED, Action.REFUSE, "mode_autonomous"),  # uint8(260) = 4
    (command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 6), ARMED, Action.PASS, "mode_land_takeoff_hold"),  # AUTO.LAND
    (command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 6), policy(land_and_takeoff_commands="refuse"), Action.REFUSE,
     "mode_land_takeoff_hold"),
    (command(mavlink.MAV_CMD_DO_SET_MODE, 1, 3), ARMED, Action.REFUSE, "mode_manual"),  # POSCTL
    (command(mavlink.MAV_CMD_DO_SET_MODE, 1, 3), policy(manual_modes="pass"), Action.PASS, "mode_manual"),
    (command(mavlink.MAV_CMD_DO_SET_MODE, 64 | 8), ARMED, Action.REFUSE, "mode_manual"),  # base: POSCTL
    (command(mavlink.MAV_CMD_DO_SET_MODE, 1, 2), ARMED, Action.REFUSE, "mode_manual"),  # ALTCTL
    (command(mavlink.MAV_CMD_DO_SET_MODE, 1, 7), ARMED, Action.REFUSE, "mode_manual"),  # STABILIZED
    (command(mavlink.MAV_CMD_DO_SET_MODE, 1, 5), ARMED, Action.REFUSE, "mode_manual"),  # ACRO
    (command(mavlink.MAV_CMD_DO_SET_MODE, 1, math.nan, 4), ARMED, Action.REFUSE, "mode_unknown"),
    (command(mavlink.MAV_CMD_DO_SET_MODE, math.inf, 6), ARMED, Action.REFUSE, "mode_unknown"),
    (command(mavlink.MAV_CMD_DO_SET_MODE, 0, 6), ARMED, Action.REFUSE, "mode_unknown"),  # no mode bit: PX4 refuses
    (command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, math.nan), ARMED, Action.PASS, "mode_offboard"),  # sub not read
    (command(mavlink.MAV_CMD_DO_SET_MODE, 1, 3, math.nan), ARMED, Action.REFUSE, "mode_unknown"),  # POSCTL reads it
    (command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, as_int=True), ARMED, Action.PASS, "mode_offboard"),
    (command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 4, as_int=True), ARMED, Action.REFUSE, "mode_autonomous"),
    (set_mode(1, 4, 4), ARMED, Action.REFUSE, "mode_autonomous"),
    (set_mode(1, 4, 5), ARMED, Action.REFUSE, "mode_autonomous"),
    (set_mode(1, 4, 8), ARMED, Action.REFUSE, "mode_autonomous"),  # FOLLOW_TARGET
    (set_mode(1, 3), ARMED, Action.REFUSE, "mode_manual"),
    (set_mode(1, 6), ARMED, Action.PASS, "mode_offboard"),
    (set_mode(1, 4, 3), ARMED, Action.PASS, "mode_land_takeoff_hold"),  # AUTO.LOITER: PX4's hold
    *[(command(mavlink.MAV_CMD_DO_SET_STANDARD_MODE, m), ARMED, Action.REFUSE, kind) for m, kind in (
        (1, "mode_manual"), (2, "mode_autonomous"), (3, "mode_manual"), (4, "mode_manual"), (5, "mode_autonomous"),
        (6, "mode_autonomous"), (0, "mode_unknown"), (math.nan, "mode_unknown"))],
    (command(mavlink.MAV_CMD_DO_SET_STANDARD_MODE, 7), ARMED, Action.PASS, "mode_land_takeoff_hold"),
    # PX4's own land and take-off: pass unless the config refuses them.
    (command(mavlink.MAV_CMD_NAV_LAND), ARMED, Action.PASS, "land_takeoff_command"),
    (command(mavlink.MAV_CMD_NAV_TAKEOFF), policy(land_and_takeoff_commands="refuse"), Action.REFUSE,
     "land_takeoff_command"),
    # Arming, the emergency stops.
    (command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1), ARMED, Action.PASS, "arm"),
    (command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196), ARMED, Action.REFUSE, "force_arm"),
    (command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0), ARMED, Action.PASS, "disarm"),
    (command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196), ARMED, Action.PASS, "forced_disarm"),
    (command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196), policy(emergency_commands="refuse"), Action.REFUSE,
     "forced_disarm"),
    (command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, math.nan), ARMED, Action.REFUSE, "arm_disarm"),
    (command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, *[math.nan] * 6), ARMED, Action.PASS, "arm"),  # MAVSDK's arm
    (command(mavlink.MAV_CMD_DO_FLIGHTTERMINATION, 1), ARMED, Action.PASS, "flight_termination"),
    (command(mavlink.MAV_CMD_DO_FLIGHTTERMINATION, 1), policy(emergency_commands="refuse"), Action.REFUSE,
     "flight_termination"),
    # Ground set-up: only while disarmed; a parameter reset never.
    (command(mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1), ARMED, Action.REFUSE, "reboot"),
    (command(mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1), Context(POLICY, armed=None), Action.REFUSE, "reboot"),
    (command(mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1), Context(POLICY, armed=False), Action.PASS, "reboot"),
    (command(mavlink.MAV_CMD_PREFLIGHT_CALIBRATION, 1), Context(POLICY, armed=False), Action.PASS, "calibration"),
    (command(mavlink.MAV_CMD_PREFLIGHT_CALIBRATION, 1), ARMED, Action.REFUSE, "calibration"),
    (command(mavlink.MAV_CMD_PREFLIGHT_STORAGE, 1), Context(POLICY, armed=False), Action.PASS, "parameter_storage"),
    (command(mavlink.MAV_CMD_PREFLIGHT_STORAGE, 2), Context(POLICY, armed=False), Action.REFUSE, "parameter_reset"),
    # Behind the filter's back.
    *[(command(c), ARMED, Action.REFUSE, "changes_the_vehicle") for c in (
        mavlink.MAV_CMD_DO_SET_PARAMETER, mavlink.MAV_CMD_DO_SET_HOME, mavlink.MAV_CMD_INJECT_FAILURE,
        mavlink.MAV_CMD_DO_MOTOR_TEST, mavlink.MAV_CMD_EXTERNAL_POSITION_ESTIMATE)],
    (command(31999), ARMED, Action.REFUSE, "command_unlisted"),
    (command(mavlink.MAV_CMD_REQUEST_MESSAGE, 33), ARMED, Action.PASS, "request"),
    (command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 33, 1e5), ARMED, Action.PASS, "request"),
    # Parameters.
    *[(param_set(n, 60.0), ARMED, Action.REFUSE, "protected_parameter") for n in (
        "COM_OF_LOSS_T", "COM_OBL_RC_ACT", "NAV_DLL_ACT", "EKF2_EV_CTRL", "MPC_XY_VEL_MAX", "CBRK_SUPPLY_CHK",
        "MAV_SYS_ID", "BAT1_N_CELLS", "SENS_BOARD_ROT")],
    (param_set("COM_OF_LOSS_T"), Context(POLICY, armed=False), Action.REFUSE, "protected_parameter"),  # always
    (param_set("MIS_TAKEOFF_ALT"), ARMED, Action.PASS, "parameter_set"),
    (param_set("LNDMC_Z_VEL_MAX"), ARMED, Action.PASS, "parameter_set"),
    (mavlink.MAVLink_param_set_message(1, 1, b"\xff\xfe", 1.0, 9), ARMED, Action.REFUSE, "parameter_name"),
    (mavlink.MAVLink_param_ext_set_message(1, 1, b"EKF2_HGT_REF", b"1", 6), ARMED, Action.REFUSE,
     "protected_parameter"),
    # FTP: reads pass, writes do not.
    *[(ftp(op), ARMED, Action.PASS, "ftp_read") for op in (3, 4, 5, 15)],
    *[(ftp(op), ARMED, Action.REFUSE, "ftp_write") for op in (6, 7, 8, 13)],
    # What the vehicle believes.
    *[(msg, ARMED, Action.REFUSE, "estimate_input") for msg in (
        mavlink.MAVLink_vision_position_estimate_message(0, 0, 0, 0, 0, 0, 0),
        mavlink.MAVLink_set_gps_global_origin_message(1, 0, 0, 0),
        mavlink.MAVLink_battery_status_message(0, 0, 0, 0, [0] * 10, 0, 0, 0, 2),
        mavlink.MAVLink_distance_sensor_message(0, 0, 0, 0, 0, 0, 0, 0))],
    (mavlink.MAVLink_serial_control_message(10, 0, 0, 0, 0, [0] * 70), ARMED, Action.REFUSE, "mavlink_shell"),
    (mavlink.MAVLink_gps_rtcm_data_message(0, 0, [0] * 180), ARMED, Action.PASS, "rtk_corrections"),
    (mavlink.MAVLink_gps_rtcm_data_message(0, 0, [0] * 180), policy(rtk_corrections="refuse"), Action.REFUSE,
     "rtk_corrections"),
    (mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3), ARMED, Action.PASS, "link"),
    (mavlink.MAVLink_statustext_message(6, b"hello"), ARMED, Action.REFUSE, "message_unlisted"),
]


@pytest.mark.parametrize("msg, ctx, action, kind", ROWS, ids=[f"{i}-{r[3]}-{r[2].value}" for i, r in enumerate(ROWS)])
def test_every_policy_row(msg, ctx, action, kind):
    assert decide(msg, ctx) == (action, kind)


@pytest.mark.parametrize("base, main, sub, mode", [
    (1, 6, 0, "OFFBOARD"), (1, 4, 0, "AUTO.MISSION"), (1, 4, 3, "AUTO.LOITER"), (1, 4, 7, None), (1, 4, 1, None),
    (1, 4, 10, None), (1, 4, 11, "EXTERNAL1"), (1, 4, 18, "EXTERNAL8"), (1, 3, 1, "POSCTL"), (1, 9, 0, None),
    (1, 10, 0, None), (1 | 4, 6, 0, "OFFBOARD"), (4, 6, 0, "AUTO.MISSION"), (64, 0, 0, "MANUAL"),
    (64 | 16, 0, 0, "STABILIZED"), (64 | 8 | 16, 0, 0, "POSCTL"), (0, 4, 4, None), (128, 6, 0, None),
])
def test_modes_are_decoded_as_px4s_commander_does(base, main, sub, mode):
    """Commander.cpp, VEHICLE_CMD_DO_SET_MODE: the custom bit first, then AUTO, then MANUAL_INPUT."""
    assert px4_mode(base, main, sub) == mode


def test_every_message_row_names_a_message_of_the_daemons_dialect_and_every_mode_a_px4_mode():
    names = {c.msgname for c in dialect.mavlink_map.values()}
    assert set(MESSAGES) <= names
    assert not {name for name, _ in gcs_policy.OUTSIDE_THE_DIALECT.values()} & names
    assert all(i not in dialect.mavlink_map for i in gcs_policy.OUTSIDE_THE_DIALECT)
    decodable = {px4_mode(1, main, sub) for main in range(256) for sub in range(256)} - {None}
    assert set(gcs_policy.MODES) == decodable  # a row for every mode PX4 can be switched to, and no other


def test_every_config_key_of_the_policy_names_rows_and_every_row_key_is_a_config_key():
    keys = {f.name for f in dataclasses.fields(PolicyConfig)}
    named = {r.decide for r in [*MESSAGES.values(), *COMMANDS.values(), *gcs_policy.MODES.values()]
             if isinstance(r.decide, str) and not isinstance(r.decide, Action)}
    # velocity / position setpoints and the pause rule name their keys inside rules
    assert named <= keys and keys - named == {"velocity_setpoints", "position_setpoints"}


def test_the_printed_table_has_every_row():
    text = gcs_policy.table_markdown()
    assert all(f"| {m} |" in text for m in MESSAGES)
    assert all(f"({c}) |" in text for c in COMMANDS)
    assert "| AUTO.RTL | mode_autonomous | policy.autonomous_flight |" in text


# -- through the daemon: everything a ground station can send at an armed vehicle ---------------------

#: What must reach the vehicle when sent with every field 0 (the independent statement of the table's relay
#: rows): the link, parameter reads, mission / log / FTP-read transfer, camera and gimbal, Remote ID, debug
#: values, tunes, RTK corrections.
RELAYED_WHEN_ZERO = {
    "HEARTBEAT", "SYSTEM_TIME", "TIMESYNC", "PING", "COMMAND_ACK", "RADIO_STATUS", "REQUEST_DATA_STREAM",
    "LOGGING_ACK", "PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "PARAM_EXT_REQUEST_READ", "PARAM_EXT_REQUEST_LIST",
    "MISSION_REQUEST_LIST", "MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_COUNT", "MISSION_ITEM",
    "MISSION_ITEM_INT", "MISSION_ACK", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT", "MISSION_REQUEST_PARTIAL_LIST",
    "MISSION_WRITE_PARTIAL_LIST", "LOG_REQUEST_LIST", "LOG_REQUEST_DATA", "LOG_REQUEST_END", "LOG_ERASE",
    "FILE_TRANSFER_PROTOCOL", "GIMBAL_MANAGER_SET_ATTITUDE", "GIMBAL_MANAGER_SET_MANUAL_CONTROL",
    "GIMBAL_MANAGER_SET_PITCHYAW", "OPEN_DRONE_ID_OPERATOR_ID", "OPEN_DRONE_ID_SELF_ID", "OPEN_DRONE_ID_SYSTEM",
    "OPEN_DRONE_ID_SYSTEM_UPDATE", "OPEN_DRONE_ID_BASIC_ID", "NAMED_VALUE_FLOAT", "NAMED_VALUE_INT", "DEBUG",
    "DEBUG_VECT", "DEBUG_FLOAT_ARRAY", "PLAY_TUNE", "GPS_RTCM_DATA", "GPS_INJECT_DATA",
}
#: Commands that must reach the vehicle with every parameter 0 (armed): requests, camera and gimbal, logging,
#: the mission item pointer, a normal disarm, PX4's land / take-off / pause, flight termination (0: none).
RELAYED_COMMANDS_WHEN_ZERO = {
    "MAV_CMD_REQUEST_MESSAGE", "MAV_CMD_SET_MESSAGE_INTERVAL", "MAV_CMD_GET_MESSAGE_INTERVAL",
    "MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES", "MAV_CMD_REQUEST_PROTOCOL_VERSION", "MAV_CMD_REQUEST_CAMERA_INFORMATION",
    "MAV_CMD_REQUEST_CAMERA_SETTINGS", "MAV_CMD_REQUEST_STORAGE_INFORMATION", "MAV_CMD_REQUEST_CAMERA_CAPTURE_STATUS",
    "MAV_CMD_REQUEST_FLIGHT_INFORMATION", "MAV_CMD_REQUEST_VIDEO_STREAM_INFORMATION",
    "MAV_CMD_REQUEST_VIDEO_STREAM_STATUS", "MAV_CMD_RUN_PREARM_CHECKS", "MAV_CMD_IMAGE_START_CAPTURE",
    "MAV_CMD_IMAGE_STOP_CAPTURE", "MAV_CMD_VIDEO_START_CAPTURE", "MAV_CMD_VIDEO_STOP_CAPTURE",
    "MAV_CMD_VIDEO_START_STREAMING", "MAV_CMD_VIDEO_STOP_STREAMING", "MAV_CMD_SET_CAMERA_MODE",
    "MAV_CMD_SET_CAMERA_ZOOM", "MAV_CMD_SET_CAMERA_FOCUS", "MAV_CMD_DO_DIGICAM_CONTROL", "MAV_CMD_DO_DIGICAM_CONFIGURE",
    "MAV_CMD_DO_TRIGGER_CONTROL", "MAV_CMD_DO_SET_CAM_TRIGG_DIST", "MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL",
    "MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW", "MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE", "MAV_CMD_LOGGING_START",
    "MAV_CMD_LOGGING_STOP", "MAV_CMD_DO_SET_MISSION_CURRENT", "MAV_CMD_COMPONENT_ARM_DISARM", "MAV_CMD_NAV_TAKEOFF",
    "MAV_CMD_NAV_LAND", "MAV_CMD_DO_PAUSE_CONTINUE", "MAV_CMD_DO_FLIGHTTERMINATION",
}


def zero_message(cls):
    """A message of class `cls` with every field 0 (empty strings, zero arrays)."""
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    args = []
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes):
        args.append(b"" if ftype == "char" else [0] * lengths[name] if lengths[name] else 0)
    return cls(*args)


@pytest.fixture
def armed_daemon():
    """A daemon (links not opened) whose autopilot 1/1 is armed in OFFBOARD, with a GCS endpoint "gcs"; the
    frames it sends on its own are recorded as (endpoint, message)."""
    from companion.config import config_from_dict
    from companion.daemon import VEHICLE, Daemon
    from companion.link.frames import FrameSplitter

    daemon = Daemon(config_from_dict({"vehicle": {"url": "udpin:127.0.0.1:14969"},
                                      "ground_stations": [{"name": "gcs", "url": "udpin:127.0.0.1:14968"}]}), None)
    sent = []
    daemon.relay.send_own = lambda raw, endpoint=None: sent.append((endpoint, FrameSplitter().feed(
        raw, final=True)[0].message())) or [endpoint]
    vehicle = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    hb = mavlink.MAVLink_heartbeat_message(2, 12, mavlink.MAV_MODE_FLAG_SAFETY_ARMED | 1, 6 << 16, 4, 3)
    daemon.relay.handle(VEHICLE, FrameSplitter().feed(hb.pack(vehicle), final=True)[0])
    assert daemon.vehicle_armed is True
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)

    def send(msg) -> bool:
        """True if the frame reached the vehicle link unchanged."""
        frame = FrameSplitter().feed(msg.pack(gcs), final=True)[0]
        return VEHICLE in daemon.relay.handle("gcs", frame)

    return daemon, send, sent


def test_of_every_message_of_the_dialect_sent_at_an_armed_vehicle_only_the_relay_rows_reach_it(armed_daemon):
    daemon, send, _ = armed_daemon
    reached = set()
    for cls in dialect.mavlink_map.values():
        if cls.msgname in ("SETUP_SIGNING",):
            continue
        if send(zero_message(cls)):
            reached.add(cls.msgname)
    assert reached == RELAYED_WHEN_ZERO
    assert daemon.relay.counters.intercept_errors == 0


def test_of_every_command_sent_at_an_armed_vehicle_only_the_relay_rows_reach_it(armed_daemon):
    daemon, send, sent = armed_daemon
    commands = {v: k for k, v in vars(dialect).items() if k.startswith("MAV_CMD_") and isinstance(v, int)
                and k not in ("MAV_CMD_ENUM_END",)}
    for as_int in (False, True):
        reached = {commands[c] for c in commands if send(command(c, as_int=as_int))}
        assert reached == RELAYED_COMMANDS_WHEN_ZERO, as_int
    acks = [m for e, m in sent if e == "gcs" and m.get_type() == "COMMAND_ACK"]
    refused = 2 * (len(commands) - len(RELAYED_COMMANDS_WHEN_ZERO))
    assert len(acks) == refused and all(a.result == mavlink.MAV_RESULT_DENIED for a in acks)


def test_refusals_are_answered_as_each_protocol_expects(armed_daemon):
    from companion.daemon import VEHICLE

    daemon, send, sent = armed_daemon
    assert not send(param_set("COM_OF_LOSS_T", 60.0))
    # The vehicle is asked for the parameter: the GCS hears its unchanged value, a failed write.
    (endpoint, ask), = [(e, m) for e, m in sent if m.get_type() == "PARAM_REQUEST_READ"]
    assert endpoint == VEHICLE and ask.param_id == "COM_OF_LOSS_T" and ask.param_index == -1
    assert (ask.target_system, ask.target_component) == (1, 1)
    request = [0x34, 0x12, 7, 7] + [0] * 247  # seq 0x1234, session 7, opcode 7 (WriteFile)
    assert not send(mavlink.MAVLink_file_transfer_protocol_message(0, 1, 1, request))
    (endpoint, nak), = [(e, m) for e, m in sent if m.get_type() == "FILE_TRANSFER_PROTOCOL"]
    assert endpoint == "gcs" and (nak.target_system, nak.target_component) == (255, 190)
    assert list(nak.payload[:5]) == [0x35, 0x12, 7, 129, 1] and nak.payload[5] == 7 and nak.payload[12] == 9
    assert not send(command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH))
    ack = [m for e, m in sent if m.get_type() == "COMMAND_ACK"][-1]
    assert ack.command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH and ack.result == mavlink.MAV_RESULT_DENIED
    assert daemon.counters.refused == {"protected_parameter": 1, "ftp_write": 1, "autonomous_command": 1}


def test_a_frame_for_another_ground_station_only_is_not_the_vehicles_business(armed_daemon):
    """Routed to another GCS's system, not to the vehicle: relayed there, whatever it is."""
    from companion.link.frames import FrameSplitter

    daemon, _, _ = armed_daemon
    daemon.relay.table.learn("other", 42, 1)
    daemon.relay.endpoints["other"] = daemon.relay.endpoints["gcs"]
    frame = FrameSplitter().feed(mavlink.MAVLink_command_long_message(
        42, 1, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, 0, 0, 0, 0, 0, 0, 0, 0).pack(
        mavlink.MAVLink(None, srcSystem=255, srcComponent=190)), final=True)[0]
    assert daemon.relay.handle("gcs", frame) == ["other"]
    assert daemon.counters.refused == {}


def test_a_refusal_is_answered_only_in_the_vehicles_name_or_the_companions(armed_daemon):
    """An RTL to a system nobody has heard (flooded, so it would reach the vehicle) is refused and answered from
    the companion, not in the name of a system the sender made up; the answering identities stay few."""
    daemon, send, sent = armed_daemon
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    from companion.link.frames import FrameSplitter

    for target in range(2, 200):
        frame = FrameSplitter().feed(mavlink.MAVLink_command_long_message(
            target, target, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, 0, 0, 0, 0, 0, 0, 0, 0).pack(gcs), final=True)[0]
        assert "vehicle" not in daemon.relay.handle("gcs", frame)
    acks = [m for e, m in sent if m.get_type() == "COMMAND_ACK"]
    assert len(acks) == 198 and {(a.get_srcSystem(), a.get_srcComponent()) for a in acks} == {(1, 191)}
    assert len(daemon._encoders) <= 3
