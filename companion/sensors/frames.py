"""The sensor frame stream: one binary frame format for RGB and depth images over a byte stream (TCP).

The simulator's sensor server (`sitl_tests.sensor_server`) speaks it, and so can a bridge for a real
ToF camera (a few lines of C or Python beside the vendor SDK): connect, or accept a connection, and
write frames back to back. The daemon's `DepthStreamSource` is the client.

Frame layout, little-endian, a 36-byte header followed by the payload::

    offset size type    field
         0    4 bytes   magic            b"SSFR"
         4    1 u8      version          1
         5    1 u8      kind             1 = rgb8, 2 = depth16_mm, 3 = depth32f_m
         6    1 u8      clock            0 = vehicle, 1 = monotonic (see below)
         7    1 u8      flags            0 (reserved; receivers ignore it)
         8    2 u16     width            pixels, 1..8192
        10    2 u16     height           pixels, 1..8192
        12    4 u32     sequence         per kind, +1 per frame (wraps); a gap is counted as drops
        16    8 u64     timestamp_us     when the image was taken, microseconds, in `clock`
        24    4 u32     payload_length   bytes; must be width * height * bytes per pixel of `kind`
        28    4 u32     payload_crc32    CRC-32 (zlib / IEEE 802.3) of the payload
        32    4 u32     header_crc32     CRC-32 of header bytes 0..31
        36    payload_length bytes: the image, row-major, rows top to bottom, no padding

Kinds (pixel (u, v) = (column, row), OpenCV convention):

- ``rgb8``: 3 bytes per pixel, R, G, B order (not OpenCV's BGR).
- ``depth16_mm``: u16 per pixel, z-depth (along the optical axis, not the range along the ray) in
  millimetres; 0 = invalid. Range 1 mm .. 65.535 m.
- ``depth32f_m``: float32 per pixel, z-depth in metres; 0, negative or non-finite = invalid.

Clocks:

- ``vehicle`` (0): the autopilot's clock, the one of ODOMETRY.time_usec (PX4's boot time, i.e.
  hrt_absolute_time). The simulator stamps this way; a bridge that knows the vehicle clock (e.g. it
  runs its own MAVLink TIMESYNC) may too.
- ``monotonic`` (1): CLOCK_MONOTONIC (Python's time.monotonic) of the computer the daemon runs on,
  i.e. a bridge process on the companion computer itself. The daemon converts it to the vehicle clock
  with its TIMESYNC estimate. A sender on another computer must not use it.

Robustness (`FrameDecoder`): garbage before a frame is skipped up to the next magic; a header with a
bad CRC, an unknown version / kind / clock, an absurd size or a payload length that does not match
its size is refused without waiting for its payload; a payload whose CRC fails is refused and the
search for the next magic resumes one byte after the refused frame's start (so a truncated frame
that swallowed the start of the next one costs only itself). Every refusal is counted by reason.
The decoder never holds more than one header plus `max_payload_bytes` of unconsumed data beyond the
chunk it is fed.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field

import numpy as np

MAGIC = b"SSFR"
VERSION = 1
HEADER = struct.Struct("<4sBBBBHHIQIII")
HEADER_SIZE = HEADER.size  # 36
MAX_DIMENSION = 8192
#: Default limit of one payload (32 MiB: a 4K RGB image is 24.9 MB).
MAX_PAYLOAD_BYTES = 32 << 20

KINDS = {"rgb8": 1, "depth16_mm": 2, "depth32f_m": 3}
KIND_NAMES = {v: k for k, v in KINDS.items()}
#: (bytes per pixel, numpy dtype, channels) of each kind.
PIXEL = {"rgb8": (3, np.dtype(np.uint8), 3), "depth16_mm": (2, np.dtype("<u2"), 1),
         "depth32f_m": (4, np.dtype("<f4"), 1)}
CLOCKS = {"vehicle": 0, "monotonic": 1}
CLOCK_NAMES = {v: k for k, v in CLOCKS.items()}
#: Decoder error reasons (keys of FrameDecoder.errors).
ERROR_REASONS = ("garbage", "bad_header_crc", "bad_version", "bad_kind", "bad_clock", "bad_size",
                 "too_large", "bad_payload_crc", "truncated")


class FrameFormatError(ValueError):
    """encode_frame was given something the format cannot carry."""


@dataclass(frozen=True)
class WireFrame:
    """One decoded frame: kind ('rgb8', 'depth16_mm', 'depth32f_m'), clock ('vehicle' or
    'monotonic'), timestamp_us, sequence, width, height and the raw payload."""

    kind: str
    clock: str
    timestamp_us: int
    sequence: int
    width: int
    height: int
    payload: bytes = field(repr=False)

    @property
    def t_s(self) -> float:
        return self.timestamp_us * 1e-6

    def image(self) -> np.ndarray:
        """RGB frames: (h, w, 3) uint8 RGB. Depth frames: (h, w) float32 z-depth in metres, 0 where
        invalid (0, negative or non-finite values). A fresh, writable array."""
        _, dtype, channels = PIXEL[self.kind]
        shape = (self.height, self.width, 3) if channels == 3 else (self.height, self.width)
        raw = np.frombuffer(self.payload, dtype=dtype).reshape(shape)
        if self.kind == "rgb8":
            return raw.copy()
        if self.kind == "depth16_mm":
            return raw.astype(np.float32) * np.float32(1e-3)
        depth = raw.astype(np.float32)
        depth[~(np.isfinite(depth) & (depth > 0))] = 0.0
        return depth


def encode_frame(kind: str, image: np.ndarray, timestamp_us: int, clock: str = "vehicle",
                 sequence: int = 0) -> bytes:
    """One frame (header + payload) of `image`.

    rgb8: (h, w, 3) uint8 in RGB order. depth16_mm / depth32f_m: (h, w) z-depth in METRES (any float
    or integer dtype), 0 or non-finite = invalid; depth16_mm rounds to millimetres and sends values
    outside 1 mm .. 65.535 m as 0 (invalid) rather than clipping them to a wrong distance.
    """
    if kind not in KINDS:
        raise FrameFormatError(f"kind {kind!r}: must be one of {', '.join(KINDS)}")
    if clock not in CLOCKS:
        raise FrameFormatError(f"clock {clock!r}: must be one of {', '.join(CLOCKS)}")
    img = np.asarray(image)
    if kind == "rgb8":
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise FrameFormatError(f"rgb8 needs an (h, w, 3) uint8 image, got {img.shape} {img.dtype}")
        payload = np.ascontiguousarray(img).tobytes()
    else:
        if img.ndim != 2:
            raise FrameFormatError(f"{kind} needs an (h, w) depth image, got shape {img.shape}")
        d = img.astype(np.float64)
        valid = np.isfinite(d) & (d > 0)
        if kind == "depth16_mm":
            mm = np.where(valid, np.round(np.where(valid, d, 0.0) * 1000.0), 0.0)
            mm[(mm < 1) | (mm > 65535)] = 0
            payload = mm.astype("<u2").tobytes()
        else:
            payload = np.where(valid, d, 0.0).astype("<f4").tobytes()
    h, w = img.shape[:2]
    if not (1 <= w <= MAX_DIMENSION and 1 <= h <= MAX_DIMENSION):
        raise FrameFormatError(f"image size {w}x{h}: each side must be 1..{MAX_DIMENSION}")
    if not 0 <= int(timestamp_us) < 2 ** 64:
        raise FrameFormatError(f"timestamp_us {timestamp_us!r}: must fit an unsigned 64-bit integer")
    head = HEADER.pack(MAGIC, VERSION, KINDS[kind], CLOCKS[clock], 0, w, h, int(sequence) % 2 ** 32,
                       int(timestamp_us), len(payload), zlib.crc32(payload), 0)
    head = head[:-4] + struct.pack("<I", zlib.crc32(head[:-4]))
    return head + payload


class FrameDecoder:
    """Incremental decoder of a frame stream (see the module docstring): feed it bytes as they come,
    get complete, checked frames back. Never raises on input; every refusal is counted in
    `errors[reason]` (reasons in ERROR_REASONS) and the bytes it skipped in `bytes_skipped`."""

    def __init__(self, max_payload_bytes: int = MAX_PAYLOAD_BYTES):
        if max_payload_bytes < 1:
            raise ValueError(f"max_payload_bytes must be >= 1, got {max_payload_bytes!r}")
        self.max_payload_bytes = int(max_payload_bytes)
        self._buf = bytearray()
        self._header: tuple | None = None  # a checked header waiting for its payload
        self._in_garbage = False  # inside a run of skipped bytes (already counted)
        self.frames = 0
        self.bytes_in = 0
        self.bytes_skipped = 0
        self.errors = {r: 0 for r in ERROR_REASONS}

    @property
    def error_count(self) -> int:
        return sum(self.errors.values())

    @property
    def buffered(self) -> int:
        """Bytes held that are not yet a frame."""
        return len(self._buf)

    def reset(self) -> int:
        """Forget the partial frame (the stream restarts, e.g. on reconnect). Returns the bytes
        dropped; a dropped partial frame is counted as truncated."""
        n = len(self._buf)
        if n:
            if self._header is not None or self._buf.startswith(MAGIC[:min(n, 4)]):
                self.errors["truncated"] += 1
            else:
                self.errors["garbage"] += 1
            self.bytes_skipped += n
        self._buf.clear()
        self._header = None
        self._in_garbage = False
        return n

    def feed(self, data: bytes) -> list[WireFrame]:
        """Take the next bytes of the stream; return the frames they complete, in order."""
        self.bytes_in += len(data)
        self._buf += data
        out: list[WireFrame] = []
        pos = 0
        buf = self._buf
        while True:
            if self._header is None:
                start = buf.find(MAGIC, pos)
                if start < 0:
                    # Keep a tail that could be the start of a magic split across chunks.
                    keep = next((k for k in (3, 2, 1) if len(buf) - pos >= k and MAGIC.startswith(bytes(buf[-k:]))), 0)
                    self._skip(len(buf) - keep - pos)
                    pos = len(buf) - keep
                    break
                if start > pos:
                    self._skip(start - pos)
                    pos = start
                if len(buf) - pos < HEADER_SIZE:
                    break
                fields = HEADER.unpack_from(buf, pos)
                reason = self._check_header(buf, pos, fields)
                if reason is not None:
                    self.errors[reason] += 1
                    self.bytes_skipped += 1
                    self._in_garbage = True  # what follows up to the next magic is part of this error
                    pos += 1  # resync: look for the next magic after this one
                    continue
                self._header = fields
                self._in_garbage = False
            length = self._header[9]
            if len(buf) - pos < HEADER_SIZE + length:
                break
            fields, self._header = self._header, None
            payload = bytes(buf[pos + HEADER_SIZE:pos + HEADER_SIZE + length])
            if zlib.crc32(payload) != fields[10]:
                self.errors["bad_payload_crc"] += 1
                self.bytes_skipped += 1
                self._in_garbage = True
                pos += 1  # the length may have swallowed the next frame: rescan from here
                continue
            _, _, kind, clock, _, w, h, seq, t_us, _, _, _ = fields
            out.append(WireFrame(KIND_NAMES[kind], CLOCK_NAMES[clock], t_us, seq, w, h, payload))
            self.frames += 1
            pos += HEADER_SIZE + length
        del buf[:pos]
        return out

    def _skip(self, n: int) -> None:
        """Skip n bytes that are not a frame; a run of them (across chunks) is one garbage error."""
        if n > 0:
            if not self._in_garbage:
                self.errors["garbage"] += 1
            self._in_garbage = True
            self.bytes_skipped += n

    def _check_header(self, buf: bytearray, pos: int, fields: tuple) -> str | None:
        _, version, kind, clock, _, w, h, _, _, length, _, head_crc = fields
        if zlib.crc32(bytes(buf[pos:pos + HEADER_SIZE - 4])) != head_crc:
            return "bad_header_crc"
        if version != VERSION:
            return "bad_version"
        if kind not in KIND_NAMES:
            return "bad_kind"
        if clock not in CLOCK_NAMES:
            return "bad_clock"
        if not (1 <= w <= MAX_DIMENSION and 1 <= h <= MAX_DIMENSION) or length != w * h * PIXEL[KIND_NAMES[kind]][0]:
            return "bad_size"
        if length > self.max_payload_bytes:
            return "too_large"
        return None
