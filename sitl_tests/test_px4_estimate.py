"""Fitting the estimate error (sitl_tests.px4_estimate) recovers a known Gauss-Markov error."""

from __future__ import annotations

import numpy as np
import pytest

from sitl_tests.px4_estimate import GRID_S, correlation_time_s, fit
from sitl_tests.px4_telemetry import GaussMarkov


def _run(std, tau_s, seed, seconds=600.0):
    gm = GaussMarkov(std, tau_s, np.random.default_rng(seed))
    return np.array([gm.at(k * GRID_S) for k in range(int(seconds / GRID_S))])


def test_the_fit_recovers_the_deviations_and_correlation_times_of_known_errors():
    runs = [(_run([0.008, 0.013, 0.008], 0.7, seed), _run([0.02, 0.056, 0.04], 0.3, seed + 10)) for seed in range(4)]
    e = fit(runs)
    np.testing.assert_allclose(e.position_m, [0.008, 0.013, 0.008], rtol=0.1)
    np.testing.assert_allclose(e.velocity_mps, [0.02, 0.056, 0.04], rtol=0.06)
    assert e.position_correlation_s == pytest.approx(0.7, rel=0.15)
    assert e.velocity_correlation_s == pytest.approx(0.3, rel=0.1)


def test_a_white_error_has_no_correlation_time_and_no_samples_is_an_error():
    assert correlation_time_s([_run(0.01, 0.0, 1, seconds=60.0)]) < GRID_S
    with pytest.raises(ValueError):
        fit([(np.zeros((0, 3)), np.zeros((0, 3)))])
