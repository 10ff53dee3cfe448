"""companion.sensors.timesync: the companion-to-vehicle clock offset from TIMESYNC exchanges stays within the
bound it reports, against a simulated vehicle clock with an offset, a drift and random delays."""

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.sensors.timesync import TimeSync, TimeSyncConfig


class SimClocks:
    """Companion time c (s); vehicle time v = offset0 + (1 + drift) c (the autopilot booted 873 s after
    the companion computer); delays in seconds."""

    def __init__(self, offset0_s=-873.123456, drift=50e-6, seed=0):
        self.offset0_s, self.drift = offset0_s, drift
        self.rng = np.random.default_rng(seed)

    def vehicle_s(self, c_s: float) -> float:
        return self.offset0_s + (1.0 + self.drift) * c_s

    def delay_s(self) -> float:
        """About 1 ms one way (0.3 ms floor + exponential 0.7 ms), 5 % of messages 20-60 ms late."""
        d = 0.0003 + self.rng.exponential(0.0007)
        if self.rng.random() < 0.05:
            d += self.rng.uniform(0.02, 0.06)
        return d


def _exchange(ts: TimeSync, clocks: SimClocks, c_s: float, delays_s=None) -> float:
    """One request at companion time c_s answered by the vehicle the way PX4 does (tc1 = its time in
    ns, ts1 mirrored), with random delays (or the given (up, down)); returns the companion time the
    answer arrived."""
    up, down = delays_s if delays_s is not None else (clocks.delay_s(), clocks.delay_s())
    req = ts.request(now_ns=round(c_s * 1e9))
    assert req.tc1 == 0 and req.ts1 == round(c_s * 1e9)
    at_vehicle = c_s + up
    answer = mavlink.MAVLink_timesync_message(round(clocks.vehicle_s(at_vehicle) * 1e9), req.ts1)
    back = at_vehicle + 0.0001 + down
    assert ts.on_timesync(answer, now_ns=round(back * 1e9)) is None
    return back


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_offset_error_stays_within_the_reported_bound_and_the_bound_is_small(seed):
    clocks = SimClocks(seed=seed)
    now = [1000.0]
    ts = TimeSync(clock_ns=lambda: round(now[0] * 1e9))
    rng = np.random.default_rng(100 + seed)
    c = 1000.0
    worst_ratio, bounds = 0.0, []
    for _ in range(300):  # 5 minutes at one request every second
        c = _exchange(ts, clocks, c) + 1.0 - 0.002
        for q in rng.uniform(c - 1.0, c, 5):  # frames between two exchanges
            v = ts.vehicle_time_s(q)
            if v is None:  # only until the first low-RTT answer
                assert ts.counters["samples"] == 0
                continue
            bound = ts.error_bound_s(q)
            err = abs(v - clocks.vehicle_s(q))
            assert err <= bound + 1e-9, (err, bound)
            worst_ratio = max(worst_ratio, err / bound)
            bounds.append(bound)
    now[0] = c
    assert ts.source == "timesync"
    assert np.median(bounds[50:]) < 0.0015 and max(bounds[50:]) < 0.003  # about 1 ms delays each way
    assert ts.counters["samples"] > 250 and ts.counters["resets"] == 0


def test_bound_is_half_the_round_trip_of_a_single_sample():
    ts = TimeSync(TimeSyncConfig(max_drift_ppm=0.0))
    req = ts.request(now_ns=1_000_000_000)
    ts.on_timesync(mavlink.MAVLink_timesync_message(5_000_000_000, req.ts1), now_ns=1_004_000_000)
    assert ts.error_bound_s(1.002) == pytest.approx(0.002)
    # MAVSDK's estimate: (tc1 * 2 - (ts1 + now)) / 2
    assert ts.offset_s(1.002) == pytest.approx((5.0 * 2 - (1.0 + 1.004)) / 2)
    assert ts.vehicle_time_s(1.002) == pytest.approx(5.0)


def test_high_rtt_answers_and_answers_to_other_requests_are_not_used():
    ts = TimeSync(TimeSyncConfig(max_rtt_s=0.01))
    req = ts.request(now_ns=1_000_000_000)
    ts.on_timesync(mavlink.MAVLink_timesync_message(7_000_000_000, req.ts1), now_ns=1_050_000_000)  # 50 ms
    assert ts.counters["high_rtt"] == 1
    # The GCS's own timesync answered by PX4 and relayed past the daemon: ts1 is not ours.
    ts.on_timesync(mavlink.MAVLink_timesync_message(7_000_000_000, 123_456_789), now_ns=1_060_000_000)
    assert ts.counters["not_ours"] == 1
    # A second answer to the same request (two autopilot links) is not ours any more either.
    req = ts.request(now_ns=2_000_000_000)
    ts.on_timesync(mavlink.MAVLink_timesync_message(8_000_000_000, req.ts1), now_ns=2_002_000_000)
    ts.on_timesync(mavlink.MAVLink_timesync_message(9_000_000_000, req.ts1), now_ns=2_003_000_000)
    assert ts.counters["samples"] == 1 and ts.counters["not_ours"] == 2
    assert ts.vehicle_time_s(2.001) == pytest.approx(7.999, abs=0.002)


def test_vehicle_requests_are_answered_with_the_companion_clock_in_ns():
    ts = TimeSync()
    reply = ts.on_timesync(mavlink.MAVLink_timesync_message(0, 424242), now_ns=9_876_543_210)
    assert reply.get_type() == "TIMESYNC" and (reply.tc1, reply.ts1) == (9_876_543_210, 424242)
    assert ts.counters["answers_sent"] == 1 and ts.vehicle_time_s(9.9) is None


def test_unknown_until_the_first_answer_and_again_after_samples_expire():
    now = [1000.0]
    ts = TimeSync(TimeSyncConfig(max_sample_age_s=10.0), clock_ns=lambda: round(now[0] * 1e9))
    assert ts.vehicle_time_s(1000.0) is None and math.isinf(ts.offset_error_bound_s) and ts.source is None
    _exchange(ts, SimClocks(), 1000.0, (0.001, 0.001))
    assert ts.vehicle_time_s(1000.1) is not None and ts.source == "timesync"
    now[0] = 1100.0
    assert ts.vehicle_time_s(1100.0) is None and ts.source is None


def test_vehicle_reboot_resets_the_estimate_to_the_new_clock():
    clocks = SimClocks(drift=0.0)
    ts = TimeSync()
    c = 1000.0
    for _ in range(10):
        c = _exchange(ts, clocks, c) + 1.0
    clocks.offset0_s = 5.0 - c  # the autopilot rebooted: its clock restarts at 5 s
    c = _exchange(ts, clocks, c)
    assert ts.counters["resets"] == 1
    assert abs(ts.vehicle_time_s(c) - clocks.vehicle_s(c)) <= ts.error_bound_s(c) + 1e-9


def test_odometry_fallback_is_a_lower_bound_plus_the_assumed_latency():
    clocks = SimClocks(drift=30e-6)
    rng = np.random.default_rng(5)
    cfg = TimeSyncConfig(odometry_latency_s=0.02)
    c = 1000.0
    now = [c]
    ts = TimeSync(cfg, clock_ns=lambda: round(now[0] * 1e9))
    for k in range(500):  # 10 s of 50 Hz ODOMETRY, 2-30 ms latency (estimator + link)
        stamp_c = c + 0.02 * k
        arrival = stamp_c + 0.002 + rng.exponential(0.005)
        ts.on_odometry(round(clocks.vehicle_s(stamp_c) * 1e6), arrival)
        now[0] = arrival
        q = arrival + rng.uniform(0, 0.02)
        err = abs(ts.vehicle_time_s(q) - clocks.vehicle_s(q))
        if k > 20:
            assert err <= ts.error_bound_s(q) + 1e-6, (k, err)
    assert ts.source == "odometry" and ts.error_bound_s() == pytest.approx(0.01, abs=1e-4)
    # TIMESYNC, once answered, takes over.
    _exchange(ts, clocks, now[0], (0.001, 0.001))
    assert ts.source == "timesync" and ts.error_bound_s() < 0.01
