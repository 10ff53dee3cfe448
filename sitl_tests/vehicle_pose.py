"""The simulated vehicle's true pose (position and full attitude) at its own clock, for simulated sensors.

`SimVehicle.truth()` reports position, velocity and yaw, but not the roll and pitch the vehicle flies
with (they follow from the lagged actuator acceleration inside the dynamics). `PosedSimVehicle` is a
`SimVehicle` that also snapshots its attitude, under the same lock and at the same instant as the rest
of the truth, so a sensor image rendered at `true_pose()` is exactly what a camera on the vehicle
would have seen at that vehicle time: the time ODOMETRY.time_usec counts (seconds since the vehicle
started), and the attitude ODOMETRY.q reports when the vehicle is configured without noise and latency.

    vehicle = PosedSimVehicle(VehicleConfig(...)).start()
    t_s, p_ned, q_wxyz = vehicle.true_pose()
"""

from __future__ import annotations

import numpy as np

from sitl_tests.dynamics import quat_wxyz_from_euler
from sitl_tests.vehicle import SimVehicle, Truth


class PosedSimVehicle(SimVehicle):
    """A SimVehicle whose truth snapshot includes the attitude quaternion (module docstring)."""

    def _snapshot(self) -> Truth:
        truth = super()._snapshot()
        q = np.array(quat_wxyz_from_euler(*self.dyn.attitude()))
        self._pose = (truth.t_s, truth.p_ned.copy(), q)
        return truth

    def true_pose(self) -> tuple[float, np.ndarray, np.ndarray]:
        """(t_s vehicle clock, p_ned m, q body -> NED w,x,y,z) of the latest physics tick (copies)."""
        with self._lock:
            t, p, q = self._pose
        return t, p.copy(), q.copy()
