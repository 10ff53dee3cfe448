"""Vehicle state from its telemetry: ODOMETRY (preferred) or LOCAL_POSITION_NED + ATTITUDE.

ODOMETRY: position in `frame_id` (MAV_FRAME_LOCAL_NED, or LOCAL_FRD which PX4 uses for its local
frame), attitude q (w,x,y,z) of the body in that frame, and velocity in `child_frame_id`: body FRD
(PX4 <= 1.13, rotated into NED here with q) or local NED (PX4 >= 1.14). LOCAL_POSITION_NED and
ATTITUDE are used only while no ODOMETRY has been fresh for `prefer_odometry_s`. Non-finite,
implausible (a position beyond MAX_POSITION_M of the origin on an axis, a speed above MAX_SPEED_MPS) or
unsupported messages are rejected and counted, never stored: the state goes stale and the vehicle brakes.
With `consistency` (companion.control.consistent_velocity), the stored velocity is the estimate's corrected to
move with its own position, on the vehicle's timestamps; an estimator reset starts it again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from filter.ellipsoids import quat_to_matrix

from companion.control.consistent_velocity import ConsistentVelocity
from companion.control.setpoints import VehicleState

_LOCAL_FRAMES = (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_FRD)
MAX_POSITION_M = 1.0e4  # per axis, from the local origin: past it the estimate is broken, not the vehicle far
MAX_SPEED_MPS = 60.0  # faster than any multirotor flies
_BODY_FRAMES = (mavlink.MAV_FRAME_BODY_FRD, mavlink.MAV_FRAME_BODY_NED)


def euler_to_quat_wxyz(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """ZYX (yaw, pitch, roll) Euler angles in radians -> quaternion w,x,y,z body -> NED."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ])


def _plausible(p: np.ndarray, v: np.ndarray) -> bool:
    return bool(np.abs(p).max() <= MAX_POSITION_M and np.linalg.norm(v) <= MAX_SPEED_MPS)


@dataclass
class StateIntake:
    """Keeps the latest state estimate and when it arrived (monotonic seconds)."""

    prefer_odometry_s: float = 0.5
    state: VehicleState | None = None
    received_s: float = -math.inf
    latest: tuple = (None, -math.inf)  # (state, received_s), replaced as one
    landed_state: int = 0  # EXTENDED_SYS_STATE.landed_state of the autopilot (0: not known)
    #: Changes of ODOMETRY.reset_counter seen: each is a jump of the estimate (an estimator reset).
    estimator_resets: int = 0
    _reset_counter: int | None = None
    source: str = ""
    consistency: ConsistentVelocity | None = None
    rejected: dict = field(default_factory=dict)
    _odometry_s: float = -math.inf
    _lpos: tuple | None = None
    _attitude: np.ndarray | None = None

    def age_s(self, now_s: float) -> float:
        return now_s - self.received_s

    def update(self, msg, now_s: float) -> bool:
        """Take a telemetry message; True if it produced a new state estimate."""
        kind = msg.get_type()
        if kind == "ODOMETRY":
            return self._odometry(msg, now_s)
        if now_s - self._odometry_s <= self.prefer_odometry_s:
            return False
        if kind == "ATTITUDE":
            values = (msg.roll, msg.pitch, msg.yaw)
            if not all(math.isfinite(v) for v in values):
                return self._reject("attitude_non_finite")
            self._attitude = euler_to_quat_wxyz(*values)
            return False
        if kind == "LOCAL_POSITION_NED":
            p = np.array([msg.x, msg.y, msg.z], dtype=np.float64)
            v = np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64)
            if not (np.isfinite(p).all() and np.isfinite(v).all()):
                return self._reject("local_position_non_finite")
            if not _plausible(p, v):
                return self._reject("local_position_implausible")
            if self._attitude is None:
                return self._reject("local_position_without_attitude")
            return self._store(VehicleState(p, v, self._attitude), now_s, "local_position_ned", msg.time_boot_ms * 1e-3)
        return False

    def _odometry(self, msg, now_s: float) -> bool:
        if msg.frame_id not in _LOCAL_FRAMES:
            return self._reject(f"odometry_frame_{msg.frame_id}")
        p = np.array([msg.x, msg.y, msg.z], dtype=np.float64)
        q = np.array(msg.q, dtype=np.float64)
        v = np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64)
        if not (np.isfinite(p).all() and np.isfinite(q).all() and np.isfinite(v).all()):
            return self._reject("odometry_non_finite")
        norm = float(np.linalg.norm(q))
        if norm < 1e-6:
            return self._reject("odometry_zero_quaternion")
        q = q / norm
        if msg.child_frame_id in _BODY_FRAMES:
            v = quat_to_matrix(q[None])[0] @ v
        elif msg.child_frame_id not in _LOCAL_FRAMES:
            return self._reject(f"odometry_child_frame_{msg.child_frame_id}")
        if not _plausible(p, v):
            return self._reject("odometry_implausible")
        self._odometry_s = now_s
        if self._reset_counter is not None and msg.reset_counter != self._reset_counter:
            self.estimator_resets += 1
            if self.consistency is not None:
                self.consistency.reset()
        self._reset_counter = msg.reset_counter
        return self._store(VehicleState(p, v, q), now_s, "odometry", msg.time_usec * 1e-6)

    def _store(self, state: VehicleState, now_s: float, source: str, vehicle_s: float) -> bool:
        """Keep the state (arrived at now_s, taken at the vehicle's time vehicle_s)."""
        if self.consistency is not None:
            v = self.consistency.update(vehicle_s, state.position_ned, state.velocity_ned)
            state = VehicleState(state.position_ned, v, state.quat_wxyz)
        self.state, self.received_s, self.source = state, now_s, source
        self.latest = (state, now_s)  # one assignment: a reader on another thread sees a matching pair
        return True

    def _reject(self, reason: str) -> bool:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        return False
