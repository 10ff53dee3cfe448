"""The companion-to-vehicle clock offset, from MAVLink TIMESYNC (and, as a fallback, ODOMETRY stamps).

Sensor frames stamped by the companion's monotonic clock must be matched to odometry stamped by the
autopilot (ODOMETRY.time_usec: PX4's boot time, hrt_absolute_time). `TimeSync` estimates
offset = vehicle time - companion time, with an error bound it can prove.

TIMESYNC (mavlink.io "Time Synchronization Protocol"; as PX4's mavlink_timesync.cpp and MAVSDK's
timesync.cpp implement it): a request has tc1 = 0 and ts1 = the sender's time in nanoseconds; the
answer mirrors ts1 and puts the answerer's own time, in nanoseconds, in tc1. PX4 answers with
hrt_absolute_time() * 1000, the clock of ODOMETRY.time_usec. So for a request sent at companion
time t1 whose answer arrives at t4, the vehicle read its clock (tc1) at some companion instant in
[t1, t4], and

    offset in [tc1 - t4, tc1 - t1]     (width = the round-trip time, RTT; midpoint = MAVSDK's
                                        (tc1 * 2 - (ts1 + now)) / 2)

whatever the split of the delay between the two directions. The clocks' rates may differ by up to
`max_drift_ppm`, so a sample taken dt earlier bounds the offset now only to that interval widened by
drift * (dt + RTT/2). The estimate is the middle of the intersection of these intervals over the
recent samples, and `error_bound_s` its half-width: at most RTT/2 of the best recent sample, plus the
drift since. Samples with an RTT above `max_rtt_s` are dropped (PX4 and MAVSDK keep only low-RTT
samples too). An answer whose ts1 is not one of our outstanding requests (the GCS's own timesync,
relayed by the daemon) is ignored. A sample inconsistent with all earlier ones (an empty
intersection: the autopilot rebooted and its clock restarted) resets the estimate to it.

ODOMETRY fallback (while no TIMESYNC answer is recent): each ODOMETRY was stamped before it arrived,
so offset >= time_usec - arrival (a max-filter over the samples, widened by drift over time, gives
a lower bound that holds whatever the latency). How much higher the offset is, is the smallest
latency of an ODOMETRY message (estimator, serial transfer), which nothing measures: the fallback
assumes it is at most `odometry_latency_s`, puts the estimate in the middle of
[lower bound, lower bound + odometry_latency_s] and reports half that as the bound. That bound is
an assumption, not a measurement; prefer TIMESYNC (PX4 answers it on every MAVLink instance).

Times: `now_ns` / companion seconds are this computer's time.monotonic(_ns); vehicle seconds are
the autopilot's clock.
"""

from __future__ import annotations

import collections
import math
import time
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink


@dataclass(frozen=True)
class TimeSyncConfig:
    """Parameters of `TimeSync`.

    max_rtt_s: TIMESYNC samples with a longer round trip are dropped (counted), s. 0.05 s covers a
        serial link at 57600 baud and UDP over a busy WiFi; PX4 itself keeps 10 ms.
    window: TIMESYNC samples kept (the newest). max_sample_age_s: older samples are forgotten, s;
        with none left the estimate falls back to ODOMETRY, then to None.
    max_drift_ppm: bound on the rate difference of the two clocks, parts per million (crystals:
        tens of ppm). Widens old samples' intervals; too small a value can make honest samples
        look inconsistent (counted as resets).
    pending_max: requests whose answer is still accepted (the newest).
    odometry_latency_s: assumed bound of the smallest ODOMETRY latency (module docstring), s.
    odometry_max_age_s: the ODOMETRY lower bound is forgotten after this long without a sample, s.
    odometry_reset_s: an ODOMETRY sample this far below the lower bound means the vehicle clock
        restarted: the bound starts over, s.
    """

    max_rtt_s: float = 0.05
    window: int = 32
    max_sample_age_s: float = 60.0
    max_drift_ppm: float = 200.0
    pending_max: int = 16
    odometry_latency_s: float = 0.02
    odometry_max_age_s: float = 2.0
    odometry_reset_s: float = 1.0

    def __post_init__(self):
        for name in ("max_rtt_s", "max_sample_age_s", "odometry_latency_s", "odometry_max_age_s",
                     "odometry_reset_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"TimeSyncConfig.{name} must be a finite number > 0, got {v!r}")
        if not (isinstance(self.max_drift_ppm, (int, float)) and 0 <= self.max_drift_ppm <= 1e4):
            raise ValueError(f"TimeSyncConfig.max_drift_ppm must be in [0, 10000], got {self.max_drift_ppm!r}")
        for name in ("window", "pending_max"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ValueError(f"TimeSyncConfig.{name} must be an integer >= 1, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class _Sample:
    t1_s: float  # companion, request sent
    t4_s: float  # companion, answer received
    tv_s: float  # vehicle, answer stamped

    @property
    def mid_s(self) -> float:
        return 0.5 * (self.t1_s + self.t4_s)

    def interval(self, at_s: float, rho: float) -> tuple[float, float]:
        widen = rho * (abs(at_s - self.mid_s) + 0.5 * (self.t4_s - self.t1_s))
        return self.tv_s - self.t4_s - widen, self.tv_s - self.t1_s + widen


class TimeSync:
    """Clock offset estimator (module docstring). Not thread-safe: call it from the event loop.

    Daemon use: every second or so send `request()` to the vehicle; hand every TIMESYNC from the
    vehicle to `on_timesync(msg, now_ns)` and send back what it returns (the answer to the vehicle's
    own requests); optionally hand ODOMETRY stamps to `on_odometry`. Then
    `vehicle_time_s(time.monotonic())` and `error_bound_s(...)`.
    """

    def __init__(self, config: TimeSyncConfig | None = None, clock_ns=time.monotonic_ns):
        self.config = config or TimeSyncConfig()
        self._clock_ns = clock_ns
        self._rho = self.config.max_drift_ppm * 1e-6
        self._samples: collections.deque[_Sample] = collections.deque(maxlen=self.config.window)
        self._pending: collections.deque[int] = collections.deque(maxlen=self.config.pending_max)
        self._odo_lower: tuple[float, float] | None = None  # (lower bound of the offset, at companion s)
        self._odo_last_s = -math.inf
        self.counters = {"requests_sent": 0, "answers_sent": 0, "samples": 0, "not_ours": 0, "high_rtt": 0,
                         "invalid": 0, "resets": 0, "odometry_samples": 0, "odometry_resets": 0}

    # -- TIMESYNC ------------------------------------------------------------------------------------

    def request(self, now_ns: int | None = None):
        """A TIMESYNC request (tc1 = 0, ts1 = now in ns) to send to the vehicle; its answer is expected."""
        now_ns = self._clock_ns() if now_ns is None else int(now_ns)
        self._pending.append(now_ns)
        self.counters["requests_sent"] += 1
        return mavlink.MAVLink_timesync_message(0, now_ns)

    def on_timesync(self, msg, now_ns: int | None = None):
        """Take a TIMESYNC from the vehicle, received at now_ns (companion monotonic ns). Returns the
        answer to send back when it is the vehicle's request (tc1 == 0), else None."""
        now_ns = self._clock_ns() if now_ns is None else int(now_ns)
        tc1, ts1 = int(msg.tc1), int(msg.ts1)
        if tc1 == 0:
            self.counters["answers_sent"] += 1
            return mavlink.MAVLink_timesync_message(max(1, now_ns), ts1)
        if tc1 < 0:
            self.counters["invalid"] += 1
            return None
        if ts1 not in self._pending:
            self.counters["not_ours"] += 1
            return None
        self._pending.remove(ts1)
        rtt_ns = now_ns - ts1
        if rtt_ns < 0:
            self.counters["invalid"] += 1
            return None
        if rtt_ns > self.config.max_rtt_s * 1e9:
            self.counters["high_rtt"] += 1
            return None
        self._add(_Sample(ts1 * 1e-9, now_ns * 1e-9, tc1 * 1e-9))
        return None

    def _add(self, s: _Sample) -> None:
        self._expire(s.t4_s)
        if self._samples and self._intersection(s.mid_s, [*self._samples, s]) is None:
            self.counters["resets"] += 1
            self._samples.clear()
        self._samples.append(s)
        self.counters["samples"] += 1

    def _expire(self, now_s: float) -> None:
        while self._samples and now_s - self._samples[0].t4_s > self.config.max_sample_age_s:
            self._samples.popleft()

    def _intersection(self, at_s: float, samples) -> tuple[float, float] | None:
        lo, hi = -math.inf, math.inf
        for s in samples:
            a, b = s.interval(at_s, self._rho)
            lo, hi = max(lo, a), min(hi, b)
        return (lo, hi) if lo <= hi else None

    # -- ODOMETRY fallback -----------------------------------------------------------------------------

    def on_odometry(self, time_usec: int, arrival_s: float) -> None:
        """Take the stamp of an ODOMETRY (vehicle time_usec) that arrived at companion time arrival_s."""
        if not time_usec or not math.isfinite(arrival_s):
            return
        sample = time_usec * 1e-6 - arrival_s
        self.counters["odometry_samples"] += 1
        self._odo_last_s = arrival_s
        if self._odo_lower is not None:
            lower, at = self._odo_lower
            carried = lower - self._rho * abs(arrival_s - at)
            if sample < carried - self.config.odometry_reset_s:
                self.counters["odometry_resets"] += 1
            elif sample < carried:
                self._odo_lower = (carried, arrival_s)
                return
        self._odo_lower = (sample, arrival_s)

    # -- answers ---------------------------------------------------------------------------------------

    def _estimate(self, companion_s: float) -> tuple[float, float, str] | None:
        self._expire(companion_s)
        if self._samples:
            iv = self._intersection(companion_s, self._samples)
            if iv is not None:
                return 0.5 * (iv[0] + iv[1]), 0.5 * (iv[1] - iv[0]), "timesync"
        if self._odo_lower is not None and companion_s - self._odo_last_s <= self.config.odometry_max_age_s:
            lower, at = self._odo_lower
            lower -= self._rho * abs(companion_s - at)
            half = 0.5 * self.config.odometry_latency_s
            return lower + half, half, "odometry"
        return None

    def offset_s(self, companion_s: float | None = None) -> float | None:
        """Estimated vehicle time - companion time, s, at companion_s (default now); None if unknown."""
        est = self._estimate(self._now_s() if companion_s is None else companion_s)
        return None if est is None else est[0]

    def vehicle_time_s(self, companion_monotonic_s: float) -> float | None:
        """The vehicle-clock time (s) of a companion monotonic time (s), or None while unknown."""
        est = self._estimate(companion_monotonic_s)
        return None if est is None else companion_monotonic_s + est[0]

    def companion_time_s(self, vehicle_s: float) -> float | None:
        """The companion monotonic time (s) of a vehicle-clock time (s), or None while unknown."""
        est = self._estimate(self._now_s())
        return None if est is None else vehicle_s - est[0]

    def error_bound_s(self, companion_s: float | None = None) -> float:
        """Bound on |estimated - true offset| at companion_s (default now), s; inf while unknown."""
        est = self._estimate(self._now_s() if companion_s is None else companion_s)
        return math.inf if est is None else est[1]

    @property
    def offset_error_bound_s(self) -> float:
        """error_bound_s() now."""
        return self.error_bound_s()

    @property
    def source(self) -> str | None:
        """'timesync', 'odometry' or None: what the estimate rests on now."""
        est = self._estimate(self._now_s())
        return None if est is None else est[2]

    def status(self) -> dict:
        """Counters plus the estimate now (offset_s, error_bound_s, source), for logs and status files."""
        now = self._now_s()
        est = self._estimate(now)
        return {**self.counters, "offset_s": None if est is None else est[0],
                "error_bound_s": None if est is None else est[1], "source": None if est is None else est[2],
                "window": len(self._samples)}

    def _now_s(self) -> float:
        return self._clock_ns() * 1e-9
