"""The push flights of the PX4 SITL suite, on the simulated vehicle calibrated against PX4 (px4_sih), in CI.

The same MAVSDK pilot and daemon as sitl_tests/test_px4_sitl.py (sitl_tests.push_flights), so they fail the
same way without PX4: on the px4_sih profile the filter's double-integrator barrier lets the robot sphere
into the obstacle (issue 14), on the ideal vehicle it holds. Judged on the simulator's ground truth.
"""

from __future__ import annotations

import pytest

from sitl_tests.push_flights import CASES, ISSUE_14, SimFlightVehicle, fly, fly_without_companion, sim_vehicle

pytestmark = pytest.mark.timeout(180)


@pytest.fixture
def px4_like(tmp_path):
    vehicle = sim_vehicle(tmp_path, "px4_sih")
    yield SimFlightVehicle(vehicle, "px4_sih")
    vehicle.stop()


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.xfail(reason=ISSUE_14, strict=False))
                                  for n in CASES])
def test_a_pilot_pushing_for_30_s_never_touches_the_obstacle(px4_like, name, push_report):
    result = fly(CASES[name], px4_like)
    push_report(result.line())
    assert result.safe(), result.line()


def test_on_the_ideal_vehicle_the_same_push_holds(tmp_path, push_report):
    """The vehicle the loopback was built on: the barrier holds it (what the suite saw before PX4)."""
    vehicle = sim_vehicle(tmp_path, "ideal")
    try:
        result = fly(CASES["wall_0"], SimFlightVehicle(vehicle, "ideal"), push_s=10.0)
    finally:
        vehicle.stop()
    push_report(result.line())
    assert result.safe(), result.line()


def test_without_the_companion_the_same_pilot_flies_into_the_wall(px4_like, push_report):
    result = fly_without_companion(CASES["wall_0_gentle"], px4_like, push_s=8.0)
    push_report(result.line())
    assert result.min_clearance_m < -0.2 and result.centre_reached_surface, result.line()
