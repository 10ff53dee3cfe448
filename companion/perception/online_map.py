"""The daemon's side of online mapping: the worker process, the snapshots it publishes, the filter.

    online = OnlineMap(config, on_map=daemon.update_map)
    online.start()
    online.submit(keyframe)       # never blocks (drop-oldest inside the worker handle)
    events = online.poll(now_s)   # call at a few Hz: liveness, restarts; returns what to tell the GCS
    online.stop(save_path)
    keyframe_stages(...)          # where a keyframe's capture -> filter time went (Perception.keyframe_stages)

Snapshots reach the filter through `mapping.snapshot.MapFollower` on its own thread: building the
EllipsoidSet and the filter's index never runs on the event loop, and the filter keeps its previous
map until the new one is swapped in. If the worker dies, the last snapshot stays (the segment
belongs to this process), the filter keeps it, and the worker is restarted from it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import structlog

from mapping.mapper import MapperConfig
from mapping.snapshot import MapFollower
from mapping.worker import MappingWorker, WorkerConfig

log = structlog.get_logger()

#: The stages of keyframe -> filter: (name, from, to), each a stage time of `keyframe_stages`.
STAGES = (
    ("capture -> daemon", "captured", "arrived"),  # sensor: rendering, transport, decoding
    ("pairing / pose wait", "arrived", "selected"),  # SensorIntake: RGB partner, odometry after it
    ("selected -> submitted", "selected", "submitted"),
    ("daemon queue", "submitted", "sent"),  # MappingWorker's deque -> the worker's size-1 queue
    ("worker pickup", "sent", "received"),  # in the queue while the worker finishes what it does
    ("seeding", "received", "seeded"),
    ("publish", "seeded", "published"),
    ("follower notices", "published", "seen"),
    ("EllipsoidSet", "seen", "read"),
    ("update_map", "read", "applied"),
)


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
                      mapper_config: MapperConfig | None = None, log_setup=None, free_space=None,
                      vehicle_free_m: float = 0.0) -> "OnlineMap":
        """log_setup: the worker process's logging set-up (WorkerConfig.log_setup; the daemon passes
        `companion.service.logging_setup.worker_log_setup(cfg.logging.level)`). free_space, vehicle_free_m: the
        record of observed space (WorkerConfig.free_space)."""
        return cls(WorkerConfig(mapper_config=mapper_config or MapperConfig(), capacity=capacity,
                                publish_max_hz=publish_max_hz, refine_iterations=refine_iterations,
                                torch_threads=torch_threads, nice=nice, confidence_scale=confidence_scale,
                                prior_ply_path=prior_ply_path, log_setup=log_setup, free_space=free_space,
                                vehicle_free_m=vehicle_free_m), on_map)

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


def keyframe_stages(intake_times, worker_stages, follower_history, companion_time_s: Callable,
                    since_s: float) -> dict:
    """Where the time from a keyframe's capture to the filter holding it goes, from the stage times the
    intake, the worker handle, the worker and the follower keep (all on the monotonic clock, which is
    system-wide; the capture through the TIMESYNC offset).

    Per keyframe submitted at or after `since_s` (monotonic s) that reached the filter: the duration
    (s) of each of `STAGES` and the total (captured -> applied), as lists under the stage's name and
    "total"; plus "not_applied": the keyframes submitted since then that no applied snapshot holds
    (dropped, failed, or still on their way).

    intake_times: SensorIntake.recent_keyframe_times(); worker_stages: MappingWorker.keyframe_stages();
    follower_history: MapFollower.history; companion_time_s: vehicle time -> monotonic s (or None)."""
    arrived = {t: (a, sel) for t, a, sel in intake_times}
    history = sorted(follower_history)
    out: dict = {name: [] for name, _, _ in STAGES}
    out["total"], out["not_applied"] = [], 0
    for rec in worker_stages:
        if rec.get("submitted", -math.inf) < since_s:
            continue
        snap = next((h for h in history if "version" in rec and h[0] >= rec["version"]), None)
        if snap is None:
            out["not_applied"] += 1
            continue
        at = dict(rec)
        at["captured"] = companion_time_s(rec["t_s"])
        if rec["t_s"] in arrived:
            at["arrived"], at["selected"] = arrived[rec["t_s"]]
        at["seen"], at["read"], at["applied"] = snap[3], snap[4], snap[5]
        for name, a, b in STAGES:
            if at.get(a) is not None and at.get(b) is not None:
                out[name].append(at[b] - at[a])
        if at["captured"] is not None:
            out["total"].append(at["applied"] - at["captured"])
    return out
