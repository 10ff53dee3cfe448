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
    bf.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    cc = sub.add_parser("check-config", help="validate a daemon config file and print what it configures")
    cc.add_argument("file", help="the YAML config file (see config/default.yaml)")
    rn = sub.add_parser("run", help="run the companion daemon")
    rn.add_argument("--config", required=True, help="the YAML config file (see config/default.yaml)")
    return parser


def _run_daemon(path: str) -> int:
    """`safer-splat run`: exit 2 on a bad config or map, 0 after a clean stop (SIGTERM / SIGINT)."""
    import asyncio
    import signal

    from .config import ConfigError, load_config
    from .daemon import Daemon
    from .logging_setup import configure_logging
    from .map_source import load_map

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

    async def main_async() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        await Daemon(cfg, start_map).run(stop)

    asyncio.run(main_async())
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "bench" and args.bench == "filter":
        from filter import FilterConfig

        from .bench_filter import run

        gains = {k: getattr(args, k) for k in ("alpha", "beta") if getattr(args, k) is not None}
        try:
            config = FilterConfig(**gains)
        except ValueError as exc:
            print(f"safer-splat: {exc}", file=sys.stderr)
            return 2
        run(args.gaussians, max(1, args.full_steps), config, args.json)
        return 0
    if args.command == "check-config":
        from .config import ConfigError, load_config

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
    return 2


if __name__ == "__main__":
    sys.exit(main())
