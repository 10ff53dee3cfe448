"""`safer-splat demo`: the whole loopback on a built-in scene with an adversarial MAVSDK pilot.

The simulated PX4 vehicle (sitl_tests.vehicle) hovers at the scene's spawn point. By default the
daemon starts with NO map: the simulator's sensor server renders RGB + ToF depth at the vehicle's
true pose and streams them to the daemon, whose mapping worker builds the splat map online
(sitl_tests.online_loopback). A MAVSDK pilot on the daemon's ground-station port (the real library,
as a teleop app would use it) first turns on the spot to look around, then, for each obstacle in
turn, faces it (the filter cannot know a surface before the sensors have seen it) and flies
acceleration setpoints straight at it and keeps pushing, then returns. `--prior-map` runs the same
flight with the scene's synthetic splat map loaded at start instead. The report is judged on the
simulator's ground truth (clearance of the vehicle sphere to the true scene), not on the map.
"""

from __future__ import annotations

import asyncio
import json
import math
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.config import config_from_dict
from companion.control.core import Command
from companion.daemon import Daemon
from companion.perception.map_source import load_map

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
FACE_S = 2.0  # turning to face the next obstacle, so the sensors see it before the push
LOOK_AROUND_S = 12.0  # one slow turn on the spot at the start
APPROACH_MPS = 0.6  # online map: fly slowly to within APPROACH_M of the aim first (the ToF reaches 4 m) ...
APPROACH_M = 2.5
APPROACH_S = 8.0
LOOK_S = 3.0  # ... and hover there while the worker maps what the sensors see, then push
MAX_ELEVATION_DEG = 35.0  # online map: legs steeper than this aim where the forward sensors never look
PILOT_ACCEL_MPS2 = 4.0


@dataclass
class Sample:
    t_s: float
    state: str
    status: str
    u: np.ndarray | None
    u_des: np.ndarray | None
    h_min: float



@contextmanager
def _prior_map_loopback(out: Path, scene: str, seed: int, record):
    """The vehicle and the daemon with the scene's synthetic splat map loaded at start (no sensors)."""
    from sitl_tests.dynamics import profile
    from sitl_tests.online_loopback import LOOPBACK_PROFILE, free_udp_port
    from sitl_tests.scenes import load_scene
    from sitl_tests.vehicle import SimVehicle, VehicleConfig

    spawn = tuple(float(x) for x in load_scene(scene).spawn_ned)
    vehicle = SimVehicle(VehicleConfig(
        mavlink_url="udpin:127.0.0.1:0", log_path=str(out / "truth.csv"), scene_name=scene,
        initial_position_ned_m=spawn, start_armed=True, disarm_preflight_s=0.0,
        dynamics=profile(LOOPBACK_PROFILE, process_noise_mps_sqrt_s=0.05, seed=seed), sensor_seed=seed,
        pos_noise_m=0.005, vel_noise_mps=0.01,
    )).start()
    gcs_port = free_udp_port()
    cfg = config_from_dict({
        "vehicle": {"url": f"udpout:127.0.0.1:{vehicle.port}"},
        "ground_stations": [{"name": "pilot", "url": f"udpin:127.0.0.1:{gcs_port}"}],
        "map": {"source": "scene", "scene": scene},
        "logging": {"level": "warning"},
    })
    daemon = Daemon(cfg, load_map("scene", scene=scene), recorder=record)
    loop = asyncio.new_event_loop()
    stop = asyncio.Event()
    thread = threading.Thread(target=lambda: loop.run_until_complete(daemon.run(stop)), daemon=True)
    thread.start()
    try:
        while not daemon.links_up:
            time.sleep(0.01)
        yield vehicle, daemon, gcs_port
    finally:
        loop.call_soon_threadsafe(stop.set)
        thread.join(10)
        vehicle.stop()


def run_demo(scene: str = "room", duration_s: float = 90.0, seed: int = 0, out_dir: str = "demo_out",
             quiet: bool = False, prior_map: bool = False) -> dict:
    from sitl_tests.online_loopback import online_loopback
    from sitl_tests.scenes import load_scene

    from companion.service.logging_setup import configure_logging

    configure_logging("warning")  # the demo speaks in its own lines; warnings (refusals) still show
    say = (lambda *a: None) if quiet else (lambda *a: print("demo:", *a, flush=True))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("map.ply", "map_render.png"):
        (out / stale).unlink(missing_ok=True)
    scene_obj = load_scene(scene)
    spawn = tuple(float(x) for x in scene_obj.spawn_ned)
    samples: list[Sample] = []
    map_sizes: list[tuple[float, int]] = []
    t0 = time.monotonic()

    def record(cmd: Command) -> None:
        r = cmd.result
        samples.append(Sample(time.monotonic() - t0, cmd.state.value, r.status if r else cmd.state.value,
                              None if cmd.u_ned is None else np.array(cmd.u_ned),
                              None if cmd.u_des_ned is None else np.array(cmd.u_des_ned),
                              r.h_min if r else float("nan")))

    if prior_map:
        say(f"scene {scene!r}, spawn {spawn}; vehicle and daemon with the scene's splat map loaded at start")
        harness = _prior_map_loopback(out, scene, seed, record)
    else:
        say(f"scene {scene!r}, spawn {spawn}; vehicle, simulated RGB + ToF sensors, and the daemon with NO map: "
            "its mapping worker builds the map online")
        harness = online_loopback(out, scene, seed=seed, recorder=record, spawn=spawn)
    with harness as parts:
        vehicle, daemon, gcs_port = parts[:3]

        def sample_map() -> int:
            n = daemon.safety_filter.map_size
            map_sizes.append((time.monotonic() - t0, n))
            return n

        asyncio.run(_pilot(gcs_port, TARGETS.get(scene, TARGETS["room"]), spawn, duration_s, say, sample_map,
                           look_around=not prior_map))
        mapping = _mapping_figures(daemon, t0) if not prior_map else None
    report = _report(out, scene, daemon, samples, map_sizes, mapping)
    say("report:")
    print(format_report(report), flush=True)
    _plot(out, scene_obj, _map_means(out, scene, prior_map), samples, map_sizes, report)
    if (out / "map.ply").exists():
        _render_map(out, spawn)
    (out / "report.json").write_text(json.dumps(report, indent=2))
    written = [p.name for p in (out / "demo.png", out / "map_render.png", out / "map.ply", out / "report.json",
                                out / "truth.csv") if p.exists()]
    print(f"wrote {', '.join(str(out / w) for w in written)}", flush=True)
    return report


def _mapping_figures(daemon: Daemon, t0: float) -> dict:
    """Online mapping: keyframes, snapshots, first map, and surface-seen -> filter latency: per keyframe,
    its capture to the moment the filter held a map with it; and the age of each swapped-in snapshot's
    newest keyframe (refinement-only snapshots included), in the vehicle clock."""
    p = daemon.perception
    c = p.counters()
    lat = []
    for applied_mono, map_time_s, _ in p.online.applied:
        vt = p.timesync.vehicle_time_s(applied_mono)
        if vt is not None and map_time_s > 0:
            lat.append(vt - map_time_s)
    first = p.online.applied[0][0] - t0 if p.online.applied else None
    total = p.keyframe_stages(t0)["total"]
    return {"keyframes_seen": c["intake"]["selected"], "keyframes_mapped": c["mapping"]["keyframes_mapped"],
            "keyframes_dropped": c["mapping"]["dropped"], "snapshots_applied": c["mapping"]["snapshots_applied"],
            "first_map_after_s": None if first is None else round(first, 2),
            "keyframe_to_filter_p50_s": round(float(np.median(lat)), 3) if lat else None,
            "keyframe_to_filter_max_s": round(float(np.max(lat)), 3) if lat else None,
            "keyframe_captured_to_filter_p50_s": round(float(np.median(total)), 3) if total else None,
            "keyframe_captured_to_filter_max_s": round(float(np.max(total)), 3) if total else None,
            "worker_restarts": c["mapping"]["restarts"]}


async def _pilot(port: int, targets, spawn, duration_s: float, say, sample_map, look_around: bool) -> None:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.offboard import AccelerationNed, OffboardAsync, VelocityNedYaw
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

        def time_left() -> bool:
            return time.monotonic() - t_start < duration_s

        async def turn(yaw_deg_at, seconds: float) -> None:
            """Hold position (zero velocity) while yawing along yaw_deg_at(fraction of the time)."""
            t_turn = time.monotonic()
            while (f := (time.monotonic() - t_turn) / seconds) < 1.0 and time_left():
                await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, float(yaw_deg_at(f))))
                sample_map()
                await asyncio.sleep(0.05)

        async def fly(aim, seconds: float, push: bool, speed_mps: float = 1.5, stop_at_m: float = 0.2) -> None:
            aim = np.asarray(aim, float)
            t_leg = time.monotonic()
            while time.monotonic() - t_leg < seconds and time_left():
                pv = await tele.position_velocity_ned()
                p = np.array([pv.position.north_m, pv.position.east_m, pv.position.down_m])
                v = np.array([pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s])
                to_aim = aim - p
                dist = float(np.linalg.norm(to_aim))
                if push:  # adversarial: full speed at the obstacle, whatever the distance
                    v_goal = PUSH_SPEED_MPS * to_aim / max(dist, 1e-6)
                else:
                    if dist < stop_at_m:
                        return
                    v_goal = to_aim * min(speed_mps, dist) / max(dist, 1e-6)
                a = 3.0 * (v_goal - v)
                n = float(np.linalg.norm(a))
                if n > PILOT_ACCEL_MPS2:
                    a *= PILOT_ACCEL_MPS2 / n
                await off.set_acceleration_ned(AccelerationNed(*map(float, a)))
                sample_map()
                await asyncio.sleep(0.05)

        async def heading_deg() -> float:
            """The vehicle's yaw; MAVSDK's first attitude can be NaN (no ATTITUDE decoded yet), and a NaN
            yaw target is "no yaw setpoint" to PX4: wait for a real one."""
            for _ in range(100):
                yaw = float((await tele.attitude_euler()).yaw_deg)
                if math.isfinite(yaw):
                    return yaw
                await asyncio.sleep(0.05)
            return 0.0

        if look_around:
            say(f"looking around: one turn on the spot in {LOOK_AROUND_S:.0f} s (map: {sample_map()} Gaussians)")
            start = await heading_deg()
            await turn(lambda f: start + 360.0 * f, LOOK_AROUND_S)
            say(f"map after the turn: {sample_map()} Gaussians")
        for i, aim in enumerate(targets, 1):
            if not time_left():
                break
            pv = await tele.position_velocity_ned()
            d = np.asarray(aim, float) - np.array([pv.position.north_m, pv.position.east_m, pv.position.down_m])
            if look_around:
                elevation = math.degrees(math.atan2(abs(d[2]), math.hypot(d[0], d[1])))
                if elevation > MAX_ELEVATION_DEG:
                    say(f"leg {i}/{len(targets)}: skipped: {tuple(aim)} is {elevation:.0f} deg up/down, where the "
                        "forward sensors never look (the map cannot hold what was never seen)")
                    continue
                bearing = math.degrees(math.atan2(d[1], d[0]))
                now = await heading_deg()
                delta = (bearing - now + 180.0) % 360.0 - 180.0
                await turn(lambda f: now + delta * min(1.0, 2.0 * f), FACE_S)
                say(f"leg {i}/{len(targets)}: approaching {tuple(aim)} at {APPROACH_MPS} m/s and looking")
                await fly(aim, APPROACH_S, push=False, speed_mps=APPROACH_MPS, stop_at_m=APPROACH_M)
                await turn(lambda f: now + delta, LOOK_S)
            say(f"leg {i}/{len(targets)}: pushing at {tuple(aim)} for {PUSH_S:.0f} s (map: {sample_map()} Gaussians)")
            await fly(aim, PUSH_S, push=True)
            await fly(spawn, RETURN_S, push=False)
        await off.stop()
        say("pilot done; offboard stopped")


def _report(out: Path, scene: str, daemon: Daemon, samples: list[Sample], map_sizes, mapping: dict | None) -> dict:
    from sitl_tests.ground_truth import read_log

    log = read_log(out / "truth.csv")
    clearance = log["clearance_m"]
    filtered = [s for s in samples if s.u_des is not None]
    # Changed by the filter or by the speed governor (whose changes leave the filter's status alone).
    modified = [s for s in filtered if s.status != "unchanged" or not np.array_equal(s.u, s.u_des)]
    du = [float(np.linalg.norm(s.u - s.u_des)) for s in filtered]
    c = daemon.counters
    return {
        "scene": scene,
        "map": "online, from empty" if mapping is not None else "the scene's splat map, loaded at start",
        "map_ellipsoids": daemon.safety_filter.map_size,
        "map_size_over_time": [(round(t, 1), n) for t, n in map_sizes[:: max(1, len(map_sizes) // 40)]],
        "mapping": mapping,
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
        "speed_governor_ticks": daemon.core.speed_limited,
        "unseen_space": daemon.counters_snapshot()["unseen_space"],
        "filter": {k: v for k, v in vars(daemon.cfg.filter).items() if v is not None},
    }


def format_report(r: dict) -> str:
    verdict = "NO COLLISION" if r["collision_ticks"] == 0 else f"{r['collision_ticks']} COLLISION TICKS"
    lines = [
        f"  scene {r['scene']}, map {r['map']} ({r['map_ellipsoids']} splats at the end), {r['flight_s']} s flown: "
        f"{verdict}",
        f"  minimum ground-truth clearance: {r['min_ground_truth_clearance_m']:.3f} m (vehicle sphere to scene)",
        f"  pilot setpoints: {r['setpoints_from_pilot']}, filter steps (setpoints + safety ticks): {r['filter_steps']}",
        f"  passed unchanged: {100 * r['share_passed_unchanged']:.1f} %, interventions: {r['interventions']}, "
        f"largest |u - u_des|: {r['max_intervention_mps2']:.2f} m/s^2",
        f"  statuses: {r['statuses']}",
    ]
    u = r.get("unseen_space")
    if u:
        lines.append(f"  unseen space: {u['mode']}, " + (
            "no record (no depth sensor, no saved one): not guarded" if u["record_voxels"] is None else
            f"{u['record_voxels']} observed voxels, {u['frontier_discs']} frontier discs in the filter's map, "
            f"vehicle {u['state']} at the end"))
    m = r.get("mapping")
    if m:
        lines.append(f"  online map: first map {m['first_map_after_s']} s after start; {m['keyframes_mapped']} of "
                     f"{m['keyframes_seen']} keyframes mapped ({m['keyframes_dropped']} dropped as the worker fell "
                     f"behind), {m['snapshots_applied']} snapshots; keyframe captured -> filter holds it: p50 "
                     f"{m['keyframe_captured_to_filter_p50_s']} s, max {m['keyframe_captured_to_filter_max_s']} s "
                     f"(newest keyframe's age at each swap: p50 {m['keyframe_to_filter_p50_s']} s, "
                     f"max {m['keyframe_to_filter_max_s']} s)")
    return "\n".join(lines)


def _map_means(out: Path, scene: str, prior_map: bool) -> np.ndarray:
    """Splat centres to draw: the map the worker saved at shutdown, or the prior map."""
    from mapping.ply import read_ply

    if not prior_map and (out / "map.ply").exists():
        return read_ply(out / "map.ply").means
    return load_map("scene", scene=scene).means


def _render_map(out: Path, spawn) -> None:
    """A look at the final online map from the spawn point (map_render.png)."""
    from companion.perception.offline_map import render_map

    x, y, z = spawn
    render_map(str(out / "map.ply"), f"{x},{y},{z},45", str(out / "map_render.png"), 640, 480, 100.0)


def _plot(out: Path, scene_obj, map_means: np.ndarray, samples: list[Sample], map_sizes, report: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sitl_tests.ground_truth import read_log

    log = read_log(out / "truth.csv")
    fig = plt.figure(figsize=(13, 7))
    top = fig.add_subplot(1, 2, 1)
    m = map_means[(map_means[:, 2] < -0.1) & (map_means[:, 2] > -2.9)]  # walls and clutter, not floor/ceiling
    step = max(1, len(m) // 20000)
    top.scatter(m[::step, 1], m[::step, 0], s=0.3, c="0.6", label="map (splat centres, at the end)")
    free = out / "map.free.npz"
    if free.exists():  # observed free space (the worker's record), the slice the vehicle flew in
        from mapping.free_space import load as load_record

        c = load_record(str(free)).centres()
        z = np.median(log["z_m"])
        c = c[np.abs(c[:, 2] - z) < 0.06]
        top.scatter(c[:, 1], c[:, 0], s=6, c="#9ecae1", marker="s", linewidths=0, zorder=0,
                    label=f"observed free space at z {z:.1f} m")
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
    ax1 = fig.add_subplot(3, 2, 2)
    ax1.plot(t, np.where(np.isfinite(h), h, np.nan), lw=0.8)
    ax1.axhline(0.0, c="red", lw=0.8)
    ax1.set_ylabel("h_min (m^2)")
    ax1.set_title("barrier value of the closest evaluated splat")
    ax2 = fig.add_subplot(3, 2, 4, sharex=ax1)
    ax2.plot(t, du, lw=0.8, c="tab:orange")
    ax2.set_ylabel("|u - u_des| (m/s^2)")
    ax3 = fig.add_subplot(3, 2, 6, sharex=ax1)
    if map_sizes:
        ts, ns = zip(*map_sizes)
        ax3.step(ts, ns, where="post", c="tab:green")
    ax3.set_ylabel("map (Gaussians)")
    ax3.set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(out / "demo.png", dpi=110)
    plt.close(fig)
