"""A flight as `safer-splat identify` reads it: the acceleration commands the vehicle was given, its state
estimate, and (in simulation) its true state, on one clock.

Two sources:
  * the daemon's own tlog (`telemetry.tlog_path`): the acceleration setpoints the daemon sent (its component's
    SET_POSITION_TARGET_LOCAL_NED, acceleration type mask), the vehicle's LOCAL_POSITION_NED, its ODOMETRY
    covariance, and EXTENDED_SYS_STATE for when it was in the air. States are put on the daemon's clock by their
    time_boot_ms plus the lower envelope of the arrival offsets (the smallest in each ENVELOPE_S of the
    vehicle's time, interpolated): the link's jitter removed, its smallest latency kept (it shows in the fitted
    dead time, which is where the daemon's predictor wants it), and a vehicle clock that runs at another rate
    followed (PX4 SITL's ran 0.7 % slow: 0.28 s over a 40 s flight). No truth.
  * a PX4 ULog: trajectory_setpoint's acceleration while PX4 flew it (position and velocity unset),
    vehicle_local_position (the estimate, with eph / epv / evh / evv), vehicle_land_detected, and in SITL
    vehicle_local_position_groundtruth (SIH's truth), all on PX4's clock. PX4's default logger profile logs
    trajectory_setpoint at 5 Hz, too coarse to time a dead time of tens of ms: such a log is refused for the
    actuation fit (FitError, from `fit_actuation`'s check of `command_period_s`) and serves the estimate's error.

Frames and units: NED, m, m/s, m/s^2, s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.control.setpoints import local_setpoint_kind

class FlightLogError(ValueError):
    """A log that cannot be read as a flight (missing messages, unknown format)."""


@dataclass(frozen=True)
class FlightLog:
    """t_cmd_s (M,) and u_ned (M,3): acceleration commands, each in force until the next (NaN rows: none);
    t_s (N,), p_ned, v_ned (N,3): the vehicle's estimate; in_air (N,) bool; truth_p_ned, truth_v_ned (N,3) at t_s
    or None; sigma_p_m, sigma_v_mps (N,): the largest reported standard deviation per sample (NaN: none)."""

    source: str
    t_cmd_s: np.ndarray
    u_ned: np.ndarray
    t_s: np.ndarray
    p_ned: np.ndarray
    v_ned: np.ndarray
    in_air: np.ndarray
    truth_p_ned: np.ndarray | None = None
    truth_v_ned: np.ndarray | None = None
    sigma_p_m: np.ndarray | None = None
    sigma_v_mps: np.ndarray | None = None


def read_flight_log(path: Path, component_id: int = 191) -> FlightLog:
    """The FlightLog of a daemon tlog or a PX4 ULog (.ulg), told apart by the ULog magic."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            magic = f.read(7)
    except OSError as exc:
        raise FlightLogError(f"{path}: {exc.strerror}") from exc
    return from_ulog(path) if magic == b"ULog\x01\x12\x35" else from_tlog(path, component_id)


def from_tlog(path: Path, component_id: int = 191) -> FlightLog:
    """The FlightLog of a daemon tlog; component_id: the daemon's (companion.component_id)."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path), dialect="common", robust_parsing=True)
    cmds, states, offsets, air, sig_p, sig_v = [], [], [], [], [], []
    landed_in_air = None  # EXTENDED_SYS_STATE: the last landed state (None: never reported)
    odo_sigma = (math.nan, math.nan)
    try:
        while (m := conn.recv_match(type=["SET_POSITION_TARGET_LOCAL_NED", "LOCAL_POSITION_NED", "ODOMETRY",
                                          "EXTENDED_SYS_STATE"])) is not None:
            kind, src = m.get_type(), m.get_srcComponent()
            if kind == "SET_POSITION_TARGET_LOCAL_NED":
                if src == component_id and local_setpoint_kind(m.type_mask) == "acceleration_setpoint":
                    cmds.append((m._timestamp, m.afx, m.afy, m.afz))
            elif kind == "EXTENDED_SYS_STATE":
                landed_in_air = m.landed_state == 2  # MAV_LANDED_STATE_IN_AIR
            elif kind == "ODOMETRY":
                odo_sigma = (_largest_sigma(m.pose_covariance), _largest_sigma(m.velocity_covariance))
            elif src != component_id:  # LOCAL_POSITION_NED from the vehicle
                offsets.append(m._timestamp - m.time_boot_ms * 1e-3)
                states.append((m.time_boot_ms * 1e-3, m.x, m.y, m.z, m.vx, m.vy, m.vz))
                air.append(landed_in_air)
                sig_p.append(odo_sigma[0])
                sig_v.append(odo_sigma[1])
    finally:
        conn.close()
    if not states:
        raise FlightLogError(f"{path}: no LOCAL_POSITION_NED from the vehicle: not a daemon tlog of a flight")
    if not cmds:
        raise FlightLogError(f"{path}: no acceleration setpoints sent by component {component_id}")
    s = np.array(states)
    t = s[:, 0] + _arrival_envelope(s[:, 0], np.array(offsets))
    order = np.argsort(t, kind="stable")
    c = np.array(cmds)
    in_air = np.array([a if a is not None else True for a in air]) if any(a is not None for a in air) \
        else _airborne_by_height(s[:, 3])
    return FlightLog(f"tlog {path.name}", c[:, 0], c[:, 1:], t[order], s[order, 1:4], s[order, 4:7], in_air[order],
                     sigma_p_m=np.array(sig_p)[order], sigma_v_mps=np.array(sig_v)[order])


#: The ULog topics identify reads (the groundtruth one exists in simulation only).
ULOG_TOPICS = ("trajectory_setpoint", "vehicle_local_position", "vehicle_land_detected",
               "vehicle_local_position_groundtruth")


def px4_logger_topics() -> str:
    """The lines of PX4's etc/logging/logger_topics.txt (on the SD card; in SITL under the build's rootfs) that log
    ULOG_TOPICS at their full rate (interval 0). PX4's default profile logs trajectory_setpoint every 200 ms, too
    seldom to time a response. The file replaces the logger's whole topic set while it exists."""
    return "".join(f"{name} 0\n" for name in ULOG_TOPICS)


def from_ulog(path: Path) -> FlightLog:
    """The FlightLog of a PX4 ULog."""
    from pyulog import ULog

    try:
        log = ULog(str(path), list(ULOG_TOPICS))
    except Exception as exc:  # noqa: BLE001 - pyulog raises several kinds on a corrupt file
        raise FlightLogError(f"{path}: not a readable ULog ({type(exc).__name__}: {exc})") from exc
    topics = {d.name: d.data for d in log.data_list if d.multi_id == 0}
    if "vehicle_local_position" not in topics or "trajectory_setpoint" not in topics:
        raise FlightLogError(f"{path}: no vehicle_local_position or trajectory_setpoint in the log")
    est, sp = topics["vehicle_local_position"], topics["trajectory_setpoint"]
    t = est["timestamp"] * 1e-6
    acc = np.stack([sp[f"acceleration[{i}]"] for i in range(3)], axis=1)
    pos_unset = np.isnan(np.stack([sp[f"position[{i}]"] for i in range(3)], axis=1)).all(axis=1)
    vel_unset = np.isnan(np.stack([sp[f"velocity[{i}]"] for i in range(3)], axis=1)).all(axis=1)
    flown = pos_unset & vel_unset & np.isfinite(acc).all(axis=1)
    u = np.where(flown[:, None], acc, np.nan)  # another kind of setpoint: no acceleration command in force
    if not flown.any():
        raise FlightLogError(f"{path}: no acceleration setpoints in trajectory_setpoint")

    def xyz(d, keys):
        return np.stack([d[k] for k in keys], axis=1).astype(np.float64)

    p, v = xyz(est, ("x", "y", "z")), xyz(est, ("vx", "vy", "vz"))
    if "vehicle_land_detected" in topics:
        ld = topics["vehicle_land_detected"]
        idx = np.clip(np.searchsorted(ld["timestamp"] * 1e-6, t, side="right") - 1, 0, None)
        in_air = ~ld["landed"][idx].astype(bool) & (t >= ld["timestamp"][0] * 1e-6)
    else:
        in_air = _airborne_by_height(p[:, 2])
    truth_p = truth_v = None
    if "vehicle_local_position_groundtruth" in topics:
        gt = topics["vehicle_local_position_groundtruth"]
        tg = gt["timestamp"] * 1e-6
        truth_p = np.stack([np.interp(t, tg, gt[k]) for k in ("x", "y", "z")], axis=1)
        truth_v = np.stack([np.interp(t, tg, gt[k]) for k in ("vx", "vy", "vz")], axis=1)
    sigma_p = np.maximum(est["eph"], est["epv"]).astype(np.float64) if "eph" in est else None
    sigma_v = np.maximum(est["evh"], est["evv"]).astype(np.float64) if "evh" in est else None
    return FlightLog(f"ULog {path.name}", sp["timestamp"] * 1e-6, u, t, p, v, in_air, truth_p, truth_v,
                     sigma_p, sigma_v)


ENVELOPE_S = 2.0


def _arrival_envelope(t_vehicle_s: np.ndarray, offsets_s: np.ndarray) -> np.ndarray:
    """The lower envelope of arrival offsets (arrival - vehicle time) at each vehicle time (module docstring)."""
    bins = np.floor((t_vehicle_s - t_vehicle_s.min()) / ENVELOPE_S).astype(int)
    centres, lows = [], []
    for b in np.unique(bins):
        inside = bins == b
        k = np.argmin(np.where(inside, offsets_s, np.inf))
        centres.append(t_vehicle_s[k])
        lows.append(offsets_s[k])
    return np.interp(t_vehicle_s, centres, lows)


def _largest_sigma(covariance) -> float:
    """The largest standard deviation of the x, y, z diagonal of a MAVLink upper-triangle covariance (NaN if unknown)."""
    diag = np.array([covariance[i] for i in (0, 6, 11)], dtype=np.float64)
    return float(np.sqrt(diag.max())) if np.isfinite(diag).all() and (diag >= 0).all() else math.nan


def _airborne_by_height(z_ned: np.ndarray, above_m: float = 0.3) -> np.ndarray:
    """In the air where the estimate is more than above_m over the lowest it was (no landed state in the log)."""
    return z_ned < z_ned.max() - above_m
