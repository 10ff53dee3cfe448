"""The simulated estimator error (px4_telemetry.GaussMarkov, SensorModel) against its closed-form statistics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl_tests.px4_telemetry import GaussMarkov, SensorModel


@pytest.mark.parametrize("step_s", [0.004, 0.02, 0.1])
def test_a_gauss_markov_error_has_its_deviation_and_its_correlation_at_any_step(step_s):
    std, tau = np.array([0.01, 0.05, 0.03]), 0.4
    gm = GaussMarkov(std, tau, np.random.default_rng(3))
    t = np.arange(0.0, 4000.0 * tau, step_s)
    x = np.array([gm.at(tk) for tk in t])
    np.testing.assert_allclose(x.std(axis=0), std, rtol=0.05)
    lag = int(round(tau / step_s))  # the autocorrelation at one correlation time is 1/e
    acf = (x[:-lag] * x[lag:]).mean(axis=0) / (x * x).mean(axis=0)
    np.testing.assert_allclose(acf, math.exp(-lag * step_s / tau), atol=0.04)


def test_without_a_correlation_time_the_error_is_white_and_without_a_deviation_it_is_zero():
    white = GaussMarkov(0.02, 0.0, np.random.default_rng(1))
    x = np.array([white.at(k * 0.01) for k in range(20000)])
    assert abs((x[:-1] * x[1:]).mean() / (x * x).mean()) < 0.03
    assert math.isclose(float(x.std()), 0.02, rel_tol=0.05)
    assert not GaussMarkov(0.0, 0.5, np.random.default_rng(1)).at(1.0).any()
    with pytest.raises(ValueError):
        GaussMarkov(-0.01, 0.5, np.random.default_rng(1))
    with pytest.raises(ValueError):
        GaussMarkov(0.01, math.nan, np.random.default_rng(1))


def test_the_sensor_model_reports_the_truth_plus_a_correlated_error():
    sensors = SensorModel(pos_noise_m=(0.0, 0.02, 0.0), vel_noise_mps=0.05, seed=2, pos_correlation_s=0.5,
                          vel_correlation_s=0.5)
    errors_p, errors_v = [], []
    for k in range(50000):
        t = k * 0.02
        sensors.record(t, [1.0, 2.0, 3.0], [0.5, 0.0, 0.0], (0.0, 0.0, 0.0), 0.0)
        s = sensors.sample(t)
        errors_p.append(s.p_ned - [1.0, 2.0, 3.0])
        errors_v.append(s.v_ned - [0.5, 0.0, 0.0])
    ep, ev = np.array(errors_p), np.array(errors_v)
    assert not ep[:, [0, 2]].any()
    np.testing.assert_allclose([ep[:, 1].std(), *ev.std(axis=0)], [0.02, 0.05, 0.05, 0.05], rtol=0.08)
    acf = (ev[:-25] * ev[25:]).mean() / (ev * ev).mean()  # 0.5 s apart: 1/e
    assert abs(acf - math.exp(-1.0)) < 0.06
