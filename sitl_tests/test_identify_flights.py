"""`safer-splat identify` on flights the daemon flew and logged: an excitation flight (push_flights.EXCITATION) on
the simulated vehicle, whose dynamics are known (PX4 SITL's: sitl_tests/test_px4_sitl.py)."""

from __future__ import annotations

import pytest

from companion.identify.fit import fit_actuation
from companion.identify.flight_log import read_flight_log

from .dynamics import PROFILES
from .push_flights import EXCITATION, SimFlightVehicle, fly, sim_vehicle

#: (horizontal lag s, vertical lag s, dead time s) of the simulated vehicles identified.
VEHICLES = {"px4_sih": (0.184, 0.0, 0.08), "lag_0.5": (0.5, 0.5, 0.15)}


@pytest.mark.parametrize("name", list(VEHICLES))
def test_identify_recovers_the_simulated_vehicle_from_the_daemon_tlog(tmp_path, name, push_report):
    lag, lag_z, dead = VEHICLES[name]
    vehicle = sim_vehicle(tmp_path, "px4_sih", accel_time_constant_s=lag, accel_time_constant_z_s=lag_z,
                          latency_s=dead)
    try:
        fly(EXCITATION, SimFlightVehicle(vehicle, name), push_s=30.0, workdir=tmp_path / "daemon")
    finally:
        vehicle.stop()
    fit = fit_actuation(read_flight_log(tmp_path / "daemon" / "daemon.tlog"))
    push_report(f"identify, simulator {name} (lag {lag} / {lag_z} s, dead time {dead} s, drag "
                f"{PROFILES['px4_sih'].drag_per_s}): dead time {fit.dead_time_s:.3f} s, lag {fit.lag_s[0]:.3f} / "
                f"{fit.lag_s[1]:.3f} / {fit.lag_s[2]:.3f} s, drag {fit.drag_per_s:.3f} /s, explained "
                f"{' / '.join(f'{e:.3f}' for e in fit.explained)}")
    # The dead time as the tlog times it: the vehicle's plus the link's, on a 5 ms grid; on a loaded 2-core machine
    # the fit gave 70-80 ms for the 80 ms vehicle, so it is held to 15 ms, not to 10 %.
    assert fit.dead_time_s == pytest.approx(dead, abs=0.015)
    assert fit.lag_s[0] == pytest.approx(lag, rel=0.1) and fit.lag_s[1] == pytest.approx(lag, rel=0.1)
    assert fit.lag_s[2] == pytest.approx(lag_z, rel=0.1, abs=0.03)
    assert fit.drag_per_s == pytest.approx(PROFILES["px4_sih"].drag_per_s, rel=0.1)
    assert min(fit.explained) > 0.8
