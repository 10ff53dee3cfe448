"""The `safer-splat` command line."""

from __future__ import annotations

import argparse
import sys


def _sizes(text: str) -> list[int]:
    try:
        sizes = [int(s) for s in text.split(",") if s.strip()]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from exc
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"sizes must be positive integers, got {text!r}")
    return sizes


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="safer-splat", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    bench = sub.add_parser("bench", help="benchmarks that print their figures")
    bench_sub = bench.add_subparsers(dest="bench", required=True)
    bf = bench_sub.add_parser("filter", help="filter step time vs map size, pruned vs full")
    bf.add_argument("--gaussians", type=_sizes, default=[15000, 100000, 300000, 1000000],
                    help="comma-separated map sizes (default 15000,100000,300000,1000000)")
    bf.add_argument("--full-steps", type=int, default=20,
                    help="trajectory states replayed through the full variant per size (default 20)")
    bf.add_argument("--alpha", type=float, default=None, help="CBF gain alpha, 1/s (default: FilterConfig's)")
    bf.add_argument("--beta", type=float, default=None, help="CBF gain beta, 1/s (default: FilterConfig's)")
    bf.add_argument("--frontier", action="store_true",
                    help="add the frontier of observed space around the flight, as unseen_space block does")
    bf.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    bd = bench_sub.add_parser("daemon", help="setpoint latency added by the daemon vs a plain relay, under load")
    bd.add_argument("--seconds", type=float, default=10.0, help="measured seconds per path (default 10)")
    bd.add_argument("--other-rate", type=float, default=1000.0,
                    help="other traffic the daemon relays, msg/s, half each way (default 1000)")
    bd.add_argument("--rounds", type=int, default=5,
                    help="alternating daemon / plain-relay segments per path (default 5)")
    bd.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    bm = bench_sub.add_parser("mapping", help="seeding time, refinement it/s, snapshot latency")
    bm.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    bp = bench_sub.add_parser("pipeline", help="filter step and safety-tick jitter with online mapping vs mapping off")
    bp.add_argument("--seconds", type=float, default=20.0,
                    help="measured seconds of flight per configuration (default 20)")
    bp.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    bp.add_argument("--modes", default="online,online_unseen_ignored,prior_ply,prior_scene",
                    help="comma-separated configurations to fly, of online, prior_ply (needs online), prior_scene, "
                         "(default all four), online_unseen_ignored (online with unseen_space ignore)")
    cc = sub.add_parser("check-config", help="validate a daemon config file and print what it configures")
    cc.add_argument("file", help="the YAML config file (see config/default.yaml)")
    dm = sub.add_parser("demo", help="the whole loopback on a built-in scene with an adversarial MAVSDK pilot")
    dm.add_argument("--scene", default="room", help="built-in scene (room, wall, pillars, gate, poles)")
    dm.add_argument("--duration", type=float, default=120.0, help="longest flight, s (default 120)")
    dm.add_argument("--seed", type=int, default=0, help="seed of the simulator's noise")
    dm.add_argument("--out", default="demo_out", help="folder for demo.png, report.json, truth.csv")
    dm.add_argument("--quiet", action="store_true", help="print only the report")
    dm.add_argument("--prior-map", action="store_true",
                    help="load the scene's synthetic splat map at start instead of mapping online from the sensors")
    st = sub.add_parser("status", help="print the counters a running daemon wrote to telemetry.status_path")
    st.add_argument("file", help="the status JSON file (config telemetry.status_path)")
    mp = sub.add_parser("map", help="offline map from a recording in TUM RGB-D layout, written as a 3DGS PLY")
    mp.add_argument("--input", required=True, help="recording folder (rgb.txt, depth.txt, groundtruth.txt)")
    mp.add_argument("--output", required=True, help="PLY file to write")
    mp.add_argument("--iterations", type=int, default=30, help="refinement iterations per keyframe (default 30)")
    mp.add_argument("--final-iterations", type=int, default=200, help="refinement after the last keyframe (default 200)")
    mp.add_argument("--intrinsics", default=None,
                    help="fx,fy,cx,cy,width,height for a recording without intrinsics.yaml")
    mp.add_argument("--quiet", action="store_true", help="no progress line")
    rd = sub.add_parser("render", help="render a PLY map from a pose to a PNG")
    rd.add_argument("ply", help="the map (3DGS PLY)")
    rd.add_argument("--pose", required=True, help="x,y,z[,yaw_deg] (NED m) or x,y,z,qw,qx,qy,qz (body attitude)")
    rd.add_argument("--out", required=True, help="PNG to write")
    rd.add_argument("--depth-out", default=None, help="also write the expected depth (16-bit PNG, value/5000 = m)")
    rd.add_argument("--width", type=int, default=640)
    rd.add_argument("--height", type=int, default=480)
    rd.add_argument("--hfov", type=float, default=90.0, help="horizontal field of view, deg (default 90)")
    rn = sub.add_parser("run", help="run the companion daemon")
    rn.add_argument("--config", required=True, help="the YAML config file (see config/default.yaml)")
    ex = sub.add_parser("experiment", help="the paper's experiments, reproduced on synthetic scenes")
    ex_sub = ex.add_subparsers(dest="experiment", required=True)
    ep = ex_sub.add_parser("paper", help="the simulation study of Section VI (Fig. 3): table, figure, results")
    ep.add_argument("--scenes", default=None, help="comma-separated scenes (default: stonehenge,statues,"
                    "flightroom,adirondacks,flightroom_lowres)")
    ep.add_argument("--trajectories", type=int, default=None, help="per scene (default 100; 3 with --quick)")
    ep.add_argument("--steps", type=int, default=None, help="steps of 0.05 s per trajectory (default 300)")
    ep.add_argument("--full-states", type=int, default=None,
                    help="safer_splat states per scene replayed through `full` (default 200; 12 with --quick)")
    ep.add_argument("--out", default="paper_out", help="folder for table.md, fig3.png, results.json")
    ep.add_argument("--quick", action="store_true", help="the test suite's size: small scenes, few trajectories")
    ep.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def _print_status(path: str) -> int:
    """`safer-splat status FILE`: the daemon's last counters, per link; exit 2 if unreadable."""
    import json
    import time

    try:
        snap = json.loads(open(path, encoding="utf-8").read())
        links = snap["links"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        print(f"safer-splat: {path}: not a daemon status file ({exc})", file=sys.stderr)
        return 2
    age = time.time() - float(snap.get("time_unix_s", 0.0))
    print(f"state {snap.get('state', '?')}, written {age:.0f} s ago")
    keys = ["rx_msgs", "tx_msgs", "crc_errors", "parse_errors", "seq_gaps", "drops", "rx_drops"]
    print(f"{'link':<12}" + "".join(f"{k:>13}" for k in keys))
    for name, c in links.items():
        print(f"{name:<12}" + "".join(f"{c.get(k, 0):>13}" for k in keys))
    for name, c in snap.get("signing", {}).items():
        print(f"signing {name}: " + ", ".join(f"{k}={v}" for k, v in c.items()))
    print("relay: " + ", ".join(f"{k}={v}" for k, v in snap.get("relay", {}).items()))
    print("daemon: " + ", ".join(f"{k}={v}" for k, v in snap.get("daemon", {}).items()))
    return 0


def _run_daemon(path: str) -> int:
    """`safer-splat run`: exit 2 on a bad config or map, 0 after a clean stop (SIGTERM / SIGINT)."""
    import asyncio
    import signal

    from companion.config import ConfigError, load_config
    from companion.daemon import Daemon
    from companion.service.logging_setup import configure_logging
    from companion.perception.map_source import load_map

    try:
        cfg = load_config(path)
    except ConfigError as exc:
        print(f"safer-splat: {exc}", file=sys.stderr)
        return 2
    configure_logging(cfg.logging.level)
    m = cfg.map
    try:
        start_map = load_map(m.source, m.scene, m.ply_path, m.confidence_scale)
    except (ValueError, OSError) as exc:
        print(f"safer-splat: map: {exc}", file=sys.stderr)
        return 2

    try:
        daemon = Daemon(cfg, start_map)
    except (ValueError, OSError) as exc:
        print(f"safer-splat: {exc}", file=sys.stderr)
        return 2

    async def main_async() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        await daemon.run(stop)

    asyncio.run(main_async())
    return 0


def _map_commands(args) -> int:
    """`map` and `render`; bad input (unreadable recording, corrupt PLY, bad pose) exits 2."""
    from mapping.camera import Intrinsics
    from mapping.ply import PlyError
    from mapping.tum import RecordingError

    from companion.perception.offline_map import map_recording, render_map

    try:
        if args.command == "render":
            render_map(args.ply, args.pose, args.out, args.width, args.height, args.hfov, args.depth_out)
            return 0
        k = None
        if args.intrinsics:
            try:
                fx, fy, cx, cy, w, h = (float(v) for v in args.intrinsics.split(","))
            except ValueError:
                raise ValueError(f"--intrinsics {args.intrinsics!r}: expected fx,fy,cx,cy,width,height") from None
            k = Intrinsics(fx, fy, cx, cy, int(w), int(h))
        map_recording(args.input, args.output, max(0, args.iterations), max(0, args.final_iterations), k, args.quiet)
        return 0
    except (RecordingError, PlyError, ValueError, OSError) as exc:
        print(f"safer-splat: {exc}", file=sys.stderr)
        return 2


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "bench" and args.bench == "filter":
        from filter import FilterConfig

        from companion.bench_filter import run

        gains = {k: getattr(args, k) for k in ("alpha", "beta") if getattr(args, k) is not None}
        try:
            config = FilterConfig(**gains)
        except ValueError as exc:
            print(f"safer-splat: {exc}", file=sys.stderr)
            return 2
        run(args.gaussians, max(1, args.full_steps), config, args.json, frontier=args.frontier)
        return 0
    if args.command == "bench" and args.bench == "daemon":
        if not (args.seconds > 0 and args.other_rate >= 0 and args.rounds >= 1):
            print("safer-splat: --seconds must be > 0, --other-rate >= 0, --rounds >= 1", file=sys.stderr)
            return 2
        from companion.bench_daemon import run as run_bench_daemon

        run_bench_daemon(args.seconds, args.other_rate, args.rounds, args.json)
        return 0
    if args.command == "bench" and args.bench == "mapping":
        from companion.bench_mapping import run as run_bench_mapping

        run_bench_mapping(args.json)
        return 0
    if args.command == "bench" and args.bench == "pipeline":
        if not args.seconds > 0:
            print("safer-splat: --seconds must be > 0", file=sys.stderr)
            return 2
        from companion.bench_pipeline import MODES
        from companion.bench_pipeline import run as run_bench_pipeline

        modes = [m.strip() for m in args.modes.split(",") if m.strip()]
        unknown = sorted(set(modes) - set(MODES))
        if unknown or not modes or ("prior_ply" in modes and "online" not in modes):
            print(f"safer-splat: --modes {args.modes!r}: must name some of {', '.join(MODES)} "
                  "(prior_ply only with online)", file=sys.stderr)
            return 2
        run_bench_pipeline(args.seconds, args.json, modes=modes)
        return 0
    if args.command == "check-config":
        from companion.config import ConfigError, load_config

        try:
            daemon_config = load_config(args.file)
        except ConfigError as exc:
            print(f"safer-splat: {exc}", file=sys.stderr)
            return 2
        print(f"ok: {args.file}")
        for line in daemon_config.summary():
            print(f"  {line}")
        return 0
    if args.command == "run":
        return _run_daemon(args.config)
    if args.command == "status":
        return _print_status(args.file)
    if args.command in ("map", "render"):
        return _map_commands(args)
    if args.command == "experiment" and args.experiment == "paper":
        from sitl_tests.paper_experiment import main as run_paper_experiment

        return run_paper_experiment(args.scenes, args.trajectories, args.steps, args.full_states, args.out,
                                    args.quick, args.quiet)
    if args.command == "demo":
        from companion.demo import run_demo

        report = run_demo(args.scene, args.duration, args.seed, args.out, args.quiet, args.prior_map)
        return 0 if report["collision_ticks"] == 0 else 1
    return 2


if __name__ == "__main__":
    sys.exit(main())
