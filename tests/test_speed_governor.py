"""The map-lag speed governor: its limit against a simulated stop, its shaping, and the control core."""

import math

import numpy as np
import pytest

from companion.control.core import ControlCore
from companion.control.safety_state import SafetyStateMachine
from companion.control.speed_governor import SpeedGovernor
from companion.control.state_intake import StateIntake
from filter import FilterConfig, SafetyFilter

from .maps import combine, wall
from .test_control import GAINS, accel, odometry

GOV = SpeedGovernor(reveal_distance_m=2.0, rho_m=0.3, decel_mps2=5.0, gain_per_s=2.0, min_speed_mps=0.3)


def travel_before_stop(v, lag, a, dt=1e-5):
    """Distance covered at v for lag s, then braking at a to rest: integrated, not the formula."""
    x, t = 0.0, 0.0
    while t < lag:
        x += v * dt
        t += dt
    while v > 0:
        x += v * dt - 0.5 * a * dt * dt
        v -= a * dt
    return x


@pytest.mark.parametrize("lag", [0.0, 0.3, 1.0, 2.5])
def test_the_limit_is_the_speed_that_stops_just_short_of_a_surface_revealed_at_the_reveal_distance(lag):
    v = GOV.limit_mps(lag)
    room = GOV.reveal_distance_m - GOV.rho_m
    assert travel_before_stop(v, lag, GOV.decel_mps2) == pytest.approx(room, abs=1e-3)
    assert travel_before_stop(1.05 * v, lag, GOV.decel_mps2) > room  # a faster vehicle would not stop


def test_the_limit_falls_with_the_lag_and_has_a_floor():
    lags = [0.0, 0.5, 1.0, 2.0, 5.0, 50.0]
    limits = [GOV.limit_mps(x) for x in lags]
    assert all(a > b for a, b in zip(limits[:-2], limits[1:-1]))
    assert limits[-1] == GOV.min_speed_mps
    assert GOV.limit_mps(float("nan")) == GOV.min_speed_mps  # unknown lag: creep
    assert GOV.limit_mps(-1.0) == GOV.limit_mps(0.0)
    assert SpeedGovernor(0.2, 0.3, 5.0, 2.0, 0.3).limit_mps(0.0) == 0.3  # no room at all: the floor


def test_a_demand_within_the_limit_passes_bit_for_bit():
    u = np.array([1.0, -0.5, 0.2])
    for v, demand in ((np.zeros(3), u), (np.array([0.5, 0.0, 0.0]), u),
                      (np.array([2.0, 0.0, 0.0]), -u)):  # over the limit but slowing hard enough
        out, changed = GOV.shape(v, demand, 1.5)
        assert not changed and out is demand


def test_shaping_is_the_smallest_change_that_keeps_the_speed_barrier():
    rng = np.random.default_rng(1)
    n_changed = 0
    for _ in range(500):
        v = rng.normal(size=3) * 1.5
        u = rng.uniform(-4, 4, 3)
        v_lim = rng.uniform(0.3, 2.5)
        out, changed = GOV.shape(v, u, v_lim)
        row = lambda x: -2.0 * v @ x + GOV.gain_per_s * (v_lim**2 - v @ v)  # noqa: E731 - >= 0 wanted
        if not changed:
            assert row(u) >= 0 and out is u
            continue
        n_changed += 1
        assert row(u) < 0
        if np.abs(out).max() < GOV.decel_mps2 - 1e-9:  # not scaled into the box: on the barrier exactly
            assert row(out) == pytest.approx(0.0, abs=1e-9)
            delta = out - u
            assert np.linalg.norm(np.cross(delta, v)) <= 1e-9 * (1 + np.linalg.norm(delta))  # along v only
        else:
            assert -v @ out >= -v @ u  # at the box: still slowing harder than the demand
    assert n_changed > 50


def test_over_the_limit_the_vehicle_is_slowed_to_it_and_held_there():
    """A double integrator pushed forward at full demand while the limit is 1 m/s."""
    v, dt = np.array([2.5, 0.0, 0.0]), 0.02
    for _ in range(400):
        u, _ = GOV.shape(v, np.array([5.0, 0.0, 0.0]), 1.0)
        v = v + u * dt
    assert np.linalg.norm(v) == pytest.approx(1.0, abs=0.02)


def test_the_control_core_filters_the_governed_demand_and_reports_the_pilots():
    emap = combine(wall(20.0, (-1, 1), (-2, 0)))  # far away: the filter leaves the demand alone
    lag = {"s": 3.0}
    core = ControlCore(SafetyFilter(emap, FilterConfig()), SafetyStateMachine(0.5, 0.2, 1.5), StateIntake(), GAINS,
                       governor=GOV, map_lag_s=lambda now: lag["s"])
    core.map_ready = True
    core.intake.update(odometry((0, 0, -1), (2.0, 0, 0)), 0.0)
    cmd, why = core.on_setpoint(accel((3.0, 0.0, 0.0)), 0.0)
    assert why == "" and cmd.speed_limit_mps == pytest.approx(GOV.limit_mps(3.0))
    assert cmd.u_des_ned.tolist() == [3.0, 0.0, 0.0]  # what the pilot asked for
    assert cmd.u_ned[0] < 0  # 2 m/s is over the ~0.55 m/s limit of a 3 s lag: slowing
    assert core.speed_limited == 1
    lag["s"] = 0.0  # a fresh map: ~4.1 m/s allowed, the demand passes as sent
    core.intake.update(odometry((0, 0, -1), (2.0, 0, 0)), 0.02)
    cmd = core.tick(0.02)
    assert cmd.u_ned.tobytes() == np.array([3.0, 0.0, 0.0]).tobytes() and core.speed_limited == 1
    assert math.isclose(cmd.speed_limit_mps, GOV.limit_mps(0.0))


class _Clock:
    """Vehicle clock = monotonic + 100 s."""

    def companion_time_s(self, t_s):
        return t_s - 100.0


class _Online:
    def __init__(self):
        self.applied = []  # (monotonic s applied, map time s (vehicle clock), Gaussians)


def _perception():
    from companion.perception.pipeline import Perception

    p = object.__new__(Perception)  # only the lag bookkeeping: no sensors, no worker
    p.enabled, p.online, p.timesync = True, _Online(), _Clock()
    p._in_flight, p._lag_s = __import__("collections").deque(maxlen=1000), math.nan
    return p


def test_the_map_lag_is_the_last_keyframes_way_to_the_filter_or_the_oldest_ones_still_on_it():
    p = _perception()
    assert math.isnan(p.map_lag_s(0.0))  # nothing mapped yet: unknown (the governor's floor)
    p.note_submitted(110.0)  # captured at monotonic 10.0
    assert math.isnan(p.map_lag_s(10.5))
    p.online.applied.append((10.4, 110.0, 500))  # in the filter 0.4 s after capture
    assert p.map_lag_s(10.5) == pytest.approx(0.4)
    p.note_submitted(111.0)  # captured at 11.0, still on its way
    assert p.map_lag_s(11.2) == pytest.approx(0.4)  # not overdue yet
    assert p.map_lag_s(13.0) == pytest.approx(2.0)  # overdue: its age counts (a stalled worker)
    p.note_submitted(112.0)
    p.online.applied.append((13.5, 112.0, 900))  # a snapshot holding both (the older one was merged)
    assert p.map_lag_s(13.6) == pytest.approx(1.5)  # the newest one's way: 12.0 -> 13.5
    p.online.applied.append((14.0, 112.0, 950))  # a refinement-only snapshot changes nothing
    assert p.map_lag_s(20.0) == pytest.approx(1.5)
    p.enabled = False
    assert math.isnan(p.map_lag_s(20.0))


def test_a_failing_governor_makes_the_vehicle_brake_never_pass_the_demand():
    def broken_lag(now_s):
        raise RuntimeError("lag bookkeeping broke")

    core = ControlCore(SafetyFilter(combine(wall(20.0, (-1, 1), (-2, 0))), FilterConfig()),
                       SafetyStateMachine(0.5, 0.2, 1.5), StateIntake(), GAINS, governor=GOV, map_lag_s=broken_lag)
    core.map_ready = True
    core.intake.update(odometry((0, 0, -1), (2.0, 0, 0)), 0.0)
    cmd, _ = core.on_setpoint(accel((3.0, 0.0, 0.0)), 0.0)
    assert core.governor_errors == 1 and "lag bookkeeping broke" in core.last_governor_error
    assert cmd.state.sends_brake and cmd.u_ned[0] < 0  # braking against the 2 m/s, not the +3 m/s^2 asked
    assert cmd.changed and cmd.intervention_mps2 == pytest.approx(np.linalg.norm(cmd.u_ned - [3.0, 0.0, 0.0]))
