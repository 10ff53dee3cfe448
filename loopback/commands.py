"""The loopback tools as `safer-splat` commands (entry point `safer_splat.commands`): `demo`, `bench`
(filter, daemon, mapping, pipeline) and `experiment paper`. Each module they run is imported only when its
command runs."""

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


def register(sub) -> None:
    """Add the loopback commands to the `safer-splat` subparsers `sub`."""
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
    bf.set_defaults(handler=_bench_filter)
    bd.set_defaults(handler=_bench_daemon)
    bm.set_defaults(handler=_bench_mapping)
    bp.set_defaults(handler=_bench_pipeline)
    dm = sub.add_parser("demo", help="the whole loopback on a built-in scene with an adversarial MAVSDK pilot")
    dm.add_argument("--scene", default="room", help="built-in scene (room, wall, pillars, gate, poles)")
    dm.add_argument("--duration", type=float, default=120.0, help="longest flight, s (default 120)")
    dm.add_argument("--seed", type=int, default=0, help="seed of the simulator's noise")
    dm.add_argument("--out", default="demo_out", help="folder for demo.png, report.json, truth.csv")
    dm.add_argument("--quiet", action="store_true", help="print only the report")
    dm.add_argument("--prior-map", action="store_true",
                    help="load the scene's synthetic splat map at start instead of mapping online from the sensors")
    dm.set_defaults(handler=_demo)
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
    ep.set_defaults(handler=_paper)


def _fail(text: str) -> int:
    print(f"safer-splat: {text}", file=sys.stderr)
    return 2


def _bench_filter(args) -> int:
    from filter import FilterConfig

    from loopback.bench_filter import run

    gains = {k: getattr(args, k) for k in ("alpha", "beta") if getattr(args, k) is not None}
    try:
        config = FilterConfig(**gains)
    except ValueError as exc:
        return _fail(str(exc))
    run(args.gaussians, max(1, args.full_steps), config, args.json, frontier=args.frontier)
    return 0


def _bench_daemon(args) -> int:
    if not (args.seconds > 0 and args.other_rate >= 0 and args.rounds >= 1):
        return _fail("--seconds must be > 0, --other-rate >= 0, --rounds >= 1")
    from loopback.bench_daemon import run

    run(args.seconds, args.other_rate, args.rounds, args.json)
    return 0


def _bench_mapping(args) -> int:
    from loopback.bench_mapping import run

    run(args.json)
    return 0


def _bench_pipeline(args) -> int:
    if not args.seconds > 0:
        return _fail("--seconds must be > 0")
    from loopback.bench_pipeline import MODES, run

    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    unknown = sorted(set(modes) - set(MODES))
    if unknown or not modes or ("prior_ply" in modes and "online" not in modes):
        return _fail(f"--modes {args.modes!r}: must name some of {', '.join(MODES)} (prior_ply only with online)")
    run(args.seconds, args.json, modes=modes)
    return 0


def _demo(args) -> int:
    from loopback.demo import run_demo

    report = run_demo(args.scene, args.duration, args.seed, args.out, args.quiet, args.prior_map)
    return 0 if report["collision_ticks"] == 0 else 1


def _paper(args) -> int:
    from loopback.paper_experiment import main

    return main(args.scenes, args.trajectories, args.steps, args.full_states, args.out, args.quick, args.quiet)
