"""`safer-splat demo`: the whole loopback on a built-in scene with an adversarial MAVSDK pilot.

The simulated PX4 vehicle (sitl_tests.vehicle) hovers at the scene's spawn point; the daemon runs
with the scene's synthetic splat map between it and a UDP ground-station port; a MAVSDK pilot on that
port (the real library, as a teleop app would use it) flies acceleration setpoints straight at one
obstacle after another and keeps pushing, then returns. The report is judged on the simulator's
ground truth (clearance of the vehicle sphere to the true scene), not on the map.
"""

from __future__ import annotations

import asyncio
import json
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .config import config_from_dict
from .control import Command
from .daemon import Daemon
from .map_source import load_map

#: Aim points per scene (NED m): the pilot flies at each one in turn at full intent.
TARGETS = {
    "room": [(0.8, -0.4, -1.5), (-0.8, 1.0, -1.5), (3.5, 0.0, -1.5), (0.0, 3.0, -1.5), (1.5, 1.2, -0.3),
             (2.0, -1.5, -2.6), (-2.0, 0.0, -3.5), (-2.0, 0.0, 0.5)],
    "wall": [(4.0, 0.0, -1.5), (4.0, 2.0, -1.5), (4.0, -2.0, -1.0)],
    "pillars": [(3.0, 0.0, -1.5), (3.0, 1.0, -1.5), (3.0, -1.0, -1.5)],
    "gate": [(4.0, 0.0, -1.5), (4.0, 1.5, -1.5), (4.0, 0.0, -0.3)],
    "poles": [(3.0, 0.0, -1.5), (3.0, 0.5, -1.5), (3.0, -0.5, -1.5)],
}
PUSH_SPEED_MPS = 2.5
PUSH_S = 4.0
RETURN_S = 6.0
PILOT_ACCEL_MPS2 = 4.0


@dataclass
class Sample:
    t_s: float
    state: str
    status: str
    u: np.ndarray | None
    u_des: np.ndarray | None
    h_min: float


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_demo(scene: str = "room", duration_s: float = 90.0, seed: int = 0, out_dir: str = "demo_out",
             quiet: bool = False) -> dict:
    from sitl_tests.dynamics import DynamicsConfig
    from sitl_tests.scenes import load_scene
    from sitl_tests.vehicle import SimVehicle, VehicleConfig

    from .logging_setup import configure_logging

    configure_logging("warning")  # the demo speaks in its own lines; warnings (refusals) still show
    say = (lambda *a: None) if quiet else (lambda *a: print("demo:", *a, flush=True))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scene_obj = load_scene(scene)
    spawn = tuple(float(x) for x in scene_obj.spawn_ned)
    say(f"scene {scene!r}, spawn {spawn}; starting the simulated vehicle")
    vehicle = SimVehicle(VehicleConfig(
        mavlink_url="udpin:127.0.0.1:0", log_path=str(out / "truth.csv"), scene_name=scene,
        initial_position_ned_m=spawn, start_armed=True, disarm_preflight_s=0.0,
        dynamics=DynamicsConfig(process_noise_mps_sqrt_s=0.05, seed=seed), sensor_seed=seed,
        pos_noise_m=0.005, vel_noise_mps=0.01,
    )).start()
    gcs_port = _free_udp_port()
    cfg = config_from_dict({
        "vehicle": {"url": f"udpout:127.0.0.1:{vehicle.port}"},
        "ground_stations": [{"name": "pilot", "url": f"udpin:127.0.0.1:{gcs_port}"}],
        "map": {"source": "scene", "scene": scene},
        "logging": {"level": "warning"},
    })
    say("building the scene's splat map and starting the daemon")
    emap = load_map("scene", scene=scene)
    samples: list[Sample] = []
    t0 = time.monotonic()

    def record(cmd: Command) -> None:
        r = cmd.result
        samples.append(Sample(time.monotonic() - t0, cmd.state.value, r.status if r else cmd.state.value,
                              None if cmd.u_ned is None else np.array(cmd.u_ned),
                              None if cmd.u_des_ned is None else np.array(cmd.u_des_ned),
                              r.h_min if r else float("nan")))

    daemon = Daemon(cfg, emap, recorder=record)
    loop = asyncio.new_event_loop()
    stop = asyncio.Event()
    thread = threading.Thread(target=lambda: loop.run_until_complete(daemon.run(stop)), daemon=True)
    thread.start()
    try:
        while not daemon.links_up:
            time.sleep(0.01)
        asyncio.run(_pilot(gcs_port, TARGETS.get(scene, TARGETS["room"]), spawn, duration_s, say))
    finally:
        loop.call_soon_threadsafe(stop.set)
        thread.join(10)
        vehicle.stop()
    report = _report(out, scene, emap, daemon, samples, cfg)
    say("report:")
    print(format_report(report), flush=True)
    _plot(out, scene_obj, emap, samples, report)
    (out / "report.json").write_text(json.dumps(report, indent=2))
    print(f"wrote {out / 'demo.png'}, {out / 'report.json'}, {out / 'truth.csv'}", flush=True)
    return report


async def _pilot(port: int, targets, spawn, duration_s: float, say) -> None:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.offboard import AccelerationNed, OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as drone:
        await drone.add_any_connection(f"udpout://127.0.0.1:{port}")
        system = await drone.first_autopilot(timeout_s=30.0)
        if system is None:
            raise RuntimeError("the pilot saw no autopilot through the daemon")
        tele, off = TelemetryAsync(system), OffboardAsync(system)
        say("MAVSDK pilot connected through the daemon; starting offboard")
        await off.set_acceleration_ned(AccelerationNed(0.0, 0.0, 0.0))
        await off.start()
        t_start = time.monotonic()

        async def fly(aim, seconds: float, push: bool) -> None:
            aim = np.asarray(aim, float)
            t_leg = time.monotonic()
            while time.monotonic() - t_leg < seconds and time.monotonic() - t_start < duration_s:
                pv = await tele.position_velocity_ned()
                p = np.array([pv.position.north_m, pv.position.east_m, pv.position.down_m])
                v = np.array([pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s])
                to_aim = aim - p
                dist = float(np.linalg.norm(to_aim))
                if push:  # adversarial: full speed at the obstacle, whatever the distance
                    v_goal = PUSH_SPEED_MPS * to_aim / max(dist, 1e-6)
                else:
                    if dist < 0.2:
                        return
                    v_goal = to_aim * min(1.5, dist) / max(dist, 1e-6)
                a = 3.0 * (v_goal - v)
                n = float(np.linalg.norm(a))
                if n > PILOT_ACCEL_MPS2:
                    a *= PILOT_ACCEL_MPS2 / n
                await off.set_acceleration_ned(AccelerationNed(*map(float, a)))
                await asyncio.sleep(0.05)

        for i, aim in enumerate(targets, 1):
            if time.monotonic() - t_start >= duration_s:
                break
            say(f"leg {i}/{len(targets)}: pushing at {tuple(aim)} for {PUSH_S:.0f} s")
            await fly(aim, PUSH_S, push=True)
            await fly(spawn, RETURN_S, push=False)
        await off.stop()
        say("pilot done; offboard stopped")


def _report(out: Path, scene: str, emap, daemon: Daemon, samples: list[Sample], cfg) -> dict:
    from sitl_tests.ground_truth import read_log

    log = read_log(out / "truth.csv")
    clearance = log["clearance_m"]
    filtered = [s for s in samples if s.u_des is not None]
    modified = [s for s in filtered if s.status != "unchanged"]
    du = [float(np.linalg.norm(s.u - s.u_des)) for s in filtered]
    c = daemon.counters
    return {
        "scene": scene,
        "map_ellipsoids": len(emap),
        "flight_s": round(float(log["t_s"][-1]), 1),
        "min_ground_truth_clearance_m": round(float(np.nanmin(clearance)), 4),
        "collision_ticks": int(np.sum(clearance < 0)),
        "physics_ticks": int(clearance.size),
        "setpoints_from_pilot": c.setpoints_filtered,
        "filter_steps": len(filtered),
        "share_passed_unchanged": round(1.0 - len(modified) / max(1, len(filtered)), 3),
        "interventions": len(modified),
        "max_intervention_mps2": round(max(du, default=0.0), 3),
        "statuses": {st: sum(s.status == st for s in filtered) for st in sorted({s.status for s in filtered})},
        "safety_transitions": c.transitions,
        "filter": {k: v for k, v in vars(cfg.filter).items() if v is not None},
    }


def format_report(r: dict) -> str:
    verdict = "NO COLLISION" if r["collision_ticks"] == 0 else f"{r['collision_ticks']} COLLISION TICKS"
    lines = [
        f"  scene {r['scene']} ({r['map_ellipsoids']} splats), {r['flight_s']} s flown: {verdict}",
        f"  minimum ground-truth clearance: {r['min_ground_truth_clearance_m']:.3f} m (vehicle sphere to scene)",
        f"  pilot setpoints: {r['setpoints_from_pilot']}, filter steps (setpoints + safety ticks): {r['filter_steps']}",
        f"  passed unchanged: {100 * r['share_passed_unchanged']:.1f} %, interventions: {r['interventions']}, "
        f"largest |u - u_des|: {r['max_intervention_mps2']:.2f} m/s^2",
        f"  statuses: {r['statuses']}",
    ]
    return "\n".join(lines)


def _plot(out: Path, scene_obj, emap, samples: list[Sample], report: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sitl_tests.ground_truth import read_log

    log = read_log(out / "truth.csv")
    fig = plt.figure(figsize=(12, 6))
    top = fig.add_subplot(1, 2, 1)
    m = emap.means[(emap.means[:, 2] < -0.1) & (emap.means[:, 2] > -2.9)]  # walls and clutter, not floor/ceiling
    step = max(1, len(m) // 20000)
    top.scatter(m[::step, 1], m[::step, 0], s=0.3, c="0.6", label="map (splat centres)")
    top.plot(log["y_m"], log["x_m"], lw=1.0, c="tab:blue", label="vehicle (ground truth)")
    hit = log["clearance_m"] < 0
    if hit.any():
        top.scatter(log["y_m"][hit], log["x_m"][hit], c="red", s=6, label="collision")
    top.set_xlabel("east (m)")
    top.set_ylabel("north (m)")
    top.set_aspect("equal")
    top.set_title(f"{report['scene']}: top view, min clearance {report['min_ground_truth_clearance_m']:.3f} m")
    top.legend(loc="upper right", fontsize=8)
    t = np.array([s.t_s for s in samples if s.u_des is not None])
    h = np.array([s.h_min for s in samples if s.u_des is not None])
    du = np.array([np.linalg.norm(s.u - s.u_des) for s in samples if s.u_des is not None])
    ax1 = fig.add_subplot(2, 2, 2)
    ax1.plot(t, np.where(np.isfinite(h), h, np.nan), lw=0.8)
    ax1.axhline(0.0, c="red", lw=0.8)
    ax1.set_ylabel("h_min (m^2)")
    ax1.set_title("barrier value of the closest evaluated splat")
    ax2 = fig.add_subplot(2, 2, 4)
    ax2.plot(t, du, lw=0.8, c="tab:orange")
    ax2.set_ylabel("|u - u_des| (m/s^2)")
    ax2.set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(out / "demo.png", dpi=110)
    plt.close(fig)
