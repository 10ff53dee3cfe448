"""The house is one-way: companion (the drone's package) never imports the loopback tools or the simulator,
and each of its rooms imports only the rooms its __init__ allows. Checked on the source, and by running the
daemon in a process where sitl_tests and loopback cannot be imported."""

from __future__ import annotations

import ast
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COMPANION = ROOT / "companion"

#: The rooms of companion/ and the rooms each may import (their __init__ docstrings say the same).
ROOMS = {"service": set(), "link": {"service"}, "control": {"service"}, "sensors": {"link", "service"},
         "perception": {"sensors", "service"}, "identify": {"control"}}


def imported_modules(path: Path) -> set[str]:
    """Absolute module names a source file imports, at any level (function bodies included)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path}: relative import (companion imports absolutely)"
            names.update([node.module] + [f"{node.module}.{a.name}" for a in node.names])
    return names


def test_companion_never_imports_the_loopback_or_the_simulator():
    offenders = {str(p.relative_to(ROOT)): sorted(m for m in imported_modules(p)
                                                  if m.split(".")[0] in ("sitl_tests", "loopback"))
                 for p in COMPANION.rglob("*.py")}
    assert {p: m for p, m in offenders.items() if m} == {}
    assert set(ROOMS) == {p.name for p in COMPANION.iterdir() if (p / "__init__.py").exists()}


def test_each_room_imports_only_the_rooms_it_may():
    breaches = []
    for room, allowed in ROOMS.items():
        for path in (COMPANION / room).rglob("*.py"):
            for module in imported_modules(path):
                parts = module.split(".")
                if parts[0] == "companion" and len(parts) > 1 and parts[1] != room:
                    if parts[1] not in allowed:
                        breaches.append(f"{path.relative_to(ROOT)} imports {module}")
    assert breaches == []


def test_the_daemon_relays_with_the_loopback_and_the_simulator_unimportable(tmp_path):
    script = textwrap.dedent(f"""
        import asyncio, importlib.abc, socket, sys

        class Refuse(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in ("sitl_tests", "loopback"):
                    raise ModuleNotFoundError(f"No module named {{name!r}}")
                return None

        sys.meta_path.insert(0, Refuse())
        from pymavlink.dialects.v20 import common as mavlink
        from companion.cli import main
        from companion.config import load_config
        from companion.daemon import Daemon

        assert main(["check-config", {str(ROOT / "config" / "default.yaml")!r}]) == 0
        vehicle, gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for s in (vehicle, gcs):
            s.bind(("127.0.0.1", 0)); s.setblocking(False)
        config = {str(tmp_path / "c.yaml")!r}
        open(config, "w").write(
            "vehicle: {{url: 'udpout:127.0.0.1:%d'}}\\n"
            "ground_stations: [{{name: gcs, url: 'udpout:127.0.0.1:%d'}}]\\n"
            "map: {{source: none}}\\n" % (vehicle.getsockname()[1], gcs.getsockname()[1]))
        daemon = Daemon(load_config(config), None)
        autopilot = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        beat = autopilot.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0).pack(autopilot)

        async def fly():
            stop = asyncio.Event()
            run = asyncio.create_task(daemon.run(stop))
            loop = asyncio.get_running_loop()
            relayed = None
            for _ in range(300):
                await asyncio.sleep(0.01)
                try:
                    _, daemon_addr = vehicle.recvfrom(4096)  # the daemon's heartbeat: its vehicle port
                except BlockingIOError:
                    continue
                vehicle.sendto(beat, daemon_addr)
                try:
                    relayed = gcs.recv(4096)
                    if beat in relayed:
                        break
                except BlockingIOError:
                    pass
            stop.set()
            await run
            return relayed

        relayed = asyncio.run(fly())
        assert relayed is not None and beat in relayed, relayed
        assert not any(m.split(".")[0] in ("sitl_tests", "loopback") for m in sys.modules)
        print("relayed", len(relayed))
    """)
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "relayed" in done.stdout
    assert "commands of loopback.commands:register unavailable" in done.stderr
