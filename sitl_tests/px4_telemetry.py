"""The telemetry streams the simulated vehicle sends, encoded as PX4 sends them.

Each stream is a function ``(mav, sample, status) -> None`` that sends one message; the vehicle
schedules them at the rates in ``DEFAULT_RATES_HZ`` (changeable by MAV_CMD_SET_MESSAGE_INTERVAL).

Frames: LOCAL_POSITION_NED is local NED position / velocity. ODOMETRY is sent as PX4 v1.14+
sends its estimator output (streams/ODOMETRY.hpp): ``frame_id = MAV_FRAME_LOCAL_NED`` (pose in local
NED, quaternion body FRD -> NED), ``child_frame_id = MAV_FRAME_LOCAL_NED`` with the velocity in
local NED, ``estimator_type = MAV_ESTIMATOR_TYPE_AUTOPILOT``, covariances NaN except the
diagonal variances (the configured sensor noise squared). With ``odometry_body_velocity`` the
older PX4 (<= v1.13) layout is sent instead: ``child_frame_id = MAV_FRAME_BODY_FRD`` and the
velocity rotated into the body FRD frame. Consumers must read ``child_frame_id``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sitl_tests.dynamics import quat_wxyz_from_euler

EARTH_RADIUS_M = 6371000.0

#: PX4 SITL's default home (Zurich), used for GLOBAL_POSITION_INT / HOME_POSITION.
HOME_LAT_DEG = 47.397742
HOME_LON_DEG = 8.545594
HOME_ALT_AMSL_M = 488.0


@dataclass(frozen=True)
class TelemetrySample:
    """What the estimator reports at one instant (noise and latency already applied)."""

    t_s: float
    p_ned: np.ndarray
    v_ned: np.ndarray
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    rates_frd_rps: tuple[float, float, float]


@dataclass
class VehicleStatus:
    """Commander state that telemetry reports."""

    sysid: int
    base_mode: int
    custom_mode: int
    system_status: int
    landed_state: int
    home_ned: np.ndarray
    boot_time_s: float
    estimator_type: int = mavlink.MAV_ESTIMATOR_TYPE_AUTOPILOT
    odometry_body_velocity: bool = False
    pos_var_m2: float = 0.0
    vel_var_m2ps2: float = 0.0
    att_var_rad2: float = 0.0


def _ms(t_s: float) -> int:
    return int(t_s * 1000.0) & 0xFFFFFFFF


def _us(t_s: float) -> int:
    return int(t_s * 1e6)


def ned_to_global(p_ned) -> tuple[float, float, float]:
    """Flat-earth (lat_deg, lon_deg, alt_amsl_m) of a local NED point around the home origin."""
    lat = HOME_LAT_DEG + math.degrees(p_ned[0] / EARTH_RADIUS_M)
    lon = HOME_LON_DEG + math.degrees(p_ned[1] / (EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))))
    return lat, lon, HOME_ALT_AMSL_M - p_ned[2]


def global_to_ned(lat_deg: float, lon_deg: float, alt_amsl_m: float) -> tuple[float, float, float]:
    """Inverse of ned_to_global."""
    n = math.radians(lat_deg - HOME_LAT_DEG) * EARTH_RADIUS_M
    e = math.radians(lon_deg - HOME_LON_DEG) * EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))
    return n, e, HOME_ALT_AMSL_M - alt_amsl_m


def send_heartbeat(mav, sample, st: VehicleStatus) -> None:
    mav.heartbeat_send(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, st.base_mode, st.custom_mode,
        st.system_status,
    )


_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
    | mavlink.MAV_SYS_STATUS_PREARM_CHECK
)


def send_sys_status(mav, sample, st: VehicleStatus) -> None:
    # Everything present, enabled and healthy: MAVSDK's Health reads gyro/accel/mag calibration,
    # local/global position and armability (PREARM_CHECK) from these bits.
    mav.sys_status_send(_SENSORS, _SENSORS, _SENSORS, 100, 16200, 500, 90, 0, 0, 0, 0, 0, 0)


def send_extended_sys_state(mav, sample, st: VehicleStatus) -> None:
    mav.extended_sys_state_send(mavlink.MAV_VTOL_STATE_UNDEFINED, st.landed_state)


def send_attitude(mav, s: TelemetrySample, st: VehicleStatus) -> None:
    mav.attitude_send(_ms(s.t_s), s.roll_rad, s.pitch_rad, s.yaw_rad, *s.rates_frd_rps)


def send_attitude_quaternion(mav, s: TelemetrySample, st: VehicleStatus) -> None:
    q = quat_wxyz_from_euler(s.roll_rad, s.pitch_rad, s.yaw_rad)
    mav.attitude_quaternion_send(_ms(s.t_s), *q, *s.rates_frd_rps, [0.0, 0.0, 0.0, 0.0])


def send_local_position_ned(mav, s: TelemetrySample, st: VehicleStatus) -> None:
    mav.local_position_ned_send(_ms(s.t_s), *map(float, s.p_ned), *map(float, s.v_ned))


def send_odometry(mav, s: TelemetrySample, st: VehicleStatus) -> None:
    q = quat_wxyz_from_euler(s.roll_rad, s.pitch_rad, s.yaw_rad)
    if st.odometry_body_velocity:
        child, v = mavlink.MAV_FRAME_BODY_FRD, _ned_to_body(q, s.v_ned)
    else:
        child, v = mavlink.MAV_FRAME_LOCAL_NED, tuple(float(c) for c in s.v_ned)
    pose_cov = [math.nan] * 21
    vel_cov = [math.nan] * 21
    for i in (0, 6, 11):  # upper-right-triangle indices of the diagonal's first three entries
        pose_cov[i], vel_cov[i] = st.pos_var_m2, st.vel_var_m2ps2
    for i in (15, 18, 20):
        pose_cov[i] = st.att_var_rad2
    mav.odometry_send(
        _us(s.t_s), mavlink.MAV_FRAME_LOCAL_NED, child, *map(float, s.p_ned), list(q), *v,
        *s.rates_frd_rps, pose_cov, vel_cov, 0, st.estimator_type, 100,
    )


def _ned_to_body(q_wxyz, v):
    w, x, y, z = q_wxyz
    # R^T v for the body->NED rotation of q.
    r = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
    return tuple(float(c) for c in r.T @ np.asarray(v, float))


def send_global_position_int(mav, s: TelemetrySample, st: VehicleStatus) -> None:
    lat, lon, alt = ned_to_global(s.p_ned)
    hdg = int(round(math.degrees(s.yaw_rad) % 360.0 * 100)) % 36000
    mav.global_position_int_send(
        _ms(s.t_s), int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
        int(round((st.home_ned[2] - s.p_ned[2]) * 1000)),
        int(round(s.v_ned[0] * 100)), int(round(s.v_ned[1] * 100)), int(round(s.v_ned[2] * 100)), hdg,
    )


def send_altitude(mav, s: TelemetrySample, st: VehicleStatus) -> None:
    amsl = HOME_ALT_AMSL_M - float(s.p_ned[2])
    rel = float(st.home_ned[2] - s.p_ned[2])
    mav.altitude_send(_us(s.t_s), amsl, amsl, -float(s.p_ned[2]), rel, math.nan, -float(s.p_ned[2]))


def send_home_position(mav, s, st: VehicleStatus) -> None:
    lat, lon, alt = ned_to_global(st.home_ned)
    mav.home_position_send(
        int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
        *map(float, st.home_ned), [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, _us(s.t_s),
    )


def send_gps_global_origin(mav, s, st: VehicleStatus) -> None:
    mav.gps_global_origin_send(
        int(HOME_LAT_DEG * 1e7), int(HOME_LON_DEG * 1e7), int(HOME_ALT_AMSL_M * 1000), _us(s.t_s)
    )


def send_battery_status(mav, s, st: VehicleStatus) -> None:
    mav.battery_status_send(
        0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 2500,
        [4050, 4050, 4050, 4050] + [65535] * 6, 500, -1, -1, 90, 0,
    )


#: msg id -> (sender, default rate Hz). Rate 0 means "only on request".
STREAMS = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: (send_heartbeat, 1.0),
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: (send_sys_status, 2.0),
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: (send_extended_sys_state, 5.0),
    mavlink.MAVLINK_MSG_ID_ATTITUDE: (send_attitude, 50.0),
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: (send_attitude_quaternion, 50.0),
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: (send_local_position_ned, 30.0),
    mavlink.MAVLINK_MSG_ID_ODOMETRY: (send_odometry, 50.0),
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: (send_global_position_int, 10.0),
    mavlink.MAVLINK_MSG_ID_ALTITUDE: (send_altitude, 10.0),
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: (send_home_position, 0.5),
    mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: (send_gps_global_origin, 0.0),
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: (send_battery_status, 1.0),
}


class GaussMarkov:
    """A first-order Gauss-Markov (Ornstein-Uhlenbeck) error per axis: standard deviation `std` (scalar or
    per axis), correlation time `time_s` (0: white, a fresh draw per sample). `at(t_s)` advances it to t_s
    (exactly, for any step) and returns it."""

    def __init__(self, std, time_s: float, rng: np.random.Generator):
        self.std = np.broadcast_to(np.asarray(std, dtype=float), (3,)).copy()
        if not (np.isfinite(self.std).all() and (self.std >= 0).all() and math.isfinite(time_s) and time_s >= 0):
            raise ValueError(f"GaussMarkov std={std!r}, time_s={time_s!r}: must be finite and >= 0")
        self.time_s, self._rng = time_s, rng
        self._x = rng.normal(0.0, 1.0, 3) * self.std
        self._t: float | None = None

    def at(self, t_s: float) -> np.ndarray:
        if not self.std.any():
            return np.zeros(3)
        if self.time_s <= 0:
            return self._rng.normal(0.0, 1.0, 3) * self.std
        if self._t is not None:
            keep = math.exp(-max(t_s - self._t, 0.0) / self.time_s)
            self._x = keep * self._x + math.sqrt(1.0 - keep * keep) * self._rng.normal(0.0, 1.0, 3) * self.std
        self._t = t_s
        return self._x.copy()


@dataclass(frozen=True)
class EstimateError:
    """What an estimator's output gets wrong, per NED axis: position (m) and velocity (m/s) standard
    deviations, each a Gauss-Markov error with its correlation time (s, 0: white)."""

    position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    velocity_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    position_correlation_s: float = 0.0
    velocity_correlation_s: float = 0.0


#: PX4 SITL's EKF2 output (LOCAL_POSITION_NED / ODOMETRY) against SIH's truth with the harness's VIO and EKF2
#: set-up (sitl_tests.px4_sitl: fusion horizon 20 ms, EKF2_TAU_VEL 0.1 s), fitted by `python -m
#: sitl_tests.px4_estimate` to PX4's logs of the eight 30 s push flights of the PX4 suite (2026-12-21).
PX4_SIH_ESTIMATE_ERROR = EstimateError(position_m=(0.0068, 0.0081, 0.0056), velocity_mps=(0.0135, 0.0383, 0.0306),
                                       position_correlation_s=0.87, velocity_correlation_s=0.17)


class SensorModel:
    """What the estimator reports: ground truth ``latency_s`` ago plus an error.

    ``record`` is called every physics tick with the true state; ``sample`` returns the newest
    recorded state at least ``latency_s`` old, with Gaussian errors on position (m) and velocity (m/s)
    (scalars or per axis; white, or Gauss-Markov with the correlation times) and white noise on the attitude
    angles (rad).
    """

    def __init__(self, latency_s: float = 0.0, pos_noise_m=0.0, vel_noise_mps=0.0,
                 att_noise_rad: float = 0.0, seed: int | None = None, physics_rate_hz: float = 250.0,
                 pos_correlation_s: float = 0.0, vel_correlation_s: float = 0.0):
        self.latency_s = latency_s
        self.att_noise_rad = att_noise_rad
        self._rng = np.random.default_rng(seed)
        self.position_error = GaussMarkov(pos_noise_m, pos_correlation_s, self._rng)
        self.velocity_error = GaussMarkov(vel_noise_mps, vel_correlation_s, self._rng)
        self._history: deque = deque(maxlen=max(4, int((latency_s + 1.0) * physics_rate_hz) + 4))

    def record(self, t_s: float, p_ned, v_ned, roll_pitch_yaw, yaw_rate_rps: float) -> None:
        self._history.append((t_s, np.array(p_ned), np.array(v_ned), roll_pitch_yaw, yaw_rate_rps))

    def sample(self, now_s: float) -> TelemetrySample | None:
        target = now_s - self.latency_s
        chosen = None
        for item in reversed(self._history):
            if item[0] <= target + 1e-9:
                chosen = item
                break
        if chosen is None:
            if not self._history:
                return None
            chosen = self._history[0]
        t, p, v, (roll, pitch, yaw), yaw_rate = chosen
        rng = self._rng
        p = p + self.position_error.at(now_s)
        v = v + self.velocity_error.at(now_s)
        if self.att_noise_rad > 0:
            roll, pitch, yaw = (a + rng.normal(0.0, self.att_noise_rad) for a in (roll, pitch, yaw))
        return TelemetrySample(t, p, v, roll, pitch, yaw, (0.0, 0.0, yaw_rate))


class StreamScheduler:
    """Per-message send intervals (MAV_CMD_SET_MESSAGE_INTERVAL semantics) and due times."""

    MIN_INTERVAL_S = 0.002  # 500 Hz at most

    def __init__(self):
        self._interval_s = {mid: (1.0 / r if r > 0 else None) for mid, (_, r) in STREAMS.items()}
        self._next_s = {mid: 0.0 for mid in STREAMS}

    def knows(self, mid: int) -> bool:
        return mid in STREAMS

    def interval_s(self, mid: int) -> float | None:
        """Current interval, None when the stream is off."""
        return self._interval_s[mid]

    def set_interval(self, mid: int, interval_us: float, now_s: float) -> bool:
        """-1 disables, 0 restores the default; False for a message the vehicle cannot stream."""
        if mid not in STREAMS:
            return False
        if interval_us < 0:
            self._interval_s[mid] = None
        elif interval_us == 0:
            rate = STREAMS[mid][1]
            self._interval_s[mid] = 1.0 / rate if rate > 0 else None
        else:
            self._interval_s[mid] = max(interval_us * 1e-6, self.MIN_INTERVAL_S)
        self._next_s[mid] = now_s
        return True

    def next_due_s(self, now_s: float) -> float:
        due = [t for mid, t in self._next_s.items() if self._interval_s[mid] is not None]
        return min(due) if due else now_s + 1.0

    def due(self, now_s: float) -> list[int]:
        """Messages to send now; keeps each stream's phase but never bursts after a stall."""
        out = []
        for mid, iv in self._interval_s.items():
            if iv is not None and self._next_s[mid] <= now_s:
                out.append(mid)
                self._next_s[mid] = max(self._next_s[mid] + iv, now_s + 0.5 * iv)
        return out
