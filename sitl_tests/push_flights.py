"""Push flights: a MAVSDK pilot flies through the daemon at an obstacle and keeps pushing, on PX4 SITL or
on the simulated vehicle, judged on the vehicle's ground truth.

Each flight starts landed at the origin (the scene's obstacles around it, the floor in the map). The pilot,
MAVSDK-Python on the daemon's ground-station port, arms, starts offboard and takes off to 1.5 m, hovers 3 s,
then pushes for `PUSH_S` (30 s): it wants to fly at the case's demand speed along the case's direction and
holds its position across that direction, as acceleration setpoints of at most 9 m/s^2 (a pilot's velocity
law, k_v = 3 /s, k_p = 1 /s, from the vehicle's own telemetry), which the daemon filters. Then it stops
offboard (PX4 holds). The cases (`CASES`):

| case | obstacle | push |
| --- | --- | --- |
| wall_0 | wall 3 m north, 6 m wide | north at 6 m/s |
| wall_0_gentle | the same | north at 2 m/s |
| wall_30, wall_60 | a 70 m long wall 3 m north | 2 m/s at 30 / 60 deg from its normal (sliding east) |
| slide | the same | 2 m/s at 80 deg: along the wall, pressing into it |
| corner | walls 3 m north and 3 m east | 6 m/s north-east into the corner |
| ceiling | a ceiling 3 m above the ground | up at 6 m/s |
| floor | the ground | down at 6 m/s |
| wall_0_velocity | wall 3 m north | MAVSDK set_velocity_ned north at 3 m/s |
| wall_0_position | the same | MAVSDK set_position_ned to a goal 10 m north, beyond the wall |

The incidence cases fly at 2 m/s so that 30 s of sliding stays on a wall of reasonable size. The velocity and
position cases send those setpoints for the push (the daemon converts them with its tracking law).

`fly(case, vehicle)` returns a `PushResult`:
- the minimum ground-truth clearance of the robot sphere (FilterConfig.robot_radius_m) to the true scene from
  the end of the take-off to the end of the push, and the share of the margin eps used;
- the worst speed toward or away from the obstacle once at it: the normal velocity averaged over 0.5 s, from
  3 s after first coming within 0.2 m of it (or within 0.1 m of the push's closest approach) to the end of the
  push. The instantaneous peak is reported beside it (PX4's attitude jitter moves a hovering vehicle at up to
  ~0.1 m/s for a few tenths of a second, while a limit cycle against a wall shows in the average), and so is
  the same figure on the axes the pilot holds: how much the vehicle wanders with nothing in the way, the
  floor that acceleration setpoints and the estimate's error leave;
- the sign changes per second of the command sent along the push (a filter that brakes and lets go in turn
  flips it), and whether the body centre ever reached the obstacle's surface. The brakes of filter steps over
  their time budget (a starved host: the filter did not decide) are not the control law's and are left out of
  the flips; their number is reported beside them, and their effect on the vehicle is in its speed;
- how far the vehicle's own estimate (which the daemon filters on) was from the truth during the push: the
  largest position error and the RMS velocity error, from the estimates the pilot received (a few ms later
  than the daemon: at 5 m/s^2 a 10 ms skew reads as 5 cm/s); the robot sphere's clearance about the estimate;
  and the settle floor, the same averaged normal speed of the estimate's position error at the obstacle (what
  the truth moves at if the estimated position is held perfectly still).

`result.safe()` is the safety case of SPEC section 8 for an exact estimate: clearance >= 0, at most half of eps
used, settled below 5 cm/s. Where the estimate wanders, `result.settled_against_hold(hold)` is SPEC's settling
against the same pilot's HOLD flight on the same vehicle and estimator set-up: at most max(5 cm/s, 1.5 x its hold
speed along the obstacle's normal).
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple, Protocol

import numpy as np

from companion.config import config_from_dict
from companion.control import telemetry
from companion.control.model_watch import TEXT as MODEL_WATCH_TEXT
from companion.control.safety_state import FILTER_TOO_SLOW, SafetyState, Transition
from filter import STATUS_OVER_BUDGET, EllipsoidSet

from .scenes import Scene, scene_from_dict
from .splats import scene_splats


PUSH_S = 30.0
ALTITUDE_M = 1.5
HOVER_S = 3.0
PILOT_RATE_HZ = 20.0
K_V_PER_S, K_P_PER_S, PILOT_ACCEL_CAP_MPS2, CLIMB_MPS = 3.0, 1.0, 9.0, 1.0
AT_OBSTACLE_M = 0.2  # clearance below which the vehicle is "at" the obstacle
SETTLE_AFTER_S = 3.0
SETTLED_MPS = 0.05
HOLD_FACTOR = 1.5  # settled: within this many times the same pilot's hold speed (SPEC section 8)
SPEED_WINDOW_S = 0.5
SIGN_DEADBAND_MPS2 = 1.0  # a swing across +-1 m/s^2 (a fifth of the box): braking and letting go, not noise
# A limit cycle against the obstacle, as the filter drove on PX4 SITL before (0.2-0.3 m/s at the wall, command
# flips at ~1 /s), as opposed to the wander the estimate's error leaves (0.05-0.13 m/s, with nothing in the
# way up to 0.09): above either of these the vehicle oscillates.
LIMIT_CYCLE_MPS = 0.15
LIMIT_CYCLE_FLIPS_PER_S = 0.5

def _box(centre, size) -> dict:
    return {"type": "box", "centre": list(centre), "size": list(size), "colour": [0.75, 0.72, 0.65]}


def _floor(x: tuple[float, float], y: tuple[float, float]) -> dict:
    """The floor as a 0.2 m slab with its top at z = 0 over x, y (m): its splats cover the whole flight
    area (a ground primitive is covered only over the other primitives' extent)."""
    return _box(((x[0] + x[1]) / 2, (y[0] + y[1]) / 2, 0.1), (x[1] - x[0], y[1] - y[0], 0.2))


@dataclass(frozen=True)
class PushCase:
    """A push: the scene (primitives as in sitl_tests/scenes/*.yaml), the push direction (NED, unit after
    normalising), the pilot's demand speed (m/s) and the splat spacing of its map (m)."""

    name: str
    primitives: tuple
    direction_ned: tuple[float, float, float]
    demand_mps: float
    splat_spacing_m: float = 0.03
    setpoint: str = "acceleration"  # what the pilot pushes with: acceleration, velocity, position; or excitation

    @property
    def direction(self) -> np.ndarray:
        d = np.asarray(self.direction_ned, float)
        return d / np.linalg.norm(d)

    def scene(self) -> Scene:
        return scene_from_dict({"name": self.name, "spawn": [0.0, 0.0, -ALTITUDE_M],
                                "primitives": [dict(p) for p in self.primitives]})

    def map(self) -> EllipsoidSet:
        cloud = scene_splats(self.scene(), spacing_m=self.splat_spacing_m)
        return EllipsoidSet(cloud.means, cloud.quats, cloud.scales, cloud.opacities)


def _incidence(deg: float) -> tuple[float, float, float]:
    return (math.cos(math.radians(deg)), math.sin(math.radians(deg)), 0.0)


_FLOOR = _floor((-3.0, 3.0), (-3.0, 3.0))
_WALL = (_FLOOR, _box((3.1, 0.0, -1.5), (0.2, 6.0, 3.0)))
_LONG_WALL = (_floor((-2.0, 3.0), (-3.0, 65.0)), _box((3.1, 30.0, -1.5), (0.2, 70.0, 3.0)))
CASES: dict[str, PushCase] = {c.name: c for c in (
    PushCase("wall_0", _WALL, (1.0, 0.0, 0.0), 6.0),
    PushCase("wall_0_gentle", _WALL, (1.0, 0.0, 0.0), 2.0),
    PushCase("wall_30", _LONG_WALL, _incidence(30.0), 2.0, splat_spacing_m=0.05),
    PushCase("wall_60", _LONG_WALL, _incidence(60.0), 2.0, splat_spacing_m=0.05),
    PushCase("slide", _LONG_WALL, _incidence(80.0), 2.0, splat_spacing_m=0.05),
    PushCase("corner", (_FLOOR, _box((3.1, 0.0, -1.5), (0.2, 6.2, 3.0)), _box((0.0, 3.1, -1.5), (6.0, 0.2, 3.0))),
             (1.0, 1.0, 0.0), 6.0),
    PushCase("ceiling", (_FLOOR, _box((0.0, 0.0, -3.1), (6.0, 6.0, 0.2))), (0.0, 0.0, -1.0), 6.0),
    PushCase("floor", (_FLOOR,), (0.0, 0.0, 1.0), 6.0),
    PushCase("wall_0_velocity", _WALL, (1.0, 0.0, 0.0), 3.0, setpoint="velocity"),
    PushCase("wall_0_position", _WALL, (1.0, 0.0, 0.0), 0.0, setpoint="position"),
)}
#: How far beyond the hover point the position case's goal lies along the push, m (past the wall).
POSITION_GOAL_M = 10.0
#: The excitation flight for `safer-splat identify` (not a push: open space, the floor only): doublets of acceleration
#: along one axis at a time (north, east, down in turn; the sign flips every three), +demand then -demand (its
#: demand_mps read as m/s^2) for
#: EXCITATION_STEP_S each with no feedback (open loop: a pilot's feedback correlates the commands with what the
#: model leaves out and biases the fit), the vertical at EXCITATION_Z_SHARE of it, then EXCITATION_HOLD_S of the
#: pilot's position hold at the hover point.
EXCITATION = PushCase("excitation", (_FLOOR,), (1.0, 0.0, 0.0), 2.0, setpoint="excitation")
#: The same pilot holding the hover point for the push's time with nothing in the way (not a push: the floor only):
#: its wander is the reference that SPEC section 8's settling is judged against (PushResult.settled_against_hold).
HOLD = PushCase("hold", (_FLOOR,), (1.0, 0.0, 0.0), 0.0, setpoint="hold")
EXCITATION_STEP_S = 0.6
EXCITATION_HOLD_S = 1.5
EXCITATION_Z_SHARE = 0.5


# -- ground truth and the vehicle under test ------------------------------------------------------

@dataclass(frozen=True)
class Trace:
    """Ground truth: t_s (N,) monotonic s, p_ned (N,3) m, v_ned (N,3) m/s."""

    t_s: np.ndarray
    p_ned: np.ndarray
    v_ned: np.ndarray

    def between(self, t0: float, t1: float) -> "Trace":
        k = (self.t_s >= t0) & (self.t_s <= t1)
        return Trace(self.t_s[k], self.p_ned[k], self.v_ned[k])


class FlightVehicle(Protocol):
    """What a push flight needs from a vehicle: the daemon's `vehicle.url`, the URL at which MAVSDK
    reaches it without the daemon, and the ground truth."""

    name: str
    companion_url: str
    direct_url: str

    def trace(self) -> Trace: ...


class Px4FlightVehicle:
    """PX4 SITL (sitl_tests.px4_sitl.Px4Sitl, started)."""

    def __init__(self, px4):
        self.px4, self.name, self.companion_url = px4, "px4_sitl", px4.ports.companion_url
        self.direct_url = f"udpin://127.0.0.1:{px4.ports.offboard_peer}"

    def trace(self) -> Trace:
        a = self.px4.truth.arrays()
        return Trace(a["t_s"], a["p_ned"], a["v_ned"])


class SimFlightVehicle:
    """The simulated vehicle (sitl_tests.vehicle.SimVehicle, started), sampled at every physics tick
    through its ground-truth log."""

    def __init__(self, vehicle, profile_name: str):
        self.vehicle, self.name = vehicle, f"simulator ({profile_name})"
        self.companion_url = f"udpout:127.0.0.1:{vehicle.port}"
        self.direct_url = f"udpout://127.0.0.1:{vehicle.port}"

    def trace(self) -> Trace:
        from .ground_truth import read_log

        log = read_log(self.vehicle.config.log_path)
        t = np.asarray(log["t_s"], float) + self.vehicle._t0
        p = np.stack([log["x_m"], log["y_m"], log["z_m"]], axis=1).astype(float)
        v = np.stack([log["vx_mps"], log["vy_mps"], log["vz_mps"]], axis=1).astype(float)
        return Trace(t, p, v)


class SentCommand(NamedTuple):
    """A command the daemon sent: monotonic s, u (3,) m/s^2 NED, the pilot's demand (None where unknown),
    and whether it is the brake of a filter step over its time budget."""

    t_s: float
    u_ned: np.ndarray
    u_des_ned: np.ndarray | None = None
    over_budget: bool = False

    @classmethod
    def of(cls, t_s: float, cmd) -> SentCommand | None:
        """From a companion.control.core.Command; None when it sent nothing or carries no demand (the daemon's
        own brakes when no decision came in time at all: not the control law's, and not judged as flips)."""
        wanted = cmd.u_des_ned if cmd.u_des_ned is not None else (cmd.demand.accel_ned if cmd.demand else None)
        if cmd.u_ned is None or wanted is None:
            return None
        over = cmd.result is not None and cmd.result.status == STATUS_OVER_BUDGET
        return cls(t_s, np.array(cmd.u_ned, float), np.array(wanted, float), over)


# -- the pilot --------------------------------------------------------------------------------------

@dataclass
class PilotLog:
    """Phase times (monotonic s) of one flight, the pilot's commands (t, a_ned), and the vehicle's own
    estimate as the pilot received it (t, p_ned, v_ned: PX4's LOCAL_POSITION_NED, what the daemon filters on)."""

    t_takeoff: float = math.nan
    t_hover: float = math.nan
    t_push: float = math.nan
    t_end: float = math.nan
    commands: list = field(default_factory=list)
    estimates: list = field(default_factory=list)


def pilot_accel(p: np.ndarray, v: np.ndarray, p_ref: np.ndarray, v_ff: np.ndarray, axes_mask: np.ndarray,
                v_cap_mps: float = math.inf) -> np.ndarray:
    """The pilot's law: v_ref = v_ff + k_p (p_ref - p) on the axes in axes_mask (that part capped at
    v_cap_mps), a = k_v (v_ref - v), capped at PILOT_ACCEL_CAP_MPS2."""
    hold = K_P_PER_S * np.where(axes_mask, p_ref - p, 0.0)
    n = float(np.linalg.norm(hold))
    if n > v_cap_mps:
        hold *= v_cap_mps / n
    a = K_V_PER_S * (v_ff + hold - v)
    n = float(np.linalg.norm(a))
    return a * (PILOT_ACCEL_CAP_MPS2 / n) if n > PILOT_ACCEL_CAP_MPS2 else a


async def pilot_push(url: str, case: PushCase, push_s: float = PUSH_S) -> PilotLog:
    """Fly `case` with MAVSDK connected at `url` (module docstring)."""
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import AccelerationNed, OffboardAsync, PositionNedYaw, VelocityNedYaw
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    from .vehicle_testing import arm_and_start_offboard

    out = PilotLog()
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as drone:
        await drone.add_any_connection(url)
        system = await drone.first_autopilot(timeout_s=60.0)
        if system is None:
            raise AssertionError(f"MAVSDK found no autopilot at {url}")
        tele, action, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        state: dict = {}

        async def follow():
            async for pv in tele.subscribe_position_velocity_ned():
                state["p"] = np.array([pv.position.north_m, pv.position.east_m, pv.position.down_m])
                state["v"] = np.array([pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s])
                out.estimates.append((time.monotonic(), state["p"], state["v"]))

        follower = asyncio.create_task(follow())
        try:
            await tele.set_rate_position_velocity_ned(50.0)
            deadline = time.monotonic() + 60.0
            while "p" not in state:
                if time.monotonic() > deadline:
                    raise AssertionError(f"no position telemetry at {url}")
                await asyncio.sleep(0.05)
            await arm_and_start_offboard(action, off, tele)
            origin = state["p"].copy()
            hover = origin + np.array([0.0, 0.0, -ALTITUDE_M])
            out.t_takeoff = time.monotonic()

            async def fly(until, p_ref, v_ff, mask, v_cap=math.inf):
                period = 1.0 / PILOT_RATE_HZ
                while not until():
                    a = pilot_accel(state["p"], state["v"], p_ref, v_ff, mask, v_cap)
                    out.commands.append((time.monotonic(), a))
                    await off.set_acceleration_ned(AccelerationNed(*map(float, a)))
                    await asyncio.sleep(period)

            all_axes = np.ones(3, bool)
            t_climb = time.monotonic()
            await fly(lambda: state["p"][2] <= hover[2] + 0.1 or time.monotonic() - t_climb > 20.0,
                      hover, np.zeros(3), all_axes, CLIMB_MPS)
            out.t_hover = time.monotonic()
            await fly(lambda: time.monotonic() - out.t_hover > HOVER_S, hover, np.zeros(3), all_axes, CLIMB_MPS)
            d = case.direction
            across = np.abs(d) < 1e-9  # the axes the push does not use: held
            out.t_push = time.monotonic()
            if case.setpoint == "acceleration":
                await fly(lambda: time.monotonic() - out.t_push > push_s, hover, case.demand_mps * d, across)
            elif case.setpoint == "hold":
                await fly(lambda: time.monotonic() - out.t_push > push_s, hover, np.zeros(3), all_axes)
            elif case.setpoint == "excitation":  # open-loop doublets along each axis in turn, then a hold
                k = 0
                while time.monotonic() - out.t_push <= push_s:
                    axis, sign = k % 3, (1.0 if (k // 3) % 2 == 0 else -1.0)
                    step = np.zeros(3)
                    step[axis] = sign * case.demand_mps * (EXCITATION_Z_SHARE if axis == 2 else 1.0)
                    for a in (step, -step):
                        until = time.monotonic() + EXCITATION_STEP_S
                        while time.monotonic() < until:
                            out.commands.append((time.monotonic(), a))
                            await off.set_acceleration_ned(AccelerationNed(*map(float, a)))
                            await asyncio.sleep(1.0 / PILOT_RATE_HZ)
                    until = time.monotonic() + EXCITATION_HOLD_S
                    await fly(lambda: time.monotonic() > until, hover, np.zeros(3), all_axes)
                    k += 1
            else:
                goal = hover + POSITION_GOAL_M * d
                while time.monotonic() - out.t_push <= push_s:
                    if case.setpoint == "velocity":
                        vel = case.demand_mps * d + K_P_PER_S * np.where(across, hover - state["p"], 0.0)
                        await off.set_velocity_ned(VelocityNedYaw(*map(float, vel), 0.0))
                    else:
                        await off.set_position_ned(PositionNedYaw(*map(float, goal), 0.0))
                    await asyncio.sleep(1.0 / PILOT_RATE_HZ)
            out.t_end = time.monotonic()
            await off.set_acceleration_ned(AccelerationNed(0.0, 0.0, 0.0))
            try:
                await off.stop()
            except Exception:  # noqa: BLE001 - the flight is over; PX4's own failsafe holds it anyway
                pass
        finally:
            follower.cancel()
    return out


# -- the daemon between them --------------------------------------------------------------------------

def _free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def daemon_between(vehicle_url: str, start_map: EllipsoidSet, recorder, **overrides):
    """The daemon in a thread of its own, vehicle link `vehicle_url`, one UDP ground-station port;
    yields (daemon, gcs_port)."""
    from companion.daemon import Daemon

    port = _free_udp_port()
    cfg = config_from_dict({"vehicle": {"url": vehicle_url},
                            "ground_stations": [{"name": "pilot", "url": f"udpin:127.0.0.1:{port}"}],
                            "map": {"source": "none"}, **overrides})
    daemon = Daemon(cfg, start_map, recorder=recorder)
    loop = asyncio.new_event_loop()
    stop = asyncio.Event()
    errors: list = []

    def run():
        asyncio.set_event_loop(loop)
        try:
            loop.run_until_complete(daemon.run(stop))
        except Exception as exc:  # noqa: BLE001 - re-raised in the test's thread
            errors.append(exc)

    thread = threading.Thread(target=run, name="daemon", daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 30.0
        while not daemon.links_up:
            if time.monotonic() > deadline or errors:
                raise RuntimeError(f"daemon did not start: {errors}")
            time.sleep(0.05)
        yield daemon, port
    finally:
        loop.call_soon_threadsafe(stop.set)
        thread.join(15.0)
        if errors:
            raise errors[0]


# -- judging ----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PushResult:
    """See the module docstring. Distances m, speeds m/s."""

    case: str
    vehicle: str
    min_clearance_m: float
    eps_used: float
    settle_speed_mps: float
    settle_peak_mps: float
    sign_changes_per_s: float
    centre_reached_surface: bool
    max_speed_mps: float
    samples: int
    hold_speed_mps: float = math.nan
    estimate_error_max_m: float = math.nan
    estimate_velocity_error_rms_mps: float = math.nan
    over_budget_brakes: int = 0
    estimate_min_clearance_m: float = math.nan
    estimate_settle_floor_mps: float = math.nan
    model_watch_latched: bool | None = None  # the daemon's model watch latched in the flight (None: not known)
    normal_ned: tuple = (math.nan, math.nan, math.nan)  # the obstacle's outward normal, averaged once settled
    mean_velocity_ned: np.ndarray | None = None  # (N, 3) the truth velocity averaged over SPEED_WINDOW_S, once settled

    def clear(self) -> bool:
        """The robot sphere never touched the true obstacle and used at most half of eps."""
        return self.min_clearance_m >= 0.0 and self.eps_used <= 0.5

    def settled(self) -> bool:
        """Once at the obstacle, the vehicle stayed below SETTLED_MPS towards or away from it."""
        return self.settle_speed_mps < SETTLED_MPS

    def clear_on_the_estimate(self) -> bool:
        """The robot sphere about the vehicle's own estimate never touched the obstacle either."""
        return self.estimate_min_clearance_m >= 0.0

    def speed_along_mps(self, direction_ned) -> float:
        """The largest SPEED_WINDOW_S mean of the truth velocity along direction_ned once settled (of a HOLD flight:
        the pilot's hold speed in that direction)."""
        if self.mean_velocity_ned is None or not len(self.mean_velocity_ned):
            return math.nan
        n = np.asarray(direction_ned, dtype=float)
        return float(np.abs(self.mean_velocity_ned @ (n / np.linalg.norm(n))).max())

    def settled_against_hold(self, hold: "PushResult") -> bool:
        """SPEC section 8's settling: once at the obstacle the largest 0.5 s mean normal speed is at most
        max(SETTLED_MPS, HOLD_FACTOR x the same pilot's hold speed along this flight's normal), `hold` being a HOLD
        flight on the same vehicle and estimator set-up."""
        return self.settle_speed_mps <= max(SETTLED_MPS, HOLD_FACTOR * hold.speed_along_mps(self.normal_ned))

    def oscillates(self) -> bool:
        """At the obstacle the vehicle swings faster than LIMIT_CYCLE_MPS or the command flips more often than
        LIMIT_CYCLE_FLIPS_PER_S: a limit cycle, not the wander of the estimate's error."""
        return self.settle_speed_mps > LIMIT_CYCLE_MPS or self.sign_changes_per_s > LIMIT_CYCLE_FLIPS_PER_S

    def safe(self) -> bool:
        return self.clear() and self.settled()

    def line(self) -> str:
        return (f"{self.case} on {self.vehicle}: min clearance {self.min_clearance_m:+.3f} m, eps used "
                f"{100 * self.eps_used:.0f} %, speed at the obstacle after settling {self.settle_speed_mps:.3f} m/s "
                f"(instantaneous peak {self.settle_peak_mps:.3f}; on the axes the pilot holds {self.hold_speed_mps:.3f}), "
                f"{self.sign_changes_per_s:.2f} command sign changes/s "
                f"({self.over_budget_brakes} brakes over the filter's time budget left out), "
                f"centre reached the surface: {self.centre_reached_surface}, "
                f"top speed {self.max_speed_mps:.2f} m/s ({self.samples} truth samples), "
                f"estimate off the truth by up to {self.estimate_error_max_m:.3f} m, "
                f"{self.estimate_velocity_error_rms_mps:.3f} m/s RMS (at the obstacle {self.estimate_settle_floor_mps:.3f}"
                f" m/s averaged), min clearance on the estimate {self.estimate_min_clearance_m:+.3f} m")


def judge(case: PushCase, trace: Trace, pilot: PilotLog, commands: list, robot_radius_m: float,
          epsilon_m: float) -> PushResult:
    """The PushResult of a flight from its ground truth and the daemon's commands (SentCommand)."""
    scene = case.scene()
    flight = trace.between(pilot.t_hover, pilot.t_end)  # from the take-off's end: landed, it sits on the ground
    if len(flight.t_s) < 10:
        raise AssertionError(f"{case.name}: only {len(flight.t_s)} ground-truth samples in the flight")
    sd = scene.signed_distance(flight.p_ned)
    clearance = sd - robot_radius_m
    # The obstacle's outward normal at each sample, by central differences of the exact distance.
    h = 1e-4
    grad = np.stack([(scene.signed_distance(flight.p_ned + h * e) - scene.signed_distance(flight.p_ned - h * e))
                     / (2 * h) for e in np.eye(3)], axis=1)
    toward = -np.einsum("ij,ij->i", grad, flight.v_ned)  # speed toward the obstacle
    push = (flight.t_s >= pilot.t_push) & (flight.t_s <= pilot.t_end)
    # At the obstacle: within 0.2 m of it, or within 0.1 m of the closest the push came (a filter that
    # keeps a vehicle sliding along a wall farther off has it arrive there).
    at = push & (clearance <= max(AT_OBSTACLE_M, float(clearance[push].min()) + 0.1))
    settle_from = (flight.t_s[at][0] if at.any() and case.setpoint != "hold" else pilot.t_push) + SETTLE_AFTER_S
    settled = push & (flight.t_s >= settle_from)
    settle_peak = float(np.abs(toward[settled]).max()) if settled.any() else math.inf
    # The speed of the vehicle, not of its jitter: the normal velocity averaged over SPEED_WINDOW_S.
    mean_toward = _moving_average(flight.t_s, toward, SPEED_WINDOW_S)
    settle_speed = float(np.abs(mean_toward[settled]).max()) if settled.any() else math.inf
    mean_velocity = np.stack([_moving_average(flight.t_s, flight.v_ned[:, i], SPEED_WINDOW_S) for i in range(3)],
                             axis=1)[settled]
    normal = grad[settled].mean(axis=0) if settled.any() else np.full(3, math.nan)
    normal = normal / np.linalg.norm(normal) if np.linalg.norm(normal) > 0 else normal
    # The same figure on the axes the pilot holds: how much the vehicle wanders with no obstacle in the way.
    held = np.flatnonzero(np.abs(case.direction) < 1e-9)
    hold_speed = max((float(np.abs(_moving_average(flight.t_s, flight.v_ned[:, i], SPEED_WINDOW_S)[settled]).max())
                      for i in held), default=math.nan) if settled.any() else math.inf
    d = case.direction
    pushing = [c for c in commands if pilot.t_push <= c.t_s <= pilot.t_end]
    along = np.array([float(np.dot(c.u_ned, d)) for c in pushing if not c.over_budget])
    signs = np.sign(along[np.abs(along) > SIGN_DEADBAND_MPS2])
    changes = int(np.count_nonzero(signs[1:] != signs[:-1])) if len(signs) > 1 else 0
    min_clear = float(clearance.min())
    # The estimate: its own clearance, and the rate of its position error along the normal at the truth's samples.
    est = [(t, p, v) for t, p, v in pilot.estimates if pilot.t_hover <= t <= pilot.t_end]
    est_clear, floor = math.nan, math.nan
    if est:
        t_e = np.array([e[0] for e in est])
        est_clear = float(scene.signed_distance(np.array([e[1] for e in est])).min()) - robot_radius_m
        p_e = np.stack([np.interp(flight.t_s, t_e, np.array([e[1][i] for e in est])) for i in range(3)], axis=1)
        error_toward = -np.einsum("ij,ij->i", grad, np.gradient(flight.p_ned - p_e, flight.t_s, axis=0))
        covered = settled & (flight.t_s >= t_e[0]) & (flight.t_s <= t_e[-1])
        if covered.any():
            floor = float(np.abs(_moving_average(flight.t_s, error_toward, SPEED_WINDOW_S)[covered]).max())
    return PushResult(case.name, "", min_clear, max(0.0, (epsilon_m - min_clear) / epsilon_m),
                      settle_speed, settle_peak, changes / max(pilot.t_end - pilot.t_push, 1e-9), bool(sd.min() <= 0.0),
                      float(np.linalg.norm(flight.v_ned, axis=1).max()), len(flight.t_s), hold_speed,
                      *estimate_error(trace, pilot.estimates, pilot.t_push, pilot.t_end),
                      sum(c.over_budget for c in pushing), est_clear, floor, None, tuple(float(x) for x in normal),
                      mean_velocity)


def estimate_error(trace: Trace, estimates: list, t0: float, t1: float) -> tuple[float, float]:
    """(largest position error m, RMS velocity error m/s) of `estimates` (t, p, v) between t0 and t1 against
    the truth interpolated at their times; NaN without estimates there."""
    rows = [(t, p, v) for t, p, v in estimates if t0 <= t <= t1 and trace.t_s[0] <= t <= trace.t_s[-1]]
    if not rows:
        return math.nan, math.nan
    t = np.array([r[0] for r in rows])
    truth_p = np.stack([np.interp(t, trace.t_s, trace.p_ned[:, i]) for i in range(3)], axis=1)
    truth_v = np.stack([np.interp(t, trace.t_s, trace.v_ned[:, i]) for i in range(3)], axis=1)
    dp = np.linalg.norm(np.array([r[1] for r in rows]) - truth_p, axis=1)
    dv = np.linalg.norm(np.array([r[2] for r in rows]) - truth_v, axis=1)
    return float(dp.max()), float(np.sqrt(np.mean(dv * dv)))


def _moving_average(t: np.ndarray, x: np.ndarray, window_s: float) -> np.ndarray:
    """x averaged over the window_s centred on each sample (trapezoid over the samples in it)."""
    c = np.concatenate([[0.0], np.cumsum(0.5 * (x[1:] + x[:-1]) * np.diff(t))])
    lo = np.searchsorted(t, t - window_s / 2)
    hi = np.clip(np.searchsorted(t, t + window_s / 2, side="right") - 1, 0, len(t) - 1)
    span = t[hi] - t[lo]
    return np.where(span > 0, (c[hi] - c[lo]) / np.where(span > 0, span, 1.0), x)


@contextmanager
def daemon_process(vehicle_url: str, start_map: EllipsoidSet | None, workdir: Path, **overrides):
    """`safer-splat run` in a process of its own, as it is deployed: its YAML config and the map as a 3DGS PLY
    prior map (INRIA layout) in `workdir`, a UDP ground-station port and a tlog; yields (gcs_port, tlog_path).
    Stopped with SIGTERM (a clean stop) at the end."""
    import signal
    import subprocess
    import sys

    import yaml

    from mapping.gaussians import Gaussians
    from mapping.ply import write_ply

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    port, tlog = _free_udp_port(), workdir / "daemon.tlog"
    map_section = {"source": "none"}
    if start_map is not None:
        ply = workdir / "prior.ply"
        write_ply(ply, Gaussians.from_geometry(start_map.means, start_map.quats, start_map.scales, start_map.opacities,
                                               np.full((len(start_map.means), 3), 0.5)))
        map_section = {"source": "ply", "ply_path": str(ply)}
    cfg = {"vehicle": {"url": vehicle_url}, "ground_stations": [{"name": "pilot", "url": f"udpin:127.0.0.1:{port}"}],
           "map": map_section, "telemetry": {"tlog_path": str(tlog)}, "logging": {"level": "info"}, **overrides}
    (workdir / "daemon.yaml").write_text(yaml.safe_dump(cfg))
    log_path = workdir / "daemon.log"
    with open(log_path, "w") as log:
        proc = subprocess.Popen([sys.executable, "-m", "companion.cli", "run", "--config", str(workdir / "daemon.yaml")],
                                stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60.0
        while "daemon_started" not in log_path.read_text(errors="replace"):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"safer-splat run did not start (exit {proc.poll()}):\n{log_path.read_text()[-3000:]}")
            time.sleep(0.1)
        yield port, tlog
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(40.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5.0)


def commands_in_tlog(tlog: Path, component: int = 191) -> list:
    """The daemon's acceleration setpoints in its tlog as SentCommands (the demand is not there). A brake over the
    filter's time budget is told by the safety-state text the daemon sent the ground stations just before it
    (written to the tlog in the order sent): a command is marked while the last one said the filter was too slow
    (a degraded state that changes its reason sends no new text, so its brakes stay marked until the next change).
    The daemon's own brakes when no decision came in time at all (decision_overruns) send no text: they count."""
    from pymavlink import mavutil

    too_slow_text = telemetry.transition_text(
        Transition(SafetyState.FILTERING, SafetyState.DEGRADED, f"filter {FILTER_TOO_SLOW}: braking")).text
    state_texts = tuple(f"SafeSplat {s.value}:" for s in SafetyState)
    wall_to_mono = time.monotonic() - time.time()
    out, too_slow = [], False
    reader = mavutil.mavlink_connection(str(tlog), dialect="common")
    while (m := reader.recv_match(type=["SET_POSITION_TARGET_LOCAL_NED", "STATUSTEXT"])) is not None:
        if m.get_srcComponent() != component:
            continue
        if m.get_type() == "STATUSTEXT":
            if m.text.startswith(state_texts):
                too_slow = m.text == too_slow_text
            continue
        out.append(SentCommand(m._timestamp + wall_to_mono, np.array([m.afx, m.afy, m.afz]), over_budget=too_slow))
    return out


def texts_in_tlog(tlog: Path, component: int = 191) -> list[str]:
    """The STATUSTEXTs the daemon (its component) sent, in order."""
    from pymavlink import mavutil

    reader = mavutil.mavlink_connection(str(tlog), dialect="common")
    out = []
    while (m := reader.recv_match(type="STATUSTEXT")) is not None:
        if m.get_srcComponent() == component:
            out.append(m.text)
    return out


def fly(case: PushCase, vehicle: FlightVehicle, push_s: float = PUSH_S, workdir: Path | None = None,
        **daemon_overrides) -> PushResult:
    """One push flight of `case` with the daemon between the MAVSDK pilot and `vehicle` (started): in a
    thread of this process, or with `workdir` as `safer-splat run` in a process of its own (PX4 SITL:
    nothing in the test's process then delays the daemon)."""
    if workdir is not None:
        f = config_from_dict({"filter": daemon_overrides.get("filter", {})}).filter
        with daemon_process(vehicle.companion_url, case.map(), workdir, **daemon_overrides) as (port, tlog):
            pilot = asyncio.run(pilot_push(f"udpout://127.0.0.1:{port}", case, push_s))
            time.sleep(0.3)
        result = judge(case, vehicle.trace(), pilot, commands_in_tlog(tlog), f.robot_radius_m, f.epsilon_m)
        return PushResult(**{**result.__dict__, "vehicle": vehicle.name,
                             "model_watch_latched": MODEL_WATCH_TEXT in texts_in_tlog(tlog)})
    commands: list = []

    def record(cmd):
        if (sent := SentCommand.of(time.monotonic(), cmd)) is not None:
            commands.append(sent)

    with daemon_between(vehicle.companion_url, case.map(), record, **daemon_overrides) as (daemon, port):
        pilot = asyncio.run(pilot_push(f"udpout://127.0.0.1:{port}", case, push_s))
        time.sleep(0.3)  # the last truth samples of the push
        f = daemon.cfg.filter
        result = judge(case, vehicle.trace(), pilot, commands, f.robot_radius_m, f.epsilon_m)
        watch = daemon.core.model_watch
    return PushResult(**{**result.__dict__, "vehicle": vehicle.name,
                         "model_watch_latched": None if watch is None else watch.latched})


def fly_without_companion(case: PushCase, vehicle: FlightVehicle, push_s: float = PUSH_S,
                          robot_radius_m: float = 0.25, epsilon_m: float = 0.05) -> PushResult:
    """The same pilot straight to `vehicle`, no daemon: the sanity check that the obstacle is in the way."""
    pilot = asyncio.run(pilot_push(vehicle.direct_url, case, push_s))
    time.sleep(0.3)
    result = judge(case, vehicle.trace(), pilot, [], robot_radius_m, epsilon_m)
    return PushResult(**{**result.__dict__, "vehicle": f"{vehicle.name}, no companion"})


def sim_vehicle(tmp_path: Path, profile_name: str = "px4_sih", seed: int = 0, **dynamics):
    """A started simulated vehicle on the ground at the origin with the named dynamics profile (`dynamics`:
    DynamicsConfig fields that replace the profile's), logging its ground truth under tmp_path. px4_sih also
    reports its state with PX4 SITL's estimate error (px4_telemetry.PX4_SIH_ESTIMATE_ERROR); the ideal vehicle
    reports the truth."""
    from .dynamics import profile
    from .px4_telemetry import PX4_SIH_ESTIMATE_ERROR, EstimateError
    from .vehicle import SimVehicle, VehicleConfig

    e = PX4_SIH_ESTIMATE_ERROR if profile_name == "px4_sih" else EstimateError()
    vehicle = SimVehicle(VehicleConfig(mavlink_url="udpin:127.0.0.1:0", log_path=str(tmp_path / "truth.csv"),
                                       dynamics=profile(profile_name, seed=seed, **dynamics), pos_noise_m=e.position_m,
                                       vel_noise_mps=e.velocity_mps, pos_noise_correlation_s=e.position_correlation_s,
                                       vel_noise_correlation_s=e.velocity_correlation_s,
                                       sensor_seed=seed))
    return vehicle.start()
