"""Map snapshots in shared memory: never torn, never blocking, clear errors, no leaked segments."""

import multiprocessing as mp
import os
import signal
import threading
import time
from multiprocessing import shared_memory

import numpy as np
import pytest

from filter import EllipsoidSet, FilterConfig, SafetyFilter
from mapping.gaussians import Gaussians
from mapping.snapshot import (FIELDS, MapFollower, SnapshotCapacityError, SnapshotCorruptError, SnapshotError,
                              SnapshotReader, SnapshotTornError, SnapshotWriter, bench, segment_bytes, to_gaussians)

SPAWN = mp.get_context("spawn")


def _shm_names() -> set:
    return {n for n in os.listdir("/dev/shm") if n.startswith("ssplat_")} if os.path.isdir("/dev/shm") else set()


@pytest.fixture
def no_leaks():
    before = _shm_names()
    yield
    assert _shm_names() - before == set(), "snapshot segments left in /dev/shm"


def _one(n, value=0.0):
    return (np.full((n, 3), value), np.tile([1.0, 0, 0, 0], (n, 1)), np.full((n, 3), 0.1), np.full(n, 0.5))


# -- content derived from the version, so that any mix of two snapshots is detectable ----------------


def _count_for(version: int, capacity: int) -> int:
    return 1000 + (version * 7919) % (capacity - 1000)


def _snapshot_for(version: int, capacity: int) -> dict:
    n = _count_for(version, capacity)
    v = np.float32(version)
    means = np.empty((n, 3), np.float32)
    means[:, 0], means[:, 1], means[:, 2] = v, np.arange(n, dtype=np.float32), -v
    quats = np.empty((n, 4), np.float32)
    quats[:, 0], quats[:, 1:] = version % 1000, [1.0, 2.0, 3.0]
    return dict(means=means, quats_wxyz=quats, semi_axes=np.full((n, 3), (version % 13) + 1, np.float32),
                opacity=np.full(n, ((version % 97) + 1) / 100.0, np.float32),
                colours=np.full((n, 3), (version % 7) / 7.0, np.float32), timestamp_s=version * 0.01)


def _fingerprint(view) -> tuple:
    """Computed on the zero-copy views inside the consumer: what a torn read would get wrong."""
    m = view.means
    return (view.count, float(m[:, 0].min()), float(m[:, 0].max()), float(-m[:, 2].min()), float(-m[:, 2].max()),
            bool(np.array_equal(m[:, 1], np.arange(view.count, dtype=np.float32))),
            float(view.quats_wxyz[:, 0].min()), float(view.quats_wxyz[:, 0].max()),
            float(view.semi_axes.min()), float(view.semi_axes.max()), float(view.opacity.min()),
            float(view.opacity.max()), float(view.colours.min()), float(view.colours.max()), view.timestamp_s)


def _consistent(fp: tuple, version: int, capacity: int) -> bool:
    s = _snapshot_for(version, capacity)
    q0, semi, op, col = s["quats_wxyz"][0, 0], s["semi_axes"][0, 0], s["opacity"][0], s["colours"][0, 0]
    return fp == (_count_for(version, capacity), version, version, version, version, True, q0, q0, semi, semi,
                  float(op), float(op), float(col), float(col), s["timestamp_s"])


def _stress_writer(name: str, capacity: int, n_publishes: int, rate_hz: float, result) -> None:
    """Publishes n_publishes snapshots paced at rate_hz; sends back (count, achieved rate)."""
    writer = SnapshotWriter(name, create=False)
    n, t0 = 0, time.monotonic()
    while n < n_publishes:
        t_next = time.monotonic() + 1.0 / rate_hz
        version = writer.latest_version() + 1
        s = _snapshot_for(version, capacity)
        ts = s.pop("timestamp_s")
        assert writer.publish(timestamp_s=ts, **s) == version
        n += 1
        time.sleep(max(0.0, t_next - time.monotonic()))
    result.send((n, n / (time.monotonic() - t0)))
    writer.close()


def _flat_out_writer(name: str, capacity: int) -> None:
    """Publishes as fast as it can until killed."""
    writer = SnapshotWriter(name, create=False)
    while True:
        version = writer.latest_version() + 1
        s = _snapshot_for(version, capacity)
        ts = s.pop("timestamp_s")
        writer.publish(timestamp_s=ts, **s)


def test_stress_writer_over_100hz_reader_never_sees_a_torn_snapshot(no_leaks):
    capacity = 40_000
    with SnapshotWriter(capacity=capacity, n_slots=2) as owner:  # 2 slots: the tightest lapping
        reader = SnapshotReader(owner.name)
        got, sent = SPAWN.Pipe(duplex=False)
        proc = SPAWN.Process(target=_stress_writer, args=(owner.name, capacity, 600, 200.0, sent), daemon=True)
        proc.start()
        reads = torn = slow = 0
        last_version = 0
        versions = set()
        while proc.is_alive() or reads == 0:
            # Every 10th read is slower than two publish periods on its first attempt: lapped, retried.
            slow_read = reads % 10 == 9
            first = [True]

            def consume(view, slow_read=slow_read, first=first):
                fp = _fingerprint(view)
                if slow_read and first[0]:
                    first[0] = False
                    time.sleep(0.012)
                return fp

            out = reader.read(consume, verify=reads % 2 == 0)  # half the reads: the seqlock alone
            if out is None:
                time.sleep(0.0005)
                continue
            fp, meta = out
            reads += 1
            slow += slow_read
            torn += not _consistent(fp, meta.version, capacity)
            assert meta.version >= last_version, "versions must never go back"
            last_version = meta.version
            versions.add(meta.version)
        proc.join(10)
        n_published, rate_hz = got.recv()
        reader.close()
    print(f"\nsnapshot stress: {n_published} publishes at {rate_hz:.0f} Hz, {reads} reads ({slow} slow), "
          f"{len(versions)} distinct versions, {reader.retries} retries, {torn} torn, "
          f"{reader.checksum_failures} checksum failures")
    assert proc.exitcode == 0 and n_published == 600  # the rate is printed, not asserted (no timed tests)
    assert torn == 0 and reader.checksum_failures == 0
    assert reads > 100 and len(versions) > 50


def test_kill_9_mid_publish_keeps_the_last_snapshot_and_a_new_writer_continues(no_leaks):
    capacity = 200_000
    with SnapshotWriter(capacity=capacity, n_slots=3) as owner:
        reader = SnapshotReader(owner.name)  # outlives both writers
        proc = SPAWN.Process(target=_flat_out_writer, args=(owner.name, capacity), daemon=True)
        proc.start()
        assert reader.wait_newer(5, timeout_s=30.0) > 5
        os.kill(proc.pid, signal.SIGKILL)
        proc.join(10)
        assert proc.exitcode == -signal.SIGKILL
        fp, meta = reader.read(_fingerprint)
        assert _consistent(fp, meta.version, capacity)
        assert reader.read(_fingerprint)[1].version == meta.version  # nothing moves while no writer lives
        successor = SnapshotWriter(owner.name, create=False)
        s = _snapshot_for(meta.version + 1, capacity)
        ts = s.pop("timestamp_s")
        assert successor.publish(timestamp_s=ts, **s) == meta.version + 1
        fp2, meta2 = reader.read(_fingerprint)
        assert meta2.version == meta.version + 1 and _consistent(fp2, meta2.version, capacity)
        successor.close()
        reader.close()


def test_a_writer_that_died_mid_publish_leaves_the_previous_version_intact(no_leaks):
    with SnapshotWriter(capacity=100, n_slots=3) as w:
        w.publish(*_one(10, 1.0), 1.0)
        w.publish(*_one(20, 2.0), 2.0)
        # Simulate the start of version 3 and a death: odd seq, half the data overwritten.
        hdr, _, arrays = w._seg.slots[3 % 3]
        hdr[0] = 2 * 3 - 1
        arrays["means"][:5] = 99.0
        with SnapshotReader(w.name) as r:
            view, meta = r.read_copy()
            assert meta.version == 2 and view.count == 20 and np.all(view.means == 2.0)
            w2 = SnapshotWriter(w.name, create=False)
            assert w2.publish(*_one(30, 3.0), 3.0) == 3
            view, meta = r.read_copy()
            assert meta.version == 3 and view.count == 30 and np.all(view.means == 3.0)
            w2.close()


def test_the_consistency_check_detects_a_mixed_snapshot():
    """The stress test's checker is not vacuous: half of one version and half of another fails it."""
    capacity = 40_000

    class View:
        pass

    a, b = _snapshot_for(7, capacity), _snapshot_for(8, capacity)
    v = View()
    n = min(len(a["opacity"]), len(b["opacity"]))
    v.count, v.timestamp_s = n, a["timestamp_s"]
    v.means = np.concatenate([a["means"][: n // 2], b["means"][n // 2: n]])
    for f in ("quats_wxyz", "semi_axes", "opacity", "colours"):
        setattr(v, f, a[f][:n])
    assert not _consistent(_fingerprint(v), 7, capacity)


def test_publish_over_capacity_is_refused_counted_and_keeps_the_last_snapshot(no_leaks):
    with SnapshotWriter(capacity=10) as w:
        assert w.publish(*_one(10), 1.0) == 1
        with pytest.raises(SnapshotCapacityError, match="11 Gaussians exceeds the segment capacity of 10"):
            w.publish(*_one(11), 2.0)
        assert w.n_refused == 1
        with SnapshotReader(w.name) as r:
            assert r.refused_publishes() == 1
            view, meta = r.read_copy()
            assert meta.version == 1 and view.count == 10


def test_publish_rejects_inconsistent_shapes(no_leaks):
    with SnapshotWriter(capacity=10) as w:
        m, q, s, o = _one(4)
        with pytest.raises(ValueError, match="quats_wxyz must have shape"):
            w.publish(m, q[:3], s, o, 0.0)
        with pytest.raises(ValueError, match="opacity must have shape"):
            w.publish(m, q, s, o[:, None], 0.0)
        assert w.latest_version() == 0


def test_attaching_to_a_missing_or_foreign_segment_is_a_clear_error(no_leaks):
    with pytest.raises(SnapshotError, match="no map snapshot segment 'ssplat_missing_x'"):
        SnapshotReader("ssplat_missing_x")
    with pytest.raises(SnapshotError, match="no map snapshot segment"):
        SnapshotWriter("ssplat_missing_x", create=False)
    foreign = shared_memory.SharedMemory(create=True, size=4096)
    try:
        foreign.buf[:8] = b"garbage!"
        with pytest.raises(SnapshotError, match="not a map snapshot segment"):
            SnapshotReader(foreign.name)
    finally:
        foreign.close()
        foreign.unlink()


def test_a_truncated_segment_is_reported_corrupt(no_leaks):
    with SnapshotWriter(capacity=1000) as w:
        fake = shared_memory.SharedMemory(create=True, size=4096)
        try:
            fake.buf[:128] = bytes(w._seg.mm[:128])  # a valid header claiming far more bytes than there are
            with pytest.raises(SnapshotError, match="corrupt"):
                SnapshotReader(fake.name)
        finally:
            fake.close()
            fake.unlink()


def test_creating_a_segment_that_exists_is_a_clear_error(no_leaks):
    with SnapshotWriter(capacity=10) as w:
        with pytest.raises(SnapshotError, match="already exists"):
            SnapshotWriter(w.name, capacity=10)


def test_nothing_published_reads_none_and_views_are_read_only(no_leaks):
    with SnapshotWriter(capacity=10) as w, SnapshotReader(w.name) as r:
        assert r.latest_version() == 0 and r.read(lambda v: 1) is None
        w.publish(*_one(3), 0.5)

        def scribble(view):
            view.means[0, 0] = 1.0

        with pytest.raises(ValueError, match="read-only"):
            r.read(scribble)


def test_a_consumer_exception_on_an_untorn_snapshot_is_raised(no_leaks):
    with SnapshotWriter(capacity=10) as w, SnapshotReader(w.name) as r:
        w.publish(*_one(3), 0.5)
        with pytest.raises(ZeroDivisionError):
            r.read(lambda v: 1 / 0)


def test_a_reader_lapped_on_every_attempt_gives_up_clearly(no_leaks):
    with SnapshotWriter(capacity=10, n_slots=2) as w, SnapshotReader(w.name) as r:
        w.publish(*_one(3), 0.0)

        def slow_consumer(view):  # the writer publishes twice while we read: lapped every time
            w.publish(*_one(3), 0.0)
            w.publish(*_one(3), 0.0)

        with pytest.raises(SnapshotTornError, match="lapped this reader on 5 attempts"):
            r.read(slow_consumer, max_attempts=5)
        assert r.retries == 5


def test_a_checksum_mismatch_under_a_stable_seq_is_never_returned(no_leaks):
    with SnapshotWriter(capacity=10) as w, SnapshotReader(w.name) as r:
        w.publish(*_one(3, 1.0), 0.0)
        _, _, arrays = w._seg.slots[1 % w.n_slots]
        arrays["means"][1, 1] = 5.0  # a second writer / corruption: data changed, seq did not
        with pytest.raises(SnapshotCorruptError, match="checksum"):
            r.read_copy()
        assert r.read_copy(verify=False)[0].means[1, 1] == 5.0


def test_a_taken_over_writer_may_not_publish(no_leaks):
    with SnapshotWriter(capacity=10) as w:
        w2 = SnapshotWriter(w.name, create=False)
        with pytest.raises(SnapshotError, match="taken over"):
            w.publish(*_one(1), 0.0)
        assert w2.publish(*_one(1), 0.0) == 1
        w2.close()


def test_close_and_unlink_leave_no_segment_and_are_idempotent():
    before = _shm_names()
    w = SnapshotWriter(capacity=1000)
    r = SnapshotReader(w.name)
    assert w.name in _shm_names()
    w.publish(*_one(5), 0.0)
    kept = r.read_copy()[0]  # owned copies survive close
    r.close()
    r.close()
    w.unlink()
    w.unlink()
    w.close()
    w.close()
    assert _shm_names() == before
    assert kept.count == 5 and np.all(kept.means == 0.0)
    with pytest.raises(SnapshotError, match="closed"):
        r.latest_version()


def test_segment_size_is_the_documented_104_bytes_per_gaussian_per_slot():
    assert sum(w for _, w in FIELDS) * 4 == 104
    assert abs(segment_bytes(1_000_000, 3) - 312e6) < 1e4


def test_ellipsoid_set_from_a_snapshot_is_float64_and_sanitised(no_leaks):
    with SnapshotWriter(capacity=10) as w, SnapshotReader(w.name) as r:
        m, q, s, o = _one(4, 2.0)
        m[1, 0] = np.nan
        q[2] = [2.0, 0.0, 0.0, 0.0]
        w.publish(m, q, s, o, 3.0)
        emap, meta = r.read_ellipsoids()
        assert isinstance(emap, EllipsoidSet) and emap.means.dtype == np.float64
        assert len(emap) == 3 and emap.report.n_dropped_nonfinite == 1
        np.testing.assert_allclose(np.linalg.norm(emap.quats, axis=1), 1.0)
        assert meta.version == 1 and meta.timestamp_s == 3.0


def test_gaussians_round_trip_through_a_snapshot(no_leaks):
    rng = np.random.default_rng(0)
    g = Gaussians.from_geometry(rng.normal(size=(50, 3)), rng.normal(size=(50, 4)), rng.uniform(0.01, 0.2, (50, 3)),
                                rng.uniform(0.05, 0.95, 50), rng.uniform(0.1, 0.9, (50, 3)))
    with SnapshotWriter(capacity=100) as w, SnapshotReader(w.name) as r:
        w.publish_gaussians(g, 1.0, confidence_scale=2.0)
        view, _ = r.read_copy()
        np.testing.assert_allclose(view.semi_axes, 2.0 * g.semi_axes(), rtol=1e-6)
        back = to_gaussians(view, confidence_scale=2.0)
    np.testing.assert_allclose(back.means, g.means, atol=1e-6)
    np.testing.assert_allclose(back.semi_axes(), g.semi_axes(), rtol=1e-5)
    np.testing.assert_allclose(back.opacities(), g.opacities(), atol=1e-5)
    np.testing.assert_allclose(back.colours(), g.colours(), atol=1e-5)
    np.testing.assert_allclose(np.abs(np.sum(back.unit_quats() * g.unit_quats(), axis=1)), 1.0, atol=1e-6)


def test_map_follower_swaps_new_snapshots_into_the_filter_and_survives_errors(no_leaks):
    sf = SafetyFilter(EllipsoidSet.empty(), FilterConfig())
    with SnapshotWriter(capacity=100) as w, SnapshotReader(w.name) as r:
        follower = MapFollower(r, lambda emap, meta: sf.update_map(emap))
        assert not follower.poll_once()
        w.publish(*_one(7, 5.0), 1.0)
        assert follower.poll_once() and sf.map_size == 7 and follower.applied_version == 1
        assert not follower.poll_once()

        def broken(emap, meta):
            raise RuntimeError("index build failed")

        follower.on_map = broken
        w.publish(*_one(9, 5.0), 2.0)
        assert not follower.poll_once()
        assert follower.n_errors == 1 and "index build failed" in follower.last_error and sf.map_size == 7
        follower.on_map = lambda emap, meta: sf.update_map(emap)
        follower.start()
        deadline = time.monotonic() + 10
        while follower.applied_version < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        follower.stop()
        assert sf.map_size == 9


def test_map_follower_survives_a_reader_that_fails_before_reading(no_leaks):
    with SnapshotWriter(capacity=100) as w, SnapshotReader(w.name) as r:
        follower = MapFollower(r, lambda emap, meta: None)
        real = r.latest_version

        def closed():
            raise SnapshotError("snapshot reader is closed")

        r.latest_version = closed
        assert not follower.poll_once()
        assert follower.n_errors == 1 and "closed" in follower.last_error
        r.latest_version = real
        w.publish(*_one(7, 5.0), 1.0)
        assert follower.poll_once() and follower.applied_version == 1


def test_map_follower_keeps_when_each_snapshot_was_published_seen_read_and_applied(no_leaks):
    with SnapshotWriter(capacity=100) as w, SnapshotReader(w.name) as r:
        follower = MapFollower(r, lambda emap, meta: None)
        w.publish(*_one(7, 5.0), 1.5)
        t_published = time.monotonic()
        assert follower.poll_once()
        w.publish(*_one(8, 5.0), 2.5)
        assert follower.poll_once() and not follower.poll_once()
    assert [(v, ts) for v, ts, *_ in follower.history] == [(1, 1.5), (2, 2.5)]
    for _, _, published, seen, read, applied in follower.history:
        assert published <= seen <= read <= applied
    assert follower.history[0][2] <= t_published <= follower.history[0][3]


def test_a_map_published_in_filter_order_is_the_same_map_and_needs_no_reordering(no_leaks):
    rng = np.random.default_rng(3)
    n = 5000
    means = rng.uniform([2, -5, -5], [12, 5, 5], (n, 3))
    quats = rng.normal(size=(n, 4))
    semi = np.exp(rng.uniform(np.log(0.003), np.log(0.3), (n, 3)))
    with SnapshotWriter(capacity=n) as w, SnapshotReader(w.name) as r:
        w.publish(means, quats, semi, np.full(n, 0.9), 1.0)
        plain, _ = r.read_ellipsoids()
        w.publish(means, quats, semi, np.full(n, 0.9), 2.0, in_filter_order=True)
        ordered, meta = r.read_ellipsoids()
    assert meta.version == 2
    # The same Gaussians (a permutation of them) ...
    key = lambda e: np.lexsort(e.means.T)  # noqa: E731
    for field in ("means", "quats", "scales", "opacities"):
        np.testing.assert_array_equal(getattr(plain, field)[key(plain)], getattr(ordered, field)[key(ordered)])
    # ... which the filter takes as they are, and which it answers exactly as the plain map.
    sf_plain, sf_ordered = SafetyFilter(plain, FilterConfig()), SafetyFilter(ordered, FilterConfig())
    assert sf_plain._map.source is not None and sf_ordered._map.source is None
    for _ in range(50):
        p, v, u = rng.uniform([0, -2, -2], [3, 2, 2]), rng.normal(size=3), rng.uniform(-5, 5, 3)
        a, b = sf_plain.filter(p, v, u), sf_ordered.filter(p, v, u)
        assert a.status == b.status
        np.testing.assert_allclose(a.u, b.u, atol=1e-7)


def test_the_control_loop_keeps_filtering_while_a_map_is_swapped_in(no_leaks):
    """Never blocked: filter steps run (and use the old map) while the follower builds a new one."""
    sf = SafetyFilter(EllipsoidSet.empty(), FilterConfig())
    with SnapshotWriter(capacity=60_000) as w, SnapshotReader(w.name) as r:
        rng = np.random.default_rng(1)
        n = 50_000
        w.publish(rng.uniform([2, -5, -5], [12, 5, 5], (n, 3)), np.tile([1.0, 0, 0, 0], (n, 1)),
                  rng.uniform(0.01, 0.05, (n, 3)), np.full(n, 0.9), 0.0)
        building = threading.Event()
        steps_during = []

        def on_map(emap, meta):
            building.set()
            sf.update_map(emap)
            building.clear()

        follower = MapFollower(r, on_map)
        t = threading.Thread(target=follower.poll_once)
        t.start()
        while t.is_alive():
            res = sf.filter(np.zeros(3), np.array([1.0, 0, 0]), np.array([1.0, 0, 0]))
            if building.is_set():
                steps_during.append(res.status)
        t.join()
        assert sf.map_size == n
        print(f"\nfilter steps completed while the map was being built: {len(steps_during)}")
        assert len(steps_during) > 0


def test_bench_reports_publish_to_visible_latency():
    out = bench(2000, n_snapshots=2, period_s=0.2, control_hz=50.0)
    print("\n", out)
    assert out["snapshots_seen"] == 2
    for key in ("publish_to_visible", "publish_to_ellipsoid_set", "publish_to_filter"):
        assert out[key]["n"] == 2 and out[key]["max_ms"] >= 0.0
    assert out["control_step_baseline"]["n"] > 0


@pytest.mark.parametrize("n", [300_000])
def test_publish_to_visible_latency_at_300k_gaussians_is_measured(n, no_leaks):
    """The spec's figure: printed, never asserted (benchmarks are commands, tests never time)."""
    out = bench(n, n_snapshots=3, period_s=1.0)
    print(f"\n{n} Gaussians: publish {out['publish']}, visible {out['publish_to_visible']}, "
          f"EllipsoidSet {out['publish_to_ellipsoid_set']}, filter {out['publish_to_filter']}, "
          f"control step during updates {out['control_step_during_updates']}")
    assert out["snapshots_seen"] == 3 and out["reader_retries"] >= 0
