"""Record PX4 SITL (SIH) responses to offboard acceleration setpoints, for calibrating the simulator.

    PX4_SITL_BUILD=.../build/px4_sitl_default python -m sitl_tests.px4_record --out sitl_tests/data/px4_sih

flies a fresh PX4 SITL (no companion in between) through `PROGRAM`: an offboard take-off on a position
setpoint, then acceleration steps along each axis from hover and at speed, long pushes to the speed
where drag stops the acceleration, commands beyond the tilt and thrust limits, short pulses for the
latency, and zero-command drift, each segment started from a hover at HOME (a position setpoint, 4 s).
It writes one gzipped CSV per run (`px4_sih_<n>.csv.gz`), one row per ground-truth sample (100 Hz):

    t_s                      seconds since the first row (arrival time of the truth sample)
    mode                     1 while an acceleration setpoint is in effect, 0 on the position setpoint
    acmd_{x,y,z}_mps2        the acceleration setpoint in effect (sent at 50 Hz), NED
    {x,y,z}_m, v{x,y,z}_mps  SIH's true position / velocity, NED
    ekf_{x,y,z}_m, ekf_v{x,y,z}_mps  PX4's ODOMETRY (EKF2, the state the companion flies on), the newest
                             that had arrived

`sitl_tests.px4_calibration` fits the simulator's `px4_sih` profile to these files.
"""

from __future__ import annotations

import argparse
import csv
import gzip
import threading
import time
from pathlib import Path

import numpy as np

from sitl_tests.px4_sitl import Px4Sitl, build_dir
from sitl_tests.vehicle_testing import RawClient, wait_until

ACCEL_MASK = 0b1100_0011_1111  # acceleration only, yaw and yaw rate ignored (MAVSDK's set_acceleration_ned)
POSITION_MASK = 0b1101_1111_1000  # position only, yaw rate ignored
HOME_NED = (0.0, 0.0, -2.0)
RESET_S = 4.0

#: (name, [(acceleration NED m/s^2, seconds), ...]): each segment starts from a hover at HOME.
PROGRAM: list[tuple[str, list[tuple[tuple[float, float, float], float]]]] = [
    ("x_step", [((5.0, 0.0, 0.0), 1.5), ((0.0, 0.0, 0.0), 3.0)]),
    ("x_step_back", [((-5.0, 0.0, 0.0), 1.5), ((0.0, 0.0, 0.0), 3.0)]),
    ("y_step", [((0.0, 3.0, 0.0), 1.5), ((0.0, 0.0, 0.0), 3.0)]),
    ("reverse_at_speed", [((5.0, 0.0, 0.0), 1.5), ((-5.0, 0.0, 0.0), 1.5), ((0.0, 0.0, 0.0), 3.0)]),
    ("terminal_speed", [((3.0, 0.0, 0.0), 5.0), ((-3.0, 0.0, 0.0), 2.0), ((0.0, 0.0, 0.0), 2.0)]),
    ("tilt_limit", [((12.0, 0.0, 0.0), 1.0), ((-12.0, 0.0, 0.0), 1.0), ((0.0, 0.0, 0.0), 2.0)]),
    ("climb", [((0.0, 0.0, -3.0), 1.0), ((0.0, 0.0, 0.0), 2.0), ((0.0, 0.0, 2.0), 1.0), ((0.0, 0.0, 0.0), 2.0)]),
    ("thrust_limit", [((0.0, 0.0, -12.0), 0.5), ((0.0, 0.0, 0.0), 2.0)]),
    ("pulses", [((1.0, 0.0, 0.0), 0.3), ((-1.0, 0.0, 0.0), 0.3), ((0.0, 1.0, 0.0), 0.3), ((0.0, -1.0, 0.0), 0.3),
                ((0.0, 0.0, 0.0), 1.5)]),
    ("drift", [((0.0, 0.0, 0.0), 5.0)]),
]

COLUMNS = ("t_s", "mode", "acmd_x_mps2", "acmd_y_mps2", "acmd_z_mps2", "x_m", "y_m", "z_m", "vx_mps", "vy_mps",
           "vz_mps", "ekf_x_m", "ekf_y_m", "ekf_z_m", "ekf_vx_mps", "ekf_vy_mps", "ekf_vz_mps")


class _Pilot:
    """The setpoint in effect, streamed at 50 Hz, with its change times (monotonic)."""

    def __init__(self, client: RawClient):
        self.client = client
        self.lock = threading.Lock()
        self.changes: list[tuple[float, int, tuple[float, float, float]]] = []
        self.set(0, HOME_NED)

    def set(self, mode: int, value: tuple[float, float, float]) -> None:
        with self.lock:
            self.current = (mode, tuple(float(x) for x in value))
            self.changes.append((time.monotonic(), mode, self.current[1]))
        self.send()

    def send(self) -> None:
        with self.lock:
            mode, v = self.current
        if mode:
            self.client.setpoint(ACCEL_MASK, acc=v)
        else:
            self.client.setpoint(POSITION_MASK, pos=v)

    def in_effect(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """mode (N,) and acceleration command (N,3) in effect at monotonic times t (NaN on position)."""
        times = np.array([c[0] for c in self.changes])
        idx = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 1)
        mode = np.array([self.changes[i][1] for i in idx])
        acc = np.array([self.changes[i][2] if self.changes[i][1] else (np.nan,) * 3 for i in idx], float)
        return mode, acc


def record(out_dir: Path, run: int = 0) -> Path:
    """Fly PROGRAM once on a fresh PX4 SITL and write px4_sih_<run>.csv.gz to out_dir."""
    build = build_dir()
    if build is None:
        raise SystemExit("PX4_SITL_BUILD is not set: build PX4 SITL first (../shared/px4-sitl/build.sh)")
    out_dir.mkdir(parents=True, exist_ok=True)
    with Px4Sitl(build) as px4, RawClient(px4.ports.offboard_px4, sysid=255, compid=190) as client:
        pilot = _Pilot(client)
        client.stream(pilot.send, rate_hz=50.0)
        wait_until(lambda: client.latest("HEARTBEAT"), 30.0, what="PX4 heartbeat")
        _ok(client.set_offboard(), "offboard")
        _ok(client.arm(), "arm")
        t_rec = time.monotonic()
        wait_until(lambda: px4.truth.latest().p_ned[2] < HOME_NED[2] + 0.1, 30.0, what="take-off to HOME")
        time.sleep(RESET_S)
        for name, steps in PROGRAM:
            print(f"segment {name}", flush=True)
            for acc, seconds in steps:
                pilot.set(1, acc)
                time.sleep(seconds)
            pilot.set(0, HOME_NED)
            time.sleep(RESET_S)
        client.stop_stream()
        truth = px4.truth.arrays(since_s=t_rec)
        ekf = [(m.arrival_monotonic_s, m) for m in client.messages("ODOMETRY")]
    return _write(out_dir / f"px4_sih_{run}.csv.gz", truth, pilot, ekf)


def _ok(ack, what: str) -> None:
    if ack.result != 0:
        raise RuntimeError(f"PX4 refused {what}: {ack}")


def _write(path: Path, truth: dict, pilot: _Pilot, ekf: list) -> Path:
    t = truth["t_s"]
    mode, acc = pilot.in_effect(t)
    ekf_t = np.array([e[0] for e in ekf])
    ekf_state = np.array([[m.x, m.y, m.z, m.vx, m.vy, m.vz] for _, m in ekf], float).reshape(-1, 6)
    j = np.searchsorted(ekf_t, t, side="right") - 1
    with gzip.open(path, "wt", newline="") as f:
        w = csv.writer(f)
        w.writerow(COLUMNS)
        for k in range(len(t)):
            e = ekf_state[j[k]] if j[k] >= 0 else (np.nan,) * 6
            w.writerow([f"{t[k] - t[0]:.3f}", int(mode[k]), *(f"{a:.2f}" for a in acc[k]),
                        *(f"{x:.4f}" for x in truth["p_ned"][k]), *(f"{x:.3f}" for x in truth["v_ned"][k]),
                        *(f"{x:.4f}" for x in e[:3]), *(f"{x:.3f}" for x in e[3:])])
    print(f"wrote {path} ({len(t)} rows)")
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("sitl_tests/data/px4_sih"))
    p.add_argument("--runs", type=int, default=1, help="recordings, each on a fresh PX4")
    args = p.parse_args(argv)
    for run in range(args.runs):
        record(args.out, run)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
