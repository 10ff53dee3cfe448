"""Global setpoints in the local frame: SET_POSITION_TARGET_GLOBAL_INT -> SET_POSITION_TARGET_LOCAL_NED.

The vehicle's local NED frame is anchored at its EKF origin, which PX4 reports as GPS_GLOBAL_ORIGIN
(latitude, longitude, altitude AMSL of local (0, 0, 0)); HOME_POSITION gives home's local position.
A global setpoint becomes a local one the way PX4's mavlink_receiver turns it into a trajectory
setpoint:

    north, east = PX4's MapProjection::project(origin, lat, lon)   (azimuthal equidistant, R = 6371 km)
    down        = origin_alt_amsl - alt                  for MAV_FRAME_GLOBAL_INT (alt AMSL)
                = home_down - alt                        for MAV_FRAME_GLOBAL_RELATIVE_ALT_INT (alt above home)

Velocity, acceleration (both NED already), yaw and yaw rate are copied; so is the type mask. The
result is then converted and filtered like any local setpoint (companion.control.setpoints). Refused, with
the reason: MAV_FRAME_GLOBAL_TERRAIN_ALT_INT (the daemon knows no terrain), any other frame, a
position with some axes ignored (PX4 uses all three or none), a used position while the origin is
unknown (or, relative to home, while home is unknown), an invalid latitude / longitude, non-finite
values. A setpoint without a position (velocity / acceleration only) needs no origin.

`GlobalReference` keeps the newest origin and home from the vehicle's telemetry; a new origin
(PX4 resets it e.g. on a first GPS fix) applies to every global setpoint from then on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from companion.control.setpoints import POS_BITS

EARTH_RADIUS_M = 6371000.0  # PX4's CONSTANTS_RADIUS_OF_EARTH

GLOBAL_AMSL = mavlink.MAV_FRAME_GLOBAL_INT
GLOBAL_RELATIVE = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
GLOBAL_TERRAIN = mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT


@dataclass(frozen=True)
class GlobalOrigin:
    """The local frame's (0, 0, 0): latitude and longitude in degrees (WGS84), altitude m AMSL."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float


def project(origin: GlobalOrigin, lat_deg: float, lon_deg: float) -> tuple[float, float]:
    """(north_m, east_m) of a latitude / longitude: the azimuthal equidistant projection about the
    origin, as PX4's MapProjection::project (lib/geo) computes it."""
    ref_lat, ref_lon = math.radians(origin.lat_deg), math.radians(origin.lon_deg)
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    sin_ref, cos_ref = math.sin(ref_lat), math.cos(ref_lat)
    sin_lat, cos_lat = math.sin(lat), math.cos(lat)
    cos_d_lon = math.cos(lon - ref_lon)
    c = math.acos(min(1.0, max(-1.0, sin_ref * sin_lat + cos_ref * cos_lat * cos_d_lon)))
    k = c / math.sin(c) if c != 0.0 else 1.0
    north = k * (cos_ref * sin_lat - sin_ref * cos_lat * cos_d_lon) * EARTH_RADIUS_M
    east = k * cos_lat * math.sin(lon - ref_lon) * EARTH_RADIUS_M
    return north, east


class GlobalReference:
    """The newest GPS_GLOBAL_ORIGIN and HOME_POSITION of the vehicle (invalid ones are counted, not kept)."""

    def __init__(self) -> None:
        self.origin: GlobalOrigin | None = None
        self.home_down_m: float | None = None
        self.rejected = 0
        self.origin_changes = 0

    def update(self, msg) -> None:
        kind = msg.get_type()
        if kind == "GPS_GLOBAL_ORIGIN":
            lat, lon, alt = msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3
            if not _valid_lat_lon(lat, lon):
                self.rejected += 1
                return
            origin = GlobalOrigin(lat, lon, alt)
            if self.origin is not None and origin != self.origin:
                self.origin_changes += 1
            self.origin = origin
        elif kind == "HOME_POSITION":
            if not math.isfinite(msg.z):
                self.rejected += 1
                return
            self.home_down_m = float(msg.z)


def _valid_lat_lon(lat_deg: float, lon_deg: float) -> bool:
    return -90.0 <= lat_deg <= 90.0 and -180.0 <= lon_deg <= 180.0


def local_from_global(msg, ref: GlobalReference):
    """SET_POSITION_TARGET_GLOBAL_INT -> (SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED, "") or
    (None, why it is refused); rules in the module docstring."""
    frame = msg.coordinate_frame
    if frame == GLOBAL_TERRAIN:
        return None, "terrain-relative altitude: the daemon knows no terrain"
    if frame not in (GLOBAL_AMSL, GLOBAL_RELATIVE):
        return None, f"frame {frame} is not supported (GLOBAL_INT or GLOBAL_RELATIVE_ALT_INT)"
    mask = msg.type_mask
    north = east = down = 0.0
    if mask & POS_BITS != POS_BITS:
        if mask & POS_BITS:
            return None, "a global position with some axes ignored is not supported"
        if ref.origin is None:
            return None, "the vehicle's global origin is not known yet (no GPS_GLOBAL_ORIGIN)"
        if frame == GLOBAL_RELATIVE and ref.home_down_m is None:
            return None, "home is not known yet (no HOME_POSITION) for an altitude above home"
        lat, lon = msg.lat_int * 1e-7, msg.lon_int * 1e-7
        if not _valid_lat_lon(lat, lon):
            return None, "latitude / longitude out of range"
        if not math.isfinite(msg.alt):
            return None, "non-finite value in a used field"
        north, east = project(ref.origin, lat, lon)
        down = ref.origin.alt_amsl_m - msg.alt if frame == GLOBAL_AMSL else ref.home_down_m - msg.alt
    local = mavlink.MAVLink_set_position_target_local_ned_message(
        msg.time_boot_ms, msg.target_system, msg.target_component, mavlink.MAV_FRAME_LOCAL_NED, mask,
        north, east, down, msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz, msg.yaw, msg.yaw_rate,
    )
    return local, ""
