"""`safer-splat identify`: the actuation model recovered from a tlog of a vehicle with known dynamics, flights the
model does not explain said so, and logs that hold no flight refused clearly.

The synthetic vehicle is integrated independently of the fit (forward Euler at 1 ms, the command applied after
its dead time through a first-order lag, drag and a bias), its estimate sent at 50 Hz with white noise, and the
daemon's acceleration setpoints at 50 Hz: random steps per axis held 0.5-1.5 s, as an excitation flight would.
"""

from __future__ import annotations

import dataclasses
import math
import struct

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.cli import main
from companion.control.setpoints import ACCEL_ONLY_MASK
from companion.identify.fit import FitError, fit_actuation
from companion.identify.flight_log import ULOG_TOPICS, FlightLogError, read_flight_log

DEAD_S, LAGS_S, DRAG, BIAS = 0.08, (0.30, 0.22, 0.03), 1.0, (0.1, -0.05, 0.2)


class _Writer:
    """MAVLink frames into a tlog (8-byte big-endian microsecond timestamp before each), per source component."""

    def __init__(self, path):
        self.out = open(path, "wb")
        self.links = {c: mavlink.MAVLink(None, srcSystem=1, srcComponent=c) for c in (1, 191)}

    def write(self, t_s: float, component: int, msg) -> None:
        self.out.write(struct.pack(">Q", int(t_s * 1e6)) + msg.pack(self.links[component]))

    def close(self):
        self.out.close()


def _fly(path, seconds=40.0, lags=LAGS_S, noise_mps=0.03, follows_model=True, seed=0, boot_offset_s=1000.0):
    """A synthetic flight written to the tlog `path` (module docstring). follows_model=False: the velocity is a
    random walk that ignores the commands."""
    rng = np.random.default_rng(seed)
    dt = 0.001
    tc = np.arange(0.0, seconds, 0.02)
    uc, cur, change_at = np.zeros((len(tc), 3)), np.zeros(3), 0.0
    for i, t in enumerate(tc):
        if t >= change_at:
            cur, change_at = rng.uniform(-3, 3, 3), t + rng.uniform(0.5, 1.5)
        uc[i] = cur
    w = _Writer(path)
    w.write(boot_offset_s, 1, mavlink.MAVLink_extended_sys_state_message(0, mavlink.MAV_LANDED_STATE_IN_AIR))
    a, v, p, sent = np.zeros(3), np.zeros(3), np.zeros(3), 0
    for n in range(int(seconds / dt)):
        t = n * dt
        while sent < len(tc) and tc[sent] <= t + 1e-9:
            u = uc[sent]
            w.write(boot_offset_s + tc[sent], 191, mavlink.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, ACCEL_ONLY_MASK, 0, 0, 0, 0, 0, 0, *u, 0, 0))
            sent += 1
        k = np.searchsorted(tc, t - DEAD_S, side="right") - 1
        u = uc[k] if k >= 0 else np.zeros(3)
        if follows_model:
            a += dt * (u - a) / np.array(lags)
            v += dt * (a - DRAG * v + np.array(BIAS))
        else:
            v += math.sqrt(dt) * rng.normal(0, 1.0, 3) - dt * v
        p += dt * v
        if n % 20 == 0:  # the estimate at 50 Hz, arriving 2-6 ms after it was taken
            vm = v + rng.normal(0, noise_mps, 3)
            w.write(boot_offset_s + t + rng.uniform(0.002, 0.006), 1,
                    mavlink.MAVLink_local_position_ned_message(int(round(t * 1e3)), *p, *vm))
    w.close()


def test_the_model_of_a_vehicle_with_known_dynamics_is_recovered_from_its_tlog_within_10_percent(tmp_path):
    _fly(tmp_path / "flight.tlog")
    fit = fit_actuation(read_flight_log(tmp_path / "flight.tlog"))
    # The dead time as the states' stamps show it: the vehicle's, plus the link's smallest latency (2 ms here).
    assert fit.dead_time_s == pytest.approx(DEAD_S + 0.002, abs=0.008)
    assert fit.lag_s[0] == pytest.approx(LAGS_S[0], rel=0.1)
    assert fit.lag_s[1] == pytest.approx(LAGS_S[1], rel=0.1)
    assert fit.lag_s[2] == pytest.approx(LAGS_S[2], abs=0.02)
    assert fit.drag_per_s == pytest.approx(DRAG, rel=0.1)
    np.testing.assert_allclose(fit.bias_mps2, BIAS, atol=0.05)
    assert min(fit.explained) > 0.95
    # The residual is the estimate's noise (0.03 m/s), not the model's.
    assert max(fit.residual_rms_mps) < 0.045


def test_identify_prints_the_config_block_and_a_vehicle_that_ignores_its_commands_is_called_out(tmp_path, capsys):
    _fly(tmp_path / "good.tlog", seconds=20.0)
    assert main(["identify", str(tmp_path / "good.tlog")]) == 0
    out = capsys.readouterr().out
    assert "actuation_lag_s: 0.3" in out and "actuation_dead_time_s: 0.0" in out and "WARNING" not in out
    _fly(tmp_path / "bad.tlog", seconds=20.0, follows_model=False)
    assert main(["identify", str(tmp_path / "bad.tlog")]) == 1
    assert "WARNING: the model explains less than" in capsys.readouterr().out
    # A vertical lag beyond the fit's range (5 s: a vehicle that barely follows vertical commands).
    _fly(tmp_path / "slow_z.tlog", seconds=20.0, lags=(0.30, 0.22, 5.0))
    assert main(["identify", str(tmp_path / "slow_z.tlog")]) == 1
    assert "WARNING: the fit stopped at the end of the range of lag z" in capsys.readouterr().out


def test_logs_that_hold_no_flight_are_refused_with_the_reason(tmp_path, capsys):
    assert main(["identify", str(tmp_path / "missing.tlog")]) == 2
    assert "No such file" in capsys.readouterr().err
    (tmp_path / "noise.tlog").write_bytes(np.random.default_rng(1).bytes(20000))
    assert main(["identify", str(tmp_path / "noise.tlog")]) == 2
    assert "no LOCAL_POSITION_NED" in capsys.readouterr().err
    _fly(tmp_path / "short.tlog", seconds=3.0)
    with pytest.raises(FitError, match="at least 5 s"):
        fit_actuation(read_flight_log(tmp_path / "short.tlog"))
    # A tlog whose setpoints came from another component: nothing the daemon sent.
    with pytest.raises(FlightLogError, match="no acceleration setpoints sent by component 42"):
        read_flight_log(tmp_path / "short.tlog", component_id=42)


def test_commands_logged_too_seldom_to_time_the_response_are_refused(tmp_path):
    """PX4's default logger profile keeps trajectory_setpoint at 5 Hz: a dead time of tens of ms cannot be timed from
    that, so the fit refuses rather than answer (the estimate's error can still be read from such a log)."""
    _fly(tmp_path / "f.tlog", seconds=20.0)
    log = read_flight_log(tmp_path / "f.tlog")
    every_10th = dataclasses.replace(log, t_cmd_s=log.t_cmd_s[::10], u_ned=log.u_ned[::10])
    with pytest.raises(FitError, match="logged every 200 ms.*--px4-logger-topics"):
        fit_actuation(every_10th)


def test_identify_prints_the_px4_logger_topics_it_reads_at_full_rate(capsys):
    """PX4's logger_topics.txt format: one `<topic> <interval ms>` per line, 0 for every sample."""
    assert main(["identify", "--px4-logger-topics"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines == [f"{name} 0" for name in ULOG_TOPICS] and "trajectory_setpoint 0" in lines
    assert main(["identify"]) == 2
    assert "needs a LOG" in capsys.readouterr().err
