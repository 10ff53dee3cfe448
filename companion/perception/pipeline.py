"""Sensors -> keyframes -> the mapping worker -> the filter's map, as one part of the daemon.

    perception = Perception(cfg, on_map=daemon.update_map)      # None parts when nothing is configured
    reply = perception.on_vehicle_message(msg)                   # ODOMETRY, TIMESYNC from the vehicle
    await perception.run(say, send_to_vehicle)                   # the tasks below, until cancelled
    perception.stop()                                            # stops the worker, saves the map

Tasks: the keyframe loop (every source's frames, paired and posed by `SensorIntake`, offered to the
keyframe selector, submitted to the worker without waiting); a watch at 2 Hz (worker deaths and
restarts, sources that went stale or came back: each a STATUSTEXT once; a stale depth source stops
the map from growing, a stale camera only takes its colour: keyframes are then made from depth
alone, `stale_report`); TIMESYNC requests to the vehicle for the clock offset. The map reaches the
filter through `OnlineMap`'s follower thread. A set-up with no depth source at all (a camera alone)
makes no keyframes: it is reported once at start, log and STATUSTEXT (`no_depth_report`).
"""

from __future__ import annotations

import asyncio
import collections
import math
import time
from typing import Callable

import structlog

from mapping.free_space import FreeSpaceConfig
from mapping.mapper import MapperConfig
from mapping.refine import RefineConfig

from companion.perception.online_map import OnlineMap, keyframe_stages
from companion.sensors.intake import build_pose_history, build_sensor_intake, build_sources, build_timesync
from companion.service.logging_setup import worker_log_setup

log = structlog.get_logger("safer_splat")
WATCH_PERIOD_S = 0.5


def stale_report(name: str, sources) -> tuple[str, dict]:
    """The STATUSTEXT and the sensor_stale log fields for source `name` gone stale (or never heard
    from). A camera (a source of RGB only, `FrameSource.kinds`) beside a depth source takes only the
    colour with it: keyframes are then made from depth alone (`companion.sensors.intake`). Any other
    source is the map's depth: without it the map stops growing."""
    kinds = {s.name: s.kinds for s in sources}
    if "depth" not in kinds.get(name, ("depth",)) and any("depth" in k for n, k in kinds.items() if n != name):
        return (f"{name} stream stopped: depth only, no colour",
                {"missing": "camera images", "effect": "keyframes from depth only: the geometry grows, without colour"})
    return f"{name} stream stopped: map not growing", {}


def no_depth_report(sources) -> tuple[str, dict] | None:
    """The STATUSTEXT and the sensor_no_depth log fields when no source gives depth (a camera alone:
    `FrameSource.kinds`), else None. Every keyframe needs depth (`companion.sensors.intake`), so such a
    set-up makes none: the map stays what it started from (a prior map, or empty)."""
    if any("depth" in s.kinds for s in sources):
        return None
    return ("no depth source: camera alone, map not growing",
            {"sources": [s.name for s in sources],
             "effect": "no keyframes: the camera alone cannot map, the map will not grow (configure sensors.depth)"})


def free_space_config(cfg) -> FreeSpaceConfig:
    """How depth frees space (config unseen_space, the depth sensor's noise model as seeding's)."""
    u = cfg.unseen_space
    return FreeSpaceConfig(voxel_m=u.voxel_m, max_range_m=u.max_range_m, no_return_free_m=u.no_return_free_m)


class Perception:
    def __init__(self, cfg, on_map: Callable, clock: Callable[[], float] = time.monotonic, vehicle_free_m: float = 0.0):
        """vehicle_free_m: the ball around each keyframe's body position that counts as observed
        (`companion.control.unseen_space`)."""
        s, m = cfg.sensors, cfg.mapping
        self.enabled = s.enabled and m.enabled
        self.clock = clock
        self.sources = build_sources(s) if self.enabled else []
        replay = next((src for src in self.sources if hasattr(src, "pose_history")), None)
        self.poses = replay.pose_history() if replay is not None else build_pose_history(s)
        self.timesync = build_timesync(s)
        self.intake = build_sensor_intake(s, self.poses, self.timesync, self.sources, clock) if self.enabled else None
        self.online = None
        if self.enabled:
            prior = cfg.map.ply_path if cfg.map.source == "ply" else None
            self.online = OnlineMap.from_settings(
                on_map, capacity=m.capacity, publish_max_hz=m.publish_max_hz, refine_iterations=m.refine_iterations,
                torch_threads=m.torch_threads, nice=m.nice, confidence_scale=cfg.map.confidence_scale,
                prior_ply_path=prior, log_setup=worker_log_setup(cfg.logging.level),
                mapper_config=MapperConfig(refine=RefineConfig(refine_poses=m.refine_keyframe_poses)),
                free_space=free_space_config(cfg), vehicle_free_m=vehicle_free_m)
        self.replaying = replay is not None
        self.save_path = m.save_path
        self._timesync_interval_s = s.timesync_interval_s
        self._stale: set[str] = set()
        self.keyframes_submitted = 0
        # Keyframes submitted and not yet in the filter's map: (time, vehicle clock; capture, monotonic).
        self._in_flight: collections.deque = collections.deque(maxlen=1000)
        self._lag_s = math.nan

    @property
    def record_path(self) -> str | None:
        """The file of the worker's live record of observed space (None without online mapping)."""
        return self.online.worker.record_path if self.online is not None else None

    def on_vehicle_message(self, msg, now_s: float):
        """Feed vehicle telemetry; returns a TIMESYNC answer to send to the vehicle, or None."""
        kind = msg.get_type()
        if kind == "ODOMETRY":
            if not self.replaying:
                self.poses.add_odometry(msg)
            self.timesync.on_odometry(msg.time_usec, now_s)
        elif kind == "TIMESYNC":
            return self.timesync.on_timesync(msg)
        return None

    async def run(self, say: Callable[[str, str], None], send_to_vehicle: Callable[[object], None]) -> None:
        if not self.enabled:
            return
        self.online.start()
        log.info("online_mapping_started", sources=[s.name for s in self.sources],
                 snapshot=self.online.worker.snapshot_name)
        say("online mapping started", "info")
        no_depth = no_depth_report(self.sources)
        if no_depth is not None:
            text, fields = no_depth
            log.warning("sensor_no_depth", **fields)
            say(text, "warning")
        tasks = [asyncio.create_task(self._keyframes()), asyncio.create_task(self._watch(say)),
                 asyncio.create_task(self._timesync(send_to_vehicle))]
        try:
            await asyncio.gather(*tasks)
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

    async def _keyframes(self) -> None:
        async for kf in self.intake.keyframes(self.sources):
            self.online.submit(kf)
            self.keyframes_submitted += 1
            self.note_submitted(kf.t_s)

    def note_submitted(self, t_s: float) -> None:
        """A keyframe of time t_s (vehicle clock) went to the mapping worker: on its way to the filter."""
        self._in_flight.append((t_s, self.timesync.companion_time_s(t_s)))

    def map_lag_s(self, now_s: float) -> float:
        """How long what the sensors see takes to reach the filter, s (monotonic clock): the newest
        keyframe the filter holds took, or the oldest keyframe still on its way has already taken,
        whichever is longer. NaN while no keyframe has reached the filter, or with mapping off."""
        if not self.enabled:
            return math.nan
        applied = self.online.applied
        if applied:
            applied_s, map_time_s, _ = applied[-1]
            while self._in_flight and self._in_flight[0][0] <= map_time_s:
                _, captured_s = self._in_flight.popleft()
                if captured_s is not None:
                    self._lag_s = applied_s - captured_s
        if self._in_flight and self._in_flight[0][1] is not None and math.isfinite(self._lag_s):
            return max(self._lag_s, now_s - self._in_flight[0][1])
        return self._lag_s
        log.info("sensor_sources_ended", keyframes=self.keyframes_submitted)

    async def _watch(self, say) -> None:
        while True:
            for ev in self.online.poll():
                log.warning("mapping_event", text=ev.text, severity=ev.severity)
                say(ev.text, ev.severity)
            stale = set(self.intake.stale_sources())
            for name in sorted(stale - self._stale):
                text, fields = stale_report(name, self.sources)
                log.warning("sensor_stale", source=name, **fields)
                say(text, "warning")
            for name in sorted(self._stale - stale):
                log.info("sensor_back", source=name)
                say(f"{name} stream back: mapping", "info")
            self._stale = stale
            await asyncio.sleep(WATCH_PERIOD_S)

    async def _timesync(self, send_to_vehicle) -> None:
        while True:
            send_to_vehicle(self.timesync.request())
            await asyncio.sleep(self._timesync_interval_s)

    def counters(self) -> dict:
        if not self.enabled:
            return {"enabled": False}
        return {"enabled": True, "keyframes_submitted": self.keyframes_submitted, "intake": self.intake.counters(),
                "sources": {s.name: s.counters() for s in self.sources}, "mapping": self.online.counters(),
                "stale": sorted(self._stale), "clock": self.timesync.status()}

    def keyframe_stages(self, since_s: float = -float("inf")) -> dict:
        """Per keyframe submitted since `since_s` (monotonic s): its capture -> filter time and stages
        (`companion.perception.online_map.keyframe_stages`); empty lists while mapping is off."""
        if not self.enabled:
            return keyframe_stages([], [], [], self.timesync.companion_time_s, since_s)
        return keyframe_stages(self.intake.recent_keyframe_times(), self.online.worker.keyframe_stages(),
                               list(self.online.follower.history), self.timesync.companion_time_s, since_s)

    def stop(self) -> None:
        if self.online is not None:
            self.online.stop(save_path=self.save_path)

