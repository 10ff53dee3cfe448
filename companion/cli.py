"""The `safer-splat` command line: the daemon's commands, and those a plugin adds.

A package adds commands by declaring, under the entry-point group `safer_splat.commands`, a function
`register(subparsers)` that adds its parsers with `set_defaults(handler=f)`; `f(args)` returns the exit
code. The loopback tools (demo, benchmarks, the paper study: `loopback.commands`) come this way, so this
package never imports them.
"""

from __future__ import annotations

import argparse
import sys
from importlib.metadata import entry_points

COMMANDS_GROUP = "safer_splat.commands"


def command_plugins() -> list:
    """The `register` functions declared under COMMANDS_GROUP; one whose package cannot be imported here
    (the loopback tools on a drone without them) is left out with a line on stderr."""
    found = []
    for ep in entry_points(group=COMMANDS_GROUP):
        try:
            found.append(ep.load())
        except ImportError as exc:
            print(f"safer-splat: commands of {ep.value} unavailable: {exc}", file=sys.stderr)
    return found


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="safer-splat",
                                     description="The SAFER-Splat companion daemon and its tools.")
    sub = parser.add_subparsers(dest="command", required=True)
    cc = sub.add_parser("check-config", help="validate a daemon config file and print what it configures")
    cc.add_argument("file", help="the YAML config file (see config/default.yaml)")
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
    idf = sub.add_parser("identify", help="fit the vehicle's actuation model and error sizes to a flight log; "
                                          "print the config block")
    idf.add_argument("log", nargs="?", help="the daemon's tlog (telemetry.tlog_path) or a PX4 ULog (.ulg)")
    idf.add_argument("--px4-logger-topics", action="store_true",
                     help="print the etc/logging/logger_topics.txt that has PX4 log what identify reads at full rate "
                          "(it replaces PX4's default topic set while it is on the SD card), and exit")
    idf.add_argument("--component-id", type=int, default=191,
                     help="the daemon's MAVLink component id in a tlog (companion.component_id, default 191)")
    rn = sub.add_parser("run", help="run the companion daemon")
    rn.add_argument("--config", required=True, help="the YAML config file (see config/default.yaml)")
    for register in command_plugins():
        register(sub)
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
    from companion.perception.map_source import load_map
    from companion.service.logging_setup import configure_logging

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


def _identify(path: str, component_id: int) -> int:
    """`safer-splat identify`: 0 with a block to use, 1 when the model does not explain the flight or only the
    estimate's part could be fitted, 2 when the log cannot be read or holds too little for either."""
    from companion.identify.fit import FitError, fit_actuation, fit_estimate
    from companion.identify.flight_log import FlightLogError, read_flight_log
    from companion.identify.report import config_block, quality_lines

    try:
        log = read_flight_log(path, component_id)
        est = fit_estimate(log)
    except (FlightLogError, FitError) as exc:
        print(f"safer-splat: {exc}", file=sys.stderr)
        return 2
    try:
        act = fit_actuation(log)
    except FitError as exc:
        print(f"safer-splat: {exc}", file=sys.stderr)
        if est is None:
            return 2
        act = None
    lines = quality_lines(act, est)
    print(config_block(log.source, act, est))
    print()
    for line in lines:
        print(line)
    return 1 if act is None or any(line.startswith("WARNING") for line in lines) else 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "handler", None) is not None:  # a command a plugin added
        return args.handler(args)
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
    if args.command == "identify":
        if args.px4_logger_topics:
            from companion.identify.flight_log import px4_logger_topics

            print(px4_logger_topics(), end="")
            return 0
        if args.log is None:
            print("safer-splat: identify needs a LOG (or --px4-logger-topics)", file=sys.stderr)
            return 2
        return _identify(args.log, args.component_id)
    if args.command in ("map", "render"):
        return _map_commands(args)
    return 2


if __name__ == "__main__":
    sys.exit(main())
