"""The daemon's side of online mapping: the worker process, the snapshots it publishes, the filter.

    online = OnlineMap(config, on_map=daemon.update_map)
    online.start()
    online.submit(keyframe)       # never blocks (drop-oldest inside the worker handle)
    events = online.poll(now_s)   # call at a few Hz: liveness, restarts; returns what to tell the GCS
    online.stop(save_path)

Snapshots reach the filter through `mapping.snapshot.MapFollower` on its own thread: building the
EllipsoidSet and the filter's index never runs on the event loop, and the filter keeps its previous
map until the new one is swapped in. If the worker dies, the last snapshot stays (the segment
belongs to this process), the filter keeps it, and the worker is restarted from it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import structlog

from mapping.mapper import MapperConfig
from mapping.snapshot import MapFollower
from mapping.worker import MappingWorker, WorkerConfig

log = structlog.get_logger()


@dataclass(frozen=True)
class MapEvent:
    """Something the ground station should hear about (as a STATUSTEXT), with its severity."""

    text: str
    severity: str  # "info", "warning", "critical"


class OnlineMap:
    def __init__(self, worker_config: WorkerConfig, on_map: Callable):
        self.worker = MappingWorker(worker_config)
        self.applied: list[tuple[float, float, int]] = []  # (monotonic s applied, map time s, Gaussians)

        def apply(emap, meta):
            on_map(emap)
            self.applied.append((time.monotonic(), meta.timestamp_s, len(emap)))
            del self.applied[:-1000]

        self.follower = MapFollower(self.worker.reader, apply)
        self._was_alive = False
        self._restarts_seen = 0
        self._errors_seen = 0

    @classmethod
    def from_settings(cls, on_map: Callable, *, capacity: int, publish_max_hz: float, refine_iterations: int,
                      torch_threads: int, nice: int, confidence_scale: float, prior_ply_path: str | None,
                      mapper_config: MapperConfig | None = None) -> "OnlineMap":
        return cls(WorkerConfig(mapper_config=mapper_config or MapperConfig(), capacity=capacity,
                                publish_max_hz=publish_max_hz, refine_iterations=refine_iterations,
                                torch_threads=torch_threads, nice=nice, confidence_scale=confidence_scale,
                                prior_ply_path=prior_ply_path), on_map)

    def start(self) -> None:
        self.worker.start()
        self.follower.start()

    def submit(self, keyframe) -> bool:
        return self.worker.submit(keyframe)

    def poll(self) -> list[MapEvent]:
        """Liveness and restarts of the worker; returns the events to report (each once)."""
        alive = self.worker.poll()
        c = self.worker.counters()
        events = []
        if self._was_alive and not alive:
            events.append(MapEvent(f"mapping worker died (exit {self.worker.last_exitcode}), using last map",
                                   "critical"))
        if c["restarts"] > self._restarts_seen:
            self._restarts_seen = c["restarts"]
            events.append(MapEvent(f"mapping worker restarted (exit {self.worker.last_exitcode}) from last map",
                                   "warning"))
        if c["mapper_errors"] > self._errors_seen:
            self._errors_seen = c["mapper_errors"]
            events.append(MapEvent(f"mapping error: {self.worker.last_error[:30]}", "warning"))
        self._was_alive = alive
        return events

    def counters(self) -> dict:
        c = dict(self.worker.counters())
        c.update(snapshots_applied=self.follower.n_applied, snapshot_errors=self.follower.n_errors,
                 snapshot_latency_s=self.follower.last_latency_s, snapshot_version=self.follower.applied_version)
        return c

    def stop(self, save_path: str | None = None) -> None:
        self.follower.stop()
        self.worker.stop(save_path=save_path)
