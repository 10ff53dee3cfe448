"""The simulated vehicle held against PX4 SITL: replay recorded commands, compare, and fit the profile.

A recording (`sitl_tests.px4_record`, committed under ``sitl_tests/data/px4_sih``) holds PX4 SITL's true
state at 100 Hz while it flew segments of offboard acceleration setpoints, each from a hover.
`replay(config, recording)` flies the simulator's dynamics (`sitl_tests.dynamics`) through the same
commands, segment by segment, from the recorded velocity at each segment's start, and `compare` reports
per segment the velocity error (RMS and worst, m/s) and the position error at its end (m).

    python -m sitl_tests.px4_calibration [--recordings DIR] [--fit]

prints that comparison for the ``px4_sih`` and ``ideal`` profiles; `--fit` first fits the latency, lag,
drag and bias (least squares on the velocities of every segment, the latency on a grid of physics steps)
and prints the profile it found. `sitl_tests/test_px4_calibration.py` holds ``px4_sih`` to the recordings
within stated bounds, and shows that the ideal profile is outside them.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import gzip
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sitl_tests.dynamics import PROFILES, Dynamics, DynamicsConfig

RECORDINGS_DIR = Path(__file__).parent / "data" / "px4_sih"


@dataclass(frozen=True)
class Recording:
    """One recording: t_s (N,), accel_mode (N,) bool, a_cmd (N,3) (NaN off accel mode), p, v (N,3) truth,
    p_ekf, v_ekf (N,3) PX4's estimate. NED, SI units."""

    name: str
    t_s: np.ndarray
    accel_mode: np.ndarray
    a_cmd: np.ndarray
    p: np.ndarray
    v: np.ndarray
    p_ekf: np.ndarray
    v_ekf: np.ndarray

    def segments(self) -> list[tuple[int, int]]:
        """[start, end) row ranges of the acceleration segments."""
        m = self.accel_mode.astype(int)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], m, [0]])))
        return list(zip(edges[::2], edges[1::2]))


def load_recording(path: Path) -> Recording:
    with gzip.open(path, "rt", newline="") as f:
        rows = list(csv.reader(f))
    col = {name: i for i, name in enumerate(rows[0])}
    d = np.array(rows[1:], dtype=float)

    def cols(*names):
        return d[:, [col[n] for n in names]]

    xyz = ("x", "y", "z")
    return Recording(path.name.split(".")[0], d[:, col["t_s"]], d[:, col["mode"]] > 0.5,
                     cols(*(f"acmd_{a}_mps2" for a in xyz)), cols(*(f"{a}_m" for a in xyz)),
                     cols(*(f"v{a}_mps" for a in xyz)), cols(*(f"ekf_{a}_m" for a in xyz)),
                     cols(*(f"ekf_v{a}_mps" for a in xyz)))


def load_recordings(directory: Path = RECORDINGS_DIR) -> list[Recording]:
    paths = sorted(Path(directory).glob("*.csv.gz"))
    if not paths:
        raise FileNotFoundError(f"no recordings (*.csv.gz) in {directory}")
    return [load_recording(p) for p in paths]


def replay_segment(config: DynamicsConfig, rec: Recording, start: int, end: int) -> tuple[np.ndarray, np.ndarray]:
    """Simulated (p, v) at the recording's rows [start, end) under the recorded commands, from the
    recorded position and velocity at `start` (hovering: no acceleration in the lag or the dead time).
    The profile's process noise is left out: this is the model's deterministic part."""
    config = dataclasses.replace(config, process_noise_mps_sqrt_s=0.0)
    dyn = Dynamics(config, p0_ned=rec.p[start])
    dyn.state.p_ned = rec.p[start].copy()
    dyn.state.v_ned = rec.v[start].copy()
    dyn.state.on_ground = False
    dt = config.dt_s
    t0 = rec.t_s[start]
    p_out, v_out = np.empty((end - start, 3)), np.empty((end - start, 3))
    t_sim = 0.0
    for k in range(start, end):
        while t_sim + dt <= rec.t_s[k] - t0 + 1e-9:
            dyn.step(rec.a_cmd[_row_at(rec, start, end, t0 + t_sim)], 0.0, True)
            t_sim += dt
        p_out[k - start], v_out[k - start] = dyn.state.p_ned, dyn.state.v_ned
    return p_out, v_out


def _row_at(rec: Recording, start: int, end: int, t: float) -> int:
    """The row whose command is in effect at time t (the last row at or before t) within [start, end)."""
    return int(np.clip(np.searchsorted(rec.t_s[start:end], t, side="right") - 1, 0, end - start - 1)) + start


@dataclass(frozen=True)
class SegmentError:
    """Velocity errors of one segment (m/s): RMS and worst of |v_sim - v_true|, and RMS of its component
    along the segment's first command (`along`) and across it (`across`: PX4's cross-axis drift, which
    no term of the model reproduces); position error at the end (m)."""

    recording: str
    index: int
    seconds: float
    v_rms_mps: float
    v_max_mps: float
    v_along_rms_mps: float
    v_across_rms_mps: float
    p_end_m: float


def in_box(rec: Recording, start: int, end: int, box_mps2: float = 5.0) -> bool:
    """Every command of the segment within the filter's per-axis acceleration box (the others probe PX4's
    tilt and thrust limits)."""
    return bool(np.abs(rec.a_cmd[start:end]).max() <= box_mps2)


def compare(config: DynamicsConfig, recordings: list[Recording], limits: bool = False) -> list[SegmentError]:
    """Per acceleration segment: RMS and worst |v_sim - v_true| (m/s), and |p_sim - p_true| at its end
    (m); the segments in the filter's box, or with `limits` those beyond it."""
    out = []
    for rec in recordings:
        for i, (a, b) in enumerate(rec.segments()):
            if in_box(rec, a, b) == limits:
                continue
            p, v = replay_segment(config, rec, a, b)
            dv = v - rec.v[a:b]
            err = np.linalg.norm(dv, axis=1)
            first = rec.a_cmd[a]
            axis = first / np.linalg.norm(first) if np.linalg.norm(first) > 0 else np.array([1.0, 0.0, 0.0])
            along = dv @ axis
            across = np.linalg.norm(dv - np.outer(along, axis), axis=1)
            out.append(SegmentError(rec.name, i, float(rec.t_s[b - 1] - rec.t_s[a]), _rms(err), float(err.max()),
                                    _rms(along), _rms(across), float(np.linalg.norm(p[-1] - rec.p[b - 1]))))
    return out


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def fit(recordings: list[Recording], start: DynamicsConfig | None = None,
        latencies_s=np.arange(0.0, 0.161, 0.02)) -> DynamicsConfig:
    """The profile minimising the velocity error over the segments in the box: horizontal and vertical
    lag, drag and bias by least squares (scipy) for each dead time on the grid, the best of those kept."""
    from scipy.optimize import least_squares

    base = start or PROFILES["px4_sih"]
    best, best_cost = base, np.inf
    for latency in latencies_s:
        def config_of(x):
            return dataclasses.replace(base, latency_s=float(latency), accel_time_constant_s=float(x[0]),
                                       accel_time_constant_z_s=float(x[1]), drag_per_s=float(x[2]),
                                       bias_mps2=(float(x[3]), float(x[4]), float(x[5])))

        def residuals(x):
            cfg = config_of(x)
            return np.concatenate([(replay_segment(cfg, r, a, b)[1] - r.v[a:b]).ravel()
                                   for r in recordings for a, b in r.segments() if in_box(r, a, b)])

        x0 = [base.accel_time_constant_s, base.time_constants_s[2], base.drag_per_s, *base.bias_mps2]
        res = least_squares(residuals, x0, bounds=([0.0, 0.0, 0.0, -2, -2, -2], [1.0, 1.0, 5.0, 2, 2, 2]),
                            diff_step=1e-3)
        if res.cost < best_cost:
            best, best_cost = config_of(res.x), res.cost
    return best


def _report(name: str, errors: list[SegmentError]) -> str:
    lines = [f"{name}: velocity error per segment, m/s (RMS / worst; RMS along the command / across it), "
             "position error at its end, m"]
    for e in errors:
        lines.append(f"  {e.recording} #{e.index:<2d} {e.seconds:4.1f} s  {e.v_rms_mps:.3f} / {e.v_max_mps:.3f}; "
                     f"{e.v_along_rms_mps:.3f} / {e.v_across_rms_mps:.3f}  {e.p_end_m:.3f}")
    rms = np.sqrt(np.mean([e.v_rms_mps ** 2 for e in errors]))
    lines.append(f"  all: {rms:.3f} m/s RMS, worst {max(e.v_max_mps for e in errors):.3f} m/s, "
                 f"worst end position {max(e.p_end_m for e in errors):.3f} m")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--recordings", type=Path, default=RECORDINGS_DIR)
    p.add_argument("--fit", action="store_true", help="fit latency, lag, drag and bias first")
    args = p.parse_args(argv)
    recs = load_recordings(args.recordings)
    profiles = dict(PROFILES)
    if args.fit:
        found = fit(recs)
        print(f"fitted: latency_s={found.latency_s:.3f} accel_time_constant_s={found.accel_time_constant_s:.3f} "
              f"accel_time_constant_z_s={found.accel_time_constant_z_s:.3f} drag_per_s={found.drag_per_s:.3f} "
              f"bias_mps2=({', '.join(f'{b:.3f}' for b in found.bias_mps2)})")
        profiles = {"fitted": found, **profiles}
    for name, cfg in profiles.items():
        print(_report(f"{name}, in the filter's box", compare(cfg, recs)))
        print(_report(f"{name}, beyond it (tilt and thrust limits)", compare(cfg, recs, limits=True)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
