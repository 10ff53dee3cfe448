"""Sensor sources: camera, ToF depth and recordings behind one small interface.

Every source is a `FrameSource`: an async iterator of `SensorFrame`s (``async for f in
src.frames()``) with per-source counters (``src.counters(now_s)``). The daemon runs one task per
source and hands the frames to `companion.sensors.intake`, which pairs them, times them against the
odometry and makes keyframes for the mapping worker. A depth source that stops delivering only stops
the map from growing, a camera that stops only its colour (keyframes are then made from depth alone);
the filter keeps protecting against what is mapped (`SensorIntake.stale_sources`).

Sources:

- `VideoCaptureSource`: a camera through OpenCV's ``cv2.VideoCapture``: a device index (0 for
  /dev/video0), a video file, an RTSP / HTTP URL (FFmpeg) or a GStreamer pipeline ending in
  ``appsink`` (needs an OpenCV built with GStreamer). It reads in a worker thread (the event loop
  never waits on the camera), reconnects when the stream ends or fails, and stamps each image with
  the companion's monotonic clock at arrival minus a configured latency. Files are paced at their
  frame rate (and start over at their end); live streams are read as fast as they deliver, because
  a paused reader lets OpenCV's buffer go stale and the arrival stamp would lie.
- `DepthStreamSource`: a TCP client of the sensor frame stream (format in `companion.sensors.frames`
  and the README, "Sensor frame stream"): the simulator's sensor server, or a bridge for a real ToF
  camera. It carries depth frames and, from the simulator, RGB frames; stamps come from the sender,
  in the vehicle's clock or the companion's monotonic clock. Reconnects; garbage on the wire is
  counted and skipped, never fatal.
- `TumReplaySource`: a recording in the TUM RGB-D layout (`mapping.tum`), its images stamped in the
  recording's clock, paced at `rate` times real time. A recording carries its own poses:
  `pose_history()` gives them to the intake in place of the odometry, and `keyframes()` yields
  ready keyframes (pose interpolated from the recording) for a replay that needs no pairing.

Clocks of `SensorFrame.t_s`: "vehicle" is the clock of the poses (the autopilot's ODOMETRY.time_usec
in flight, the recording's timestamps in replay); "companion" is time.monotonic() of this computer.
"""

from __future__ import annotations

import abc
import asyncio
import collections
import math
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import AsyncIterator, Callable

import cv2
import numpy as np
import structlog

from mapping.camera import Intrinsics, Keyframe
from mapping.tum import open_recording

from companion.sensors.frames import MAX_PAYLOAD_BYTES, FrameDecoder, WireFrame, encode_frame  # noqa: F401 (re-export)
from companion.sensors.pose_history import PoseHistory
from companion.service.timeouts import open_connection, wait_for

log = structlog.get_logger("safer_splat.sensors")

KINDS = ("rgb", "depth")
CLOCKS = ("vehicle", "companion")
_READ_CHUNK = 1 << 16


@dataclass(frozen=True)
class SensorFrame:
    """One image from a source.

    kind: "rgb" ((h, w, 3) uint8, RGB order) or "depth" ((h, w) float32 z-depth in metres, 0 =
    invalid). t_s: when it was taken, seconds in `clock` ("vehicle" or "companion", see the module
    docstring). source: the source's name. sequence: the sender's frame number (-1 if none).
    arrival_s: companion monotonic time it arrived.
    """

    kind: str
    t_s: float
    clock: str
    image: np.ndarray = field(repr=False)
    source: str = ""
    sequence: int = -1
    arrival_s: float = math.nan


@dataclass
class SourceCounters:
    """What a source has delivered and refused. decode_errors counts refused frames and bytes
    runs (by reason in `errors`), drops the frames lost before they reached the daemon (sequence
    gaps, a full hand-over queue), reconnects the connections lost or stream ends."""

    frames: int = 0
    frames_rgb: int = 0
    frames_depth: int = 0
    bytes: int = 0
    decode_errors: int = 0
    errors: dict = field(default_factory=dict)
    drops: int = 0
    reconnects: int = 0
    connect_failures: int = 0
    connected: bool = False
    last_frame_s: float = -math.inf

    def count_frame(self, frame: SensorFrame, nbytes: int) -> None:
        self.frames += 1
        if frame.kind == "rgb":
            self.frames_rgb += 1
        else:
            self.frames_depth += 1
        self.bytes += nbytes
        self.last_frame_s = frame.arrival_s

    def count_error(self, reason: str, n: int = 1) -> None:
        if n > 0:
            self.decode_errors += n
            self.errors[reason] = self.errors.get(reason, 0) + n

    def as_dict(self, now_s: float | None = None) -> dict:
        d = {k: (dict(v) if isinstance(v, dict) else v) for k, v in vars(self).items() if k != "last_frame_s"}
        age = math.inf if now_s is None or not math.isfinite(self.last_frame_s) else now_s - self.last_frame_s
        d["last_frame_age_s"] = age
        return d


class FrameSource(abc.ABC):
    """A sensor source (module docstring). Subclasses implement `frames()`. `kinds`: the kinds of
    frame it can deliver (a camera only "rgb": without it the map still grows, from depth alone)."""

    kinds: tuple[str, ...] = KINDS

    def __init__(self, name: str, clock: Callable[[], float] = time.monotonic):
        self.name = name
        self._clock = clock
        self._counters = SourceCounters()
        self._closed = False

    @abc.abstractmethod
    def frames(self) -> AsyncIterator[SensorFrame]:
        """The frames as they come, until `close()` (or the end of a recording)."""

    def counters(self, now_s: float | None = None) -> dict:
        """frames (and per kind), bytes, decode_errors (+ errors by reason), drops, reconnects,
        connect_failures, connected, last_frame_age_s (at now_s, companion monotonic; default now)."""
        return self._counters.as_dict(self._clock() if now_s is None else now_s)

    async def close(self) -> None:
        """Stop: the frames() iterator ends at its next step."""
        self._closed = True


# ---------------------------------------------------------------------------------------------------
# camera through OpenCV


def _capture_api(source: int | str) -> int:
    if isinstance(source, str) and "!" in source and "appsink" in source:
        return cv2.CAP_GSTREAMER
    return cv2.CAP_ANY


class VideoCaptureSource(FrameSource):
    """A camera through cv2.VideoCapture (module docstring).

    source: device index, file path, URL or GStreamer pipeline. latency_s: subtracted from the arrival
    time (exposure to arrival; measure it once per camera). reconnect_s: wait before reopening after a
    failure or the end of the stream. queue_size: frames waiting for the event loop (the oldest is
    dropped and counted when full). capture_factory(source, api) -> an object with isOpened(), read(),
    get(prop) and release() (tests give a fake one).
    """

    kinds = ("rgb",)

    def __init__(self, source: int | str, name: str = "camera", latency_s: float = 0.0, reconnect_s: float = 1.0,
                 queue_size: int = 2, capture_factory: Callable | None = None,
                 clock: Callable[[], float] = time.monotonic):
        super().__init__(name, clock)
        if isinstance(source, bool) or not isinstance(source, (int, str)) or source == "":
            raise ValueError(f"camera source {source!r}: must be a device index, a file, a URL or a pipeline")
        self.source = source
        self.latency_s = float(latency_s)
        self.reconnect_s = float(reconnect_s)
        self._factory = capture_factory or (lambda src, api: cv2.VideoCapture(src, api))
        self._queue: collections.deque[SensorFrame] = collections.deque()
        self._queue_size = max(1, int(queue_size))
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._wake: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._is_file = isinstance(source, str) and os.path.isfile(source)

    async def frames(self) -> AsyncIterator[SensorFrame]:
        self._loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=f"capture-{self.name}", daemon=True)
            self._thread.start()
        try:
            while not self._closed:
                with self._lock:
                    frame = self._queue.popleft() if self._queue else None
                if frame is not None:
                    yield frame
                    continue
                self._wake.clear()
                with self._lock:
                    if self._queue:
                        continue
                await self._wake.wait()
        finally:
            self._stop.set()

    async def close(self) -> None:
        await super().close()
        self._stop.set()
        if self._wake is not None:
            self._wake.set()
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, 5.0)

    # -- the capture thread ------------------------------------------------------------------------

    def _run(self) -> None:
        c = self._counters
        first = True
        while not self._stop.is_set():
            if not first:
                if self._stop.wait(self.reconnect_s):
                    break
            first = False
            try:
                cap = self._factory(self.source, _capture_api(self.source))
            except Exception as exc:  # noqa: BLE001 - a broken backend must not kill the thread
                cap = None
                log.warning("camera_open_failed", source=self.name, error=str(exc))
            if cap is None or not cap.isOpened():
                c.connect_failures += 1
                if cap is not None:
                    cap.release()
                continue
            c.connected = True
            log.info("camera_opened", source=self.name)
            try:
                self._read_until_failure(cap)
            except Exception as exc:  # noqa: BLE001 - a backend error (cv2.error) is a stream failure
                self._count_error("capture_error")
                log.warning("camera_read_failed", source=self.name, error=f"{type(exc).__name__}: {exc}")
            finally:
                c.connected = False
                try:
                    cap.release()
                except Exception:  # noqa: BLE001
                    pass
            if not self._stop.is_set():
                c.reconnects += 1
                log.warning("camera_stream_ended", source=self.name, reconnect_in_s=self.reconnect_s)

    def _read_until_failure(self, cap) -> None:
        period_s = 0.0
        if self._is_file:
            fps = cap.get(cv2.CAP_PROP_FPS)
            period_s = 1.0 / fps if fps and math.isfinite(fps) and 0 < fps <= 1000 else 1.0 / 30.0
        next_s = time.monotonic()
        seq = 0
        while not self._stop.is_set():
            ok, image = cap.read()
            arrival = self._clock()
            if not ok or image is None:
                return
            if not (isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3
                    and image.shape[2] in (3, 4) and image.size > 0):
                if isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 2 and image.size > 0:
                    image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
                else:
                    self._count_error("bad_image")
                    continue
            code = cv2.COLOR_BGRA2RGB if image.shape[2] == 4 else cv2.COLOR_BGR2RGB
            frame = SensorFrame("rgb", arrival - self.latency_s, "companion", cv2.cvtColor(image, code), self.name,
                                seq, arrival)
            seq += 1
            self._push(frame)
            if period_s:
                next_s += period_s
                delay = next_s - time.monotonic()
                if delay < -period_s:
                    next_s, delay = time.monotonic(), 0.0
                if delay > 0 and self._stop.wait(delay):
                    return

    def counters(self, now_s: float | None = None) -> dict:
        with self._lock:  # the capture thread updates them
            return super().counters(now_s)

    def _count_error(self, reason: str) -> None:
        with self._lock:
            self._counters.count_error(reason)

    def _push(self, frame: SensorFrame) -> None:
        with self._lock:
            if len(self._queue) >= self._queue_size:
                self._queue.popleft()
                self._counters.drops += 1
            self._queue.append(frame)
            self._counters.count_frame(frame, frame.image.nbytes)
        loop, wake = self._loop, self._wake
        if loop is not None and wake is not None:
            try:
                loop.call_soon_threadsafe(wake.set)
            except RuntimeError:  # the loop closed under us
                pass


# ---------------------------------------------------------------------------------------------------
# the sensor frame stream over TCP


def sensor_frame(wf: WireFrame, source: str, arrival_s: float) -> SensorFrame:
    """A SensorFrame of a decoded wire frame (images decoded, depth in metres)."""
    kind = "rgb" if wf.kind == "rgb8" else "depth"
    clock = "vehicle" if wf.clock == "vehicle" else "companion"
    return SensorFrame(kind, wf.t_s, clock, wf.image(), source, wf.sequence, arrival_s)


class DepthStreamSource(FrameSource):
    """TCP client of the sensor frame stream (module docstring; the format: `companion.sensors.frames`).

    host, port: the sender. reconnect_s: wait before reconnecting. connect_timeout_s: for one
    connection attempt. idle_timeout_s: a connection that delivers no byte for this long is dropped
    and reopened (a sender that hung). max_payload_bytes: the largest frame accepted.
    """

    def __init__(self, host: str, port: int, name: str = "tof", reconnect_s: float = 1.0,
                 connect_timeout_s: float = 2.0, idle_timeout_s: float = 5.0,
                 max_payload_bytes: int = MAX_PAYLOAD_BYTES, clock: Callable[[], float] = time.monotonic):
        super().__init__(name, clock)
        self.host, self.port = host, int(port)
        self.reconnect_s, self.connect_timeout_s, self.idle_timeout_s = reconnect_s, connect_timeout_s, idle_timeout_s
        self.decoder = FrameDecoder(max_payload_bytes)
        self._last_seq: dict[str, int] = {}
        self._reported_errors = 0
        self._writer: asyncio.StreamWriter | None = None

    async def frames(self) -> AsyncIterator[SensorFrame]:
        c = self._counters
        attempt = 0
        while not self._closed:
            if attempt:
                await asyncio.sleep(self.reconnect_s)
                if self._closed:
                    break
            attempt += 1
            try:
                reader, writer = await open_connection(self.host, self.port, self.connect_timeout_s)
            except (OSError, asyncio.TimeoutError) as exc:
                c.connect_failures += 1
                if c.connect_failures == 1 or c.connect_failures % 30 == 0:
                    log.warning("depth_stream_connect_failed", source=self.name, host=self.host, port=self.port,
                                error=str(exc) or type(exc).__name__, failures=c.connect_failures)
                continue
            self._writer = writer
            c.connected = True
            self._last_seq.clear()
            log.info("depth_stream_connected", source=self.name, host=self.host, port=self.port)
            try:
                while not self._closed:
                    try:
                        data = await wait_for(reader.read(_READ_CHUNK), self.idle_timeout_s)
                    except asyncio.TimeoutError:
                        log.warning("depth_stream_idle", source=self.name, idle_s=self.idle_timeout_s)
                        break
                    if not data:
                        break
                    c.bytes += len(data)
                    wire = self.decoder.feed(data)
                    self._sync_errors()
                    arrival = self._clock()
                    for wf in wire:
                        frame = self._frame(wf, arrival)
                        if frame is not None:
                            yield frame
            except (OSError, ConnectionError) as exc:
                log.warning("depth_stream_error", source=self.name, error=str(exc) or type(exc).__name__)
            finally:
                c.connected = False
                self._writer = None
                writer.close()
                self.decoder.reset()
                self._sync_errors()
            if not self._closed:
                c.reconnects += 1
                log.warning("depth_stream_lost", source=self.name, reconnect_in_s=self.reconnect_s,
                            reconnects=c.reconnects)

    async def close(self) -> None:
        await super().close()
        if self._writer is not None:
            self._writer.close()

    def _frame(self, wf: WireFrame, arrival: float) -> SensorFrame | None:
        c = self._counters
        last = self._last_seq.get(wf.kind)
        if last is not None:
            gap = (wf.sequence - last - 1) % 2 ** 32
            if 0 < gap < 2 ** 31:  # larger: the sender restarted its numbering
                c.drops += gap
        self._last_seq[wf.kind] = wf.sequence
        try:
            frame = sensor_frame(wf, self.name, arrival)
        except (ValueError, TypeError) as exc:  # cannot happen for a checked frame; never crash on one
            c.count_error("bad_image")
            log.warning("depth_stream_bad_image", source=self.name, error=str(exc))
            return None
        # Bytes are counted as they arrive (c.bytes); count the frame without adding them again.
        c.count_frame(frame, 0)
        return frame

    def _sync_errors(self) -> None:
        """Mirror the decoder's refusals into the counters; log the first and then every 100 more."""
        c = self._counters
        for reason, n in self.decoder.errors.items():
            c.count_error(reason, n - c.errors.get(reason, 0))
        new = c.decode_errors - self._reported_errors
        if new > 0 and (self._reported_errors == 0 or new >= 100):
            log.warning("depth_stream_decode_errors", source=self.name, errors=dict(c.errors),
                        bytes_skipped=self.decoder.bytes_skipped)
            self._reported_errors = c.decode_errors


# ---------------------------------------------------------------------------------------------------
# replay of a TUM RGB-D recording


def _list_file(path: Path) -> list[tuple[float, str]]:
    rows = []
    with open(path) as f:
        for line in f:
            words = line.split()
            if len(words) == 2 and not line.startswith("#"):
                rows.append((float(words[0]), words[1]))
    return rows


class TumReplaySource(FrameSource):
    """A TUM RGB-D recording replayed as frames (module docstring).

    root: the recording. rate: replay speed as a multiple of real time (1.0 = as recorded; 0 = as
    fast as the consumer takes them). intrinsics: for a recording without intrinsics.yaml (the TUM
    benchmark), the camera's (`mapping.tum.open_recording`). Raises `mapping.tum.RecordingError` when
    the recording cannot be read. Unreadable images are counted (decode_errors) and skipped.
    """

    def __init__(self, root, rate: float = 1.0, intrinsics: Intrinsics | None = None, name: str = "replay",
                 clock: Callable[[], float] = time.monotonic):
        super().__init__(name, clock)
        if not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate >= 0):
            raise ValueError(f"replay rate {rate!r}: must be a finite number >= 0")
        self.root = Path(root)
        self.rate = float(rate)
        self.recording = open_recording(self.root, intrinsics)
        self.rgb_mount = self.recording.rgb_mount
        self.depth_mount = self.recording.depth_mount
        entries = [(t, "rgb", f) for t, f in _list_file(self.root / "rgb.txt")]
        entries += [(t, "depth", f) for t, f in _list_file(self.root / "depth.txt")]
        self._entries = sorted(entries, key=lambda e: (e[0], e[1]))

    def pose_history(self, max_gap_s: float = math.inf) -> PoseHistory:
        """The recording's poses as a PoseHistory (its clock is the frames' "vehicle" clock)."""
        rec = self.recording
        hist = PoseHistory(capacity=max(2, len(rec.pose_t)), max_gap_s=max_gap_s)
        for t, p, q in zip(rec.pose_t, rec.pose_p, rec.pose_q):
            hist.add(float(t), p, q)
        return hist

    async def _pace(self, t_s: float, t0: float, start: float) -> None:
        if self.rate > 0:
            delay = start + (t_s - t0) / self.rate - asyncio.get_running_loop().time()
            if delay > 0:
                await asyncio.sleep(delay)

    async def frames(self) -> AsyncIterator[SensorFrame]:
        c = self._counters
        if not self._entries:
            return
        t0, start = self._entries[0][0], asyncio.get_running_loop().time()
        for seq, (t, kind, rel) in enumerate(self._entries):
            if self._closed:
                return
            await self._pace(t, t0, start)
            image = await asyncio.to_thread(self._read, kind, rel)
            if image is None:
                c.count_error(f"unreadable_{kind}")
                continue
            frame = SensorFrame(kind, t, "vehicle", image, self.name, seq, self._clock())
            c.count_frame(frame, image.nbytes)
            yield frame

    async def keyframes(self) -> AsyncIterator[Keyframe]:
        """The recording's associated frames as keyframes (pose from the recording), paced at rate."""
        c = self._counters
        frames = self.recording.frames
        if not frames:
            return
        t0, start = frames[0][0], asyncio.get_running_loop().time()
        it = iter(self.recording.keyframes())
        for t, _, _ in frames:
            if self._closed:
                return
            await self._pace(t, t0, start)
            try:
                kf = await asyncio.to_thread(next, it, None)
            except ValueError as exc:  # RecordingError: an unreadable image ends the replay
                c.count_error("unreadable_keyframe")
                log.warning("replay_unreadable", source=self.name, error=str(exc))
                return
            if kf is None:
                return
            c.frames += 1
            c.bytes += kf.rgb.nbytes + kf.depth_m.nbytes
            c.last_frame_s = self._clock()
            yield kf

    def _read(self, kind: str, rel: str) -> np.ndarray | None:
        path = str(self.root / rel)
        if kind == "rgb":
            img = cv2.imread(path, cv2.IMREAD_COLOR)
            return None if img is None else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        d16 = cv2.imread(path, cv2.IMREAD_UNCHANGED)
        if d16 is None or d16.dtype != np.uint16 or d16.ndim != 2:
            return None
        return d16.astype(np.float32) / np.float32(self.recording.depth_factor)
