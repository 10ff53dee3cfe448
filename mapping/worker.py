"""The mapping worker: a spawned process that owns the mapper (torch, the optimiser), and the
daemon-side handle that feeds it keyframes, watches it and restarts it.

    worker = MappingWorker(WorkerConfig(prior_ply_path="prior.ply"))
    worker.start()
    follower = MapFollower(worker.reader, lambda emap, meta: safety_filter.update_map(emap)).start()
    ...
    worker.submit(keyframe)          # never blocks; drops the oldest queued keyframe when full
    worker.poll()                    # periodically (e.g. 10 Hz): events, liveness, restarts
    worker.request_save("map.ply")   # 3DGS PLY, written by the worker
    ...
    follower.stop(); worker.stop(save_path="map.ply")

Process boundary (SPEC.md section 2): the parent and the child exchange only keyframes (plain
arrays and frozen dataclasses; a depth-only keyframe's rgb and rgb_mount are None), small tuples of
numbers and strings, and the map itself through the shared-memory snapshot segment
(`mapping.snapshot`). The parent creates and owns that segment, so it
outlives any worker: if the worker dies, the last snapshot stays readable, the filter keeps using it,
and the restarted worker is seeded from it (its geometry and colour; higher SH coefficients and the
work since the last publish, at most 1 / publish_max_hz of mapping, are lost).

Queues: keyframes wait in a bounded deque in the parent (drop-oldest, counted), and are handed to the
child through a multiprocessing queue of size 1, with put_nowait only, so `submit` and `poll` never
block on the child. A feeder thread of the parent hands the next waiting keyframe over as soon as the
child has taken the previous one (it retries every FEED_POLL_S while one waits, and sleeps otherwise),
so a keyframe does not wait for the next submit or poll. On stop, the child first maps every keyframe that was
handed over (the stop command, on its own queue, can overtake one still in the keyframe queue's pipe). Each worker incarnation gets fresh queues: a process killed while using a
multiprocessing queue can leave it locked or holding a partial message, so the parent never reads a
dead worker's keyframe queue, and the child's events are kept below PIPE_BUF (4096 bytes) so that
every event is one atomic pipe write and the parent never sees half of one.

Logs (structlog, from the parent, so they are in the daemon's JSON format): mapping_worker_started,
mapping_worker_died (exitcode), mapping_worker_restarting, mapping_error, snapshot_capacity_exceeded,
map_saved, map_save_failed, mapping_worker_stopped. What mapping code logs inside the worker process
itself (rasterizer_backend) goes where WorkerConfig.log_setup configured it there.
"""

from __future__ import annotations

import collections
import dataclasses
import importlib
import multiprocessing as mp
import os
import queue
import shutil
import signal
import sys
import tempfile
import threading
import time
import traceback
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import structlog

from .snapshot import SnapshotCapacityError, SnapshotError, SnapshotReader, SnapshotWriter, to_gaussians

STOP_DRAIN_S = 2.0  # on stop, the child waits at most this for a keyframe handed over before the stop command
#: Child exit codes (anything else: a crash, or a signal as -signum).
EXIT_OK = 0
EXIT_FATAL = 2  # could not start: the mapper factory failed to import or construct, segment missing
EXIT_MAPPER_FAILING = 3  # max_consecutive_errors mapper calls failed in a row
EXIT_WRITER_TAKEN_OVER = 4  # another writer attached to the snapshot segment

#: UTF-8 bytes of one text (an error message, a path) in an event, and of a traceback's end. An event
#: carries at most two texts, so it stays well below PIPE_BUF (4096 bytes, pickled) whatever the script.
_EVENT_TEXT_MAX_BYTES = 600
_EVENT_TRACE_MAX_BYTES = 400
#: Keyframes whose stage times the parent keeps (`MappingWorker.keyframe_stages`), and a published
#: event carries at most (its keyframes seeded since the last publish: normally one).
_STAGES_KEPT = 256
_STAGES_PER_EVENT = 16
#: How often the parent's feeder thread retries handing a waiting keyframe to a busy worker, s.
FEED_POLL_S = 0.005


@dataclass(frozen=True)
class WorkerConfig:
    """How the mapping worker runs.

    mapper_factory: "module:callable" (or a picklable top-level callable) called as
        factory(mapper_config, prior) in the child, returning an object with add_keyframe(kf) -> int,
        refine(iterations) -> None and gaussians() -> Gaussians. Imported in the child only.
    mapper_config: passed to the factory as is (must pickle).
    capacity: max Gaussians in a snapshot; a bigger map is not published (counted, logged).
        Shared memory: 104 bytes x capacity x n_slots, reserved at start (1M x 3 = 312 MB).
    n_slots: snapshot slots (>= 2); a reader is lapped only if it is slower than n_slots - 1 publishes.
    queue_size: keyframes waiting for the worker (plus one in flight); the oldest is dropped when full.
    publish_max_hz: snapshots per second at most, and only when the map changed (a seeded keyframe is
        published at once, whatever the rate: new surfaces first). Each one costs the
        daemon an EllipsoidSet and a filter index build (hundreds of ms at 300K Gaussians on 2 cores:
        `mapping.snapshot.bench`), so keep it low.
    refine_iterations: optimiser iterations per refine call. Refinement runs while no keyframe waits,
        and the worker takes a waiting keyframe between any two iterations (the mapper is called
        one iteration at a time), so the size of a call never delays seeding.
    idle_refine_calls: refine calls after the newest keyframe before the worker idles (0: never
        refine without new keyframes); a new keyframe starts a fresh count (the call it interrupted
        is not finished).
    confidence_scale: semi-axes = exp(log_scales) x this (SPEC.md section 3); divided out again when a
        restarted worker is seeded from a snapshot.
    torch_threads: torch intra-op threads in the worker (also OMP/MKL_NUM_THREADS); 1 leaves the
        other core to the daemon on a 2-core computer.
    nice: niceness increment of the worker process (0..19), so the control loop wins the CPU.
    max_consecutive_errors: mapper calls failing in a row before the worker exits with
        EXIT_MAPPER_FAILING and is restarted (each failure is logged and counted; one success resets it).
    stop_timeout_s: how long stop() waits for a clean exit (and the final save) before terminating, s.
    restart_backoff_s, restart_backoff_max_s: delay before restarting a worker that died within
        stable_after_s of starting, doubling per such death up to the max, s. The first death of a
        worker that ran stable_after_s restarts it at once.
    stable_after_s: see restart_backoff_s, s.
    prior_ply_path: a 3DGS PLY loaded as the prior map by a worker that has no snapshot to seed from.
    idle_wait_s: how long an idle worker waits for a keyframe before checking commands again, s.
    free_space: None (no record of observed space), or a `mapping.free_space.FreeSpaceConfig`: the worker
        carves every keyframe it maps into the record of observed free space, frees the ball of
        vehicle_free_m (m) around a keyframe's body position that is outside it (`_Child.carve`), and writes the record
        with its frontier to record_path (npz, atomically) before each publish that follows a change, so a
        reader that sees the snapshot finds the record at least as new. A restarted worker continues from
        that file; a first worker from the record saved beside prior_ply_path (`free_space.record_path`),
        or an empty one (a missing file is no error; an unreadable one is reported, where="free_space").
        `MappingWorker.free_column` frees a vertical column (the take-off). Saves write the record beside
        the PLY.
    record_path: the file of the live record; None: the handle picks one beside the snapshot segment
        (/dev/shm on Linux) and removes it on stop.
    log_setup: None, or a picklable top-level callable (e.g. functools.partial of a module-level
        function) that the worker process calls with no arguments before anything else can log
        (after setting the thread variables above, before the mapper is imported): the spawned
        process starts with no logging configuration of its own, so without it what mapping code logs
        there (e.g. `mapping.rasterize`'s rasterizer_backend) is structlog's default console format on
        the inherited stdout. The daemon passes `companion.service.logging_setup.worker_log_setup(level)`
        (its JSON lines, its stream); this package never imports companion. If it raises, the worker
        reports it (mapping_error, where="log_setup", counted in log_setup_errors) and maps on with
        structlog's default output: a logging problem is no reason to stop the map growing.
    """

    mapper_factory: Any = "mapping.mapper:Mapper"
    mapper_config: Any = None
    capacity: int = 1_000_000
    n_slots: int = 3
    queue_size: int = 4
    publish_max_hz: float = 2.0
    refine_iterations: int = 10
    idle_refine_calls: int = 50
    confidence_scale: float = 1.0
    torch_threads: int = 1
    nice: int = 10
    max_consecutive_errors: int = 5
    stop_timeout_s: float = 10.0
    restart_backoff_s: float = 1.0
    restart_backoff_max_s: float = 30.0
    stable_after_s: float = 30.0
    prior_ply_path: str | None = None
    idle_wait_s: float = 0.05
    free_space: Any = None
    vehicle_free_m: float = 0.0
    record_path: str | None = None
    log_setup: Any = None

    def __post_init__(self):
        def need(ok: bool, name: str, allowed: str):
            if not ok:
                raise ValueError(f"mapping worker {name}={getattr(self, name)!r}: must be {allowed}")

        need(isinstance(self.mapper_factory, str) and ":" in self.mapper_factory or callable(self.mapper_factory),
             "mapper_factory", "'module:callable' or a top-level callable")
        need(self.log_setup is None or callable(self.log_setup), "log_setup", "None or a top-level callable")
        need(self.capacity >= 1, "capacity", ">= 1")
        need(self.n_slots >= 2, "n_slots", ">= 2")
        need(self.queue_size >= 1, "queue_size", ">= 1")
        need(self.publish_max_hz > 0, "publish_max_hz", "> 0")
        need(self.refine_iterations >= 0, "refine_iterations", ">= 0")
        need(self.idle_refine_calls >= 0, "idle_refine_calls", ">= 0")
        need(self.confidence_scale > 0, "confidence_scale", "> 0")
        need(self.torch_threads >= 1, "torch_threads", ">= 1")
        need(0 <= self.nice <= 19, "nice", "in 0..19")
        need(self.max_consecutive_errors >= 1, "max_consecutive_errors", ">= 1")
        need(self.vehicle_free_m >= 0, "vehicle_free_m", ">= 0")
        for name in ("stop_timeout_s", "restart_backoff_s", "restart_backoff_max_s", "stable_after_s", "idle_wait_s"):
            need(getattr(self, name) >= 0, name, ">= 0")


def resolve_factory(factory: Any) -> Callable:
    """The callable named by "module:attr" (or the callable itself)."""
    if callable(factory):
        return factory
    module, _, attr = str(factory).partition(":")
    obj: Any = importlib.import_module(module)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


class MappingWorker:
    """Daemon-side handle of the mapping worker process (see the module docstring).

    Creating it creates the snapshot segment (`snapshot_name`, read it through `reader`); `stop()`
    removes it. All methods return promptly except `stop`, which waits up to stop_timeout_s.
    `submit` may be called from any thread; `poll`, `request_save` and `stop` from one.
    """

    def __init__(self, config: WorkerConfig | None = None, snapshot_name: str | None = None):
        self.config = config or WorkerConfig()
        self._ctx = mp.get_context("spawn")
        self._log = structlog.get_logger().bind(part="mapping_worker")
        self._owner = SnapshotWriter(snapshot_name, self.config.capacity, self.config.n_slots)
        self.snapshot_name = self._owner.name
        if self.config.free_space is not None and self.config.record_path is None:
            shm = "/dev/shm" if os.path.isdir("/dev/shm") else tempfile.gettempdir()
            self.config = dataclasses.replace(self.config,
                                              record_path=os.path.join(shm, f"{self.snapshot_name}.free.npz"))
            self._owns_record = True
        else:
            self._owns_record = False
        #: The live record of observed space (WorkerConfig.free_space), None without one.
        self.record_path: str | None = self.config.record_path
        self.reader = SnapshotReader(self.snapshot_name)
        self._pending: collections.deque = collections.deque()
        self._lock = threading.Lock()
        self._feed_wake = threading.Event()
        self._feeder: threading.Thread | None = None
        self._proc = None
        self._wire = self._commands = self._events = None
        self._incarnation = 0
        self._started_at = 0.0
        self._restart_at: float | None = None
        self._quick_deaths = 0
        self._stopped = False
        self._ready = False
        self._save_results: dict[str, bool] = {}
        self._c = dict(submitted=0, dropped=0, sent=0, restarts=0, snapshots_published=0, mapper_errors=0,
                       publish_errors=0, log_setup_errors=0, saves_ok=0, saves_failed=0, keyframes_mapped=0, gaussians=0,
                       free_voxels=0, frontier_faces=0, free_space_errors=0)
        self._keyframes_before = 0  # keyframes mapped by earlier incarnations
        self._sent_incarnation = 0  # keyframes handed to this incarnation's queue
        self._closing = False  # stop() under way: no more keyframes handed over
        # Stage times (monotonic s, system-wide) of the recent keyframes by t_s: `keyframe_stages`.
        self._stages: collections.OrderedDict[float, dict] = collections.OrderedDict()
        self._keyframes_now = 0
        self.last_error = ""
        self.last_exitcode: int | None = None
        self.last_saved_path = ""

    # -- lifecycle -----------------------------------------------------------------------------

    def start(self) -> None:
        """Spawn the worker (returns once the process is launched; it seeds and imports in the background)."""
        if self._stopped:
            raise RuntimeError("mapping worker was stopped; make a new MappingWorker")
        if self._proc is not None and self._proc.exitcode is None:
            return
        self._incarnation += 1
        wire, commands, events = self._ctx.Queue(maxsize=1), self._ctx.Queue(), self._ctx.Queue()
        # What the parent puts is disposable, so its exit never waits for a queue's feeder thread: a
        # keyframe is megabytes, a stalled or dead worker leaves it half-written in the pipe, and this
        # process holds the pipe's read end too, so the write neither finishes nor fails. Without this,
        # a process that exits before stop() (the daemon leaves a stuck stop behind) hangs at exit.
        wire.cancel_join_thread()
        commands.cancel_join_thread()
        proc = self._ctx.Process(target=_child_main, name=f"mapping-worker-{self._incarnation}", daemon=True,
                                 args=(self.config, self.snapshot_name, wire, commands, events, self._incarnation))
        self._ready = False
        proc.start()
        with self._lock:  # submit() on another thread pumps into the new queue from now on
            self._proc, self._wire, self._commands, self._events = proc, wire, commands, events
            self._sent_incarnation = 0
        self._started_at = time.monotonic()
        self._restart_at = None
        if self._feeder is None:
            self._feeder = threading.Thread(target=self._feed, name="mapping-feeder", daemon=True)
            self._feeder.start()
        self._feed_wake.set()  # keyframes that waited for this worker

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def is_alive(self) -> bool:
        return self._proc is not None and self._proc.exitcode is None

    @property
    def ready(self) -> bool:
        """The current worker has built its mapper and is taking keyframes."""
        return self._ready and self.is_alive()

    def submit(self, keyframe) -> bool:
        """Queue a keyframe for the worker; never blocks. Drops (and counts) the oldest waiting one when
        the queue is full. False (and counted as dropped) only after stop()."""
        with self._lock:
            self._c["submitted"] += 1
            if self._stopped:
                self._c["dropped"] += 1
                return False
            if len(self._pending) >= self.config.queue_size:
                self._pending.popleft()
                self._c["dropped"] += 1
            self._pending.append(keyframe)
            self._stage(getattr(keyframe, "t_s", None), "submitted")
            self._pump()
            if self._pending:
                self._feed_wake.set()
        return True

    def _pump(self) -> None:
        """Hand waiting keyframes to the worker while its size-1 queue has room (put_nowait only)."""
        wire, proc = self._wire, self._proc
        if wire is None or proc is None or proc.exitcode is not None or self._closing:
            return
        while self._pending:
            try:
                wire.put_nowait(self._pending[0])
            except queue.Full:
                return
            except (ValueError, OSError):  # queue closed under us (stop); the frame stays pending
                return
            kf = self._pending.popleft()
            self._c["sent"] += 1
            self._sent_incarnation += 1
            self._stage(getattr(kf, "t_s", None), "sent")

    def _feed(self) -> None:
        """The feeder thread: hands waiting keyframes over while the worker takes them (module
        docstring). It never holds the lock while it waits, so submit stays non-blocking."""
        while not self._stopped:
            self._feed_wake.clear()
            with self._lock:
                self._pump()
                waiting = bool(self._pending) and self._wire is not None and self.is_alive()
            # A waiting keyframe: retry soon. None, or no worker to take it: sleep until submit()
            # or start() wakes this thread.
            self._feed_wake.wait(FEED_POLL_S if waiting else None)

    def _stage(self, t_s: float | None, stage: str, at_s: float | None = None) -> None:
        if t_s is None:
            return
        rec = self._stages.get(t_s)
        if rec is None:
            rec = self._stages[t_s] = {"t_s": t_s}
            while len(self._stages) > _STAGES_KEPT:
                self._stages.popitem(last=False)
        rec[stage] = time.monotonic() if at_s is None else at_s

    def keyframe_stages(self) -> list[dict]:
        """The recent keyframes (at most 256, oldest first), each a dict of t_s (its time, the clock of
        Keyframe.t_s) and the monotonic time (s, system-wide) of each stage it reached: submitted (to
        this handle), sent (handed to the worker's queue), received (by the worker), seeded,
        published (the end of the first publish that included it) and version (that snapshot's)."""
        with self._lock:
            return [dict(r) for r in self._stages.values()]

    def poll(self) -> bool:
        """Process the worker's events, notice a dead worker and restart it (with backoff), hand over
        waiting keyframes. Call it periodically; returns whether a worker is running."""
        if self._stopped:
            return False
        self._drain_events()
        now = time.monotonic()
        if self._proc is not None and self._proc.exitcode is not None and self._restart_at is None:
            self._on_death(now)
        if self._restart_at is not None and now >= self._restart_at:
            self._c["restarts"] += 1
            self.start()
        with self._lock:
            self._pump()
        return self.is_alive()

    def _on_death(self, now: float, restart: bool = True) -> None:
        code = self._proc.exitcode
        self.last_exitcode = code
        self._drain_events()  # complete events only (atomic writes); the worker is gone
        self._discard_queues()
        self._ready = False
        self._keyframes_before += self._keyframes_now
        self._keyframes_now = 0
        ran_s = now - self._started_at
        if not restart:
            self._log.error("mapping_worker_died", exitcode=code, pid=self._proc.pid, ran_s=round(ran_s, 3),
                            restarts=self._c["restarts"], last_snapshot_version=self.reader.latest_version(),
                            last_error=self.last_error, restart_in_s=None)
            return
        self._quick_deaths = self._quick_deaths + 1 if ran_s < self.config.stable_after_s else 1
        delay = 0.0 if self._quick_deaths <= 1 else min(self.config.restart_backoff_max_s,
                                                          self.config.restart_backoff_s * 2 ** (self._quick_deaths - 2))
        self._restart_at = now + delay
        self._log.error("mapping_worker_died", exitcode=code, pid=self._proc.pid, ran_s=round(ran_s, 3),
                        restarts=self._c["restarts"], last_snapshot_version=self.reader.latest_version(),
                        last_error=self.last_error, restart_in_s=delay)
        if delay > 0:
            self._log.warning("mapping_worker_restarting", delay_s=delay, quick_deaths=self._quick_deaths)

    def _discard_queues(self) -> None:
        with self._lock:
            queues = (self._wire, self._commands, self._events)
            self._wire = self._commands = self._events = None
        for q in queues:
            if q is not None:
                q.cancel_join_thread()  # never wait at exit for a feeder blocked on a dead reader
                q.close()

    def request_save(self, path: str | os.PathLike) -> bool:
        """Ask the worker to write its map as 3DGS PLY to `path` (atomically: temp file, then rename).
        Returns False if no worker is running; the result arrives as a map_saved / map_save_failed
        log line and in counters() (saves_ok, saves_failed, last_saved_path)."""
        if not self.is_alive() or self._commands is None:
            return False
        self._commands.put(("save", str(path)))
        return True

    def free_column(self, base_ned, radius_m: float, height_m: float) -> bool:
        """Ask the worker to count the vertical column from base_ned (m NED) up height_m, radius_m across, as
        observed free (the take-off: WorkerConfig.free_space); it publishes the record at once. False if no
        worker is running or it keeps no record."""
        if self.config.free_space is None or not self.is_alive() or self._commands is None:
            return False
        self._commands.put(("free_column", tuple(float(x) for x in base_ned), float(radius_m), float(height_m)))
        return True

    def save_result(self, path: str | os.PathLike) -> bool | None:
        """True / False once the save to `path` finished / failed; None while pending."""
        return self._save_results.get(str(path))

    def stop(self, save_path: str | os.PathLike | None = None, timeout_s: float | None = None) -> None:
        """Stop the worker: it saves the map to `save_path` (if given) and exits; after `timeout_s`
        (default stop_timeout_s) it is terminated, then killed. If the worker could not save, the last
        snapshot is saved instead (geometry and colour). Removes the snapshot segment. Idempotent."""
        if self._stopped:
            return
        timeout_s = self.config.stop_timeout_s if timeout_s is None else timeout_s
        self._drain_events()
        if self._proc is not None and self._proc.exitcode is not None and self._restart_at is None \
                and self._wire is not None:
            self._on_death(time.monotonic(), restart=False)  # died since the last poll
        if self.is_alive() and self._commands is not None:
            with self._lock:  # what was handed over is mapped before the save: the child waits for it
                self._closing = True
                sent = self._sent_incarnation
            self._commands.put(("stop", None if save_path is None else str(save_path), sent))
            self._proc.join(timeout_s)
            if self._proc.exitcode is None:
                self._log.warning("mapping_worker_stop_timeout", timeout_s=timeout_s, pid=self._proc.pid)
                self._proc.terminate()
                self._proc.join(2.0)
                if self._proc.exitcode is None:
                    self._proc.kill()
                    self._proc.join()
        self._drain_events()
        self._stopped = True
        self._feed_wake.set()
        if self._feeder is not None:
            self._feeder.join(1.0)
        if save_path is not None and not self.save_result(save_path):
            self._save_from_snapshot(str(save_path))
        self._discard_queues()
        self._log.info("mapping_worker_stopped", exitcode=None if self._proc is None else self._proc.exitcode,
                       **self.counters())
        self.reader.close()
        self._owner.unlink()
        self._owner.close()
        if self._owns_record and self.record_path is not None and os.path.exists(self.record_path):
            os.unlink(self.record_path)

    def _save_from_snapshot(self, path: str) -> None:
        from .ply import write_ply

        try:
            got = self.reader.read_copy()
            if got is None:
                raise SnapshotError("no snapshot was ever published")
            g = to_gaussians(got[0], self.config.confidence_scale)
            _write_atomically(path, g, write_ply)
            if self.record_path is not None and os.path.exists(self.record_path):
                from .free_space import record_path

                shutil.copyfile(self.record_path, record_path(path))
        except Exception as exc:  # noqa: BLE001 - reported, never raised out of shutdown
            self._c["saves_failed"] += 1
            self._log.error("map_save_failed", path=path, source="snapshot", error=f"{type(exc).__name__}: {exc}")
            return
        self._c["saves_ok"] += 1
        self.last_saved_path = path
        self._save_results[path] = True
        self._log.info("map_saved", path=path, gaussians=len(g), source="snapshot", version=got[1].version)

    # -- events from the worker ------------------------------------------------------------------

    def _drain_events(self) -> None:
        while self._events is not None:
            try:
                event = self._events.get_nowait()
            except queue.Empty:
                return
            except (OSError, EOFError, ValueError):
                return
            self._on_event(event)

    def _on_event(self, event: tuple) -> None:
        kind, info = event[0], event[1]
        c = self._c
        if kind == "started":
            self._ready = True
            self._log.info("mapping_worker_started", **info)
        elif kind == "published":
            c["snapshots_published"] += 1
            with self._lock:
                for t_s, received, seeded in info.get("seeded", ()):
                    self._stage(t_s, "received", received)
                    self._stage(t_s, "seeded", seeded)
                    self._stage(t_s, "published", info["published_s"])
                    self._stage(t_s, "version", info["version"])
            c["gaussians"], self._keyframes_now = info["gaussians"], info["keyframes"]
            c["free_voxels"], c["frontier_faces"] = info.get("free_voxels", 0), info.get("frontier_faces", 0)
            c["keyframes_mapped"] = self._keyframes_before + self._keyframes_now
        elif kind == "error":
            if info["where"] == "publish":
                c["publish_errors"] += 1
            elif info["where"] == "free_space":
                c["free_space_errors"] += 1
            elif info["where"] == "log_setup":
                c["log_setup_errors"] += 1
            else:
                c["mapper_errors"] += 1
            self.last_error = info["error"]
            name = "snapshot_capacity_exceeded" if info.get("capacity") else "mapping_error"
            self._log.error(name, **info)
        elif kind == "saved":
            self._save_results[info["path"]] = info["ok"]
            if info["ok"]:
                c["saves_ok"] += 1
                self.last_saved_path = info["path"]
                self._log.info("map_saved", source="worker", **info)
            else:
                c["saves_failed"] += 1
                self._log.error("map_save_failed", source="worker", **info)
        elif kind == "fatal":
            self.last_error = info["error"]
            self._log.error("mapping_worker_fatal", **info)

    def counters(self) -> dict:
        """Counts since creation: submitted, dropped (keyframes never handed to a worker), sent,
        restarts, snapshots_published, mapper_errors, publish_errors, log_setup_errors, saves_ok, saves_failed,
        keyframes_mapped and gaussians (as of the last publish), plus the current state."""
        with self._lock:
            queued = len(self._pending)
        out = dict(self._c, queued=queued, alive=self.is_alive(), pid=self.pid, incarnation=self._incarnation,
                   last_error=self.last_error, last_exitcode=self.last_exitcode, last_saved_path=self.last_saved_path)
        if not self._stopped:
            out["snapshot_version"] = self.reader.latest_version()
            out["refused_publishes"] = self.reader.refused_publishes()
        return out


def _write_atomically(path: str, g, write_ply) -> None:
    tmp = f"{path}.tmp{os.getpid()}"
    try:
        write_ply(tmp, g)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


# -- the worker process ------------------------------------------------------------------------------


class _Child:
    """State of the worker process's loop."""

    def __init__(self, config: WorkerConfig, snapshot_name: str, wire, commands, events, incarnation: int):
        self.c = config
        self.wire, self.commands, self.events = wire, commands, events
        self.incarnation = incarnation
        self.writer = SnapshotWriter(snapshot_name, create=False)
        self.mapper = None
        self.changed = False
        self.map_time_s = 0.0
        self.keyframes = 0
        self.refine_calls_left = 0
        self.iterations_left = 0  # of the refine call under way
        self.consecutive_errors = 0
        self.last_publish = -float("inf")
        self.unpublished: list[tuple[float, float, float]] = []  # (t_s, received, seeded) since the last publish
        self.free = None  # mapping.free_space.FreeSpace (WorkerConfig.free_space)
        self.free_changed = False  # not written to record_path yet

    def send(self, kind: str, **info) -> None:
        self.events.put(_event(kind, **info))

    def build_mapper(self, snapshot_name: str) -> None:
        prior, seeded_version, source = None, 0, "none"
        with SnapshotReader(snapshot_name) as reader:
            got = reader.read_copy()
        if got is not None:
            view, meta = got
            prior, seeded_version, source = to_gaussians(view, self.c.confidence_scale), meta.version, "snapshot"
            self.map_time_s = meta.timestamp_s
        elif self.c.prior_ply_path:
            from .ply import read_ply

            prior, source = read_ply(self.c.prior_ply_path), "ply"
            self.changed = True  # not in shared memory yet
        factory = resolve_factory(self.c.mapper_factory)
        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(self.c.torch_threads)
        self.mapper = factory(self.c.mapper_config, prior)
        record = self.load_record()
        self.send("started", free_space=record, pid=os.getpid(), incarnation=self.incarnation, prior=source,
                  prior_gaussians=0 if prior is None else len(prior), seeded_from_version=seeded_version)

    def load_record(self) -> str:
        """The record of observed space to continue (WorkerConfig.free_space); says where it came from."""
        if self.c.free_space is None:
            return "off"
        from .free_space import FreeSpace, load, record_path

        self.free = FreeSpace(self.c.free_space.voxel_m)
        for source, path in (("live", self.c.record_path),
                             ("prior", record_path(self.c.prior_ply_path) if self.c.prior_ply_path else None)):
            if not path:
                continue
            try:
                free = load(path)
            except FileNotFoundError:
                continue
            except ValueError as exc:
                self.send("error", where="free_space", error=str(exc))
                continue
            if abs(free.voxel_m - self.free.voxel_m) > 1e-12:
                self.send("error", where="free_space",
                          error=f"observed-space record {path} has {free.voxel_m} m voxels, not {self.free.voxel_m}")
                continue
            self.free, self.free_changed = free, source != "live"
            return source
        return "empty"

    def carve(self, kf) -> None:
        """What the keyframe observed into the record of observed space; and, when the vehicle's body position
        is outside observed space (the first keyframe of a flight; a record that does not reach it), the ball
        of vehicle_free_m around it: the vehicle is there. Only then: freed at every keyframe, the ball would
        let a vehicle that backs up to its edge free the next one further back, ratcheting into space no
        sensor saw."""
        if self.free is None:
            return
        outside = not self.free.contains(np.asarray(kf.p_ned, dtype=np.float64)[None])[0]  # before this keyframe's rays
        new = self.free.carve_keyframe(kf, self.c.free_space)
        if self.c.vehicle_free_m > 0 and outside:
            new += self.free.mark_ball(kf.p_ned, self.c.vehicle_free_m)
        self.free_changed |= new > 0

    def write_record(self) -> None:
        """The record and its frontier to record_path, if it changed (before the snapshot that goes with it)."""
        if self.free is None or not self.free_changed or not self.c.record_path:
            return
        from .free_space import save

        try:
            save(self.free, self.c.record_path)
        except Exception as exc:  # noqa: BLE001 - reported; the reader keeps the older record
            self.send("error", where="free_space", error=f"{type(exc).__name__}: {exc}")
            return
        self.free_changed = False

    def call(self, where: str, fn, *args) -> bool:
        """Run a mapper call; a failure is reported and counted, repeated failures end the process."""
        try:
            fn(*args)
        except Exception as exc:  # noqa: BLE001 - mapping must not die silently on one bad frame
            self.failed(where, exc)
            return False
        self.consecutive_errors = 0
        return True

    def failed(self, where: str, exc: Exception) -> None:
        self.consecutive_errors += 1
        self.send("error", where=where, error=f"{type(exc).__name__}: {exc}",
                  trace=_trace(), consecutive=self.consecutive_errors)
        if self.consecutive_errors >= self.c.max_consecutive_errors:
            raise SystemExit(EXIT_MAPPER_FAILING)

    def add(self, kf, received_s: float) -> None:
        """Seed a keyframe and publish at once: the surfaces it saw reach the filter without waiting
        for refinement, which runs only while no keyframe is waiting (run loop)."""
        self.keyframes += 1
        if self.call("add_keyframe", self.mapper.add_keyframe, kf):
            if self.free is not None:
                self.call("free_space", self.carve, kf)
            self.unpublished.append((float(kf.t_s), received_s, time.monotonic()))
            del self.unpublished[:-_STAGES_PER_EVENT]
            self.map_time_s = max(self.map_time_s, float(kf.t_s))
            self.changed = True
            self.refine_calls_left = self.c.idle_refine_calls
            self.iterations_left = self.c.refine_iterations
            self.publish(force=True)

    def take_handed_over(self, sent: int) -> None:
        """Map the keyframes the parent handed over before it asked to stop (`sent` in all), waiting at most
        STOP_DRAIN_S for one still in the queue's pipe: the stop command can overtake it."""
        deadline = time.monotonic() + STOP_DRAIN_S
        while self.keyframes < sent:
            try:
                kf = self.wire.get(timeout=max(deadline - time.monotonic(), 0.0))
            except queue.Empty:
                return
            self.add(kf, time.monotonic())

    def refine_idle(self) -> None:
        """One optimiser iteration of the refine call under way. One at a time, so that the run
        loop takes a waiting keyframe (and commands) between iterations: seeding waits at most one
        iteration (45-80 ms on 2 cores at ~300K Gaussians), not the rest of a call."""
        if self.iterations_left <= 0:
            self.iterations_left = self.c.refine_iterations
        self.iterations_left -= 1
        if self.iterations_left == 0:
            self.refine_calls_left -= 1
        if self.call("refine", self.mapper.refine, 1):
            self.changed = True

    def publish(self, force: bool = False) -> None:
        now = time.monotonic()
        if not self.changed or (not force and now - self.last_publish < 1.0 / self.c.publish_max_hz):
            return
        self.last_publish = now
        self.write_record()
        try:
            g = self.mapper.gaussians()
            version = self.writer.publish_gaussians(g, self.map_time_s, self.c.confidence_scale, in_filter_order=True)
        except SnapshotCapacityError as exc:
            self.changed = False  # retried when the map changes again, not in a hot loop
            self.send("error", where="publish", error=str(exc), capacity=self.writer.capacity)
            return
        except SnapshotError:
            raise
        except Exception as exc:  # noqa: BLE001 - e.g. gaussians() failed; counted like a mapper error
            self.failed("gaussians", exc)
            return
        self.changed = False
        done = time.monotonic()
        seeded, self.unpublished = self.unpublished, []
        free = {} if self.free is None else {"free_voxels": len(self.free), "frontier_faces": len(self.free.frontier()[0])}
        self.send("published", version=version, gaussians=len(g), keyframes=self.keyframes,
                  publish_s=done - now, published_s=done, seeded=seeded, **free)

    def save(self, path: str) -> None:
        from .ply import write_ply

        try:
            g = self.mapper.gaussians()
            _write_atomically(path, g, write_ply)
            if self.free is not None:
                from .free_space import record_path, save

                save(self.free, record_path(path))
        except Exception as exc:  # noqa: BLE001 - reported to the parent
            self.send("saved", path=path, ok=False, error=f"{type(exc).__name__}: {exc}")
            return
        self.send("saved", path=path, ok=True, gaussians=len(g))

    def run(self) -> int:
        parent = mp.parent_process()
        while True:
            if parent is not None and not parent.is_alive():
                return EXIT_OK  # the daemon is gone: nobody reads the map
            while True:
                try:
                    cmd = self.commands.get_nowait()
                except queue.Empty:
                    break
                if cmd[0] == "save":
                    self.save(cmd[1])
                elif cmd[0] == "free_column" and self.free is not None:
                    if self.free.mark_column(*cmd[1:]):
                        self.free_changed = self.changed = True  # republished at once: the take-off waits on it
                        self.publish(force=True)
                elif cmd[0] == "stop":
                    self.take_handed_over(cmd[2])
                    self.publish(force=True)
                    if cmd[1] is not None:
                        self.save(cmd[1])
                    return EXIT_OK
            busy = self.refine_calls_left > 0 and self.c.refine_iterations > 0
            try:
                kf = self.wire.get(timeout=self.c.idle_wait_s) if not busy else self.wire.get_nowait()
            except queue.Empty:
                kf = None
            if kf is not None:
                self.add(kf, time.monotonic())
            elif busy:
                self.refine_idle()
            self.publish()


def _event(kind: str, **info) -> tuple[str, dict]:
    """An event for the parent, every text in it cut to _EVENT_TEXT_MAX_BYTES of UTF-8: one event is
    one atomic pipe write (module docstring), and a message in a non-Latin script takes up to 4 bytes
    a character."""
    return kind, {k: _clip(v, _EVENT_TEXT_MAX_BYTES) if isinstance(v, str) else v for k, v in info.items()}


def _trace() -> str:
    """The end of the traceback being handled (its innermost frames and the error)."""
    return _clip(traceback.format_exc(limit=4), _EVENT_TRACE_MAX_BYTES, keep_end=True)


def _clip(text: str, max_bytes: int, keep_end: bool = False) -> str:
    """text, or its start (its end if keep_end) with "..." marking the cut, at most max_bytes of UTF-8
    in all; never half a character."""
    def size(t: str) -> int:
        return len(t.encode("utf-8", "surrogatepass"))  # as pickle encodes it (a path may hold surrogates)

    if size(text) <= max_bytes:
        return text
    budget = max_bytes - 3
    lo, hi = 0, min(len(text), budget)  # the most characters that fit: at least 1 byte each
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if size(text[len(text) - mid:] if keep_end else text[:mid]) <= budget:
            lo = mid
        else:
            hi = mid - 1
    return "..." + text[len(text) - lo:] if keep_end else text[:lo] + "..."


def _child_main(config: WorkerConfig, snapshot_name: str, wire, commands, events, incarnation: int) -> None:
    """Entry point of the spawned worker process."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(config.torch_threads)  # read when torch / OpenMP initialise
    # Ctrl-C in a terminal reaches the whole process group: the daemon's stop() ends the worker
    # (saving the map first), so the worker does not die on its own under it.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if config.nice:
        try:
            os.nice(config.nice)
        except OSError:
            pass
    if config.log_setup is not None:
        try:
            config.log_setup()  # before anything here logs (WorkerConfig.log_setup)
        except Exception as exc:  # noqa: BLE001 - logging is no reason to stop mapping: reported, go on
            events.put(_event("error", where="log_setup", error=f"{type(exc).__name__}: {exc}", trace=_trace()))
    child = None
    try:
        child = _Child(config, snapshot_name, wire, commands, events, incarnation)
        child.build_mapper(snapshot_name)
    except Exception as exc:  # noqa: BLE001 - reported, then a nonzero exit makes the parent retry
        events.put(_event("fatal", where="startup", error=f"{type(exc).__name__}: {exc}", trace=_trace()))
        _exit(events, EXIT_FATAL)
    try:
        code = child.run()
    except SnapshotError as exc:
        events.put(_event("fatal", error=f"{type(exc).__name__}: {exc}"))
        code = EXIT_WRITER_TAKEN_OVER
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else EXIT_FATAL
    child.writer.close()
    _exit(events, code)


def _exit(events, code: int) -> None:
    parent = mp.parent_process()
    if parent is not None and not parent.is_alive():
        events.cancel_join_thread()  # nobody will read: do not wait on a full pipe
    events.close()
    events.join_thread()  # flush the events before the process is gone
    sys.exit(code)


__all__ = ["EXIT_FATAL", "EXIT_MAPPER_FAILING", "EXIT_OK", "EXIT_WRITER_TAKEN_OVER", "MappingWorker", "WorkerConfig",
           "resolve_factory"]
