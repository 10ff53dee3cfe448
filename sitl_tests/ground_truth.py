"""Ground-truth log of the simulated vehicle: one CSV row per physics tick, readable while written.

Columns (units in the names): ``t_s`` (seconds since vehicle start), position ``x_m y_m z_m``,
velocity ``vx_mps vy_mps vz_mps``, commanded acceleration ``acmd_x_mps2 ..`` (after the accel
limit), actual acceleration ``aact_x_mps2 ..`` (what changed the velocity: lag, speed limit and
ground included, process noise excluded), ``yaw_rad``, ``mode`` (PX4 name, e.g. ``OFFBOARD``),
``armed`` (0/1), ``landed`` (0/1), and, when a scene is given, ``clearance_m`` (signed distance of
the vehicle centre to the scene minus the vehicle radius) and ``min_clearance_m`` (minimum so far).
A collision is any row with ``clearance_m < 0``. Without a scene both clearance columns are empty.

Rows are flushed a few times a second, so a reader may see a partial last line; ``read_log``
drops it.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Protocol

import numpy as np

COLUMNS = (
    "t_s",
    "x_m",
    "y_m",
    "z_m",
    "vx_mps",
    "vy_mps",
    "vz_mps",
    "acmd_x_mps2",
    "acmd_y_mps2",
    "acmd_z_mps2",
    "aact_x_mps2",
    "aact_y_mps2",
    "aact_z_mps2",
    "yaw_rad",
    "mode",
    "armed",
    "landed",
    "clearance_m",
    "min_clearance_m",
)


class Scene(Protocol):
    def signed_distance(self, points_ned: np.ndarray) -> np.ndarray: ...


class ClearanceMonitor:
    """Clearance of a sphere of ``radius_m`` around the vehicle centre against a scene."""

    def __init__(self, scene: Scene, radius_m: float):
        self.scene = scene
        self.radius_m = radius_m
        self.min_clearance_m = math.inf
        self.collision_ticks = 0

    def update(self, p_ned: np.ndarray) -> float:
        d = float(np.asarray(self.scene.signed_distance(np.asarray(p_ned, float).reshape(1, 3)))[0])
        c = d - self.radius_m
        self.min_clearance_m = min(self.min_clearance_m, c)
        if c < 0.0:
            self.collision_ticks += 1
        return c


class GroundTruthLog:
    """Streams ground-truth rows to a CSV file."""

    def __init__(self, path: str | Path, flush_period_s: float = 0.1):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "w", newline="", buffering=1 << 16)
        self._f.write(",".join(COLUMNS) + "\n")
        self._f.flush()
        self._flush_period_s = flush_period_s
        self._last_flush_t = -math.inf

    def write(self, t_s, p, v, a_cmd, a_act, yaw, mode: str, armed: bool, landed: bool,
              clearance_m: float | None, min_clearance_m: float | None) -> None:
        cl = "" if clearance_m is None else f"{clearance_m:.6f}"
        mcl = "" if min_clearance_m is None else f"{min_clearance_m:.6f}"
        self._f.write(
            f"{t_s:.6f},{p[0]:.6f},{p[1]:.6f},{p[2]:.6f},{v[0]:.6f},{v[1]:.6f},{v[2]:.6f},"
            f"{a_cmd[0]:.5f},{a_cmd[1]:.5f},{a_cmd[2]:.5f},{a_act[0]:.5f},{a_act[1]:.5f},"
            f"{a_act[2]:.5f},{yaw:.6f},{mode},{int(armed)},{int(landed)},{cl},{mcl}\n"
        )
        if t_s - self._last_flush_t >= self._flush_period_s:
            self._f.flush()
            self._last_flush_t = t_s

    def close(self) -> None:
        if not self._f.closed:
            self._f.flush()
            self._f.close()


def read_log(path: str | Path) -> dict[str, np.ndarray]:
    """Read a ground-truth CSV (complete or still being written) into column arrays.

    Numeric columns are float64 (empty clearance -> NaN); ``mode`` is an array of str.
    """
    text = Path(path).read_text()
    if not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    rows = list(csv.reader(io.StringIO(text)))
    header, body = rows[0], [r for r in rows[1:] if len(r) == len(rows[0])]
    out: dict[str, np.ndarray] = {}
    for j, name in enumerate(header):
        col = [r[j] for r in body]
        if name == "mode":
            out[name] = np.array(col, dtype=str)
        else:
            out[name] = np.array([float(x) if x else math.nan for x in col], dtype=float)
    return out
