"""The push flights of the PX4 SITL suite, on the simulated vehicle calibrated against PX4 (px4_sih), in CI.

The same MAVSDK pilot and daemon as sitl_tests/test_px4_sitl.py (sitl_tests.push_flights), so what fails on
PX4 for the vehicle's dynamics fails here too without PX4 (the paper's double-integrator filter let the
robot sphere into every obstacle on this profile). Judged on the simulator's ground truth.
"""

from __future__ import annotations

import pytest

from sitl_tests.push_flights import CASES, HOLD, SimFlightVehicle, fly, fly_without_companion, sim_vehicle

pytestmark = pytest.mark.timeout(180)


@pytest.fixture
def px4_like(tmp_path):
    vehicle = sim_vehicle(tmp_path, "px4_sih")
    yield SimFlightVehicle(vehicle, "px4_sih")
    vehicle.stop()


@pytest.fixture(scope="module", params=list(CASES))
def pushed(request, tmp_path_factory):
    """One 30 s push of each case on a fresh px4_sih vehicle, the daemon in this process."""
    vehicle = sim_vehicle(tmp_path_factory.mktemp(request.param), "px4_sih")
    try:
        return fly(CASES[request.param], SimFlightVehicle(vehicle, "px4_sih"))
    finally:
        vehicle.stop()


def test_a_pilot_pushing_for_30_s_never_touches_the_obstacle(pushed, push_report):
    push_report(pushed.line())
    assert pushed.clear(), pushed.line()


@pytest.fixture(scope="module")
def held(tmp_path_factory):
    """The same pilot holding its hover point for 30 s with nothing in the way: the reference for settling."""
    vehicle = sim_vehicle(tmp_path_factory.mktemp("hold"), "px4_sih")
    try:
        return fly(HOLD, SimFlightVehicle(vehicle, "px4_sih"))
    finally:
        vehicle.stop()


def test_the_pushed_vehicle_settles_as_the_same_pilot_holds_and_does_not_oscillate(pushed, held, push_report):
    """SPEC section 8: at most max(5 cm/s, 1.5 x the same pilot's hold speed) along the obstacle's normal. This
    vehicle reports its state with PX4 SITL's estimate error (1.4-3.8 cm/s RMS per axis, correlated over 0.17 s),
    which keeps a vehicle held on it wandering at several cm/s: the hold flight measures that. And no limit cycle.
    The brakes of filter steps over their time budget, which a starved CI host causes (the daemon runs in this
    process here), are not flips of the control law: they are left out of the count and reported in the line,
    and what they do to the vehicle is in its settle speed."""
    hold = held.speed_along_mps(pushed.normal_ned)
    push_report(f"{pushed.case}: settle {pushed.settle_speed_mps:.3f} m/s, the pilot's hold along its normal {hold:.3f}")
    assert pushed.settled_against_hold(held) and not pushed.oscillates(), f"hold {hold:.3f}: {pushed.line()}"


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


#: Slower vehicles than PX4's SIH quad (heavier, softer-tuned): (horizontal lag s, vertical lag s, dead time s).
SLOW_VEHICLES = {"lag_0.1": (0.1, 0.0, 0.08), "lag_0.3": (0.3, 0.0, 0.08), "lag_0.5": (0.5, 0.5, 0.15)}


def _slow_flight(tmp_path, case: str, lags, configured_lags=None):
    lag, lag_z, dead = lags
    cfg_lag, cfg_lag_z, cfg_dead = configured_lags or lags
    vehicle = sim_vehicle(tmp_path, "px4_sih", accel_time_constant_s=lag, accel_time_constant_z_s=lag_z,
                          latency_s=dead)
    try:
        return fly(CASES[case], SimFlightVehicle(vehicle, f"px4_sih, lag {lag} s / {lag_z} s, dead time {dead} s"),
                   control={"actuation_lag_s": cfg_lag, "actuation_lag_z_s": cfg_lag_z,
                            "actuation_dead_time_s": cfg_dead})
    finally:
        vehicle.stop()


@pytest.mark.parametrize("case, vehicle", [("wall_0", "lag_0.1"), ("wall_0", "lag_0.3"), ("wall_0", "lag_0.5"),
                                           ("corner", "lag_0.5"), ("ceiling", "lag_0.5")])
def test_a_slow_vehicle_with_its_model_configured_is_never_pushed_into_the_obstacle(tmp_path, push_report, case,
                                                                                   vehicle):
    """SPEC section 8: acceleration lags up to 0.5 s and dead times up to 0.15 s, once configured. The settle speed
    is reported, not asserted: at a 0.5 s lag the vehicle wanders at 0.08-0.11 m/s at the obstacle, 1.1-1.4 x what
    it does on the axes the pilot holds. The vehicle is the configured one: the model watch stays quiet."""
    result = _slow_flight(tmp_path, case, SLOW_VEHICLES[vehicle])
    push_report(result.line() + f", model watch latched: {result.model_watch_latched}")
    assert result.clear(), result.line()
    assert result.model_watch_latched is False, result.line()


def test_a_vehicle_slower_than_configured_is_noticed_and_does_not_cross(tmp_path, push_report):
    """A 0.5 s lag configured as PX4 SIH's 0.18 s: the closed loop cycles against the wall (0.5 m/s swings); the
    margin for the estimate's reported error keeps it off (before the estimate guard the same flight went 5.5 cm
    in), and the model watch's slower rival tells the vehicle is not the configured one (it latches: more room,
    a lower speed; companion.control.model_watch)."""
    result = _slow_flight(tmp_path, "wall_0", (0.5, 0.0, 0.08), (0.18, 0.0, 0.08))
    push_report(result.line() + f", model watch latched: {result.model_watch_latched}")
    assert result.min_clearance_m >= 0.0, result.line()
    assert result.model_watch_latched, result.line()
