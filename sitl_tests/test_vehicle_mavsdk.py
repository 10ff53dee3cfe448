"""MAVSDK (the installed native binding, mavsdk>=4) flies the simulated vehicle like a real PX4.

API facts this relies on (mavsdk 4.x, ctypes binding of the C++ library, not the old gRPC
``System()`` API): ``mavsdk.asyncio.Mavsdk(Configuration.create_with_component_type(
ComponentType.GROUND_STATION))``, ``add_any_connection("udpout://127.0.0.1:PORT")``,
``first_autopilot(timeout_s)``; plugins are constructed on the system: ``ActionAsync(system)``,
``OffboardAsync(system)``, ``TelemetryAsync(system)``; streams are ``subscribe_*`` async generators.
"""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

mavsdk = pytest.importorskip("mavsdk.asyncio")

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import AccelerationNed, OffboardAsync  # noqa: E402
from mavsdk.asyncio.plugins.param import ParamAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync  # noqa: E402

from sitl_tests.ground_truth import read_log  # noqa: E402
from sitl_tests.vehicle import SimVehicle, VehicleConfig
from sitl_tests.vehicle_testing import arm_and_start_offboard  # noqa: E402
from sitl_tests.vehicle_testing import async_wait_for as wait_for  # noqa: E402

pytestmark = pytest.mark.timeout(120)

ACCEL_MAX = 2.0  # m/s^2, the box pilot's own limit


async def fly_to(tele: TelemetryAsync, off: OffboardAsync, wp, tol_m=0.15, timeout_s=40.0):
    """A PD pilot on MAVSDK's position telemetry that sends only acceleration setpoints."""
    wp = np.asarray(wp, float)

    async def step():
        pv = await tele.position_velocity_ned()
        p = np.array([pv.position.north_m, pv.position.east_m, pv.position.down_m])
        v = np.array([pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s])
        a = 1.5 * (wp - p) - 2.2 * v
        n = np.linalg.norm(a)
        if n > ACCEL_MAX:
            a *= ACCEL_MAX / n
        await off.set_acceleration_ned(AccelerationNed(*map(float, a)))
        return np.linalg.norm(wp - p) < tol_m and np.linalg.norm(v) < 0.2

    await wait_for(step, timeout_s, 0.05, what=f"waypoint {wp}")


def test_mavsdk_box_flight_matches_ground_truth(tmp_path):
    log_path = tmp_path / "truth.csv"
    vehicle = SimVehicle(VehicleConfig(mavlink_url="udpin:127.0.0.1:0", log_path=str(log_path))).start()
    try:
        asyncio.run(_box_flight(vehicle))
    finally:
        vehicle.stop()
    log = read_log(log_path)
    assert set(log["mode"]) >= {"OFFBOARD", "AUTO.LOITER"}
    assert log["z_m"].min() < -1.8  # it really flew
    assert log["x_m"].max() > 1.8 and log["y_m"].max() > 1.8


async def _box_flight(vehicle: SimVehicle) -> None:
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as drone:
        await drone.add_any_connection(f"udpout://127.0.0.1:{vehicle.port}")
        system = await drone.first_autopilot(timeout_s=30.0)
        assert system is not None
        tele, action, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)

        odometry: list = []

        async def collect():
            async for o in tele.subscribe_odometry():
                odometry.append(o)

        collector = asyncio.create_task(collect())

        async def healthy():
            h = await tele.health()
            return h.is_local_position_ok and h.is_armable
        await wait_for(healthy, what="health ok")

        # Parameters: PX4 names, integers byte-wise encoded; MAVSDK reads and writes them.
        param = ParamAsync(system)
        assert await param.get_param_float("COM_OF_LOSS_T") == pytest.approx(1.0)
        assert await param.get_param_int("SYS_HITL") == 0

        await arm_and_start_offboard(action, off, tele)

        for wp in ((0, 0, -2), (2, 0, -2), (2, 2, -2), (0, 2, -2), (0, 0, -2)):
            await fly_to(tele, off, wp)
            truth = vehicle.truth()
            assert np.allclose(truth.p_ned, wp, atol=0.25)
        # Descend into the ground and settle.
        async def landed():
            pv = await tele.position_velocity_ned()
            a = -1.0 * pv.velocity.down_m_s + 0.5 * (0.3 - pv.position.down_m)
            await off.set_acceleration_ned(AccelerationNed(0.0, 0.0, float(np.clip(a, -1, 1))))
            return await tele.landed_state() == LandedState.ON_GROUND
        await wait_for(landed, 40.0, what="landed")
        await off.stop()

        async def in_hold():
            return await tele.flight_mode() == FlightMode.HOLD
        await wait_for(in_hold, what="hold after offboard stop")
        await action.disarm()

        async def disarmed():
            return not await tele.armed()
        await wait_for(disarmed, what="disarmed telemetry")

        # The position MAVSDK reports is the ground truth (no noise or latency configured).
        pv = await tele.position_velocity_ned()
        reported = np.array([pv.position.north_m, pv.position.east_m, pv.position.down_m])
        assert np.allclose(reported, vehicle.truth().p_ned, atol=1e-3)

        collector.cancel()
        try:
            await collector
        except asyncio.CancelledError:
            pass
    _check_odometry_against_log(odometry, vehicle)


def _check_odometry_against_log(odometry, vehicle: SimVehicle) -> None:
    assert len(odometry) > 100
    log = read_log(vehicle.config.log_path)  # still being written: only rows flushed so far
    t_log = log["t_s"]
    checked = 0
    for o in odometry[:: max(1, len(odometry) // 200)]:
        t = o.time_usec * 1e-6
        if t > t_log[-1]:
            continue
        checked += 1
        i = int(np.argmin(np.abs(t_log - t)))
        assert abs(t_log[i] - t) < 1e-4  # ODOMETRY carries the sim time of its sample
        p = np.array([o.position_body.x_m, o.position_body.y_m, o.position_body.z_m])
        assert np.allclose(p, [log["x_m"][i], log["y_m"][i], log["z_m"][i]], atol=1e-4)
    assert checked > 50
