"""How far PX4's state estimate is from the truth, from PX4 SITL's own flight logs: the simulated vehicle's
estimate error (px4_telemetry.EstimateError) is fitted here.

PX4 SITL logs (ULog, in the build's rootfs/log/<date>/) hold the estimator's output, vehicle_local_position
(what PX4 sends as LOCAL_POSITION_NED and ODOMETRY, what the daemon filters on), and SIH's truth,
vehicle_local_position_groundtruth, on PX4's own clock: no transport delay enters. `fit(...)` takes the
airborne part of each log (truth z above 0.5 m), the error on a 10 ms grid, and per NED axis its RMS; the
correlation time of each of position and velocity is where their autocorrelation, averaged over the axes,
falls to 1/e (a Gauss-Markov error's correlation time).

    python -m sitl_tests.px4_estimate <build>/rootfs/log/<date>/*.ulg
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from .px4_telemetry import EstimateError

GRID_S = 0.01
AIRBORNE_M = 0.5


def errors_from_ulog(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(position error (N,3) m, velocity error (N,3) m/s) NED of the log's airborne part on a GRID_S grid."""
    from pyulog import ULog

    log = ULog(str(path), ["vehicle_local_position", "vehicle_local_position_groundtruth"])
    topics = {d.name: d.data for d in log.data_list}
    est, truth = topics["vehicle_local_position"], topics["vehicle_local_position_groundtruth"]
    te, tt = est["timestamp"] * 1e-6, truth["timestamp"] * 1e-6
    air = -truth["z"] > AIRBORNE_M
    if air.sum() < 2:
        return np.zeros((0, 3)), np.zeros((0, 3))
    grid = np.arange(tt[air][0], tt[air][-1], GRID_S)

    def diff(keys):
        return np.stack([np.interp(grid, te, est[k]) - np.interp(grid, tt, truth[k]) for k in keys], axis=1)

    return diff(("x", "y", "z")), diff(("vx", "vy", "vz"))


def correlation_time_s(runs: list[np.ndarray], step_s: float = GRID_S, longest_s: float = 5.0) -> float:
    """Where the autocorrelation of the error (runs of (N,3), axes averaged, mean kept) falls to 1/e, s."""
    lags = np.arange(0, int(longest_s / step_s) + 1)
    num, den = np.zeros(len(lags)), 0.0
    for x in runs:
        den += float((x * x).sum())
        for i, k in enumerate(lags[lags < len(x)]):
            num[i] += float((x[: len(x) - k] * x[k:]).sum())
    acf = num / den
    below = np.flatnonzero(acf < math.exp(-1.0))
    if not below.size:
        return longest_s
    k = below[0]  # between lags k-1 and k: interpolate
    a0, a1 = acf[k - 1], acf[k]
    return float((k - 1 + (a0 - math.exp(-1.0)) / (a0 - a1)) * step_s)


def fit(runs: list[tuple[np.ndarray, np.ndarray]]) -> EstimateError:
    """The EstimateError of runs of (position error, velocity error) (module docstring)."""
    pos = [p for p, _ in runs if len(p)]
    vel = [v for _, v in runs if len(v)]
    if not pos:
        raise ValueError("no airborne samples in the runs")
    rms = lambda xs: tuple(float(x) for x in np.sqrt(np.mean(np.concatenate(xs) ** 2, axis=0)))
    return EstimateError(rms(pos), rms(vel), correlation_time_s(pos), correlation_time_s(vel))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("logs", nargs="+", type=Path, help="PX4 SITL ULog files")
    args = p.parse_args(argv)
    runs = [errors_from_ulog(path) for path in args.logs]
    for path, (pe, ve) in zip(args.logs, runs):
        print(f"{path.name}: {len(pe)} samples, position RMS {np.sqrt(np.mean(pe ** 2, axis=0)).round(4)} m, "
              f"velocity RMS {np.sqrt(np.mean(ve ** 2, axis=0)).round(4)} m/s")
    e = fit(runs)
    print(f"EstimateError(position_m={tuple(round(x, 4) for x in e.position_m)}, "
          f"velocity_mps={tuple(round(x, 4) for x in e.velocity_mps)}, "
          f"position_correlation_s={e.position_correlation_s:.2f}, velocity_correlation_s={e.velocity_correlation_s:.2f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
