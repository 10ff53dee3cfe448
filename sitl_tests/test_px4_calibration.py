"""The simulated vehicle's px4_sih profile against the committed recordings of real PX4 SITL.

Every segment of acceleration setpoints in the filter's box is replayed through the simulator's
dynamics from its recorded start; the simulated velocity must stay within the stated bounds of PX4's
true velocity, and the ideal profile (the loopback's first vehicle) must not, or the bounds would not
tell the two apart. The behaviours the loopback got wrong are checked one by one: the speed at which
a constant command stops accelerating (drag), the drift under a zero command, and the dead time
before a command moves the vehicle.
"""

from __future__ import annotations

import numpy as np
import pytest

from sitl_tests.dynamics import PROFILES
from sitl_tests.px4_calibration import compare, load_recordings, replay_segment

pytestmark = pytest.mark.timeout(120)

#: What the px4_sih profile must reproduce, per segment in the box (m/s, m): the velocity along the
#: command (what the model is for), the whole velocity error with PX4's unmodelled cross-axis drift in
#: it, and the position at the end of a 2.5-9 s segment. The segments beyond the box (tilt and thrust
#: limits) are not bounded: the daemon never sends such commands (`python -m sitl_tests.px4_calibration`
#: prints them).
V_ALONG_RMS_BOUND_MPS = 0.2
V_RMS_BOUND_MPS = 0.4
V_MAX_BOUND_MPS = 0.5
P_END_BOUND_M = 2.5


@pytest.fixture(scope="module")
def recordings():
    return load_recordings()


def test_there_are_recordings_of_several_px4_runs(recordings):
    assert len(recordings) >= 3
    for rec in recordings:
        assert len(rec.segments()) >= 8 and np.isfinite(rec.v).all()


def test_the_px4_sih_profile_follows_px4_within_the_bounds(recordings):
    errors = compare(PROFILES["px4_sih"], recordings)
    assert all(e.v_along_rms_mps <= V_ALONG_RMS_BOUND_MPS for e in errors), max(errors, key=lambda e: e.v_along_rms_mps)
    assert all(e.v_rms_mps <= V_RMS_BOUND_MPS for e in errors), max(errors, key=lambda e: e.v_rms_mps)
    assert all(e.v_max_mps <= V_MAX_BOUND_MPS for e in errors), max(errors, key=lambda e: e.v_max_mps)
    assert all(e.p_end_m <= P_END_BOUND_M for e in errors), max(errors, key=lambda e: e.p_end_m)


def test_the_ideal_profile_is_outside_the_bounds(recordings):
    errors = compare(PROFILES["ideal"], recordings)
    assert sum(e.v_along_rms_mps > V_ALONG_RMS_BOUND_MPS for e in errors) >= len(errors) // 2


def _segment_starting_with(rec, command):
    for a, b in rec.segments():
        if np.allclose(rec.a_cmd[a], command):
            return a, b
    raise AssertionError(f"{rec.name}: no segment starting with {command}")


def test_a_constant_command_levels_off_where_drag_balances_it(recordings):
    """3 m/s^2 north for 5 s: PX4's speed levels off near 3 m/s (SIH's drag, 1 /s); the ideal vehicle's
    would reach its 5 m/s limit."""
    for rec in recordings:
        a, b = _segment_starting_with(rec, (3.0, 0.0, 0.0))
        k = a + np.searchsorted(rec.t_s[a:b], rec.t_s[a] + 4.9)
        for name, expect_close in (("px4_sih", True), ("ideal", False)):
            _, v = replay_segment(PROFILES[name], rec, a, b)
            assert (abs(v[k - a, 0] - rec.v[k, 0]) < 0.2) == expect_close, (name, v[k - a, 0], rec.v[k, 0])
        assert 2.5 < rec.v[k, 0] < 3.2


def _drift_speed_mps(v: np.ndarray) -> float:
    """Mean horizontal-and-vertical speed over the second half of a zero-command hover, m/s."""
    return float(np.linalg.norm(v[len(v) // 2:], axis=1).mean())


def test_the_drift_under_a_zero_command_is_reproduced(recordings):
    """5 s of zero acceleration from hover: PX4 drifts by a few cm/s (no loop closes on an acceleration
    setpoint; the hover-thrust estimate and the attitude trim are a little off). The px4_sih vehicle
    drifts at the same order of speed (within a factor 3 of the recordings' mean), the ideal one not at all."""
    from sitl_tests.dynamics import Dynamics, profile

    px4 = np.mean([_drift_speed_mps(r.v[slice(*_segment_starting_with(r, (0.0, 0.0, 0.0)))]) for r in recordings])
    assert 0.02 < px4 < 0.3, px4
    for name, low, high in (("px4_sih", px4 / 3, px4 * 3), ("ideal", -1.0, 0.005)):
        speeds = []
        for seed in range(5):
            dyn = Dynamics(profile(name, seed=seed), p0_ned=(0, 0, -2))
            vs = []
            for _ in range(int(5.0 / dyn.config.dt_s)):
                dyn.step(np.zeros(3), 0.0, True)
                vs.append(dyn.state.v_ned.copy())
            speeds.append(_drift_speed_mps(np.array(vs)))
        assert low < np.mean(speeds) < high, (name, np.mean(speeds), px4)


def test_the_dead_time_before_a_command_moves_the_vehicle_is_reproduced(recordings):
    """The first 5 m/s^2 step: the time until PX4's speed along it has grown by 0.2 m/s, simulated vs
    recorded, within 40 ms."""
    for rec in recordings:
        a, b = _segment_starting_with(rec, (5.0, 0.0, 0.0))
        _, v = replay_segment(PROFILES["px4_sih"], rec, a, b)

        def t_rise(vx):
            return rec.t_s[a + int(np.argmax(vx - vx[0] > 0.2))] - rec.t_s[a]

        assert abs(t_rise(v[:, 0]) - t_rise(rec.v[a:b, 0])) < 0.04, (t_rise(v[:, 0]), t_rise(rec.v[a:b, 0]))
