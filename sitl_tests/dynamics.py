"""Point-mass multicopter dynamics and PX4-like setpoint tracking for the simulated vehicle.

The vehicle is a point mass in local NED (x north, y east, z down; the ground is z = 0 and the
vehicle cannot go below it). The commanded kinematic acceleration (no gravity term, as in PX4's
trajectory setpoints) is limited, reaches the airframe after a dead time and a first-order lag,
and drag and a constant error act on it:

    c(t)   = limit(a_cmd(t))                              (norm, tilt and thrust limits)
    da/dt  = (c(t - latency) - a) / tau                   (tau per axis: horizontal, vertical)
    dv/dt  = a - drag * v + bias

and the velocity saturates at the configured horizontal / vertical limits. Process noise is a
random walk on velocity. Everything advances in fixed steps of ``1 / physics_rate_hz``; the caller
integrates elapsed wall time as a whole number of such steps, so results do not depend on timing
jitter.

Two profiles (`PROFILES`): ``ideal``, the double integrator with a 0.1 s lag that the loopback was
built on (no dead time, drag or bias), and ``px4_sih``, fitted to recordings of real PX4 SITL with its
SIH quadrotor flying offboard acceleration setpoints (`sitl_tests.px4_calibration`, data in
``sitl_tests/data/px4_sih``): PX4 does not close a loop on an acceleration setpoint, it tilts the
thrust by it, so SIH's linear drag (SIH_KDV / SIH_MASS) slows the vehicle, the attitude and motor
loops delay it, and an error of the hover-thrust estimate makes it climb or sink under a zero command.

Position and velocity setpoints are tracked by a cascaded P (position -> velocity) / P
(velocity -> acceleration) controller, per axis, like PX4's PositionControl, inside the
acceleration limit; on the axes it controls, PX4's velocity integrator removes drag and bias in
steady state, which the controller models by cancelling both.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field

import numpy as np

from sitl_tests.px4_protocol import Setpoint

GRAVITY_MPS2 = 9.80665


@dataclass
class DynamicsConfig:
    """Airframe and controller parameters.

    physics_rate_hz: fixed integration rate (>= 200 Hz).
    accel_time_constant_s: first-order lag from commanded to actual acceleration.
    accel_time_constant_z_s: the lag of the vertical axis, if it differs (a multicopter changes its
        thrust faster than it tilts); None: accel_time_constant_s.
    accel_limit_mps2: bound on the norm of the commanded kinematic acceleration.
    velocity_limit_xy_mps / velocity_limit_z_mps: horizontal-norm and vertical speed limits.
    process_noise_mps_sqrt_s: velocity random-walk density in the air (m/s per sqrt(s)).
    pos_gain_per_s: position error -> velocity setpoint gain (PX4 MPC_XY_P / MPC_Z_P).
    vel_gain_per_s: velocity error -> acceleration gain (PX4 MPC_XY_VEL_P_ACC).
    yaw_gain_per_s / yaw_rate_limit_rps: yaw tracking.
    hover_thrust: normalised thrust that hovers, used to read SET_ATTITUDE_TARGET thrust.
    seed: RNG seed for the process noise (None: nondeterministic).
    latency_s: dead time from a command to the start of its lag (whole physics steps).
    drag_per_s: linear drag on the velocity, 1/s (SIH: SIH_KDV / SIH_MASS).
    bias_mps2: constant kinematic acceleration error, NED (PX4: the hover-thrust estimate's error
        on z, an attitude trim on x, y).
    tilt_limit_deg: the commanded horizontal acceleration is limited to g tan(tilt_limit) (PX4
        MPC_TILTMAX_AIR); None: no limit.
    thrust_limits_mps2: (min, max) of the thrust's specific force, m/s^2, vertical first, then what
        is left for the horizontal (PX4's vertical priority); None: no limit.
    """

    physics_rate_hz: float = 250.0
    accel_time_constant_s: float = 0.1
    accel_time_constant_z_s: float | None = None
    accel_limit_mps2: float = 5.0
    velocity_limit_xy_mps: float = 5.0
    velocity_limit_z_mps: float = 3.0
    process_noise_mps_sqrt_s: float = 0.0
    pos_gain_per_s: float = 1.0
    vel_gain_per_s: float = 2.5
    yaw_gain_per_s: float = 2.0
    yaw_rate_limit_rps: float = math.radians(90.0)
    hover_thrust: float = 0.5
    seed: int | None = None
    latency_s: float = 0.0
    drag_per_s: float = 0.0
    bias_mps2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tilt_limit_deg: float | None = None
    thrust_limits_mps2: tuple[float, float] | None = None

    def __post_init__(self):
        if self.physics_rate_hz < 200.0:
            raise ValueError(f"physics_rate_hz={self.physics_rate_hz}: must be >= 200")
        for name in ("accel_time_constant_s", "latency_s", "drag_per_s"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.accel_time_constant_z_s is not None and not self.accel_time_constant_z_s >= 0.0:
            raise ValueError(f"accel_time_constant_z_s must be >= 0, got {self.accel_time_constant_z_s}")

    @property
    def time_constants_s(self) -> np.ndarray:
        """The lag of each NED axis, s."""
        tz = self.accel_time_constant_s if self.accel_time_constant_z_s is None else self.accel_time_constant_z_s
        return np.array([self.accel_time_constant_s, self.accel_time_constant_s, tz])

    @property
    def dt_s(self) -> float:
        return 1.0 / self.physics_rate_hz

    @property
    def latency_steps(self) -> int:
        return int(round(self.latency_s * self.physics_rate_hz))


@dataclass
class RigidState:
    """Ground-truth state. Arrays are float64 (3,) in local NED."""

    p_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))
    v_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))
    a_act_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))  # lagged actuator accel
    a_applied_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))  # what moved v, no noise
    a_cmd_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw_rad: float = 0.0
    yaw_rate_rps: float = 0.0
    on_ground: bool = True


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v * (limit / n) if n > limit else v


def quat_wxyz_from_euler(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def euler_from_quat_wxyz(q) -> tuple[float, float, float]:
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def tilt_from_accel(a_ned: np.ndarray, yaw: float) -> tuple[float, float]:
    """Roll and pitch (rad) of a multicopter whose thrust produces kinematic acceleration a_ned.

    The body -z axis points along the specific force a - g, with g = (0, 0, +9.81) in NED.
    """
    f = np.array([-a_ned[0], -a_ned[1], GRAVITY_MPS2 - a_ned[2]])  # body -z direction times |T|
    if f[2] <= 1e-3:  # thrust cannot point down; saturate the tilt at horizontal
        f[2] = 1e-3
    # Express the thrust direction in the yaw-rotated frame, then read pitch (about y) and roll.
    c, s = math.cos(yaw), math.sin(yaw)
    fx = c * f[0] + s * f[1]
    fy = -s * f[0] + c * f[1]
    pitch = math.atan2(fx, f[2])
    roll = math.atan2(-fy, math.hypot(fx, f[2]))
    return roll, pitch


class Dynamics:
    """Fixed-step integrator of the vehicle's motion; the only place ground truth changes."""

    def __init__(self, config: DynamicsConfig, p0_ned=(0.0, 0.0, 0.0), yaw0_rad: float = 0.0):
        self.config = config
        self.state = RigidState(p_ned=np.array(p0_ned, dtype=float), yaw_rad=yaw0_rad)
        self.state.p_ned[2] = min(self.state.p_ned[2], 0.0)
        self.state.on_ground = self.state.p_ned[2] >= 0.0
        self._rng = np.random.default_rng(config.seed)
        tau = config.time_constants_s
        self._lag_alpha = np.where(tau > 0, 1.0 - np.exp(-config.dt_s / np.where(tau > 0, tau, 1.0)), 1.0)
        self._pending = collections.deque([np.zeros(3)] * config.latency_steps)  # commands in their dead time
        self._bias = np.asarray(config.bias_mps2, dtype=float)

    # --- controllers: each returns (kinematic acceleration demand, yaw rate demand) ---------

    def track_setpoint(self, sp: Setpoint) -> tuple[np.ndarray, float]:
        """PX4 PositionControl, per axis: position -> velocity -> acceleration, plus feedforward.

        The velocity setpoint is limited to the velocity limits before the velocity loop, as PX4
        limits it; a pure acceleration setpoint is only bounded by the physical speed limit.
        """
        c, s = self.config, self.state
        if sp.attitude_q_wxyz is not None:
            return self._accel_from_attitude(sp), 0.0
        v_sp = np.full(3, np.nan)
        for i in range(3):
            pos, vel = sp.position_ned[i], sp.velocity_ned[i]
            if math.isfinite(pos):
                v_sp[i] = c.pos_gain_per_s * (pos - s.p_ned[i]) + (vel if math.isfinite(vel) else 0.0)
            elif math.isfinite(vel):
                v_sp[i] = vel
        if math.isfinite(v_sp[0]) and math.isfinite(v_sp[1]):
            vxy = math.hypot(v_sp[0], v_sp[1])
            if vxy > c.velocity_limit_xy_mps:
                v_sp[:2] *= c.velocity_limit_xy_mps / vxy
        if math.isfinite(v_sp[2]):
            v_sp[2] = max(-c.velocity_limit_z_mps, min(c.velocity_limit_z_mps, v_sp[2]))
        a = np.array([
            (acc if math.isfinite(acc) else 0.0)
            + (c.vel_gain_per_s * (v_sp[i] - s.v_ned[i]) if math.isfinite(v_sp[i]) else 0.0)
            for i, acc in enumerate(sp.accel_ned)
        ])
        return self._closed_loop(a, np.isfinite(v_sp)), self._yaw_rate_for(sp.yaw_rad, sp.yaw_rate_rps)

    def _closed_loop(self, a: np.ndarray, axes) -> np.ndarray:
        """`a` with drag and bias cancelled on the velocity-controlled `axes` (PX4's integrator)."""
        c = self.config
        return a + np.where(axes, c.drag_per_s * self.state.v_ned - np.asarray(c.bias_mps2, float), 0.0)

    def hold(self, hold_p_ned: np.ndarray | None) -> tuple[np.ndarray, float]:
        """Brake to zero velocity; with a hold point, also pull back to it."""
        c, s = self.config, self.state
        if hold_p_ned is None:
            return self._closed_loop(-c.vel_gain_per_s * s.v_ned, True), 0.0
        a, _ = self.track_setpoint(Setpoint(position_ned=tuple(float(x) for x in hold_p_ned)))
        return a, 0.0

    def vertical_speed(self, hold_xy: np.ndarray, vz_mps: float) -> tuple[np.ndarray, float]:
        """Hold the horizontal position, move vertically at vz_mps (down positive)."""
        c, s = self.config, self.state
        a = np.zeros(3)
        a[:2] = c.vel_gain_per_s * (c.pos_gain_per_s * (hold_xy - s.p_ned[:2]) - s.v_ned[:2])
        a[2] = c.vel_gain_per_s * (vz_mps - s.v_ned[2])
        return self._closed_loop(a, True), 0.0

    def _yaw_rate_for(self, yaw_sp: float, yaw_rate_sp: float) -> float:
        c = self.config
        if math.isfinite(yaw_sp):
            r = c.yaw_gain_per_s * wrap_pi(yaw_sp - self.state.yaw_rad)
        elif math.isfinite(yaw_rate_sp):
            r = yaw_rate_sp
        else:
            r = 0.0
        return max(-c.yaw_rate_limit_rps, min(c.yaw_rate_limit_rps, r))

    def _accel_from_attitude(self, sp: Setpoint) -> np.ndarray:
        # Thrust along body -z scaled so that hover_thrust balances gravity.
        roll, pitch, yaw = euler_from_quat_wxyz(sp.attitude_q_wxyz)
        self.state.yaw_rad = yaw  # attitude targets set yaw directly (no attitude dynamics)
        t = max(0.0, min(1.0, sp.thrust)) / self.config.hover_thrust * GRAVITY_MPS2
        cr, sr, cp, spch = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
        cy, sy = math.cos(yaw), math.sin(yaw)
        body_z_ned = np.array([cy * spch * cr + sy * sr, sy * spch * cr - cy * sr, cp * cr])
        return -t * body_z_ned + np.array([0.0, 0.0, GRAVITY_MPS2])

    # --- integration ------------------------------------------------------------------------

    def step(self, a_demand_ned: np.ndarray, yaw_rate_rps: float, armed: bool) -> None:
        """Advance one fixed step of dt_s with the given acceleration demand."""
        c, s = self.config, self.state
        dt = c.dt_s
        if not armed:
            s.a_cmd_ned = np.zeros(3)
            s.a_act_ned = np.zeros(3)
            if s.on_ground:
                s.v_ned[:] = 0.0
                s.a_applied_ned = np.zeros(3)
                s.yaw_rate_rps = 0.0
                return
            # Disarmed in the air (forced disarm): no thrust, free fall.
            a = np.array([0.0, 0.0, GRAVITY_MPS2])
            self._integrate(a, dt, limit_velocity=False)
            return
        s.a_cmd_ned = self.limit_command(np.asarray(a_demand_ned, dtype=float))
        if self._pending:
            self._pending.append(s.a_cmd_ned)
            reaching = self._pending.popleft()
        else:
            reaching = s.a_cmd_ned
        s.a_act_ned = s.a_act_ned + self._lag_alpha * (reaching - s.a_act_ned)
        if s.on_ground and s.a_act_ned[2] >= -1e-9:
            # Sitting on the ground and not pushing up: no motion (PX4 keeps a landed vehicle down
            # until a setpoint asks to climb).
            s.v_ned[:] = 0.0
            s.a_applied_ned = np.zeros(3)
            s.yaw_rate_rps = 0.0
            return
        s.yaw_rate_rps = yaw_rate_rps
        s.yaw_rad = wrap_pi(s.yaw_rad + yaw_rate_rps * dt)
        self._integrate(s.a_act_ned - c.drag_per_s * s.v_ned + self._bias, dt, limit_velocity=True)

    def limit_command(self, a_ned: np.ndarray) -> np.ndarray:
        """The commanded kinematic acceleration the airframe can follow: norm limit, then PX4's tilt
        limit on the horizontal part, then the thrust limits (vertical first)."""
        c = self.config
        a = _clip_norm(a_ned, c.accel_limit_mps2)
        if c.tilt_limit_deg is not None:
            a = np.concatenate([_clip_norm(a[:2], GRAVITY_MPS2 * math.tan(math.radians(c.tilt_limit_deg))), a[2:]])
        if c.thrust_limits_mps2 is not None:
            lo, hi = c.thrust_limits_mps2
            up = min(max(GRAVITY_MPS2 - a[2], lo), hi)  # the thrust's upward specific force
            a = np.concatenate([_clip_norm(a[:2], math.sqrt(max(hi * hi - up * up, 0.0))), [GRAVITY_MPS2 - up]])
        return a

    def _integrate(self, a: np.ndarray, dt: float, limit_velocity: bool) -> None:
        c, s = self.config, self.state
        v0 = s.v_ned.copy()
        v = v0 + a * dt
        if limit_velocity:
            vxy = math.hypot(v[0], v[1])
            if vxy > c.velocity_limit_xy_mps:
                v[:2] *= c.velocity_limit_xy_mps / vxy
            v[2] = max(-c.velocity_limit_z_mps, min(c.velocity_limit_z_mps, v[2]))
        s.a_applied_ned = (v - v0) / dt
        if c.process_noise_mps_sqrt_s > 0.0:
            v = v + self._rng.normal(0.0, c.process_noise_mps_sqrt_s * math.sqrt(dt), 3)
        p = s.p_ned + 0.5 * (v0 + v) * dt
        if p[2] >= 0.0:  # ground contact: stop there
            p[2] = 0.0
            if v[2] > 0.0:
                v[:] = 0.0
                s.a_applied_ned = (v - v0) / dt
            s.on_ground = True
        else:
            s.on_ground = False
        s.p_ned, s.v_ned = p, v

    def attitude(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) in rad consistent with the current actual acceleration."""
        s = self.state
        if s.on_ground and not np.any(s.a_act_ned):
            return 0.0, 0.0, s.yaw_rad
        roll, pitch = tilt_from_accel(s.a_act_ned, s.yaw_rad)
        return roll, pitch, s.yaw_rad


#: The dynamics profiles of the simulated vehicle (module docstring). px4_sih: fitted by
#: `python -m sitl_tests.px4_calibration --fit` to the recordings in sitl_tests/data/px4_sih; the tilt
#: limit is PX4's MPC_TILTMAX_AIR, the thrust limits SIH's (4 x SIH_T_MAX / SIH_MASS = 20 m/s^2, PX4's
#: MPC_THR_MIN 0.12 of it); PX4 limits no speed under acceleration setpoints (drag does). PX4 also
#: drifts across a command (0.1-0.3 m/s RMS over a 5 m/s^2 step, no term of the model reproduces it):
#: the velocity random walk stands in for that drift in flights; the calibration replays without it.
PROFILES: dict[str, DynamicsConfig] = {
    "ideal": DynamicsConfig(),
    "px4_sih": DynamicsConfig(
        accel_limit_mps2=math.inf, velocity_limit_xy_mps=20.0, velocity_limit_z_mps=10.0,
        latency_s=0.08, accel_time_constant_s=0.184, accel_time_constant_z_s=0.0, drag_per_s=1.015,
        bias_mps2=(0.022, 0.007, -0.077), process_noise_mps_sqrt_s=0.03,
        tilt_limit_deg=45.0, thrust_limits_mps2=(2.4, 20.0),
    ),
}


def profile(name: str, **overrides) -> DynamicsConfig:
    """A copy of the named profile with `overrides` (DynamicsConfig fields) applied."""
    if name not in PROFILES:
        raise ValueError(f"dynamics profile {name!r}: one of {sorted(PROFILES)}")
    from dataclasses import replace

    return replace(PROFILES[name], **overrides)
