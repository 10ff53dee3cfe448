"""Sensor intake: frames from the sources + the pose history -> keyframes for the mapping worker.

For each depth frame (the geometry the map is built from, so its instant is the keyframe's):

1. its timestamp goes to the vehicle clock: as is for "vehicle" frames, through the TIMESYNC estimate
   for "companion" frames (refused while the offset is unknown or its error bound exceeds
   `max_clock_error_s`: a pose from the wrong instant puts obstacles in the wrong place);
2. it is paired with the RGB frame nearest in time, within `pairing_tolerance_s`; without a partner
   it goes on as a depth-only frame (below);
3. the body pose at its timestamp is interpolated from the odometry (`PoseHistory.pose_at`);
4. the pose is offered to the `mapping.keyframes.KeyframeSelector`; a selected frame becomes a
   `mapping.camera.Keyframe` with the configured mounts (intrinsics and body-to-sensor extrinsics).

Depth-only keyframes: the safety filter needs the geometry, and the geometry comes from the depth
alone, so the map never waits for the camera. A depth frame without an RGB partner becomes a keyframe
with ``rgb`` None (mapped grey, refined on its depth only) unless depth frames are finding partners
(one did within `stale_timeout_s`, `pairing_rgb()`): then it is dropped as "unpaired", because a
paired frame, and an RGB keyframe, is a frame or two away. So with no camera, with a camera that
never delivers or stops, or with one whose frames never come within the tolerance, keyframes are
depth-only from at most `stale_timeout_s` after the last pairing on; when pairing resumes, so do RGB
keyframes. Counted: `keyframes_rgb`, `keyframes_depth_only` (`counters()`).

A depth frame usually arrives before the odometry sample after it, and sometimes before its RGB
partner: it waits (at most `frame_wait_s`, at most `max_pending` frames) until the pose can be
interpolated and no closer RGB frame can still come, and is then used or dropped (counted by reason).
It waits for RGB only while RGB frames arrive (one within `stale_timeout_s`, or, before the first,
since the first source was registered: a stream that sends each RGB frame after its depth frame
pairs from its first frame on, and a depth-only sensor costs at most `frame_wait_s` per frame in its
first `stale_timeout_s`), and only while a closer one can still come: RGB frames arrive in time
order, so once one is as far past the depth frame as the nearest so far is from it (or the
tolerance), none closer can. An RGB frame of the depth frame's instant, as a stream that stamps both
images with one time sends, pairs at once. The RGB image is taken as it is, although it was exposed
up to `pairing_tolerance_s` away from the depth image (at 2 m/s and 20 ms, colours land up to 4 cm
off; the geometry is not affected).

Staleness: `stale_sources(now)` names the sources that delivered nothing for `stale_timeout_s`.
Without depth frames no keyframes come and the map stops growing; without RGB frames keyframes are
depth-only (no colour). The filter keeps protecting against what is mapped, and the daemon reports
either (STATUSTEXT).

Usage in the daemon::

    poses, timesync = build_pose_history(cfg.sensors), build_timesync(cfg.sensors)
    sources = build_sources(cfg.sensors)      # a replay: poses = sources[0].pose_history()
    intake = build_sensor_intake(cfg.sensors, poses, timesync, sources)
    async for kf in intake.keyframes(sources):
        worker.submit(kf)                      # never blocks
    # on the vehicle link: poses.add_odometry(msg), timesync.on_odometry(msg.time_usec, now),
    # timesync.on_timesync(msg, now_ns) -> answer to send; every timesync_interval_s: timesync.request()
    ... intake.stale_sources(time.monotonic()), intake.counters()
"""

from __future__ import annotations

import asyncio
import collections
import math
import time
from dataclasses import dataclass, field
from typing import AsyncIterator, Callable, Iterable

import numpy as np
import structlog

from mapping.camera import Intrinsics, Keyframe, SensorMount
from mapping.keyframes import KeyframeConfig, KeyframeSelector

from companion.sensors.pose_history import PoseHistory
from companion.sensors.sources import DepthStreamSource, FrameSource, SensorFrame, TumReplaySource, VideoCaptureSource
from companion.sensors.timesync import TimeSync, TimeSyncConfig
from companion.service.timeouts import wait_for

log = structlog.get_logger("safer_splat.sensors")

DROP_REASONS = ("no_clock", "clock_uncertain", "unpaired", "no_pose", "size_mismatch", "bad_frame",
                "pending_overflow", "queue_overflow")


@dataclass(frozen=True)
class IntakeConfig:
    """How frames become keyframes (module docstring).

    pairing_tolerance_s: the RGB frame must be this close in time to the depth frame, s (without
        one, a depth-only keyframe or, while other frames pair, a drop: module docstring).
    frame_wait_s: longest wait of a depth frame for its pose, partner or clock offset, s.
    max_pending: depth frames waiting at most (the oldest is dropped beyond).
    max_clock_error_s: companion-clock frames are refused while the clock offset's error bound is
        larger, s.
    stale_timeout_s: a source with no frame for this long is stale, s; also how long after the last
        RGB frame depth frames wait for partners, and after the last pairing drop unpaired ones.
    rgb_buffer: RGB frames kept for pairing.
    keyframes: the selector's thresholds (mapping.keyframes.KeyframeConfig).
    """

    pairing_tolerance_s: float = 0.02
    frame_wait_s: float = 0.2
    max_pending: int = 8
    max_clock_error_s: float = 0.01
    stale_timeout_s: float = 1.0
    rgb_buffer: int = 16
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)


@dataclass
class _Pending:
    frame: SensorFrame
    arrival_s: float


class SensorIntake:
    """Pairs, times and selects frames into keyframes (module docstring).

    poses: the vehicle's poses (the daemon adds every ODOMETRY; a replay gives its recording's).
    timesync: an object with vehicle_time_s(companion_s) -> float | None and error_bound_s(companion_s)
    (`companion.sensors.timesync.TimeSync`), needed only for "companion"-clock frames.
    clock: companion monotonic time, s (the `now_s` default of every method).
    """

    def __init__(self, rgb_mount: SensorMount, depth_mount: SensorMount, poses: PoseHistory, timesync=None,
                 config: IntakeConfig | None = None, clock: Callable[[], float] = time.monotonic):
        self.config = config or IntakeConfig()
        self.rgb_mount, self.depth_mount = rgb_mount, depth_mount
        self.poses = poses
        self.timesync = timesync
        self.selector = KeyframeSelector(self.config.keyframes)
        self._clock = clock
        self._rgb: collections.deque[SensorFrame] = collections.deque(maxlen=max(1, self.config.rgb_buffer))
        self._rgb_seen_s: float | None = None  # last RGB frame taken, or the first registration (companion s)
        self._paired_s = -math.inf  # when a depth frame last found its RGB partner (companion s)
        self._pending: collections.deque[_Pending] = collections.deque()
        self._last_frame: dict[str, float] = {}  # source -> arrival (companion s) of its last frame
        self._registered: dict[str, float] = {}  # source -> when it was registered
        # (t_s vehicle, depth frame arrival, selected) of the recent keyframes, companion monotonic s:
        # the first two stages of the keyframe -> filter latency (`recent_keyframe_times`).
        self._keyframe_times: collections.deque[tuple[float, float, float]] = collections.deque(maxlen=256)
        self._c = {"frames": 0, "frames_rgb": 0, "frames_depth": 0, "paired": 0, "depth_only": 0, "offered": 0,
                   "selected": 0, "keyframes_rgb": 0, "keyframes_depth_only": 0,
                   "dropped": {r: 0 for r in DROP_REASONS}, "no_pose_reasons": {}, "per_source": {}}

    # -- frames in -------------------------------------------------------------------------------------

    def register_source(self, name: str, now_s: float | None = None) -> None:
        """Watch `name` for staleness from now on, before its first frame."""
        now = self._now(now_s)
        self._registered.setdefault(name, now)
        if self._rgb_seen_s is None:
            self._rgb_seen_s = now  # RGB may come: depth frames wait for it (module docstring)

    def add(self, frame: SensorFrame, now_s: float | None = None) -> list[Keyframe]:
        """Take one frame (arrived at now_s, companion monotonic); returns the keyframes now ready."""
        now = self._now(now_s)
        name = frame.source or "unnamed"
        self.register_source(name, now)
        self._last_frame[name] = now
        self._c["frames"] += 1
        self._c["per_source"][name] = self._c["per_source"].get(name, 0) + 1
        if frame.kind == "rgb":
            self._c["frames_rgb"] += 1
            k = self.rgb_mount.intrinsics
            img = frame.image
            if not (isinstance(img, np.ndarray) and img.shape == (k.height, k.width, 3) and img.dtype == np.uint8):
                self._drop("size_mismatch")
            else:
                self._rgb.append(frame)
                self._rgb_seen_s = now
        elif frame.kind == "depth":
            self._c["frames_depth"] += 1
            k = self.depth_mount.intrinsics
            img = frame.image
            if not (isinstance(img, np.ndarray) and img.shape == (k.height, k.width) and img.dtype == np.float32):
                self._drop("size_mismatch")
            else:
                if len(self._pending) >= self.config.max_pending:
                    self._pending.popleft()
                    self._drop("pending_overflow")
                self._pending.append(_Pending(frame, now))
        else:
            self._drop("bad_frame")
        return self.poll(now)

    def poll(self, now_s: float | None = None) -> list[Keyframe]:
        """Resolve the waiting depth frames that can be resolved now (call it when poses arrive, or
        periodically); returns the keyframes now ready, in time order."""
        now = self._now(now_s)
        out = []
        while self._pending:
            entry = self._pending[0]
            final = now - entry.arrival_s >= self.config.frame_wait_s
            verdict = self._resolve(entry.frame, final, now)
            if verdict == "wait":
                # Later frames are newer: if this one cannot be resolved yet, neither can they, except
                # by timing out, which happens to the oldest first.
                break
            self._pending.popleft()
            if isinstance(verdict, Keyframe):
                out.append(verdict)
                self._keyframe_times.append((verdict.t_s, entry.arrival_s, now))
        return out

    def _resolve(self, depth: SensorFrame, final: bool, now: float):
        """'wait', None (dropped or not selected, counted) or the Keyframe, RGB or depth-only."""
        cfg = self.config
        t = self._vehicle_t(depth)
        if isinstance(t, str):
            if t == "no_clock" and not final:
                return "wait"
            return self._drop(t)
        best, best_dt, newest = None, math.inf, -math.inf
        for rgb in self._rgb:
            tr = self._vehicle_t(rgb)
            if isinstance(tr, str):
                continue
            newest = max(newest, tr)
            if abs(tr - t) < best_dt:
                best, best_dt = rgb, abs(tr - t)
        if newest - t < min(best_dt, cfg.pairing_tolerance_s) and not final and self._rgb_arriving(now):
            return "wait"  # a closer RGB frame may still come (a later one is past `newest`)
        partner = best if best is not None and best_dt <= cfg.pairing_tolerance_s else None
        if partner is not None:
            if math.isfinite(now):  # not the last call of a replay, poll(inf)
                self._paired_s = now
        elif self.pairing_rgb(now):
            return self._drop("unpaired")  # the camera pairs: an RGB keyframe is a frame or two away
        newest_pose = self.poses.newest_t
        if (newest_pose is None or newest_pose < t) and not final:
            return "wait"
        before = dict(self.poses.refused)
        pose = self.poses.pose_at(t)
        if pose is None:
            reasons = self._c["no_pose_reasons"]
            for r, n in self.poses.refused.items():
                if n > before.get(r, 0):
                    reasons[r] = reasons.get(r, 0) + 1
            return self._drop("no_pose")
        self._c["paired" if partner is not None else "depth_only"] += 1
        p, q = pose
        self._c["offered"] += 1
        if not self.selector.offer(t, p, q):
            return None
        self._c["selected"] += 1
        if partner is None:
            self._c["keyframes_depth_only"] += 1
            return Keyframe(t, p, q, None, None, depth.image, self.depth_mount)
        self._c["keyframes_rgb"] += 1
        return Keyframe(t, p, q, partner.image, self.rgb_mount, depth.image, self.depth_mount)

    def _rgb_arriving(self, now: float) -> bool:
        return self._rgb_seen_s is not None and now - self._rgb_seen_s <= self.config.stale_timeout_s

    def pairing_rgb(self, now_s: float | None = None) -> bool:
        """Whether depth frames are finding RGB partners (one did within stale_timeout_s): while they
        do, an unpaired depth frame is dropped; otherwise it becomes a depth-only keyframe."""
        return self._now(now_s) - self._paired_s <= self.config.stale_timeout_s

    def _vehicle_t(self, frame: SensorFrame) -> float | str:
        if frame.clock == "vehicle":
            return frame.t_s if math.isfinite(frame.t_s) else "bad_frame"
        if frame.clock != "companion" or not math.isfinite(frame.t_s):
            return "bad_frame"
        if self.timesync is None:
            return "no_clock"
        t = self.timesync.vehicle_time_s(frame.t_s)
        if t is None:
            return "no_clock"
        if self.timesync.error_bound_s(frame.t_s) > self.config.max_clock_error_s:
            return "clock_uncertain"
        return t

    def _drop(self, reason: str) -> None:
        self._c["dropped"][reason] += 1
        return None

    # -- health ----------------------------------------------------------------------------------------

    def stale_sources(self, now_s: float | None = None) -> list[str]:
        """Names of the registered sources with no frame for stale_timeout_s (sorted)."""
        now = self._now(now_s)
        limit = self.config.stale_timeout_s
        return sorted(name for name, since in self._registered.items()
                      if now - self._last_frame.get(name, since) > limit)

    def last_frame_age_s(self, source: str, now_s: float | None = None) -> float:
        """Seconds since `source`'s last frame (inf if none)."""
        last = self._last_frame.get(source)
        return math.inf if last is None else self._now(now_s) - last

    def recent_keyframe_times(self) -> list[tuple[float, float, float]]:
        """(t_s, arrived_s, selected_s) of the last 256 keyframes: the keyframe's time (vehicle clock),
        when its depth frame arrived and when it was selected (companion clock, the `now_s` given)."""
        return list(self._keyframe_times)

    def counters(self) -> dict:
        """frames (+ per kind, per source), paired (depth frames with an RGB partner and a pose),
        depth_only (without a partner, with a pose), offered (the two), selected (= keyframes made:
        keyframes_rgb + keyframes_depth_only), dropped by reason, no_pose_reasons (PoseHistory
        refusals), pending, pairing_rgb (now)."""
        c = self._c
        return {**{k: v for k, v in c.items() if not isinstance(v, dict)}, "pairing_rgb": self.pairing_rgb(),
                "dropped": dict(c["dropped"]), "no_pose_reasons": dict(c["no_pose_reasons"]),
                "per_source": dict(c["per_source"]), "pending": len(self._pending),
                "no_pose": c["dropped"]["no_pose"]}

    def _now(self, now_s: float | None) -> float:
        return self._clock() if now_s is None else now_s

    # -- the async driver --------------------------------------------------------------------------------

    async def keyframes(self, sources: Iterable[FrameSource], poll_s: float = 0.02,
                        queue_size: int = 32) -> AsyncIterator[Keyframe]:
        """Run every source (one task each), yield keyframes as they become ready. Ends when every
        source has ended (a replay) and nothing waits any more; live sources never end. Closing this
        iterator stops the sources' tasks. A source that raises is logged and stops (its name goes
        stale); the others go on."""
        sources = list(sources)
        queue: asyncio.Queue = asyncio.Queue(maxsize=max(1, queue_size))
        running = {src.name for src in sources}

        async def pump(src: FrameSource) -> None:
            try:
                async for frame in src.frames():
                    if queue.full():
                        queue.get_nowait()
                        self._drop("queue_overflow")
                    queue.put_nowait(frame)
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # noqa: BLE001 - one broken source must not stop the others
                log.error("sensor_source_failed", source=src.name, error=f"{type(exc).__name__}: {exc}")
            finally:
                running.discard(src.name)

        for src in sources:
            self.register_source(src.name)
        tasks = [asyncio.create_task(pump(src), name=f"sensor-{src.name}") for src in sources]
        try:
            while True:
                try:
                    frame = await wait_for(queue.get(), poll_s)
                except asyncio.TimeoutError:
                    frame = None
                ready = self.add(frame) if frame is not None else self.poll()
                for kf in ready:
                    yield kf
                if not running and queue.empty():
                    # Sources done: give the waiting frames their last chance, then stop.
                    for kf in self.poll(math.inf):
                        yield kf
                    return
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            for src in sources:
                await src.close()


# ---------------------------------------------------------------------------------------------------
# building it from the config (companion.config.SensorsConfig)


def _mount(m) -> SensorMount:
    return SensorMount(Intrinsics(m.fx, m.fy, m.cx, m.cy, m.width, m.height),
                       np.array(m.R_body_to_cam, dtype=float).reshape(3, 3),
                       np.array(m.t_cam_in_body_m, dtype=float).reshape(3))


def intake_config(sensors) -> IntakeConfig:
    """The IntakeConfig of a companion.config.SensorsConfig."""
    k = sensors.keyframes
    return IntakeConfig(pairing_tolerance_s=sensors.pairing_tolerance_s, frame_wait_s=sensors.frame_wait_s,
                        max_clock_error_s=sensors.max_clock_error_s, stale_timeout_s=sensors.stale_timeout_s,
                        keyframes=KeyframeConfig(k.translation_m, k.rotation_deg, k.interval_s, k.min_interval_s))


def build_sources(sensors) -> list[FrameSource]:
    """The FrameSources a companion.config.SensorsConfig names (a replay, or camera and/or depth stream)."""
    if sensors.replay_dir is not None:
        return [TumReplaySource(sensors.replay_dir, sensors.replay_rate, intrinsics=_mount(sensors.camera.mount).intrinsics)]
    out: list[FrameSource] = []
    if sensors.camera.source is not None:
        out.append(VideoCaptureSource(sensors.camera.source, "camera", sensors.camera.latency_s,
                                      sensors.camera.reconnect_s))
    if sensors.depth.stream is not None:
        url = sensors.depth.stream
        out.append(DepthStreamSource(url.host, url.port, "tof", sensors.depth.reconnect_s))
    return out


def build_pose_history(sensors) -> PoseHistory:
    """The odometry PoseHistory of a companion.config.SensorsConfig (the daemon adds every ODOMETRY)."""
    return PoseHistory(capacity=sensors.pose_history_size, max_gap_s=sensors.pose_max_gap_s)


def build_timesync(sensors, clock_ns=time.monotonic_ns) -> TimeSync:
    """The TimeSync of a companion.config.SensorsConfig (requests every sensors.timesync_interval_s)."""
    return TimeSync(TimeSyncConfig(max_rtt_s=sensors.timesync_max_rtt_s, odometry_latency_s=sensors.odometry_latency_s),
                    clock_ns)


def build_sensor_intake(sensors, poses: PoseHistory, timesync=None, sources: list[FrameSource] | None = None,
                        clock: Callable[[], float] = time.monotonic) -> SensorIntake:
    """The SensorIntake of a companion.config.SensorsConfig. For a replay pass its source (from
    build_sources) so that the recording's own mounts are used; `poses` should then be
    `source.pose_history()`."""
    rgb_mount, depth_mount = _mount(sensors.camera.mount), _mount(sensors.depth.mount)
    replay = next((s for s in sources or () if isinstance(s, TumReplaySource)), None)
    if replay is not None:
        rgb_mount, depth_mount = replay.rgb_mount, replay.depth_mount
    return SensorIntake(rgb_mount, depth_mount, poses, timesync, intake_config(sensors), clock)
