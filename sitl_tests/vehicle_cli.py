"""Command line of the simulated vehicle: ``python -m sitl_tests.vehicle --mavlink URL ...``.

One option per ``VehicleConfig`` field that a person would set; ``--help`` lists them. Logs are
structlog JSON lines on stdout; SIGTERM and SIGINT stop the vehicle cleanly (the ground-truth log
is flushed and closed, exit status 0).
"""

from __future__ import annotations

import argparse
import math
import signal
import subprocess
import sys

import structlog

from sitl_tests.dynamics import PROFILES, DynamicsConfig, profile
from sitl_tests.vehicle import SimVehicle, VehicleConfig

def _triple(text: str) -> tuple[float, float, float]:
    parts = [float(x) for x in text.split(",")]
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"{text!r}: expected N,E,D")
    return tuple(parts)  # type: ignore[return-value]


def build_parser() -> argparse.ArgumentParser:
    d, dc = VehicleConfig(), DynamicsConfig()
    a = argparse.ArgumentParser(prog="python -m sitl_tests.vehicle",
                                description="A simulated PX4 multicopter on MAVLink 2 / UDP.")
    a.add_argument("--mavlink", default=d.mavlink_url, help="udpin:HOST:PORT or udpout:HOST:PORT")
    a.add_argument("--sysid", type=int, default=d.sysid, help="MAVLink system id (component is 1)")
    a.add_argument("--position", type=_triple, default=None, metavar="N,E,D",
                   help="initial position NED in m (D < 0 is in the air); default 0,0,0")
    a.add_argument("--yaw-deg", type=float, default=0.0, help="initial yaw in degrees")
    a.add_argument("--start-armed", action="store_true", help="start armed in hold (in the air)")
    a.add_argument("--profile", choices=sorted(PROFILES), default="ideal",
                   help="dynamics profile (sitl_tests.dynamics.PROFILES): ideal, or px4_sih fitted to PX4 SITL; "
                        "the options below override single values of it")
    a.add_argument("--physics-rate", type=float, default=None, help=f"fixed integration rate, Hz (>= 200; ideal: "
                                                                    f"{dc.physics_rate_hz:g})")
    a.add_argument("--accel-tau", type=float, default=None,
                   help=f"time constant of the commanded -> actual acceleration lag, s (ideal: {dc.accel_time_constant_s:g})")
    a.add_argument("--accel-limit", type=float, default=None,
                   help=f"bound on the commanded acceleration norm, m/s^2 (ideal: {dc.accel_limit_mps2:g})")
    a.add_argument("--vel-limit-xy", type=float, default=None,
                   help=f"horizontal speed limit, m/s (ideal: {dc.velocity_limit_xy_mps:g})")
    a.add_argument("--vel-limit-z", type=float, default=None,
                   help=f"vertical speed limit, m/s (ideal: {dc.velocity_limit_z_mps:g})")
    a.add_argument("--process-noise", type=float, default=None, help="velocity random walk, m/s/sqrt(s) (ideal: 0)")
    a.add_argument("--pos-noise", type=float, default=0.0, help="reported position noise sigma, m")
    a.add_argument("--vel-noise", type=float, default=0.0, help="reported velocity noise sigma, m/s")
    a.add_argument("--att-noise", type=float, default=0.0, help="reported attitude noise sigma, rad")
    a.add_argument("--seed", type=int, default=None, help="seed for process and sensor noise")
    a.add_argument("--latency", type=float, default=0.0, help="age of the state that telemetry reports, s")
    a.add_argument("--offboard-loss-timeout", type=float, default=d.offboard_loss_timeout_s,
                   help="COM_OF_LOSS_T: setpoint silence that triggers the hold failsafe, s")
    a.add_argument("--offboard-min-setpoints", type=int, default=d.offboard_min_setpoints,
                   help="setpoints needed within the loss timeout to enter OFFBOARD (1 = PX4)")
    a.add_argument("--disarm-preflight", type=float, default=d.disarm_preflight_s,
                   help="COM_DISARM_PRFLT, s (<= 0 disables)")
    a.add_argument("--odometry-body-velocity", action="store_true",
                   help="ODOMETRY velocity in body FRD (PX4 <= 1.13) instead of local NED")
    a.add_argument("--log", default=None, help="ground-truth CSV path")
    a.add_argument("--scene", default=None,
                   help="scene name or YAML path (sitl_tests.scenes.load_scene), used only for clearance "
                        "logging; a scene with a ground primitive makes a landed vehicle read "
                        "clearance = -radius (a collision), so start in the air")
    a.add_argument("--at-scene-spawn", action="store_true",
                   help="start at the scene's spawn point (needs --scene; overrides --position)")
    a.add_argument("--radius", type=float, default=d.vehicle_radius_m, help="vehicle radius, m")
    return a


def config_from_args(args: argparse.Namespace) -> VehicleConfig:
    overrides = {"physics_rate_hz": args.physics_rate, "accel_time_constant_s": args.accel_tau,
                 "accel_limit_mps2": args.accel_limit, "velocity_limit_xy_mps": args.vel_limit_xy,
                 "velocity_limit_z_mps": args.vel_limit_z, "process_noise_mps_sqrt_s": args.process_noise}
    dyn = profile(args.profile, seed=args.seed, **{k: v for k, v in overrides.items() if v is not None})
    scene, position = None, args.position
    if args.scene:
        from sitl_tests.scenes import load_scene  # lazy: only when a scene is asked for

        scene = load_scene(args.scene)
        if args.at_scene_spawn:
            position = tuple(float(c) for c in scene.spawn_ned)
    elif args.at_scene_spawn:
        raise SystemExit("--at-scene-spawn needs --scene")
    return VehicleConfig(
        mavlink_url=args.mavlink, sysid=args.sysid,
        initial_position_ned_m=position if position is not None else (0.0, 0.0, 0.0),
        initial_yaw_rad=math.radians(args.yaw_deg), start_armed=args.start_armed, dynamics=dyn,
        offboard_loss_timeout_s=args.offboard_loss_timeout,
        offboard_min_setpoints=args.offboard_min_setpoints, disarm_preflight_s=args.disarm_preflight,
        pos_noise_m=args.pos_noise, vel_noise_mps=args.vel_noise, att_noise_rad=args.att_noise,
        sensor_seed=None if args.seed is None else args.seed + 1, telemetry_latency_s=args.latency,
        odometry_body_velocity=args.odometry_body_velocity,
        log_path=args.log, scene=scene, scene_name=args.scene, vehicle_radius_m=args.radius,
    )


def spawn_vehicle_process(args: list[str], **popen_kwargs) -> subprocess.Popen:
    """Start ``python -m sitl_tests.vehicle ARGS`` with this interpreter; stop it with SIGTERM."""
    return subprocess.Popen([sys.executable, "-m", "sitl_tests.vehicle", *args], **popen_kwargs)


def main(argv: list[str] | None = None) -> int:
    structlog.configure(
        processors=[
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso"),
            structlog.processors.JSONRenderer(),
        ],
        logger_factory=structlog.PrintLoggerFactory(sys.stdout),
    )
    args = build_parser().parse_args(argv)
    vehicle = SimVehicle(config_from_args(args))

    def on_signal(signum, frame):
        vehicle.stop(timeout_s=0)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    vehicle.run()
    return 0

