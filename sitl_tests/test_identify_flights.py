"""`safer-splat identify` on flights the daemon flew and logged: an excitation flight (push_flights.EXCITATION) on
the simulated vehicle, whose dynamics are known (PX4 SITL's: sitl_tests/test_px4_sitl.py)."""

from __future__ import annotations

import pytest

import numpy as np

from companion.identify.fit import fit_actuation
from companion.identify.flight_log import FlightLog, read_flight_log

from .dynamics import PROFILES, Dynamics, profile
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
    # The dead time as the tlog times it: the vehicle's plus the link's, on a 5 ms grid. The estimate's error and the
    # pilot's hold blur it: the fit gave 70-75 ms for the 80 ms vehicle (exact offline: the test below), so it is
    # held to 15 ms, not to 10 %.
    assert fit.dead_time_s == pytest.approx(dead, abs=0.015)
    assert fit.lag_s[0] == pytest.approx(lag, rel=0.1) and fit.lag_s[1] == pytest.approx(lag, rel=0.1)
    assert fit.lag_s[2] == pytest.approx(lag_z, rel=0.1, abs=0.03)
    assert fit.drag_per_s == pytest.approx(PROFILES["px4_sih"].drag_per_s, rel=0.1)
    assert min(fit.explained) > 0.8


@pytest.mark.parametrize("name", list(VEHICLES))
def test_identify_recovers_the_simulator_dynamics_stepped_offline(name):
    """The fit against the simulator's own integrator (4 ms steps, dead time in whole steps, a lag updated before
    each step) flown offline through doublets, no noise: no link, no estimate error, no pilot feedback."""
    lag, lag_z, dead = VEHICLES[name]
    dyn = Dynamics(profile("px4_sih", accel_time_constant_s=lag, accel_time_constant_z_s=lag_z, latency_s=dead,
                           process_noise_mps_sqrt_s=0.0), p0_ned=(0.0, 0.0, -50.0))
    dt, t, tick = dyn.config.dt_s, 0.0, 0
    t_cmd, u, t_s, p, v, command = [], [], [], [], [], np.zeros(3)
    for k in range(12):
        step = np.zeros(3)
        step[k % 3] = (1.0 if (k // 3) % 2 == 0 else -1.0) * (1.0 if k % 3 == 2 else 2.0)
        for a, duration_s in ((step, 0.6), (-step, 0.6), (np.zeros(3), 1.5)):
            for _ in range(int(round(duration_s / dt))):
                if tick % 6 == 0:  # a command every 24 ms, off the fit's 5 ms grid
                    command = a
                    t_cmd.append(t), u.append(a)
                dyn.step(command, 0.0, True)
                t, tick = t + dt, tick + 1
                if tick % 5 == 0:  # the estimate at 50 Hz
                    t_s.append(t), p.append(dyn.state.p_ned.copy()), v.append(dyn.state.v_ned.copy())
    fit = fit_actuation(FlightLog("offline", np.array(t_cmd), np.array(u), np.array(t_s), np.array(p), np.array(v),
                                  np.ones(len(t_s), bool)))
    # The simulator's lag acts from the start of each step: half a step (2 ms) less than its time constant.
    assert fit.dead_time_s == pytest.approx(dead, abs=0.005)
    assert fit.lag_s[0] == pytest.approx(lag - dt / 2, rel=0.02) and fit.lag_s[1] == pytest.approx(lag - dt / 2, rel=0.02)
    assert fit.lag_s[2] == pytest.approx(max(lag_z - dt / 2, 0.0), rel=0.02, abs=0.005)
    assert fit.drag_per_s == pytest.approx(PROFILES["px4_sih"].drag_per_s, rel=0.02)
    assert fit.bias_mps2 == pytest.approx(PROFILES["px4_sih"].bias_mps2, abs=0.005)
    assert min(fit.explained) > 0.999
