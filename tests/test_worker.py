"""The mapping worker process: bounded drop-oldest keyframe queue, snapshots, crash and restart, saving."""

import os
import signal
import struct
import threading
import time

import numpy as np
import pytest

from mapping.camera import Intrinsics, Keyframe, SensorMount
from mapping.gaussians import Gaussians
from mapping.ply import read_ply
from mapping.worker import (EXIT_FATAL, EXIT_MAPPER_FAILING, MappingWorker, WorkerConfig, _clip, _event,
                            resolve_factory)

PER_KEYFRAME = 3  # Gaussians the test mapper adds per keyframe


class RecordingMapper:
    """Deterministic test double of `mapping.mapper.Mapper`: keyframe t_s becomes PER_KEYFRAME Gaussians
    at x = t_s (so a snapshot shows which keyframes arrived); t_s < 0 raises; refine changes nothing."""

    def __init__(self, config, prior):
        self.config = config or {}
        self.g = prior if prior is not None else Gaussians.empty()
        if self.config.get("fail_init"):
            raise RuntimeError("mapper cannot start")

    def add_keyframe(self, kf) -> int:
        if kf.t_s < 0:
            raise RuntimeError(f"bad keyframe at t={kf.t_s}")
        means = np.stack([np.full(PER_KEYFRAME, kf.t_s), np.arange(PER_KEYFRAME), np.zeros(PER_KEYFRAME)], axis=1)
        new = Gaussians.from_geometry(means, np.tile([1.0, 0, 0, 0], (PER_KEYFRAME, 1)),
                                      np.full((PER_KEYFRAME, 3), 0.05), np.full(PER_KEYFRAME, 0.8),
                                      np.full((PER_KEYFRAME, 3), 0.25))
        self.g = Gaussians.concatenate([self.g, new])
        return PER_KEYFRAME

    def refine(self, iterations: int) -> None:
        pass

    def gaussians(self) -> Gaussians:
        return self.g


def _splats(means) -> Gaussians:
    n = len(means)
    return Gaussians.from_geometry(means, np.tile([1.0, 0, 0, 0], (n, 1)), np.full((n, 3), 0.05), np.full(n, 0.8),
                                   np.full((n, 3), 0.25))


class SlowRefineMapper(RecordingMapper):
    """RecordingMapper whose optimiser iterations take ITERATION_S each and are counted. The snapshot
    shows the count: keyframe t_s's Gaussians carry in z how many iterations had run when it was
    seeded, and a marker Gaussian at x = -1 carries the running count in y."""

    ITERATION_S = 0.01

    def __init__(self, config, prior):
        super().__init__(config, prior)
        self.iterations = 0

    def add_keyframe(self, kf) -> int:
        means = np.stack([np.full(PER_KEYFRAME, kf.t_s), np.arange(PER_KEYFRAME), np.full(PER_KEYFRAME, self.iterations)],
                         axis=1)
        self.g = Gaussians.concatenate([self.g, _splats(means)])
        return PER_KEYFRAME

    def refine(self, iterations: int) -> None:
        for _ in range(iterations):
            time.sleep(self.ITERATION_S)
            self.iterations += 1

    def gaussians(self) -> Gaussians:
        return Gaussians.concatenate([self.g, _splats(np.array([[-1.0, self.iterations, 0.0]]))])


def _refine_progress(w: MappingWorker) -> tuple[dict, int]:
    """From the latest snapshot of a SlowRefineMapper: {keyframe t_s: iterations run when it was
    seeded} and the iterations run when the snapshot was published."""
    got = w.reader.read_copy()
    if got is None:
        return {}, 0
    m = got[0].means
    marker = m[m[:, 0] == -1.0]
    return {float(x): int(z) for x, z in m[m[:, 0] != -1.0][:, [0, 2]]}, int(marker[0, 1]) if len(marker) else 0


def _keyframe(t_s: float) -> Keyframe:
    mount = SensorMount(Intrinsics(4.0, 4.0, 1.5, 1.5, 4, 4))
    return Keyframe(t_s, np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros((4, 4, 3), np.uint8), mount,
                    np.ones((4, 4), np.float32), mount)


def _config(**kw) -> WorkerConfig:
    base = dict(mapper_factory=RecordingMapper, capacity=10_000, queue_size=3, publish_max_hz=50.0,
                idle_refine_calls=0, refine_iterations=1, nice=0, stop_timeout_s=10.0, restart_backoff_s=0.2,
                idle_wait_s=0.01)
    base.update(kw)
    return WorkerConfig(**base)


def _shm_names() -> set:
    return {n for n in os.listdir("/dev/shm") if n.startswith("ssplat_")} if os.path.isdir("/dev/shm") else set()


@pytest.fixture
def worker():
    before = _shm_names()
    handles = []

    def make(**kw):
        w = MappingWorker(_config(**kw))
        handles.append(w)
        return w

    yield make
    for w in handles:
        w.stop(timeout_s=5.0)
    # Only this test's segments: other processes on the machine may be creating their own.
    assert {w.snapshot_name for w in handles} & (_shm_names() - before) == set(), "snapshot segments left in /dev/shm"


def _until(w: MappingWorker, predicate, timeout_s: float = 60.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        w.poll()
        if predicate():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what or predicate}; counters {w.counters()}")


def _snapshot_times(w: MappingWorker) -> list:
    got = w.reader.read_copy()
    return [] if got is None else sorted(set(got[0].means[:, 0].tolist()))


def _submit_in_thread(w: MappingWorker, frames) -> list:
    """submit() from a thread that must finish: a blocked submit would fail here, not hang the suite."""
    results = []
    t = threading.Thread(target=lambda: results.extend(w.submit(f) for f in frames), daemon=True)
    t.start()
    t.join(10.0)
    assert not t.is_alive(), "submit blocked"
    return results


def test_keyframes_reach_the_mapper_and_a_snapshot_appears(worker):
    w = worker()
    w.start()
    _until(w, lambda: w.ready, what="worker ready")
    assert w.reader.latest_version() == 0  # an empty map is not published
    assert _submit_in_thread(w, [_keyframe(1.0), _keyframe(2.0)]) == [True, True]
    _until(w, lambda: _snapshot_times(w) == [1.0, 2.0], what="both keyframes in a snapshot")
    view, meta = w.reader.read_copy()
    assert view.count == 2 * PER_KEYFRAME and meta.timestamp_s == 2.0
    c = w.counters()
    assert c["submitted"] == 2 and c["dropped"] == 0 and c["sent"] == 2 and c["alive"]
    emap, _ = w.reader.read_ellipsoids()
    assert len(emap) == 2 * PER_KEYFRAME


def test_each_keyframe_keeps_the_time_of_every_stage_up_to_its_first_snapshot(worker):
    w = worker()
    w.start()
    _until(w, lambda: w.ready, what="worker ready")
    w.submit(_keyframe(1.0))
    _until(w, lambda: _snapshot_times(w) == [1.0], what="keyframe in a snapshot")
    _until(w, lambda: "published" in w.keyframe_stages()[-1], what="the published event")
    [rec] = w.keyframe_stages()
    assert rec["t_s"] == 1.0 and rec["version"] == w.reader.latest_version()
    order = ("submitted", "sent", "received", "seeded", "published")
    assert [rec[k] for k in order] == sorted(rec[k] for k in order)
    assert rec["published"] <= time.monotonic()


def test_a_keyframe_that_arrives_during_a_long_refine_call_is_seeded_and_published_before_the_call_ends(worker):
    # One refine call of 100000 iterations (1000 s): the keyframe must not wait for its end.
    w = worker(mapper_factory=SlowRefineMapper, refine_iterations=100_000, idle_refine_calls=1)
    w.start()
    _until(w, lambda: w.ready, what="worker ready")
    w.submit(_keyframe(1.0))
    _until(w, lambda: _refine_progress(w)[1] >= 3, what="the refine call under way")
    w.submit(_keyframe(2.0))
    _until(w, lambda: 2.0 in _refine_progress(w)[0], what="the second keyframe seeded and published")
    seeded_at, _ = _refine_progress(w)
    assert seeded_at[1.0] == 0 and 3 <= seeded_at[2.0] < 100_000
    # Refinement goes on after it (a fresh call), and stop() is taken between iterations too.
    _until(w, lambda: _refine_progress(w)[1] > seeded_at[2.0], what="refinement after the keyframe")


def test_a_keyframe_waiting_in_the_daemon_goes_to_the_worker_once_it_is_free_without_another_submit_or_poll(worker):
    w = worker(queue_size=3)
    w.start()
    _until(w, lambda: w.ready, what="worker ready")
    os.kill(w.pid, signal.SIGSTOP)  # busy: frame 1 stays in the worker's size-1 queue, 2 waits here
    try:
        assert _submit_in_thread(w, [_keyframe(1.0), _keyframe(2.0)]) == [True, True]
        assert w.counters()["sent"] == 1 and w.counters()["queued"] == 1
    finally:
        os.kill(w.pid, signal.SIGCONT)
    deadline = time.monotonic() + 60.0
    while _snapshot_times(w) != [1.0, 2.0]:  # no poll(), no submit() from here on
        assert time.monotonic() < deadline, f"frame 2 never left the daemon's queue: {w.counters()}"
        time.sleep(0.01)
    c = w.counters()
    assert c["sent"] == 2 and c["queued"] == 0 and c["dropped"] == 0


def test_submit_never_blocks_and_drops_the_oldest_while_the_worker_is_stalled(worker):
    w = worker(queue_size=3)
    w.start()
    _until(w, lambda: w.ready, what="worker ready")
    os.kill(w.pid, signal.SIGSTOP)  # a stalled worker: nothing leaves the queue
    try:
        results = _submit_in_thread(w, [_keyframe(float(t)) for t in range(1, 11)])
        assert all(results)
        c = w.counters()
        # Frame 1 went to the worker's size-1 queue; 2..10 competed for 3 places: 2..7 dropped.
        assert c["submitted"] == 10 and c["sent"] == 1 and c["queued"] == 3 and c["dropped"] == 6
        w.poll()  # polling does not block on a stalled worker either
    finally:
        os.kill(w.pid, signal.SIGCONT)
    _until(w, lambda: _snapshot_times(w) == [1.0, 8.0, 9.0, 10.0], what="the oldest dropped, the newest mapped")
    assert w.counters()["dropped"] == 6


def test_kill_9_is_noticed_restarted_from_the_last_snapshot_and_no_gaussian_is_lost(worker):
    w = worker()
    w.start()
    _until(w, lambda: w.ready, what="worker ready")
    w.submit(_keyframe(1.0))
    w.submit(_keyframe(2.0))
    _until(w, lambda: _snapshot_times(w) == [1.0, 2.0], what="first snapshot")
    before, meta_before = w.reader.read_copy()
    first_pid = w.pid
    os.kill(first_pid, signal.SIGKILL)
    deadline = time.monotonic() + 60
    while not (w.counters()["restarts"] == 1 and w.ready):
        assert time.monotonic() < deadline, w.counters()
        w.poll()
        # The last snapshot stays readable, unchanged, the whole time.
        view, meta = w.reader.read_copy()
        assert meta.version == meta_before.version and np.array_equal(view.means, before.means)
        time.sleep(0.01)
    c = w.counters()
    assert c["last_exitcode"] == -signal.SIGKILL and w.pid != first_pid and c["incarnation"] == 2
    w.submit(_keyframe(3.0))
    _until(w, lambda: _snapshot_times(w) == [1.0, 2.0, 3.0], what="restarted worker maps on top of the old map")
    after, meta_after = w.reader.read_copy()
    assert meta_after.version > meta_before.version
    assert after.count == before.count + PER_KEYFRAME
    np.testing.assert_array_equal(after.means[: before.count], before.means)  # every old Gaussian kept
    np.testing.assert_allclose(after.semi_axes[: before.count], before.semi_axes, rtol=1e-6)
    np.testing.assert_allclose(after.opacity[: before.count], before.opacity, atol=1e-6)
    np.testing.assert_allclose(after.colours[: before.count], before.colours, atol=1e-6)


def test_a_mapper_exception_is_logged_counted_and_mapping_goes_on(worker):
    w = worker(max_consecutive_errors=3)
    w.start()
    _until(w, lambda: w.ready, what="worker ready")
    w.submit(_keyframe(-1.0))
    _until(w, lambda: w.counters()["mapper_errors"] == 1, what="the error reported")
    w.submit(_keyframe(4.0))
    _until(w, lambda: _snapshot_times(w) == [4.0], what="the next keyframe mapped")
    c = w.counters()
    assert "bad keyframe at t=-1.0" in c["last_error"] and c["restarts"] == 0 and c["alive"]


def test_repeated_mapper_failure_exits_nonzero_and_the_worker_is_restarted(worker):
    w = worker(max_consecutive_errors=2)
    w.start()
    _until(w, lambda: w.ready, what="worker ready")
    w.submit(_keyframe(-1.0))
    _until(w, lambda: w.counters()["mapper_errors"] == 1, what="first error")
    w.submit(_keyframe(-2.0))
    _until(w, lambda: w.counters()["restarts"] == 1 and w.ready, what="restart after repeated failure")
    assert w.counters()["last_exitcode"] == EXIT_MAPPER_FAILING
    w.submit(_keyframe(5.0))
    _until(w, lambda: _snapshot_times(w) == [5.0], what="mapping after the restart")


def test_a_worker_that_cannot_start_is_retried_with_backoff(worker):
    w = worker(mapper_config={"fail_init": True}, restart_backoff_s=0.2, stable_after_s=60.0)
    w.start()
    _until(w, lambda: w.counters()["restarts"] >= 2, what="retries")
    c = w.counters()
    assert c["last_exitcode"] == EXIT_FATAL and "mapper cannot start" in c["last_error"]


def test_save_on_request_and_on_stop_writes_3dgs_ply(worker, tmp_path):
    w = worker()
    w.start()
    _until(w, lambda: w.ready, what="worker ready")
    w.submit(_keyframe(1.0))
    _until(w, lambda: _snapshot_times(w) == [1.0], what="snapshot")
    path = tmp_path / "on_request.ply"
    assert w.request_save(path)
    _until(w, lambda: w.save_result(path) is not None, what="save done")
    assert w.save_result(path) is True and w.counters()["saves_ok"] == 1
    g = read_ply(path)
    assert len(g) == PER_KEYFRAME and np.allclose(g.means[:, 0], 1.0)
    w.submit(_keyframe(2.0))
    _until(w, lambda: w.counters()["sent"] == 2, what="second keyframe handed over")
    final = tmp_path / "on_stop.ply"
    w.stop(save_path=final)
    g = read_ply(final)
    assert len(g) == 2 * PER_KEYFRAME and sorted(set(g.means[:, 0])) == [1.0, 2.0]
    assert not w.submit(_keyframe(3.0))  # stopped: refused and counted
    assert not list(tmp_path.glob("*.tmp*"))


def test_stop_with_a_dead_worker_saves_the_last_snapshot(worker, tmp_path):
    w = worker()
    w.start()
    _until(w, lambda: w.ready, what="worker ready")
    w.submit(_keyframe(7.0))
    _until(w, lambda: _snapshot_times(w) == [7.0], what="snapshot")
    os.kill(w.pid, signal.SIGKILL)
    while w.is_alive():
        time.sleep(0.01)
    path = tmp_path / "from_snapshot.ply"
    w.stop(save_path=path)
    assert w.counters()["last_exitcode"] == -signal.SIGKILL and w.counters()["saves_ok"] == 1
    g = read_ply(path)
    assert len(g) == PER_KEYFRAME and np.allclose(g.means[:, 0], 7.0)
    np.testing.assert_allclose(g.semi_axes(), 0.05, rtol=1e-5)
    np.testing.assert_allclose(g.colours(), 0.25, atol=1e-5)


_EXIT_WITHOUT_STOP = """
import os, signal, sys, time
import numpy as np
from mapping.camera import Intrinsics, Keyframe, SensorMount
from mapping.worker import MappingWorker
from tests.test_worker import _config

w = MappingWorker(_config())
w.start()
deadline = time.monotonic() + 60
while not w.ready:
    assert time.monotonic() < deadline, w.counters()
    w.poll()
    time.sleep(0.01)
os.kill(w.pid, signal.SIGSTOP)  # stalled: the keyframe below stays half-written in the pipe
mount = SensorMount(Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480))
w.submit(Keyframe(1.0, np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros((480, 640, 3), np.uint8), mount,
                  np.ones((480, 640), np.float32), mount))
time.sleep(0.3)
os.kill(w.pid, signal.SIGKILL)  # and then gone, unnoticed: nobody polls or stops any more
time.sleep(0.3)
print("exiting", w.counters()["sent"], flush=True)
"""


def test_a_process_that_exits_without_stop_is_not_held_by_a_keyframe_stuck_in_the_pipe(worker):
    # The daemon leaves a mapping stop that overruns behind and exits; a keyframe the worker never
    # read must not keep the process from exiting (multiprocessing joins queue feeder threads at exit).
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        done = subprocess.run([sys.executable, "-c", _EXIT_WITHOUT_STOP], cwd=root, capture_output=True, text=True,
                              timeout=60)
    except subprocess.TimeoutExpired as exc:
        raise AssertionError(f"the process did not exit: {exc.stdout!r}") from None
    assert done.returncode == 0 and "exiting 1" in done.stdout, done.stdout + done.stderr


def test_the_worker_maps_depth_only_keyframes_among_rgb_ones_with_the_real_mapper(worker):
    from mapping.mapper import MapperConfig
    from mapping.refine import RefineConfig

    # A wall 2 m ahead. The depth-only keyframe (rgb None across the queue) comes first, so it alone
    # seeded the first map; the RGB one sees the wall further east; refinement then runs on both.
    k = Intrinsics(40.0, 40.0, 31.5, 23.5, 64, 48)
    wall = np.full((48, 64), 2.0, np.float32)
    level = np.array([1.0, 0, 0, 0])
    grey = Keyframe(1.0, np.zeros(3), level, None, None, wall, SensorMount(k))
    coloured = Keyframe(2.0, np.array([0.0, 3.0, 0.0]), level, np.full((48, 64, 3), 200, np.uint8), SensorMount(k),
                        wall, SensorMount(k))
    w = worker(mapper_factory="mapping.mapper:Mapper", idle_refine_calls=3, refine_iterations=2,
               mapper_config=MapperConfig(refine=RefineConfig(backend="cpu", densify_every=0), render_scale=0.5))
    w.start()
    _until(w, lambda: w.ready, what="worker ready")
    w.submit(grey)
    _until(w, lambda: w.counters()["keyframes_mapped"] == 1, what="the depth-only keyframe mapped")
    view, _ = w.reader.read_copy()
    n_grey = view.count
    assert n_grey > 0 and np.allclose(view.means[:, 0], 2.0, atol=0.05)
    w.submit(coloured)
    _until(w, lambda: w.counters()["keyframes_mapped"] == 2, what="the RGB keyframe mapped")
    published = w.counters()["snapshots_published"]
    _until(w, lambda: w.counters()["snapshots_published"] > published, what="a refined map published")
    c = w.counters()
    assert c["mapper_errors"] == 0 and c["alive"] and c["gaussians"] > n_grey, c


def test_a_map_bigger_than_the_capacity_is_refused_and_reported(worker):
    w = worker(capacity=2 * PER_KEYFRAME)
    w.start()
    _until(w, lambda: w.ready, what="worker ready")
    w.submit(_keyframe(1.0))
    w.submit(_keyframe(2.0))
    _until(w, lambda: _snapshot_times(w) == [1.0, 2.0], what="a snapshot at the capacity")
    w.submit(_keyframe(3.0))
    _until(w, lambda: w.counters()["publish_errors"] >= 1, what="capacity error")
    c = w.counters()
    assert c["refused_publishes"] >= 1 and "exceeds the segment capacity" in c["last_error"] and c["alive"]
    assert w.reader.read_copy()[0].count == 2 * PER_KEYFRAME  # the last snapshot that fitted stays


def test_the_worker_process_runs_niced_so_the_control_loop_wins_the_cpu(worker):
    w = worker(nice=5)
    w.start()
    _until(w, lambda: w.ready, what="worker ready")
    assert os.getpriority(os.PRIO_PROCESS, w.pid) == min(19, os.getpriority(os.PRIO_PROCESS, 0) + 5)


def test_config_is_validated_with_the_field_named():
    with pytest.raises(ValueError, match="queue_size=0"):
        WorkerConfig(queue_size=0)
    with pytest.raises(ValueError, match="nice=25"):
        WorkerConfig(nice=25)
    with pytest.raises(ValueError, match="mapper_factory"):
        WorkerConfig(mapper_factory="no_colon")


def test_the_default_factory_is_the_real_mapper_imported_lazily():
    assert WorkerConfig().mapper_factory == "mapping.mapper:Mapper"
    assert resolve_factory("tests.test_worker:RecordingMapper") is RecordingMapper


def test_an_error_event_in_a_non_latin_script_stays_one_atomic_pipe_write():
    # Cyrillic, CJK and an emoji: 2, 3 and 4 bytes a character in UTF-8. Cut at 600 characters, this
    # message was 2 KB and its traceback as much again: past PIPE_BUF (4096 bytes) in one event.
    message = "RuntimeError: " + "кадр глубины 深度フレーム 🚁 " * 300
    kind, info = _event("error", where="add_keyframe", error=message, trace="Traceback ...\n" + message,
                        consecutive=1)
    from multiprocessing.reduction import ForkingPickler

    wire = struct.pack("!i", 0) + bytes(ForkingPickler.dumps((kind, info)))  # as multiprocessing.Queue writes it
    assert len(wire) < 2048  # well below PIPE_BUF
    for original, text in ((message, info["error"]), ("Traceback ...\n" + message, info["trace"])):
        assert text == original[: len(text) - 3] + "..."
        assert 600 - 4 < len(text.encode("utf-8")) <= 600  # cut after the last whole character that fits
    assert (kind, info["where"], info["consecutive"]) == ("error", "add_keyframe", 1)


def test_a_text_is_cut_on_whole_characters_from_either_end():
    text = "é" * 10 + "🚁" * 10  # 2-byte, then 4-byte characters
    head, tail = _clip(text, 16), _clip(text, 16, keep_end=True)
    assert head == "é" * 6 + "..." and tail == "..." + "🚁" * 3  # 12 + 3, 3 + 12 bytes: no half character
    assert _clip("short", 16) == "short" and _clip("x" * 16, 16) == "x" * 16
    undecodable_path = os.fsdecode(b"/maps/\xff" * 200)  # a lone surrogate per undecodable byte
    assert len(_clip(undecodable_path, 600).encode("utf-8", "surrogatepass")) <= 600


def _posed_keyframe(t_s: float, p_ned) -> Keyframe:
    """A 32 x 32 depth image of 1 m returns looking north from p_ned (90 deg field of view)."""
    mount = SensorMount(Intrinsics(16.0, 16.0, 15.5, 15.5, 32, 32))
    return Keyframe(t_s, np.asarray(p_ned, float), np.array([1.0, 0, 0, 0]), None, None,
                    np.ones((32, 32), np.float32), mount)


def _record(w: MappingWorker):
    from mapping.free_space import load

    return load(w.record_path) if w.record_path and os.path.exists(w.record_path) else None


def test_the_worker_records_observed_space_before_each_snapshot_and_saves_it_beside_the_map(worker, tmp_path):
    from mapping.free_space import FreeSpaceConfig, load

    w = worker(free_space=FreeSpaceConfig(), vehicle_free_m=0.5)
    w.start()
    _until(w, lambda: w.ready, what="worker ready")
    w.submit(_posed_keyframe(1.0, (0.0, 0.0, -1.5)))
    _until(w, lambda: _snapshot_times(w) == [1.0], what="snapshot")
    rec = _record(w)  # written before the snapshot: there as soon as the snapshot is
    assert rec is not None and rec.contains(np.array([[0.0, 0.0, -1.5], [0.0, -0.4, -1.5], [0.7, 0.0, -1.5]])).all()
    assert not rec.contains(np.array([[1.05, 0.0, -1.5], [-0.6, 0.0, -1.5]])).any()  # the wall, and behind the ball
    _until(w, lambda: w.counters()["free_voxels"] == len(rec) > 0, what="counters")
    # inside what it observed: no second ball; the column of a take-off
    w.submit(_posed_keyframe(2.0, (0.3, 0.0, -1.5)))
    _until(w, lambda: _snapshot_times(w) == [1.0, 2.0], what="second snapshot")
    assert not _record(w).contains(np.array([[0.3, 0.0, -2.05]])).any()  # 0.55 m above: not freed
    assert w.free_column((0.0, 0.0, -1.5), 0.3, 2.0)
    _until(w, lambda: _record(w).contains(np.array([[0.0, 0.0, -3.4]])).all(), what="column")
    live = w.record_path
    w.stop(save_path=tmp_path / "map.ply")
    saved = load(str(tmp_path / "map.free.npz"))
    assert saved.contains(np.array([[0.0, 0.0, -3.4], [0.7, 0.0, -1.5]])).all()
    assert not os.path.exists(live)  # the live record goes with the worker


def test_a_restarted_worker_continues_the_live_record_and_a_first_one_starts_from_the_prior_maps(worker, tmp_path):
    from mapping.free_space import FreeSpace, FreeSpaceConfig, record_path, save
    from mapping.ply import write_ply

    prior = tmp_path / "prior.ply"
    write_ply(str(prior), _splats(np.array([[5.0, 0.0, 0.0]])))
    before = FreeSpace(0.1)
    before.mark_ball([10.0, 0.0, -1.0], 0.3)
    save(before, record_path(str(prior)))
    w = worker(free_space=FreeSpaceConfig(), vehicle_free_m=0.5, prior_ply_path=str(prior))
    w.start()
    _until(w, lambda: _record(w) is not None, what="prior record published")
    assert _record(w).contains(np.array([[10.0, 0.0, -1.0]])).all()
    w.submit(_posed_keyframe(1.0, (0.0, 0.0, -1.5)))
    _until(w, lambda: 1.0 in _snapshot_times(w), what="snapshot")
    os.kill(w.pid, signal.SIGKILL)
    _until(w, lambda: w.counters()["restarts"] == 1 and w.ready, what="restart")
    w.submit(_posed_keyframe(2.0, (3.0, 0.0, -1.5)))
    _until(w, lambda: 2.0 in _snapshot_times(w), what="snapshot after the restart")
    rec = _record(w)
    assert rec.contains(np.array([[10.0, 0.0, -1.0], [0.0, 0.0, -1.5], [3.0, 0.0, -1.5]])).all()


def test_an_unreadable_prior_record_is_reported_and_the_worker_starts_an_empty_one(worker, tmp_path):
    from mapping.free_space import FreeSpaceConfig, record_path
    from mapping.ply import write_ply

    prior = tmp_path / "prior.ply"
    write_ply(str(prior), _splats(np.array([[5.0, 0.0, 0.0]])))
    with open(record_path(str(prior)), "wb") as f:
        f.write(b"garbage, not a record")
    w = worker(free_space=FreeSpaceConfig(), vehicle_free_m=0.5, prior_ply_path=str(prior))
    w.start()
    _until(w, lambda: w.counters()["free_space_errors"] == 1, what="error reported")
    assert "prior.free.npz" in w.last_error
    w.submit(_posed_keyframe(1.0, (0.0, 0.0, -1.5)))
    _until(w, lambda: 1.0 in _snapshot_times(w), what="snapshot")
    rec = _record(w)
    assert rec.contains(np.array([[0.0, 0.0, -1.5]])).all() and not rec.contains(np.array([[5.0, 0.0, 0.0]])).any()
