"""The unseen-space guard: the vehicle does not fly fast into space its sensors never observed.

The splat map holds what was seen; to the filter, anything else is free. The mapping worker keeps a record
of the space depth rays passed through (`mapping.free_space`; the ball the vehicle fills at each keyframe,
and the take-off column, count as observed too), and the daemon holds its newest copy here. Modes
(config `unseen_space.mode`):

  * block (default): the frontier of observed free space (its faces, as thin discs, `free_space.discs`)
    joins the filter's map, so the filter stops the vehicle where it could still stop inside what was
    observed, exactly as it stops it before a surface; turning and hovering are never limited. While the
    vehicle's centre is outside observed space (no keyframe yet, a record that does not reach where it is)
    its speed is held to the creep speed.
  * limit_speed: no discs; the speed is held to the creep speed whenever the vehicle, or the point it
    would stop at (its velocity's direction, robot radius plus stopping distance ahead), is outside
    observed space.
  * ignore: the record is kept (and saved) but not used.

Where the daemon holds no record and expects none (no depth sensor: a built-in scene or a PLY prior map
saved without one), the guard cannot apply: the daemon says so at start and flies on the map alone.

Frames and units: NED, m, s, m/s.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np
import structlog

from filter import EllipsoidSet
from mapping.free_space import FreeSpace, discs, load, record_path

log = structlog.get_logger("safer_splat")

MODES = ("block", "limit_speed", "ignore")
#: The thickness of a frontier disc, m (flat: the filter treats it as the surface of a wall).
DISC_THICKNESS_M = 0.01


@dataclass(frozen=True)
class GuardState:
    """Where the vehicle is with respect to observed space. code: 0 inside (or the guard is off or cannot
    apply), 1 outside or heading out (the speed is held), for the NAMED_VALUE_FLOAT ss_unseen."""

    name: str
    code: int
    text: str


INSIDE = GuardState("inside", 0, "SafeSplat: inside observed space")
OUTSIDE = GuardState("outside", 1, "SafeSplat: unobserved space, creeping")
NO_RECORD = GuardState("no_record", 0, "SafeSplat: unseen space not guarded, no record")
OFF = GuardState("off", 0, "SafeSplat: unseen space not guarded (ignore)")


class UnseenSpace:
    """The daemon's view of observed space (module docstring).

    mode: one of MODES. creep_speed_mps: the speed limit outside observed space. rho_m: the filter's robot
    radius with its margins; decel_mps2: its braking (for limit_speed's look-ahead). expect_record: a depth
    sensor feeds a record (an empty one is "outside", not "no record")."""

    def __init__(self, mode: str, creep_speed_mps: float, rho_m: float, decel_mps2: float, expect_record: bool):
        if mode not in MODES:
            raise ValueError(f"unseen_space mode {mode!r}: must be one of {MODES}")
        self.mode = mode
        self.creep_speed_mps = creep_speed_mps
        self.rho_m = rho_m
        self.decel_mps2 = decel_mps2
        self.expect_record = expect_record
        self.record: FreeSpace | None = None  # replaced whole, never changed in place: read by the control thread
        self._record_stat: tuple | None = None
        self.load_errors = 0
        self.last_error = ""

    # -- the record ----------------------------------------------------------------------------

    def refresh(self, path: str | None) -> bool:
        """Take the record at path if the file changed since the last call; True if a new one was taken. An
        unreadable file is logged and counted, and the last record kept."""
        if path is None:
            return False
        try:
            st = os.stat(path)
        except FileNotFoundError:
            return False
        stamp = (st.st_ino, st.st_mtime_ns, st.st_size)
        if stamp == self._record_stat:
            return False
        self._record_stat = stamp
        try:
            self.record = load(path)
        except (OSError, ValueError) as exc:
            self.load_errors += 1
            self.last_error = str(exc)[:300]
            log.error("observed_space_unreadable", path=path, error=self.last_error, errors=self.load_errors)
            return False
        return True

    def load_prior(self, ply_path: str) -> None:
        """Take the record saved beside a PLY prior map (no sensor to grow one). A missing or unreadable one
        is logged with what it means, and the guard cannot apply."""
        path = record_path(ply_path)
        try:
            self.record = load(path)
        except FileNotFoundError:
            log.warning("observed_space_missing", path=path,
                        effect="unseen space not guarded: the prior map was saved without a record")
        except ValueError as exc:
            log.error("observed_space_unreadable", path=path, error=str(exc),
                      effect="unseen space not guarded: the record beside the prior map cannot be read")
        else:
            log.info("observed_space_loaded", path=path, voxels=len(self.record), frontier_faces=self.frontier_size())

    def mark_column(self, base_ned: np.ndarray, radius_m: float, height_m: float) -> bool:
        """The column of radius_m and height_m above base_ned (m, NED) counts as observed, in a copy of the record
        swapped in whole; False (nothing done) without a record."""
        if self.record is None:
            return False
        record = FreeSpace.from_arrays(self.record.to_arrays())
        record.mark_column(base_ned, radius_m, height_m)
        self.record = record
        return True

    def compose(self, splats: EllipsoidSet) -> EllipsoidSet:
        """The filter's map: the splats, and (block) the frontier of the record as discs."""
        record = self.record
        if self.mode != "block" or record is None:
            return splats
        centres, normals = record.frontier()
        if not len(centres):
            return splats
        return EllipsoidSet.concatenate([splats, discs(centres, normals, record.voxel_m / math.sqrt(2.0),
                                                       DISC_THICKNESS_M)])

    def frontier_size(self) -> int:
        record = self.record
        return 0 if record is None or self.mode != "block" else len(record.frontier()[0])

    # -- the speed -------------------------------------------------------------------------------

    def state(self, position_ned: np.ndarray, velocity_ned: np.ndarray) -> GuardState:
        """Where the vehicle at position_ned moving at velocity_ned is (GuardState)."""
        if self.mode == "ignore":
            return OFF
        record = self.record
        if record is None and not self.expect_record:
            return NO_RECORD
        if record is None:
            return OUTSIDE
        p = np.asarray(position_ned, dtype=np.float64)
        points = [p]
        if self.mode == "limit_speed":
            v = np.asarray(velocity_ned, dtype=np.float64)
            speed = float(np.linalg.norm(v))
            if speed > 1e-6:
                points.append(p + v / speed * (self.rho_m + speed * speed / (2.0 * self.decel_mps2)))
        return INSIDE if record.contains(np.array(points)).all() else OUTSIDE

    def speed_limit_mps(self, state: GuardState) -> float:
        """The speed limit of a state: the creep speed outside, none (inf) otherwise."""
        return self.creep_speed_mps if state is OUTSIDE else math.inf
