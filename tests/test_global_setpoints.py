"""Global setpoints in the local frame (companion.control.global_frame), and partly ignored local positions."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.control.global_frame import GlobalOrigin, GlobalReference, local_from_global, project
from companion.control.setpoints import ACC_BITS, VEL_BITS, YAW_BIT, YAW_RATE_BIT, VehicleState, demand_from_local_setpoint

ZURICH = GlobalOrigin(47.397742, 8.545594, 488.0)
POS_ONLY = VEL_BITS | ACC_BITS | YAW_BIT | YAW_RATE_BIT


def haversine(o: GlobalOrigin, lat: float, lon: float) -> tuple[float, float]:
    """(great-circle distance m, initial bearing rad) from the origin: the independent reference."""
    p1, p2 = math.radians(o.lat_deg), math.radians(lat)
    dl = math.radians(lon - o.lon_deg)
    a = math.sin((p2 - p1) / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    d = 2 * 6371000.0 * math.asin(math.sqrt(a))
    bearing = math.atan2(math.sin(dl) * math.cos(p2), math.cos(p1) * math.sin(p2) - math.sin(p1) * math.cos(p2) * math.cos(dl))
    return d, bearing


@pytest.mark.parametrize("d_lat, d_lon", [(1e-5, 0.0), (0.0, 2e-5), (-3e-4, 4e-4), (0.05, -0.08), (0.5, 0.5)])
def test_projection_keeps_distance_and_bearing_from_the_origin(d_lat, d_lon):
    lat, lon = ZURICH.lat_deg + d_lat, ZURICH.lon_deg + d_lon
    n, e = project(ZURICH, lat, lon)
    d, bearing = haversine(ZURICH, lat, lon)
    assert math.hypot(n, e) == pytest.approx(d, rel=1e-9, abs=1e-6)
    assert math.atan2(e, n) == pytest.approx(bearing, abs=1e-9)


def test_projection_of_the_origin_is_zero():
    assert project(ZURICH, ZURICH.lat_deg, ZURICH.lon_deg) == (0.0, 0.0)


def reference(origin=ZURICH, home_down=-0.5) -> GlobalReference:
    ref = GlobalReference()
    if origin is not None:
        ref.update(mavlink.MAVLink_gps_global_origin_message(
            round(origin.lat_deg * 1e7), round(origin.lon_deg * 1e7), round(origin.alt_amsl_m * 1000), 0))
    if home_down is not None:
        ref.update(mavlink.MAVLink_home_position_message(0, 0, 0, 0.0, 0.0, home_down, [1, 0, 0, 0], 0, 0, 0, 0))
    return ref


def global_sp(frame=mavlink.MAV_FRAME_GLOBAL_INT, mask=POS_ONLY, lat=ZURICH.lat_deg, lon=ZURICH.lon_deg, alt=490.0,
              vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0), yaw=0.0):
    return mavlink.MAVLink_set_position_target_global_int_message(
        123, 1, 1, frame, mask, round(lat * 1e7), round(lon * 1e7), alt, *vel, *acc, yaw, 0.0)


def test_global_position_becomes_the_local_position_px4_would_fly_to():
    n0, e0 = project(ZURICH, ZURICH.lat_deg + 1e-4, ZURICH.lon_deg - 2e-4)
    local, why = local_from_global(global_sp(lat=ZURICH.lat_deg + 1e-4, lon=ZURICH.lon_deg - 2e-4, alt=490.0,
                                             yaw=0.7), reference())
    assert why == "" and local.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert local.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED and local.type_mask == POS_ONLY
    assert (local.x, local.y) == pytest.approx((n0, e0), abs=0.02)  # lat/lon carry 1e-7 deg (1.1 cm)
    assert local.z == pytest.approx(-2.0)  # 490 m AMSL, origin at 488 m
    assert (local.time_boot_ms, local.target_system, local.target_component, local.yaw) == (123, 1, 1, 0.7)
    relative, _ = local_from_global(global_sp(frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, alt=3.0), reference())
    assert relative.z == pytest.approx(-3.5)  # 3 m above a home at z = -0.5


def test_velocity_and_acceleration_only_global_setpoints_need_no_origin():
    local, why = local_from_global(global_sp(mask=0b111 | ACC_BITS | YAW_BIT | YAW_RATE_BIT, vel=(1.0, -2.0, 0.5)),
                                   reference(origin=None, home_down=None))
    assert why == "" and (local.vx, local.vy, local.vz) == (1.0, -2.0, 0.5)
    assert (local.x, local.y, local.z) == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("kwargs, ref, reason", [
    ({}, reference(origin=None), "global origin is not known"),
    ({"frame": mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}, reference(home_down=None), "home is not known"),
    ({"frame": mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, "mask": 3135}, reference(), "terrain"),
    ({"frame": mavlink.MAV_FRAME_LOCAL_NED}, reference(), "not supported"),
    ({"mask": POS_ONLY | 0b100}, reference(), "some axes ignored"),
    ({"alt": float("nan")}, reference(), "non-finite"),
    ({"lat": 91.0}, reference(), "out of range"),
])
def test_global_setpoints_that_cannot_be_placed_are_refused(kwargs, ref, reason):
    local, why = local_from_global(global_sp(**kwargs), ref)
    assert local is None and reason in why


def test_reference_keeps_the_newest_valid_origin_and_counts_changes():
    ref = reference()
    ref.update(mavlink.MAVLink_gps_global_origin_message(91 * 10**7, 0, 0, 0))
    assert ref.origin == GlobalOrigin(round(ZURICH.lat_deg * 1e7) * 1e-7, round(ZURICH.lon_deg * 1e7) * 1e-7, 488.0)
    assert ref.rejected == 1
    ref.update(mavlink.MAVLink_gps_global_origin_message(47 * 10**7, 8 * 10**7, 400_000, 0))
    assert ref.origin == GlobalOrigin(47.0, 8.0, 400.0) and ref.origin_changes == 1


# --- local position setpoints with some axes ignored


HOVER = VehicleState(np.array([0.0, 0.0, -2.0]), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))


def local_sp(mask, pos, frame=mavlink.MAV_FRAME_LOCAL_NED):
    return mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, *pos, 0, 0, 0, 0, 0, 0, 0, 0)


def test_an_ignored_position_axis_is_not_tracked_to_zero():
    z_ignored = POS_ONLY | 0b100
    demand, _ = demand_from_local_setpoint(local_sp(z_ignored, (1.0, 0.0, 0.0)), HOVER, 2.0, 1.0)
    assert demand.accel_ned == pytest.approx([2.0, 0.0, 0.0])  # not +4 m/s^2 down towards z = 0
    demand, _ = demand_from_local_setpoint(local_sp(POS_ONLY, (1.0, 0.0, 0.0)), HOVER, 2.0, 1.0)
    assert demand.accel_ned == pytest.approx([2.0, 0.0, 4.0])  # z used: tracked to 0
    demand, why = demand_from_local_setpoint(local_sp(z_ignored, (1.0, 0.0, float("nan"))), HOVER, 2.0, 1.0)
    assert demand is not None, why  # a NaN in the ignored axis is not a used field


# --- the daemon (no sockets)


def test_daemon_refuses_a_global_position_while_the_origin_is_unknown_and_converts_it_after():
    from companion.config import config_from_dict
    from companion.daemon import VEHICLE, Daemon
    from companion.link.frames import parse_frame
    from filter import EllipsoidSet

    daemon = Daemon(config_from_dict({"vehicle": {"url": "udpin:127.0.0.1:14987"},
                                      "ground_stations": [{"name": "gcs", "url": "udpin:127.0.0.1:14986"}]}),
                    EllipsoidSet.empty())  # a map, empty: the filter decides, nothing is in the way
    gcs = mavlink.MAVLink(None, srcSystem=245, srcComponent=190)
    px4 = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)

    def handle(endpoint, msg, mav):
        daemon.relay.handle(endpoint, parse_frame(msg.pack(mav)))

    async def go():  # the daemon takes setpoints on its event loop
        handle("gcs", global_sp(), gcs)
        assert daemon.counters.refused == {"global_setpoint": 1}
        assert daemon.core.refusals == {"the vehicle's global origin is not known yet (no GPS_GLOBAL_ORIGIN)": 1}
        handle(VEHICLE, mavlink.MAVLink_gps_global_origin_message(
            round(ZURICH.lat_deg * 1e7), round(ZURICH.lon_deg * 1e7), 488000, 0), px4)
        handle(VEHICLE, mavlink.MAVLink_attitude_message(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), px4)
        handle(VEHICLE, mavlink.MAVLink_local_position_ned_message(0, 0.0, 0.0, -2.0, 0.0, 0.0, 0.0), px4)
        handle("gcs", global_sp(alt=489.0), gcs)
        assert daemon.counters.refused == {"global_setpoint": 1} and daemon.counters.setpoints_filtered == 1
        cmd = daemon.core.tick(daemon.clock())  # the decision the accepted setpoint asks for
        assert cmd.demand.accel_ned == pytest.approx([0.0, 0.0, 2.0])  # 1 m down: 489 m AMSL

    asyncio.run(go())
    assert daemon.counters_snapshot()["global_reference"]["origin_known"]
