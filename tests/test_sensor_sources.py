"""companion.sensors.frames and companion.sensors.sources: the frame stream format round-trips and survives
garbage; the camera, depth-stream and replay sources deliver frames, reconnect and count. Every wait is
for a condition with a generous timeout; nothing asserts on speed."""

from __future__ import annotations

import asyncio
import struct
import threading
import time
import zlib

import cv2
import numpy as np
import pytest

from companion.sensors.frames import (HEADER_SIZE, MAGIC, FrameDecoder, FrameFormatError, encode_frame)
from companion.sensors.sources import DepthStreamSource, TumReplaySource, VideoCaptureSource
from mapping.tum import open_recording
from sitl_tests.scenes import load_scene
from sitl_tests.sensors import SensorRig, default_tof, record_flight

from .fake_connections import FakeWriter, connect_as_cancelled, hold_connects

pytestmark = pytest.mark.timeout(120)


def run(coro, timeout_s: float = 60.0):
    return asyncio.run(asyncio.wait_for(coro, timeout_s))


def _rgb(h=6, w=5, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _depth(h=6, w=5, seed=0):
    d = np.random.default_rng(seed).uniform(0.1, 4.0, (h, w)).astype(np.float32)
    d[0, 0] = 0.0
    return d


# --- the format -------------------------------------------------------------------------------------


def test_header_layout_is_the_documented_one():
    frame = encode_frame("depth16_mm", np.full((3, 4), 1.5), 1_234_567_890_123, "monotonic", sequence=77)
    assert len(frame) == HEADER_SIZE + 3 * 4 * 2 and HEADER_SIZE == 36
    magic, version, kind, clock, flags = frame[0:4], frame[4], frame[5], frame[6], frame[7]
    assert (magic, version, kind, clock, flags) == (b"SSFR", 1, 2, 1, 0)
    w, h, seq, t_us, length, payload_crc, header_crc = struct.unpack_from("<HHIQIII", frame, 8)
    assert (w, h, seq, t_us, length) == (4, 3, 77, 1_234_567_890_123, 24)
    assert payload_crc == zlib.crc32(frame[36:]) and header_crc == zlib.crc32(frame[:32])
    assert np.frombuffer(frame[36:], "<u2").tolist() == [1500] * 12


def test_round_trip_of_every_kind():
    rgb, depth = _rgb(), _depth()
    dec = FrameDecoder()
    out = dec.feed(encode_frame("rgb8", rgb, 10, "vehicle", 1) + encode_frame("depth32f_m", depth, 20, "vehicle", 2)
                   + encode_frame("depth16_mm", depth, 30, "monotonic", 3))
    assert [(f.kind, f.clock, f.timestamp_us, f.sequence) for f in out] == [
        ("rgb8", "vehicle", 10, 1), ("depth32f_m", "vehicle", 20, 2), ("depth16_mm", "monotonic", 30, 3)]
    np.testing.assert_array_equal(out[0].image(), rgb)
    np.testing.assert_array_equal(out[1].image(), depth)
    assert out[1].image().dtype == np.float32 and out[2].image().dtype == np.float32
    np.testing.assert_allclose(out[2].image(), depth, atol=0.5e-3 + 1e-6)
    assert out[2].image()[0, 0] == 0.0 and dec.error_count == 0 and dec.buffered == 0


def test_invalid_depth_travels_as_zero_never_as_a_wrong_distance():
    d = np.array([[np.nan, np.inf, -1.0, 0.0, 70.0, 0.0004, 2.0]])
    img = FrameDecoder().feed(encode_frame("depth32f_m", d, 0))[0].image()
    assert img[0, :4].tolist() == [0.0] * 4 and img[0, 4:].tolist() == pytest.approx([70.0, 0.0004, 2.0])
    # Millimetres: beyond 65.535 m or below 1 mm is invalid (0), not clipped to a wrong distance.
    img = FrameDecoder().feed(encode_frame("depth16_mm", d, 0))[0].image()
    assert img[0, :6].tolist() == [0.0] * 6 and img[0, 6] == pytest.approx(2.0)


def test_encoder_refuses_what_the_format_cannot_carry():
    with pytest.raises(FrameFormatError):
        encode_frame("rgb8", np.zeros((4, 4), np.uint8), 0)
    with pytest.raises(FrameFormatError):
        encode_frame("rgb8", np.zeros((4, 4, 3), np.float32), 0)
    with pytest.raises(FrameFormatError):
        encode_frame("depth8", np.zeros((4, 4)), 0)
    with pytest.raises(FrameFormatError):
        encode_frame("depth32f_m", np.zeros((4, 4)), 0, clock="gps")
    with pytest.raises(FrameFormatError):
        encode_frame("depth32f_m", np.zeros((4, 4)), -1)


def test_byte_by_byte_feeding_gives_the_same_frames():
    data = b"".join(encode_frame("rgb8", _rgb(seed=i), i, sequence=i) for i in range(3))
    dec = FrameDecoder()
    out = [f for b in data for f in dec.feed(bytes([b]))]
    assert [f.timestamp_us for f in out] == [0, 1, 2] and dec.error_count == 0


def test_random_bytes_are_counted_and_the_next_good_frame_decodes():
    rng = np.random.default_rng(1)
    dec = FrameDecoder(max_payload_bytes=1 << 16)
    good = encode_frame("depth32f_m", _depth(), 42)
    for trial in range(20):
        garbage = rng.integers(0, 256, int(rng.integers(1, 5000)), dtype=np.uint8).tobytes()
        if trial % 3 == 0:
            garbage += MAGIC + garbage[:40]  # a false magic with a broken header
        out = dec.feed(garbage)
        assert out == [] and dec.buffered <= HEADER_SIZE + (1 << 16)
        out = dec.feed(good)
        assert [f.timestamp_us for f in out] == [42], trial
    assert dec.errors["garbage"] >= 20 and dec.frames == 20 and dec.bytes_skipped > 0


def test_a_truncated_frame_costs_only_itself():
    frames = [encode_frame("rgb8", _rgb(seed=i), i, sequence=i) for i in range(4)]
    for cut in (1, 4, 10, HEADER_SIZE - 1, HEADER_SIZE, HEADER_SIZE + 7, len(frames[1]) - 1):
        dec = FrameDecoder()
        out = dec.feed(frames[0] + frames[1][:cut] + frames[2] + frames[3])
        assert [f.timestamp_us for f in out] == [0, 2, 3], cut
        assert dec.error_count >= 1


@pytest.mark.parametrize("seed", range(3))
def test_flipped_bits_are_refused_and_counted_and_the_next_frame_decodes(seed):
    rng = np.random.default_rng(seed)
    a, b = encode_frame("depth16_mm", _depth(seed=seed), 5, sequence=5), encode_frame("rgb8", _rgb(seed=seed), 6)
    for _ in range(60):
        bad = bytearray(a)
        pos = int(rng.integers(0, len(bad)))
        bad[pos] ^= 1 << int(rng.integers(0, 8))
        dec = FrameDecoder()
        out = dec.feed(bytes(bad) + b)
        assert [f.timestamp_us for f in out] == [6], pos  # the damaged frame never comes out
        assert dec.error_count >= 1


def test_absurd_sizes_are_refused_without_waiting_for_their_payload():
    dec = FrameDecoder(max_payload_bytes=1000)
    big = encode_frame("depth32f_m", np.ones((20, 20)), 1)  # 1600 bytes > 1000
    out = dec.feed(big[:HEADER_SIZE])
    assert out == [] and dec.errors["too_large"] == 1
    # A header with a valid CRC whose length does not match its size.
    head = bytearray(encode_frame("depth32f_m", np.ones((2, 2)), 1)[:HEADER_SIZE])
    struct.pack_into("<I", head, 24, 0xFFFFFFF0)
    struct.pack_into("<I", head, 32, zlib.crc32(bytes(head[:32])))
    assert dec.feed(bytes(head)) == [] and dec.errors["bad_size"] == 1
    # Unknown version / kind / clock with valid CRCs.
    for offset, reason in ((4, "bad_version"), (5, "bad_kind"), (6, "bad_clock")):
        h = bytearray(encode_frame("depth32f_m", np.ones((2, 2)), 1)[:HEADER_SIZE])
        h[offset] = 9
        struct.pack_into("<I", h, 32, zlib.crc32(bytes(h[:32])))
        dec.feed(bytes(h))
        assert dec.errors[reason] == 1
    assert dec.buffered < HEADER_SIZE
    out = dec.feed(encode_frame("depth32f_m", np.ones((2, 2)), 7))
    assert [f.timestamp_us for f in out] == [7]


def test_decoder_memory_stays_bounded_while_a_frame_is_incomplete():
    dec = FrameDecoder(max_payload_bytes=4096)
    frame = encode_frame("rgb8", _rgb(32, 40), 3)  # 3840 bytes
    for i in range(0, len(frame) - 1, 100):
        dec.feed(frame[i:i + 100] if i + 100 < len(frame) else frame[i:-1])
        assert dec.buffered <= HEADER_SIZE + 4096 + 100
    assert dec.reset() > 0 and dec.errors["truncated"] == 1 and dec.buffered == 0


# --- DepthStreamSource --------------------------------------------------------------------------------


class StreamServer:
    """A TCP server that plays one script per connection: a list of byte strings, then closes."""

    def __init__(self, scripts):
        self.scripts = list(scripts)
        self.connections = 0

    async def __aenter__(self):
        self.server = await asyncio.start_server(self._serve, "127.0.0.1", 0)
        self.port = self.server.sockets[0].getsockname()[1]
        return self

    async def __aexit__(self, *exc):
        self.server.close()
        await self.server.wait_closed()

    async def _serve(self, reader, writer):
        i = self.connections
        self.connections += 1
        for data in (self.scripts[i] if i < len(self.scripts) else []):
            writer.write(data)
            await writer.drain()
            await asyncio.sleep(0)
        if i >= len(self.scripts):
            await reader.read()  # the last connection stays open
        writer.close()


def test_depth_stream_source_decodes_counts_garbage_and_reconnects():
    d = [encode_frame("depth32f_m", _depth(seed=i), 1000 + i, "vehicle", sequence=i) for i in range(6)]
    rgb = encode_frame("rgb8", _rgb(), 1001, "vehicle", sequence=0)
    first = [b"\x00garbage" * 10, d[0], rgb, d[1][:50]]  # the connection drops mid-frame
    second = [d[2], b"\xffnoise", d[3], d[5]]  # frame 4 never sent: a drop

    async def main():
        async with StreamServer([first, second]) as server:
            src = DepthStreamSource("127.0.0.1", server.port, reconnect_s=0.05)
            got = []
            async for f in src.frames():
                got.append(f)
                if len(got) == 5:
                    break
            c = src.counters()
            await src.close()
            return got, c

    got, c = run(main())
    assert [(f.kind, f.sequence) for f in got] == [("depth", 0), ("rgb", 0), ("depth", 2), ("depth", 3), ("depth", 5)]
    assert all(f.clock == "vehicle" and f.source == "tof" for f in got)
    assert got[0].t_s == pytest.approx(1000e-6) and got[0].image.shape == (6, 5)
    np.testing.assert_array_equal(got[2].image, _depth(seed=2))
    assert c["frames"] == 5 and c["frames_depth"] == 4 and c["frames_rgb"] == 1
    assert c["reconnects"] >= 1 and c["errors"]["truncated"] >= 1 and c["errors"]["garbage"] >= 2
    assert c["drops"] == 1  # sequence 4 missing on the second connection
    assert c["bytes"] > 0 and c["last_frame_age_s"] >= 0


def test_depth_stream_source_keeps_trying_while_nobody_listens():
    async def main():
        with socktools_free_port() as port:
            src = DepthStreamSource("127.0.0.1", port, reconnect_s=0.01, connect_timeout_s=0.5)
            it = src.frames().__aiter__()
            task = asyncio.ensure_future(it.__anext__())
            while src.counters()["connect_failures"] < 3:
                await asyncio.sleep(0.01)
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            return src.counters()

    c = run(main())
    assert c["connect_failures"] >= 3 and c["frames"] == 0 and not c["connected"]


def test_a_depth_stream_cancelled_as_bytes_arrive_stops_and_closes_its_connection(monkeypatch):
    # On a busy stream a read completes every few loop iterations; the daemon's shutdown cancels the
    # source's task at any moment, so sooner or later together with a read. The task must still end.
    writer = FakeWriter()
    streams = []

    async def connect(host, port):
        return streams[0], writer

    monkeypatch.setattr(asyncio, "open_connection", connect)

    async def main():
        reader = asyncio.StreamReader()
        streams.append(reader)
        src = DepthStreamSource("127.0.0.1", 9, idle_timeout_s=60.0)

        async def consume():
            async for _ in src.frames():
                pass

        task = asyncio.create_task(consume())
        while not src.counters()["connected"]:
            await asyncio.sleep(0)
        for _ in range(3):
            await asyncio.sleep(0)  # the source waits in reader.read()
        reader.feed_data(encode_frame("depth32f_m", _depth(), 1000, "vehicle", sequence=0))
        task.cancel()  # in the same loop iteration as the read completes
        done, _ = await asyncio.wait({task}, timeout=5.0)
        if not done:
            await src.close()
            reader.feed_eof()
            await asyncio.wait({task}, timeout=5.0)
        return bool(done), task, src.counters()

    ended, task, c = run(main())
    assert ended and task.cancelled() and writer.closed and not c["connected"]


def test_a_depth_stream_connection_that_opens_as_the_source_is_cancelled_is_closed(monkeypatch):
    writer, opened = hold_connects(monkeypatch)

    async def main():
        src = DepthStreamSource("127.0.0.1", 9)

        async def consume():
            async for _ in src.frames():
                pass

        task = asyncio.create_task(consume())
        ended = await connect_as_cancelled(task, opened, writer)
        return ended, task, src.counters()

    ended, task, c = run(main())
    assert ended and task.cancelled() and writer.closed and not c["connected"]


class socktools_free_port:
    """A local TCP port that nothing listens on (bound, then released)."""

    def __enter__(self):
        import socket
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        self.port = s.getsockname()[1]
        s.close()
        return self.port

    def __exit__(self, *exc):
        return False


# --- VideoCaptureSource --------------------------------------------------------------------------------


class FakeCapture:
    """cv2.VideoCapture stand-in: n frames of a known BGR colour, then the stream ends."""

    opened = []

    def __init__(self, n=3, fail_open=False, gate: threading.Event | None = None):
        self.n, self.fail_open, self.gate, self.i = n, fail_open, gate, 0
        FakeCapture.opened.append(self)

    def isOpened(self):
        return not self.fail_open

    def read(self):
        if self.gate is not None:
            self.gate.wait(30)
        if self.i >= self.n:
            return False, None
        self.i += 1
        img = np.zeros((4, 6, 3), np.uint8)
        img[..., 0] = (10 * self.i) % 256  # blue in OpenCV's BGR
        return True, img

    def get(self, prop):
        return 0.0

    def release(self):
        pass


def test_video_capture_source_stamps_on_arrival_converts_to_rgb_and_reopens():
    attempts = []

    def factory(src, api):
        attempts.append(src)
        return FakeCapture(fail_open=len(attempts) == 2)  # the second open fails

    async def main():
        src = VideoCaptureSource(0, latency_s=0.05, reconnect_s=0.01, queue_size=100, capture_factory=factory)
        t0 = time.monotonic()
        got = []
        async for f in src.frames():
            got.append(f)
            if len(got) == 6:
                break
        c = src.counters()
        await src.close()
        return t0, got, c

    t0, got, c = run(main())
    assert len(attempts) >= 3 and attempts[0] == 0
    assert all(f.kind == "rgb" and f.clock == "companion" and f.source == "camera" for f in got)
    assert all(f.t_s == pytest.approx(f.arrival_s - 0.05) and f.arrival_s >= t0 for f in got)
    assert got[0].image.shape == (4, 6, 3) and got[0].image[0, 0].tolist() == [0, 0, 10]  # RGB order
    assert c["reconnects"] >= 1 and c["connect_failures"] >= 1 and c["frames"] >= 6


def test_a_camera_backend_error_is_a_stream_failure_not_a_dead_thread():
    class Exploding(FakeCapture):
        def read(self):
            raise cv2.error("backend fell over")

    made = []

    def factory(src, api):
        made.append(src)
        return Exploding() if len(made) == 1 else FakeCapture(n=2)

    async def main():
        src = VideoCaptureSource("rtsp://camera/stream", capture_factory=factory, reconnect_s=0.01)
        it = src.frames().__aiter__()
        frame = await it.__anext__()
        c = src.counters()
        await src.close()
        return frame, c

    frame, c = run(main())
    assert frame.kind == "rgb" and c["errors"] == {"capture_error": 1} and c["reconnects"] >= 1
    assert made[:2] == ["rtsp://camera/stream"] * 2


def test_video_capture_source_never_blocks_the_event_loop():
    gate = threading.Event()

    async def main():
        src = VideoCaptureSource(0, capture_factory=lambda s, a: FakeCapture(n=1, gate=gate), reconnect_s=0.01)
        it = src.frames().__aiter__()
        nxt = asyncio.ensure_future(it.__anext__())
        ticks = 0
        while ticks < 20:  # the loop runs while the camera thread sits in read()
            await asyncio.sleep(0.001)
            ticks += 1
        assert not nxt.done()
        gate.set()
        frame = await nxt
        await src.close()
        return frame

    assert run(main()).kind == "rgb"


def test_video_capture_source_drops_the_oldest_when_the_loop_falls_behind():
    async def main():
        gate = threading.Event()
        src = VideoCaptureSource(0, capture_factory=lambda s, a: FakeCapture(n=50, gate=gate), queue_size=2,
                                 reconnect_s=30)
        it = src.frames().__aiter__()
        nxt = asyncio.ensure_future(it.__anext__())  # starts the capture thread, which waits at the gate
        await asyncio.sleep(0)  # the consumer now waits for a frame
        gate.set()
        deadline = time.monotonic() + 30
        while src.counters()["frames"] < 50 and time.monotonic() < deadline:
            time.sleep(0.001)  # the event loop is stuck (on purpose) while the camera delivers 50 frames
        got = [await nxt, await it.__anext__()]
        c = src.counters()
        await src.close()
        return got, c

    got, c = run(main())
    assert [f.sequence for f in got] == [48, 49] and c["drops"] == 48 and c["frames"] == 50


def test_video_capture_source_reads_a_real_video_file(tmp_path):
    path = str(tmp_path / "clip.avi")
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 100.0, (64, 48))
    assert writer.isOpened()
    for i in range(10):
        img = np.zeros((48, 64, 3), np.uint8)
        img[:, :, 2] = 200  # red in BGR
        writer.write(img)
    writer.release()

    async def main():
        src = VideoCaptureSource(path, reconnect_s=0.01, queue_size=100)
        got = []
        async for f in src.frames():
            got.append(f)
            if len(got) == 12:  # more than the file holds: it starts over
                break
        c = src.counters()
        await src.close()
        return got, c

    got, c = run(main())
    assert all(f.image.shape == (48, 64, 3) for f in got)
    assert abs(int(got[0].image[24, 32, 0]) - 200) < 20 and got[0].image[24, 32, 2] < 30  # red, in RGB order
    assert c["reconnects"] >= 1


def test_camera_source_must_be_an_index_or_a_string():
    for bad in (None, True, 1.5, ""):
        with pytest.raises(ValueError):
            VideoCaptureSource(bad)


# --- TumReplaySource -----------------------------------------------------------------------------------


def _recording(tmp_path):
    rig = SensorRig(load_scene("wall"), tof=default_tof(noise_std_m=0.0))
    times = [0.0, 0.1, 0.2, 0.3]
    ps = [np.array([0.0, 0.1 * i, -1.0]) for i in range(4)]
    qs = [np.array([np.cos(0.05 * i), 0, 0, np.sin(0.05 * i)]) for i in range(4)]
    return record_flight(rig, tmp_path / "rec", times, ps, qs), rig, times, ps, qs


def test_tum_replay_yields_both_kinds_in_recording_time_with_the_recordings_poses(tmp_path):
    root, rig, times, ps, qs = _recording(tmp_path)

    async def main():
        src = TumReplaySource(root, rate=0.0)
        frames = [f async for f in src.frames()]
        kfs = [k async for k in src.keyframes()]
        return src, frames, kfs

    src, frames, kfs = run(main())
    assert [(f.kind, f.t_s) for f in frames] == [(k, t) for t in times for k in ("depth", "rgb")]
    assert all(f.clock == "vehicle" and f.source == "replay" for f in frames)
    rgb, depth = rig.render(ps[1], qs[1])
    np.testing.assert_array_equal(frames[3].image, rgb)
    np.testing.assert_allclose(frames[2].image, depth, atol=1 / 5000 + 1e-6)
    hist = src.pose_history()
    for t, p, q in zip(times, ps, qs):
        hp, hq = hist.pose_at(t)
        np.testing.assert_allclose(hp, p, atol=1e-9)
        np.testing.assert_allclose(hq, q / np.linalg.norm(q), atol=1e-9)
    expected = list(open_recording(root).keyframes())
    assert len(kfs) == len(expected) == 4
    for a, b in zip(kfs, expected):
        assert a.t_s == b.t_s
        np.testing.assert_array_equal(a.rgb, b.rgb)
    assert src.rgb_mount.intrinsics.width == rig.rgb.intrinsics.width
    assert src.counters()["frames"] == 8 + 4


def test_tum_replay_paces_at_the_rate_and_counts_unreadable_images(tmp_path):
    root, *_ = _recording(tmp_path)
    (root / "rgb.txt").write_text((root / "rgb.txt").read_text() + "0.400000 rgb/missing.png\n")

    async def main():
        src = TumReplaySource(root, rate=10.0)  # 0.4 s of recording in 0.04 s
        loop = asyncio.get_running_loop()
        start = loop.time()
        frames = [(f, loop.time() - start) async for f in src.frames()]
        return frames, src.counters()

    frames, c = run(main())
    assert len(frames) == 8 and c["errors"] == {"unreadable_rgb": 1}
    # Never early: a frame at recording time t comes no sooner than t / rate after the first.
    assert all(elapsed >= f.t_s / 10.0 - 1e-3 for f, elapsed in frames)
