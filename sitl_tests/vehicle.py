"""A simulated PX4 multicopter on MAVLink 2 / UDP, for testing the companion without a drone.

Run it as a process::

    python -m sitl_tests.vehicle --mavlink udpin:127.0.0.1:14580 --log /tmp/truth.csv

or in-process::

    with SimVehicle(VehicleConfig(mavlink_url="udpin:127.0.0.1:0")) as vehicle:
        port = vehicle.port  # the UDP port it listens on
        ...
        vehicle.truth()      # ground truth now

What it implements of PX4 (see ``px4_protocol`` for the encodings):

- HEARTBEAT 1 Hz (MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, custom mode in PX4's encoding); modes
  OFFBOARD, AUTO.LOITER (hold), AUTO.TAKEOFF, AUTO.LAND and POSCTL (flown from MANUAL_CONTROL
  sticks, a GCS joystick: x forward, y right, z throttle 0..1000 with 500 = hold altitude, r yaw;
  refused without a recent MANUAL_CONTROL, and manual-control loss for COM_RC_LOSS_T in POSCTL
  falls back to AUTO.LOITER). MANUAL / ALTCTL / STABILIZED / ACRO are refused
  (TEMPORARILY_REJECTED): attitude-level stick modes are not simulated.
- Commands (COMMAND_LONG and COMMAND_INT, addressed to our system or 0 and our component or 0):
  ARM_DISARM (400; arming only on the ground unless forced with 21196, disarming only when landed
  unless forced; forced disarm in the air free-falls), DO_SET_MODE (176), NAV_TAKEOFF (22, armed
  only), NAV_LAND (21), NAV_RETURN_TO_LAUNCH (20: climb to RTL_RETURN_ALT, fly home, land),
  DO_REPOSITION (192: hold mode flying to the target, as MAVSDK goto_location uses it),
  REQUEST_MESSAGE (512), SET_MESSAGE_INTERVAL (511), GET_MESSAGE_INTERVAL (510),
  REQUEST_AUTOPILOT_CAPABILITIES (520). Everything else: MAV_RESULT_UNSUPPORTED. Each ack is
  addressed to the sender's system and component. HEARTBEAT.system_status is STANDBY disarmed,
  ACTIVE armed, CRITICAL while a failsafe (offboard / manual-control loss) chose the mode.
- PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET on a small PX4-named set (COM_OF_LOSS_T,
  COM_DISARM_LAND, COM_DISARM_PRFLT, MIS_TAKEOFF_ALT, ...), integers byte-wise encoded like PX4.
  COM_OF_LOSS_T, COM_DISARM_* and MIS_TAKEOFF_ALT take effect when set.
- PING and TIMESYNC answered. RC_CHANNELS_OVERRIDE is ignored (counted in ``counters()``).
- Offboard: SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED and MAV_FRAME_BODY_NED (position,
  velocity, acceleration and mixed masks, yaw / yaw rate), decoded as PX4's mavlink_receiver does;
  the force bit, other frames, non-finite values and other targets are ignored.
  SET_POSITION_TARGET_GLOBAL_INT (GLOBAL_INT / RELATIVE_ALT_INT / TERRAIN_ALT_INT frames) is
  projected flat-earth around the home origin and flown the same way. SET_ATTITUDE_TARGET
  is accepted minimally (attitude quaternion + thrust, turned into an acceleration; body-rate
  feed-forward ignored, rate-only targets refused). Entering (or arming in) OFFBOARD needs the offboard signal: as in PX4
  v1.14+, a setpoint within the last COM_OF_LOSS_T (``offboard_min_setpoints`` > 1 demands a
  stream); otherwise TEMPORARILY_REJECTED. Losing the stream for COM_OF_LOSS_T (default 1 s) switches to
  AUTO.LOITER, which brakes to zero velocity and holds; a new mode request is needed to return.
- Auto-disarm on the ground: COM_DISARM_PRFLT after arming without take-off, COM_DISARM_LAND after
  landing (PX4's defaults 10 s / 2 s; <= 0 disables).
"""

from __future__ import annotations

import math
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import structlog
from pymavlink.dialects.v20 import common as mavlink

from sitl_tests import px4_protocol as px4
from sitl_tests import px4_telemetry as tel
from sitl_tests.dynamics import Dynamics, DynamicsConfig, quat_wxyz_from_euler
from sitl_tests.ground_truth import ClearanceMonitor, GroundTruthLog
from sitl_tests.mavlink_link import UdpLink
from sitl_tests.px4_params import ParamServer
from sitl_tests.px4_protocol import FlightMode

log = structlog.get_logger("sitl_tests.vehicle")

FORCE_MAGIC = 21196  # param2 of ARM_DISARM that forces it, as in PX4
HOLD_LATCH_SPEED_MPS = 0.3  # below this speed a braking hold latches its hold point


@dataclass
class VehicleConfig:
    """Everything the simulated vehicle needs; the CLI maps one option to each field.

    initial_position_ned_m: start position; z < 0 is in the air (falls unless start_armed).
    start_armed: start armed in AUTO.LOITER (hovering where it starts).
    offboard_loss_timeout_s: COM_OF_LOSS_T.
    offboard_min_setpoints: setpoints needed within COM_OF_LOSS_T to enter OFFBOARD (1 = PX4).
    disarm_preflight_s / disarm_land_s: COM_DISARM_PRFLT / COM_DISARM_LAND (<= 0 disables).
    takeoff_alt_m: MIS_TAKEOFF_ALT.
    pos_noise_m / vel_noise_mps / att_noise_rad: sensor noise on the reported state (1 sigma; position and
        velocity a scalar or per NED axis).
    pos_noise_correlation_s / vel_noise_correlation_s: the position and velocity errors' correlation times
        (Gauss-Markov, as an estimator's output errs: px4_telemetry.PX4_SIH_ESTIMATE_ERROR); 0: white.
    telemetry_latency_s: age of the state that telemetry reports.
    odometry_body_velocity: send ODOMETRY velocity in body FRD (PX4 <= 1.13) instead of local NED
        (PX4 >= 1.14, the default); see px4_telemetry.
    log_path: ground-truth CSV (None: no log).
    scene / scene_name: object with signed_distance(points (N,3)) -> (N,), or a name for
        sitl_tests.scenes.load_scene; only used for clearance logging.
    vehicle_radius_m: radius of the sphere that must keep clear of the scene.
    """

    mavlink_url: str = "udpin:127.0.0.1:14580"
    sysid: int = 1
    compid: int = mavlink.MAV_COMP_ID_AUTOPILOT1
    initial_position_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    initial_yaw_rad: float = 0.0
    start_armed: bool = False
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    offboard_loss_timeout_s: float = 1.0
    offboard_min_setpoints: int = 1
    disarm_preflight_s: float = 10.0
    disarm_land_s: float = 2.0
    takeoff_alt_m: float = 2.5
    pos_noise_m: float | tuple[float, float, float] = 0.0
    vel_noise_mps: float | tuple[float, float, float] = 0.0
    pos_noise_correlation_s: float = 0.0
    vel_noise_correlation_s: float = 0.0
    att_noise_rad: float = 0.0
    sensor_seed: int | None = None
    telemetry_latency_s: float = 0.0
    odometry_body_velocity: bool = False
    log_path: str | None = None
    scene: object | None = None
    scene_name: str | None = None
    vehicle_radius_m: float = 0.2


@dataclass(frozen=True)
class Truth:
    """A consistent snapshot of the ground truth (copies; safe to keep)."""

    t_s: float
    p_ned: np.ndarray
    v_ned: np.ndarray
    a_cmd_ned: np.ndarray
    a_act_ned: np.ndarray
    yaw_rad: float
    mode: str
    armed: bool
    landed: bool
    clearance_m: float | None
    min_clearance_m: float | None


class SimVehicle:
    """The simulated PX4 vehicle: link, commander state machine, dynamics, telemetry, log."""

    def __init__(self, config: VehicleConfig):
        self.config = config
        self.link = UdpLink(config.mavlink_url)
        self.mav = mavlink.MAVLink(self.link, srcSystem=config.sysid, srcComponent=config.compid)
        self.dyn = Dynamics(config.dynamics, config.initial_position_ned_m, config.initial_yaw_rad)
        self.params = ParamServer()
        self._seed_params()
        self.monitor = px4.OffboardStreamMonitor(config.offboard_min_setpoints)
        self.mode = FlightMode.HOLD
        self.armed = bool(config.start_armed and not self.dyn.state.on_ground)
        self.home_ned = np.array(self.dyn.state.p_ned)
        if not self.dyn.state.on_ground:
            self.home_ned[2] = 0.0
        self.setpoint: px4.Setpoint | None = None
        self._manual: tuple[float, int, int, int, int] | None = None  # (t_s, x, y, z, r)
        self._rtl_z: float | None = None
        self._rtl_cruising = False
        self.failsafe = False  # a failsafe chose the current mode (MAV_STATE_CRITICAL)
        self._hold_p: np.ndarray | None = np.array(self.dyn.state.p_ned) if self.armed else None
        self._land_xy = self.dyn.state.p_ned[:2].copy()
        self._armed_at_s = 0.0
        self._took_off = self.armed
        self._landed_since_s: float | None = 0.0 if self.dyn.state.on_ground else None
        self.sensors = tel.SensorModel(
            config.telemetry_latency_s, config.pos_noise_m, config.vel_noise_mps, config.att_noise_rad,
            config.sensor_seed, config.dynamics.physics_rate_hz,
            config.pos_noise_correlation_s, config.vel_noise_correlation_s)
        self.streams = tel.StreamScheduler()
        self.stats: dict[str, int] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = time.monotonic()
        self._sim_t_s = 0.0
        self.clearance = self._make_clearance()
        self._clearance_m: float | None = None
        self.gt_log = GroundTruthLog(config.log_path) if config.log_path else None
        self._truth = self._snapshot()

    # --- public API -------------------------------------------------------------------------

    @property
    def port(self) -> int:
        """The local UDP port (for udpin:HOST:0, the one picked)."""
        return self.link.port

    def truth(self) -> Truth:
        with self._lock:
            return self._truth

    def start(self) -> "SimVehicle":
        self._thread = threading.Thread(target=self.run, name="sim-vehicle", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)

    def __enter__(self) -> "SimVehicle":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def run(self) -> None:
        """The main loop: receive, integrate physics up to now in fixed steps, send telemetry."""
        dt = self.config.dynamics.dt_s
        self._t0 = time.monotonic()
        log.info("vehicle_started", url=self.config.mavlink_url, port=self.port,
                 sysid=self.config.sysid, physics_rate_hz=self.config.dynamics.physics_rate_hz)
        try:
            while not self._stop.is_set():
                now = time.monotonic() - self._t0
                wait = min(self._sim_t_s + dt - now, self.streams.next_due_s(now) - now, 0.02)
                for msg, addr in self.link.recv(wait):
                    # Physics first catches up to the message's arrival: a starved loop must not apply a command to
                    # steps that ran before it arrived (that would shorten the vehicle's dead time).
                    received = time.monotonic() - self._t0
                    self._advance(received)
                    self._handle(msg, received)
                now = time.monotonic() - self._t0
                self._advance(now)
                self._send_due(now)
                with self._lock:
                    self._truth = self._snapshot()
        finally:
            self._shutdown()

    def _advance(self, now_s: float) -> None:
        """Integrate the physics in fixed steps up to now_s (s since start)."""
        dt = self.config.dynamics.dt_s
        while self._sim_t_s + dt <= now_s:
            self._sim_t_s += dt
            self._tick(self._sim_t_s)

    # --- commander --------------------------------------------------------------------------

    def _seed_params(self) -> None:
        c, p = self.config, self.params
        p.set("COM_OF_LOSS_T", c.offboard_loss_timeout_s)
        p.set("COM_DISARM_PRFLT", c.disarm_preflight_s)
        p.set("COM_DISARM_LAND", c.disarm_land_s)
        p.set("MIS_TAKEOFF_ALT", c.takeoff_alt_m)
        p.set("MAV_SYS_ID", c.sysid)

    def _param(self, name: str) -> float:
        return self.params.value(name)

    def _set_mode(self, mode: FlightMode, t_s: float, why: str) -> None:
        if mode == self.mode:
            return
        log.info("mode_changed", old=px4.mode_name(self.mode), new=px4.mode_name(mode), why=why,
                 t_s=round(t_s, 3))
        self.mode = mode
        if mode in (FlightMode.HOLD, FlightMode.POSCTL):
            self._hold_p = None  # brake first, then latch
        if mode == FlightMode.LAND:
            self._land_xy = self.dyn.state.p_ned[:2].copy()
        if mode == FlightMode.RTL:
            self._rtl_z, self._rtl_cruising = None, False
            self._hold_p = self.dyn.state.p_ned.copy()
        self.failsafe = why in ("offboard_loss", "manual_control_loss")

    def _set_armed(self, armed: bool, t_s: float, why: str) -> None:
        if armed == self.armed:
            return
        self.armed = armed
        log.info("armed" if armed else "disarmed", why=why, t_s=round(t_s, 3))
        if armed:
            self._armed_at_s = t_s
            self._took_off = False
            self._hold_p = self.dyn.state.p_ned.copy()
        else:
            self.statustext(mavlink.MAV_SEVERITY_INFO, f"Disarmed by {why}")

    def _landed(self) -> bool:
        return self.dyn.state.on_ground

    def _tick(self, t_s: float) -> None:
        """One physics step of dt: failsafes and mode logic, then the controllers and dynamics."""
        s = self.dyn.state
        if self.mode == FlightMode.OFFBOARD and self.monitor.lost(t_s, self._param("COM_OF_LOSS_T")):
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe: offboard control lost, Hold")
            self._set_mode(FlightMode.HOLD, t_s, "offboard_loss")
            self._count("offboard_loss")
        if self.mode == FlightMode.POSCTL and not self._manual_available(t_s):
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe: manual control lost, Hold")
            self._set_mode(FlightMode.HOLD, t_s, "manual_control_loss")
            self._count("manual_control_loss")
        self._auto_disarm(t_s)
        demand, yaw_rate = self._demand(t_s)
        self.dyn.step(demand, yaw_rate, self.armed)
        if not s.on_ground:
            self._took_off = True
        if self.clearance is not None:
            self._clearance_m = self.clearance.update(s.p_ned)
        self.sensors.record(t_s, s.p_ned, s.v_ned, self.dyn.attitude(), s.yaw_rate_rps)
        if self.gt_log is not None:
            mcl = self.clearance.min_clearance_m if self.clearance is not None else None
            self.gt_log.write(t_s, s.p_ned, s.v_ned, s.a_cmd_ned, s.a_applied_ned, s.yaw_rad,
                              px4.mode_name(self.mode), self.armed, s.on_ground, self._clearance_m, mcl)

    def _auto_disarm(self, t_s: float) -> None:
        if not self._landed():
            self._landed_since_s = None
            return
        if self._landed_since_s is None:
            self._landed_since_s = t_s
        if not self.armed:
            return
        if self._took_off:
            limit = self._param("COM_DISARM_LAND")
            if limit > 0 and t_s - max(self._landed_since_s, self._armed_at_s) >= limit:
                self._set_armed(False, t_s, "auto_disarm_landed")
        else:
            limit = self._param("COM_DISARM_PRFLT")
            if limit > 0 and t_s - self._armed_at_s >= limit:
                self._set_armed(False, t_s, "auto_disarm_preflight")

    def _demand(self, t_s: float) -> tuple[np.ndarray, float]:
        s, d = self.dyn.state, self.dyn
        if not self.armed:
            return np.zeros(3), 0.0
        if self.mode == FlightMode.OFFBOARD and self.setpoint is not None:
            return d.track_setpoint(self.setpoint)
        if self.mode == FlightMode.TAKEOFF:
            target_z = self.home_ned[2] - self._param("MIS_TAKEOFF_ALT")
            if s.p_ned[2] <= target_z + 0.05:
                self._set_mode(FlightMode.HOLD, t_s, "takeoff_complete")
                self._hold_p = np.array([s.p_ned[0], s.p_ned[1], target_z])
            else:
                return d.vertical_speed(self._land_xy, -self._param("MPC_TKO_SPEED"))
        if self.mode == FlightMode.LAND:
            return d.vertical_speed(self._land_xy, self._param("MPC_LAND_SPEED"))
        if self.mode == FlightMode.RTL:
            return self._rtl_demand()
        if self.mode == FlightMode.POSCTL and self._manual is not None:
            sticks = self._posctl_setpoint()
            if sticks is not None:
                self._hold_p = None
                return d.track_setpoint(sticks)
        # HOLD / POSCTL with centred sticks (and OFFBOARD before any setpoint): brake, then hold.
        if self._hold_p is None and float(np.linalg.norm(s.v_ned)) < HOLD_LATCH_SPEED_MPS:
            self._hold_p = s.p_ned.copy()
        return d.hold(self._hold_p)

    def _rtl_demand(self) -> tuple[np.ndarray, float]:
        """PX4 RTL, simplified: climb to RTL_RETURN_ALT (if lower), fly home, land there."""
        s, d, home = self.dyn.state, self.dyn, self.home_ned
        return_z = min(float(s.p_ned[2]) if self._rtl_z is None else self._rtl_z,
                       float(home[2]) - self._param("RTL_RETURN_ALT"))
        self._rtl_z = return_z
        far = math.hypot(*(s.p_ned[:2] - home[:2])) > 0.2
        if far and s.p_ned[2] > return_z + 0.1 and not self._rtl_cruising:
            xy = s.p_ned[:2] if self._hold_p is None else self._hold_p[:2]
            return d.hold(np.array([xy[0], xy[1], return_z]))
        if far or float(np.linalg.norm(s.v_ned[:2])) > 0.2:
            self._rtl_cruising = True
            return d.hold(np.array([home[0], home[1], return_z]))
        return d.vertical_speed(home[:2].copy(), self._param("MPC_LAND_SPEED"))

    def _posctl_setpoint(self) -> px4.Setpoint | None:
        """PX4 POSCTL: sticks -> velocity setpoint in the yaw frame; None when all are centred."""
        _, x, y, z, r = self._manual
        dz = self._param("MPC_HOLD_DZ")
        sx, sy, sr = x / 1000.0, y / 1000.0, r / 1000.0
        sz = (z - 500.0) / 500.0  # throttle: 0..1000, 500 = hold altitude
        sx, sy, sz, sr = (0.0 if abs(v) < dz else max(-1.0, min(1.0, v)) for v in (sx, sy, sz, sr))
        if sx == sy == sz == sr == 0.0:
            return None
        vmax = self._param("MPC_VEL_MANUAL")
        yaw = self.dyn.state.yaw_rad
        vn = vmax * (math.cos(yaw) * sx - math.sin(yaw) * sy)
        ve = vmax * (math.sin(yaw) * sx + math.cos(yaw) * sy)
        vd = -sz * (self._param("MPC_Z_VEL_MAX_UP") if sz > 0 else self._param("MPC_Z_VEL_MAX_DN"))
        return px4.Setpoint(velocity_ned=(vn, ve, vd),
                            yaw_rate_rps=sr * math.radians(self._param("MPC_MAN_Y_MAX")))

    # --- message handling -------------------------------------------------------------------

    def _count(self, key: str) -> None:
        with self._lock:
            self.stats[key] = self.stats.get(key, 0) + 1

    def counters(self) -> dict[str, int]:
        """A copy of the event counters (setpoints accepted / ignored and why, commands, ...)."""
        with self._lock:
            return dict(self.stats)

    def _for_us(self, target_system: int, target_component: int) -> bool:
        return px4.addressed_to_us(target_system, target_component, self.config.sysid, self.config.compid)

    def _handle(self, msg, t_s: float) -> None:
        kind = msg.get_type()
        if msg.get_srcSystem() == self.config.sysid and msg.get_srcComponent() == self.config.compid:
            return  # our own echo through a router
        handler = {
            "SET_POSITION_TARGET_LOCAL_NED": self._on_position_target,
            "SET_ATTITUDE_TARGET": self._on_attitude_target,
            "SET_POSITION_TARGET_GLOBAL_INT": self._on_position_target_global,
            "MANUAL_CONTROL": self._on_manual_control,
            "COMMAND_LONG": self._on_command,
            "COMMAND_INT": self._on_command,
            "PARAM_REQUEST_LIST": self._on_param,
            "PARAM_REQUEST_READ": self._on_param,
            "PARAM_SET": self._on_param,
            "PING": self._on_ping,
            "TIMESYNC": self._on_timesync,
        }.get(kind)
        if handler is not None:
            try:
                handler(msg, t_s)
            except Exception:  # a malformed message must never stop the vehicle
                self._count(f"handler_error_{kind.lower()}")
                log.exception("message_handler_failed", type=kind)
        elif kind == "RC_CHANNELS_OVERRIDE":
            self._count(f"ignored_{kind.lower()}")

    def _accept_setpoint(self, sp: px4.Setpoint, t_s: float) -> None:
        self.monitor.note(t_s)
        self.setpoint = sp
        self._count("setpoints")

    def _on_position_target(self, msg, t_s: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            self._count("setpoint_wrong_target")
            return
        roll, pitch, yaw = self.dyn.attitude()
        sp, why = px4.decode_position_target(msg, quat_wxyz_from_euler(roll, pitch, yaw))
        if sp is None:
            self._count(f"setpoint_{why}")
            return
        self._accept_setpoint(sp, t_s)

    def _on_position_target_global(self, msg, t_s: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            self._count("setpoint_wrong_target")
            return

        def to_ned(lat, lon, alt, frame):
            n, e, d_amsl = tel.global_to_ned(lat, lon, alt)
            if frame == mavlink.MAV_FRAME_GLOBAL_INT:
                return n, e, d_amsl
            if frame == mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT:
                return n, e, float(self.home_ned[2]) - alt
            return n, e, -alt  # terrain: the ground is z = 0 everywhere

        sp, why = px4.decode_position_target_global(msg, to_ned)
        if sp is None:
            self._count(f"setpoint_global_{why}")
            return
        self._accept_setpoint(sp, t_s)

    def _on_manual_control(self, msg, t_s: float) -> None:
        if msg.target not in (0, self.config.sysid):
            self._count("manual_control_wrong_target")
            return
        self._manual = (t_s, msg.x, msg.y, msg.z, msg.r)
        self._count("manual_control")

    def _manual_available(self, t_s: float) -> bool:
        return self._manual is not None and t_s - self._manual[0] <= self._param("COM_RC_LOSS_T")

    def _on_attitude_target(self, msg, t_s: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            self._count("setpoint_wrong_target")
            return
        sp, why = px4.decode_attitude_target(msg)
        if sp is None:
            self._count(f"attitude_target_{why}")
            return
        self._accept_setpoint(sp, t_s)

    def _ack(self, msg, command: int, result: int) -> None:
        self.mav.command_ack_send(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def _on_command(self, msg, t_s: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return  # another component's command: not ours to ack
        cmd = msg.command
        p = (msg.param1, msg.param2, msg.param3, msg.param4)
        after = None
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            result = self._cmd_arm(p, t_s)
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            result = self._cmd_set_mode(p, t_s)
        elif cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            if self.armed:
                self._land_xy = self.dyn.state.p_ned[:2].copy()
                self._set_mode(FlightMode.TAKEOFF, t_s, "command")
                result = mavlink.MAV_RESULT_ACCEPTED
            else:
                result = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        elif cmd == mavlink.MAV_CMD_NAV_LAND:
            self._set_mode(FlightMode.LAND, t_s, "command")
            result = mavlink.MAV_RESULT_ACCEPTED
        elif cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            if self.armed and not self._landed():
                self._set_mode(FlightMode.RTL, t_s, "command")
                result = mavlink.MAV_RESULT_ACCEPTED
            else:
                result = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        elif cmd == mavlink.MAV_CMD_DO_REPOSITION:
            result = self._cmd_reposition(msg, t_s)
        elif cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            mid = _rint(p[0])
            result, after = self._cmd_request_message(mid)
        elif cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result, after = mavlink.MAV_RESULT_ACCEPTED, self._send_autopilot_version
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._cmd_set_interval(_rint(p[0]), p[1], t_s)
        elif cmd == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            mid = _rint(p[0])
            if self.streams.knows(mid):
                iv = self.streams.interval_s(mid)
                result = mavlink.MAV_RESULT_ACCEPTED
                after = lambda: self.mav.message_interval_send(mid, -1 if iv is None else int(iv * 1e6))  # noqa: E731
            else:
                result = mavlink.MAV_RESULT_UNSUPPORTED
        else:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        self._count(f"command_{cmd}")
        if cmd in (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL):
            self._count(f"command_{cmd}_msg_{_rint(p[0])}_result_{result}")
        self._ack(msg, cmd, result)
        if after is not None:
            after()

    def _cmd_arm(self, p, t_s: float) -> int:
        forced = _rint(p[1]) == FORCE_MAGIC
        if _rint(p[0]) == 1:
            if self.armed:
                return mavlink.MAV_RESULT_ACCEPTED
            if not forced and not self._landed():
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Arming denied: not landed")
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            if (not forced and self.mode == FlightMode.OFFBOARD
                    and not self.monitor.available(t_s, self._param("COM_OF_LOSS_T"))):
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Arming denied: no offboard signal")
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            self._set_armed(True, t_s, "command")
            return mavlink.MAV_RESULT_ACCEPTED
        if not self.armed:
            return mavlink.MAV_RESULT_ACCEPTED
        if not forced and not self._landed():
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        self._set_armed(False, t_s, "command")
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_reposition(self, msg, t_s: float) -> int:
        """DO_REPOSITION (MAVSDK goto_location): hold mode, flying to lat/lon/alt (AMSL, or
        relative to home for COMMAND_INT in a RELATIVE_ALT frame). NaN / INT32_MAX keep that axis."""
        if not self.armed or self._landed():
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        s = self.dyn.state
        if msg.get_type() == "COMMAND_INT":
            unused = 0x7FFFFFFF
            lat = math.nan if msg.x == unused else msg.x * 1e-7
            lon = math.nan if msg.y == unused else msg.y * 1e-7
            alt, relative = msg.z, msg.frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                                  mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
        else:
            lat, lon, alt, relative = msg.param5, msg.param6, msg.param7, False
        target = s.p_ned.copy()
        if math.isfinite(lat) and math.isfinite(lon):
            n, e, _ = tel.global_to_ned(lat, lon, 0.0)
            target[0], target[1] = n, e
        if math.isfinite(alt):
            target[2] = float(self.home_ned[2]) - alt if relative else tel.global_to_ned(0, 0, alt)[2]
        self._set_mode(FlightMode.HOLD, t_s, "reposition")
        self._hold_p = target
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_set_mode(self, p, t_s: float) -> int:
        if not _rint(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_UNSUPPORTED
        mode = px4.mode_from_px4(_rint(p[1]), _rint(p[2]))
        if mode is None:
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Switching to this mode is not available")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if mode == FlightMode.OFFBOARD and not self.monitor.available(t_s, self._param("COM_OF_LOSS_T")):
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available")
            log.info("offboard_refused", why="no_setpoint_stream", t_s=round(t_s, 3))
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if mode == FlightMode.POSCTL and not self._manual_available(t_s):
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Switching to Position is currently not available")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if mode in (FlightMode.TAKEOFF, FlightMode.RTL) and not self.armed:
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if mode == FlightMode.TAKEOFF:
            self._land_xy = self.dyn.state.p_ned[:2].copy()
        self._set_mode(mode, t_s, "command")
        self.failsafe = False  # the user has chosen the mode
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, mid: int):
        if mid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return mavlink.MAV_RESULT_ACCEPTED, self._send_autopilot_version
        if self.streams.knows(mid):
            return mavlink.MAV_RESULT_ACCEPTED, lambda: self._send_stream(mid, time.monotonic() - self._t0)
        return mavlink.MAV_RESULT_UNSUPPORTED, None

    def _cmd_set_interval(self, mid: int, interval_us: float, t_s: float) -> int:
        if self.streams.set_interval(mid, interval_us, t_s):
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_UNSUPPORTED

    def _send_autopilot_version(self) -> None:
        uid2 = [0] * 18
        self.mav.autopilot_version_send(
            px4.CAPABILITIES, px4.FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
            0, 0, 0x5349_4D00 + self.config.sysid, uid2,
        )

    def _on_param(self, msg, t_s: float) -> None:
        name = self.params.handle(msg, self.mav, self._for_us)
        if name is not None:
            log.info("param_set", name=name, value=self.params.value(name))

    def _on_ping(self, msg, t_s: float) -> None:
        if msg.target_system == 0 and msg.target_component == 0:
            self.mav.ping_send(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent())

    def _on_timesync(self, msg, t_s: float) -> None:
        if msg.tc1 == 0:
            self.mav.timesync_send(int((time.monotonic() - self._t0) * 1e9) + 1, msg.ts1)

    def statustext(self, severity: int, text: str) -> None:
        self.mav.statustext_send(severity, text.encode()[:50])

    # --- telemetry --------------------------------------------------------------------------

    def _status(self) -> tel.VehicleStatus:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode == FlightMode.OFFBOARD:
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        elif self.mode in (FlightMode.HOLD, FlightMode.TAKEOFF, FlightMode.LAND, FlightMode.RTL):
            base |= (mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
                     | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED)
        else:
            base |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        s = self.dyn.state
        if s.on_ground and not (self.armed and s.a_act_ned[2] < 0):
            landed = mavlink.MAV_LANDED_STATE_ON_GROUND
        elif self.mode == FlightMode.LAND or (
                self.mode == FlightMode.RTL and math.hypot(*(s.p_ned[:2] - self.home_ned[:2])) <= 0.2
                and self._rtl_cruising):
            landed = mavlink.MAV_LANDED_STATE_LANDING
        elif self.mode == FlightMode.TAKEOFF or s.on_ground:
            landed = mavlink.MAV_LANDED_STATE_TAKEOFF
        else:
            landed = mavlink.MAV_LANDED_STATE_IN_AIR
        return tel.VehicleStatus(
            sysid=self.config.sysid, base_mode=base, custom_mode=px4.encode_custom_mode(self.mode),
            system_status=(mavlink.MAV_STATE_CRITICAL if self.failsafe and self.armed
                           else mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY),
            landed_state=landed, home_ned=self.home_ned, boot_time_s=0.0,
            odometry_body_velocity=self.config.odometry_body_velocity,
            pos_var_m2=float(np.max(self.config.pos_noise_m)) ** 2,
            vel_var_m2ps2=float(np.max(self.config.vel_noise_mps)) ** 2,
            att_var_rad2=self.config.att_noise_rad ** 2,
        )

    def _sample(self, now_s: float) -> tel.TelemetrySample:
        sample = self.sensors.sample(now_s)
        if sample is None:  # before the first physics tick
            st = self.dyn.state
            roll, pitch, yaw = self.dyn.attitude()
            sample = tel.TelemetrySample(now_s, st.p_ned.copy(), st.v_ned.copy(), roll, pitch, yaw,
                                         (0.0, 0.0, 0.0))
        return sample

    def _send_stream(self, mid: int, now_s: float) -> None:
        tel.STREAMS[mid][0](self.mav, self._sample(now_s), self._status())

    def _send_due(self, now_s: float) -> None:
        due = self.streams.due(now_s)
        if due:
            sample, status = self._sample(now_s), self._status()
            for mid in due:
                tel.STREAMS[mid][0](self.mav, sample, status)

    # --- snapshots, clearance, shutdown -----------------------------------------------------

    def _make_clearance(self) -> ClearanceMonitor | None:
        scene = self.config.scene
        if scene is None and self.config.scene_name:
            from sitl_tests.scenes import load_scene  # lazy: only when a scene is asked for

            scene = load_scene(self.config.scene_name)
        return ClearanceMonitor(scene, self.config.vehicle_radius_m) if scene is not None else None

    def _snapshot(self) -> Truth:
        s = self.dyn.state
        mcl = None
        if self.clearance is not None and math.isfinite(self.clearance.min_clearance_m):
            mcl = self.clearance.min_clearance_m
        return Truth(
            t_s=self._sim_t_s, p_ned=s.p_ned.copy(), v_ned=s.v_ned.copy(),
            a_cmd_ned=s.a_cmd_ned.copy(), a_act_ned=s.a_applied_ned.copy(), yaw_rad=s.yaw_rad,
            mode=px4.mode_name(self.mode), armed=self.armed, landed=s.on_ground,
            clearance_m=self._clearance_m, min_clearance_m=mcl,
        )

    def _shutdown(self) -> None:
        if self.gt_log is not None:
            self.gt_log.close()
        self.link.close()
        extra = {}
        if self.clearance is not None:
            extra = dict(min_clearance_m=self.clearance.min_clearance_m,
                         collision_ticks=self.clearance.collision_ticks)
        log.info("vehicle_stopped", t_s=round(self._sim_t_s, 3), stats=self.stats, **extra)


def _rint(x: float, default: int = 0) -> int:
    """Round a command parameter; NaN (MAVSDK's "unused") and inf give default."""
    return int(round(x)) if math.isfinite(x) else default


if __name__ == "__main__":
    from sitl_tests.vehicle_cli import main

    sys.exit(main())
