"""The simulator's sensor stream: RGB and ToF images rendered at the vehicle's true pose, served over TCP
in the sensor frame stream format (`companion.sensors.frames`, README "Sensor frame stream").

A real deployment has a camera and a ToF bridge; the simulated loopback has this server: at
`rate_hz` it reads the vehicle's true pose (`pose_fn() -> (t_s, p_ned, q_wxyz)`, e.g.
`PosedSimVehicle.true_pose`), renders both sensors of a `SensorRig` there (in a worker thread, so the
event loop keeps serving), and writes a depth frame and an RGB frame, both stamped with the pose's
vehicle time in microseconds (clock "vehicle": the clock of ODOMETRY.time_usec), to every connected
client. The daemon connects with `companion.sensors.sources.DepthStreamSource` and matches the frames
to the odometry it receives; any pose noise belongs to the odometry (the vehicle's sensor noise
settings), never to the images, which always show the truth.

    server = SensorServer(survey_rig(scene), vehicle.true_pose, SensorServerConfig(rate_hz=10))
    port = await server.start()
    ...
    await server.close()

A client that cannot keep up (more than `max_client_buffer_bytes` unsent) skips frames; it sees the
gap in the sequence numbers and counts it as drops. `rendered` keeps the last poses rendered, so a
test can compare what the daemon made of a frame with the truth it was rendered from.
"""

from __future__ import annotations

import asyncio
import collections
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import structlog

from companion.sensors.frames import encode_frame

from .sensors import SensorRig

log = structlog.get_logger("sitl_tests.sensor_server")

PoseFn = Callable[[], "tuple[float, np.ndarray, np.ndarray] | None"]


@dataclass(frozen=True)
class SensorServerConfig:
    """host, port: where to listen (port 0 picks one; see SensorServer.port). rate_hz: frames per second
    of each sensor (rendering both costs tens of ms on a CPU). depth_kind: 'depth32f_m' (exact) or
    'depth16_mm' (what most ToF cameras deliver). send_rgb: also serve the RGB image.
    max_client_buffer_bytes: unsent bytes beyond which a client skips frames."""

    host: str = "127.0.0.1"
    port: int = 0
    rate_hz: float = 10.0
    depth_kind: str = "depth32f_m"
    send_rgb: bool = True
    max_client_buffer_bytes: int = 4 << 20

    def __post_init__(self):
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz!r}")
        if self.depth_kind not in ("depth32f_m", "depth16_mm"):
            raise ValueError(f"depth_kind must be depth32f_m or depth16_mm, got {self.depth_kind!r}")


class ScriptedPoses:
    """A pose_fn that returns the given poses one per call, then None: a deterministic flight for tests.
    times_s (N,) vehicle clock, positions_ned (N,3), quats_wxyz (N,4)."""

    def __init__(self, times_s, positions_ned, quats_wxyz):
        self._poses = [(float(t), np.asarray(p, float), np.asarray(q, float))
                       for t, p, q in zip(times_s, positions_ned, quats_wxyz)]
        self._i = 0

    def __call__(self):
        if self._i >= len(self._poses):
            return None
        pose = self._poses[self._i]
        self._i += 1
        return pose

    @property
    def done(self) -> bool:
        return self._i >= len(self._poses)


class SensorServer:
    """Renders the rig at the vehicle's true pose and serves the frames over TCP (module docstring)."""

    def __init__(self, rig: SensorRig, pose_fn: PoseFn, config: SensorServerConfig | None = None):
        self.rig = rig
        self.pose_fn = pose_fn
        self.config = config or SensorServerConfig()
        self.rendered: collections.deque = collections.deque(maxlen=1000)  # (t_us, p_ned, q_wxyz)
        self.counters = {"rendered": 0, "frames_sent": 0, "bytes_sent": 0, "clients": 0, "client_skips": 0}
        self._clients: set[asyncio.StreamWriter] = set()
        self._server: asyncio.base_events.Server | None = None
        self._task: asyncio.Task | None = None
        self._seq = {"rgb8": 0, self.config.depth_kind: 0}
        self._last_t: float | None = None

    @property
    def port(self) -> int:
        return self._server.sockets[0].getsockname()[1]

    async def start(self) -> int:
        """Listen and start rendering; returns the port."""
        self._server = await asyncio.start_server(self._serve, self.config.host, self.config.port)
        self._task = asyncio.create_task(self._run(), name="sensor-server")
        log.info("sensor_server_started", host=self.config.host, port=self.port, rate_hz=self.config.rate_hz)
        return self.port

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
        for w in list(self._clients):
            w.close()
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()

    async def __aenter__(self) -> "SensorServer":
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    @property
    def n_clients(self) -> int:
        return len(self._clients)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._clients.add(writer)
        self.counters["clients"] += 1
        try:
            while await reader.read(4096):  # the protocol is one-way; wait for the client to leave
                pass
        except (OSError, ConnectionError):
            pass
        finally:
            self._clients.discard(writer)
            writer.close()

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / self.config.rate_hz
        deadline = loop.time()
        while True:
            pose = self.pose_fn()
            if pose is not None and pose[0] != self._last_t:  # a new vehicle instant (not a paused clock)
                self._last_t = pose[0]
                await self._send(*pose)
            deadline += period
            delay = deadline - loop.time()
            if delay < -period:
                deadline, delay = loop.time(), 0.0
            await asyncio.sleep(max(delay, 0.0))

    async def _send(self, t_s: float, p_ned, q_wxyz) -> None:
        p, q = np.asarray(p_ned, float), np.asarray(q_wxyz, float)
        rgb, depth = await asyncio.to_thread(self._render, p, q)
        t_us = round(t_s * 1e6)
        self.rendered.append((t_us, p.copy(), q.copy()))
        self.counters["rendered"] += 1
        kinds = [(self.config.depth_kind, depth)] + ([("rgb8", rgb)] if self.config.send_rgb else [])
        frames = []
        for kind, image in kinds:
            frames.append(encode_frame(kind, image, t_us, "vehicle", self._seq[kind]))
            self._seq[kind] += 1
        for w in list(self._clients):
            if w.is_closing():
                continue
            for data in frames:
                if w.transport.get_write_buffer_size() > self.config.max_client_buffer_bytes:
                    self.counters["client_skips"] += 1
                    continue
                w.write(data)
                self.counters["frames_sent"] += 1
                self.counters["bytes_sent"] += len(data)

    def _render(self, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.rig.render_rgb(p, q), self.rig.render_depth(p, q)
