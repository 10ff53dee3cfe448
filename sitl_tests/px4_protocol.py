"""PX4's MAVLink conventions, as the simulated vehicle speaks them.

Pure functions and constants, no sockets: PX4 custom-mode encoding (``px4_custom_mode.h``), the
decoding of ``SET_POSITION_TARGET_LOCAL_NED`` / ``SET_ATTITUDE_TARGET`` into a typed setpoint the way
PX4's ``mavlink_receiver.cpp`` does it, the offboard stream monitor commander uses to allow the
switch into OFFBOARD and to detect stream loss, and the small parameter set the vehicle serves.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from enum import IntEnum

from pymavlink.dialects.v20 import common as mavlink

# --- custom modes (px4_custom_mode.h) -----------------------------------------------------------


class MainMode(IntEnum):
    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7
    RATTITUDE = 8
    TERMINATION = 9


class AutoSubMode(IntEnum):
    NONE = 0
    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6
    FOLLOW_TARGET = 8
    PRECLAND = 9
    VTOL_TAKEOFF = 10


class FlightMode(IntEnum):
    """The modes the simulated vehicle can be in (PX4 nav states it implements)."""

    POSCTL = 1
    OFFBOARD = 2
    HOLD = 3  # AUTO.LOITER
    TAKEOFF = 4  # AUTO.TAKEOFF
    LAND = 5  # AUTO.LAND
    RTL = 6  # AUTO.RTL


_MODE_TO_PX4 = {
    FlightMode.POSCTL: (MainMode.POSCTL, AutoSubMode.NONE),
    FlightMode.OFFBOARD: (MainMode.OFFBOARD, AutoSubMode.NONE),
    FlightMode.HOLD: (MainMode.AUTO, AutoSubMode.LOITER),
    FlightMode.TAKEOFF: (MainMode.AUTO, AutoSubMode.TAKEOFF),
    FlightMode.LAND: (MainMode.AUTO, AutoSubMode.LAND),
    FlightMode.RTL: (MainMode.AUTO, AutoSubMode.RTL),
}


def encode_custom_mode(mode: FlightMode) -> int:
    """HEARTBEAT.custom_mode for a mode: main mode in bits 16-23, sub mode in bits 24-31."""
    main, sub = _MODE_TO_PX4[mode]
    return (int(main) << 16) | (int(sub) << 24)


def decode_custom_mode(custom_mode: int) -> tuple[int, int]:
    """(main_mode, sub_mode) of a PX4 custom_mode word."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def mode_from_px4(main_mode: int, sub_mode: int) -> FlightMode | None:
    """The simulated mode a DO_SET_MODE request names, or None where the sim has no such mode.

    POSCTL is flown from MANUAL_CONTROL sticks. MANUAL / ALTCTL / STABILIZED / ACRO (attitude-level
    stick modes) are not simulated and are refused.
    """
    if main_mode == MainMode.AUTO:
        return {
            AutoSubMode.LOITER: FlightMode.HOLD,
            AutoSubMode.TAKEOFF: FlightMode.TAKEOFF,
            AutoSubMode.LAND: FlightMode.LAND,
            AutoSubMode.RTL: FlightMode.RTL,
        }.get(sub_mode)
    return {MainMode.POSCTL: FlightMode.POSCTL, MainMode.OFFBOARD: FlightMode.OFFBOARD}.get(main_mode)


def mode_name(mode: FlightMode) -> str:
    return {
        FlightMode.POSCTL: "POSCTL",
        FlightMode.OFFBOARD: "OFFBOARD",
        FlightMode.HOLD: "AUTO.LOITER",
        FlightMode.TAKEOFF: "AUTO.TAKEOFF",
        FlightMode.LAND: "AUTO.LAND",
        FlightMode.RTL: "AUTO.RTL",
    }[mode]


# --- capabilities ---------------------------------------------------------------------------------

#: AUTOPILOT_VERSION.capabilities. No FTP, missions or geofence: the sim does not implement them,
#: and MAVSDK would otherwise try to use them.
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)

#: PX4 packs its version as major<<24 | minor<<16 | patch<<8 | type (0xFF = release).
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 0xFF


# --- setpoints ------------------------------------------------------------------------------------

TYPEMASK_POSITION = 0x7
TYPEMASK_VELOCITY = 0x38
TYPEMASK_ACCELERATION = 0x1C0
TYPEMASK_FORCE = mavlink.POSITION_TARGET_TYPEMASK_FORCE_SET
TYPEMASK_YAW = mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
TYPEMASK_YAW_RATE = mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE

#: MAVSDK's Offboard.set_acceleration_ned type mask: position, velocity, yaw and yaw rate ignored.
TYPEMASK_ACCEL_ONLY = 3135
#: Velocity setpoint (MAVSDK set_velocity_ned): position, acceleration and yaw rate ignored, yaw used.
TYPEMASK_VEL_ONLY = TYPEMASK_POSITION | TYPEMASK_ACCELERATION | TYPEMASK_YAW_RATE  # 2503
#: Position setpoint (MAVSDK set_position_ned): velocity, acceleration and yaw rate ignored.
TYPEMASK_POS_ONLY = TYPEMASK_VELOCITY | TYPEMASK_ACCELERATION | TYPEMASK_YAW_RATE  # 2552

NAN = float("nan")


@dataclass(frozen=True)
class Setpoint:
    """One offboard trajectory setpoint in local NED; NaN components are not controlled.

    Mirrors PX4's ``trajectory_setpoint``: position (m), velocity (m/s), kinematic acceleration
    (m/s^2, no gravity term), yaw (rad), yaw rate (rad/s). ``attitude_q_wxyz``/``thrust`` are set
    only for SET_ATTITUDE_TARGET, which the dynamics turn into an acceleration.
    """

    position_ned: tuple[float, float, float] = (NAN, NAN, NAN)
    velocity_ned: tuple[float, float, float] = (NAN, NAN, NAN)
    accel_ned: tuple[float, float, float] = (NAN, NAN, NAN)
    yaw_rad: float = NAN
    yaw_rate_rps: float = NAN
    attitude_q_wxyz: tuple[float, float, float, float] | None = None
    thrust: float = NAN

    @property
    def has_position(self) -> bool:
        return any(math.isfinite(c) for c in self.position_ned)

    @property
    def has_velocity(self) -> bool:
        return any(math.isfinite(c) for c in self.velocity_ned)

    @property
    def has_acceleration(self) -> bool:
        return any(math.isfinite(c) for c in self.accel_ned)


def addressed_to_us(target_system: int, target_component: int, sysid: int, compid: int) -> bool:
    """PX4's acceptance rule for setpoints: our ids, or 0 as a wildcard (mavlink_receiver.cpp)."""
    return target_system in (0, sysid) and target_component in (0, compid)


def _rotate(q_wxyz, v):
    w, x, y, z = q_wxyz
    vx, vy, vz = v
    # v' = q v q*, written out for a unit quaternion.
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (
        vx + w * tx + (y * tz - z * ty),
        vy + w * ty + (z * tx - x * tz),
        vz + w * tz + (x * ty - y * tx),
    )


def decode_position_target(msg, q_body_to_ned_wxyz) -> tuple[Setpoint | None, str]:
    """SET_POSITION_TARGET_LOCAL_NED -> (Setpoint, "") or (None, why it is ignored).

    Follows PX4: MAV_FRAME_LOCAL_NED is taken as is; MAV_FRAME_BODY_NED rotates velocity and
    acceleration by the vehicle attitude and ignores position; other frames, non-finite values,
    an acceleration with the force bit, or a mask that ignores everything are rejected. Target
    ids are checked by the caller.
    """
    values = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz, msg.yaw)
    if not all(math.isfinite(v) for v in values):
        return None, "non_finite"
    mask = msg.type_mask

    def pick(bit, value, fill=NAN):
        return fill if mask & bit else value

    m = mavlink
    if msg.coordinate_frame == m.MAV_FRAME_LOCAL_NED:
        pos = (pick(1, msg.x), pick(2, msg.y), pick(4, msg.z))
        vel = (pick(8, msg.vx), pick(16, msg.vy), pick(32, msg.vz))
        acc = (pick(64, msg.afx), pick(128, msg.afy), pick(256, msg.afz))
    elif msg.coordinate_frame == m.MAV_FRAME_BODY_NED:
        pos = (NAN, NAN, NAN)
        if mask & TYPEMASK_VELOCITY:
            vel = (NAN, NAN, NAN)
        else:
            vel = _rotate(q_body_to_ned_wxyz, (msg.vx, msg.vy, msg.vz))
        if mask & TYPEMASK_ACCELERATION:
            acc = (NAN, NAN, NAN)
        else:
            acc = _rotate(q_body_to_ned_wxyz, (msg.afx, msg.afy, msg.afz))
    else:
        return None, f"frame_{msg.coordinate_frame}_unsupported"
    sp = Setpoint(
        position_ned=pos,
        velocity_ned=vel,
        accel_ned=acc,
        yaw_rad=pick(TYPEMASK_YAW, msg.yaw),
        yaw_rate_rps=pick(TYPEMASK_YAW_RATE, msg.yaw_rate),
    )
    return _accept(sp, mask)


def _accept(sp: Setpoint, mask: int) -> tuple[Setpoint | None, str]:
    """PX4's last checks on a decoded setpoint: no force setpoints, something to track."""
    if sp.has_acceleration and mask & TYPEMASK_FORCE:
        return None, "force_not_supported"
    if not (sp.has_position or sp.has_velocity or sp.has_acceleration):
        return None, "invalid_mask"
    return sp, ""


GLOBAL_INT_FRAMES = (
    mavlink.MAV_FRAME_GLOBAL_INT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
)


def decode_position_target_global(msg, global_to_ned) -> tuple[Setpoint | None, str]:
    """SET_POSITION_TARGET_GLOBAL_INT -> Setpoint, as PX4's mavlink_receiver does it.

    The position is used only when none of x/y/z is ignored; lat/lon are projected into the local
    frame by ``global_to_ned(lat_deg, lon_deg, alt_m, frame) -> (n, e, d)`` (the caller knows the
    origin and what altitude each frame means). Velocity and acceleration are NED.
    """
    if msg.coordinate_frame not in GLOBAL_INT_FRAMES:
        return None, f"frame_{msg.coordinate_frame}_unsupported"
    mask = msg.type_mask
    if not all(math.isfinite(v) for v in (msg.alt, msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz)):
        return None, "non_finite"
    pos = (NAN, NAN, NAN)
    if not mask & TYPEMASK_POSITION:
        pos = tuple(global_to_ned(msg.lat_int * 1e-7, msg.lon_int * 1e-7, msg.alt, msg.coordinate_frame))

    def pick(bit, value):
        return NAN if mask & bit else value

    sp = Setpoint(
        position_ned=pos,
        velocity_ned=(pick(8, msg.vx), pick(16, msg.vy), pick(32, msg.vz)),
        accel_ned=(pick(64, msg.afx), pick(128, msg.afy), pick(256, msg.afz)),
        yaw_rad=pick(TYPEMASK_YAW, msg.yaw),
        yaw_rate_rps=pick(TYPEMASK_YAW_RATE, msg.yaw_rate),
    )
    return _accept(sp, mask)


def decode_attitude_target(msg) -> tuple[Setpoint | None, str]:
    """SET_ATTITUDE_TARGET -> Setpoint, minimally: the attitude quaternion and collective thrust.

    The attitude (type_mask bit 7 clear) and thrust (bit 6 clear) are required; body rates, if
    given, are only a feed-forward in PX4 and are ignored here (the sim has no attitude dynamics).
    A rate-only target (attitude ignored) cannot be simulated and is refused.
    """
    mask = msg.type_mask
    if mask & 0x80 or mask & 0x40:
        return None, "attitude_or_thrust_ignored"
    q = tuple(float(c) for c in msg.q)
    if not all(math.isfinite(c) for c in q) or not math.isfinite(msg.thrust):
        return None, "non_finite"
    n = math.sqrt(sum(c * c for c in q))
    if n < 1e-6:
        return None, "bad_quaternion"
    return Setpoint(attitude_q_wxyz=tuple(c / n for c in q), thrust=float(msg.thrust)), ""


class OffboardStreamMonitor:
    """Tracks the arrival of offboard setpoints, as commander's offboard_control_update does.

    PX4 (v1.14+) marks the offboard signal available as soon as a setpoint arrives and keeps it
    available for COM_OF_LOSS_T after the last one (a hysteresis only on the true -> false edge),
    so OFFBOARD can be entered while ``available`` and is left (failsafe) once ``lost``. That is
    ``min_setpoints=1``, the default, and what MAVSDK relies on when it calls ``Offboard.start``
    right after the first ``set_*``. ``min_setpoints=N`` asks for a real stream instead: N
    setpoints within the last COM_OF_LOSS_T (e.g. N=2 with COM_OF_LOSS_T=1 s is ">= 2 Hz").
    """

    def __init__(self, min_setpoints: int = 1):
        if min_setpoints < 1:
            raise ValueError("min_setpoints must be >= 1")
        self.min_setpoints = min_setpoints
        self._arrivals: deque[float] = deque(maxlen=max(16, 4 * min_setpoints))

    def note(self, t_s: float) -> None:
        self._arrivals.append(t_s)

    def last_s(self) -> float | None:
        return self._arrivals[-1] if self._arrivals else None

    def available(self, t_s: float, loss_timeout_s: float) -> bool:
        """May the vehicle switch into (or arm in) OFFBOARD now?"""
        recent = sum(1 for a in self._arrivals if t_s - a <= loss_timeout_s)
        return recent >= self.min_setpoints

    def lost(self, t_s: float, loss_timeout_s: float) -> bool:
        last = self.last_s()
        return last is None or t_s - last > loss_timeout_s
