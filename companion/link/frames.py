"""MAVLink v1/v2 framing: raw byte chunks in, complete frames (exact bytes) out.

The router forwards the bytes it received, unchanged, so sequence numbers and MAVLink 2 signatures
survive the hop; it only needs to know who sent a frame and whom it is for. A `Frame` therefore carries
the raw bytes plus the header fields and the target system/component, and decodes the full pymavlink
message only when someone asks (`Frame.message()`), e.g. the setpoint interceptor.

Wire layout (MAVLink spec, "Packet Serialization"):

    v1: 0xFE len seq sys comp msgid              payload[len] crc16
    v2: 0xFD len incompat compat seq sys comp msgid[3 LE] payload[len] crc16 [signature 13 if incompat & 1]

crc16 is CRC-16/MCRF4XX over everything after the magic byte up to the payload end, then the message's
CRC_EXTRA byte. A frame whose id the dialect does not know cannot be CRC-checked; like mavlink-router it
is passed through with its targets unknown (= broadcast).
"""

from __future__ import annotations

import re
import struct
import time
from dataclasses import dataclass
from types import ModuleType
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as _default_dialect

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
HEADER_LEN_V1 = 6
HEADER_LEN_V2 = 10
CRC_LEN = 2
SIGNATURE_LEN = 13
IFLAG_SIGNED = 0x01
_KNOWN_IFLAGS = IFLAG_SIGNED

_NEED_MORE, _REJECT, _BAD_CRC, _OK = range(4)

_FORMAT_TOKEN = re.compile(r"(\d*)([a-zA-Z?])")


@dataclass
class SplitStats:
    """What the splitter threw away. Counts only ever grow.

    crc_errors: frames of a known message id whose CRC (with CRC_EXTRA) did not match, dropped.
    parse_errors: bytes discarded while hunting for the next frame start (line noise, resync,
        the tail of a datagram too short to hold the frame its header announces).
    unknown_msgs: frames with a message id the dialect does not know, passed through unchecked.
    """

    crc_errors: int = 0
    parse_errors: int = 0
    unknown_msgs: int = 0


class Frame:
    """One complete MAVLink frame as received, plus the header fields the router needs.

    target_system / target_component are 0 (broadcast) when the message has no such field or its id
    is unknown. signed: the frame carries a MAVLink 2 signature; verified: that signature was checked
    against the receiving endpoint's key and accepted (companion.link.signing). received_s: time.monotonic()
    when its bytes were taken off the link (a frame that waited in a queue is as old as that).
    """

    __slots__ = (
        "raw",
        "version",
        "msgid",
        "seq",
        "src_system",
        "src_component",
        "target_system",
        "target_component",
        "signed",
        "verified",
        "known",
        "received_s",
        "_dialect",
        "_msg",
    )

    def __init__(
        self,
        raw: bytes,
        version: int,
        msgid: int,
        seq: int,
        src_system: int,
        src_component: int,
        target_system: int = 0,
        target_component: int = 0,
        signed: bool = False,
        known: bool = True,
        dialect: ModuleType = _default_dialect,
        received_s: float | None = None,
    ) -> None:
        self.received_s = time.monotonic() if received_s is None else received_s
        self.raw = raw
        self.version = version
        self.msgid = msgid
        self.seq = seq
        self.src_system = src_system
        self.src_component = src_component
        self.target_system = target_system
        self.target_component = target_component
        self.signed = signed
        self.verified = False
        self.known = known
        self._dialect = dialect
        self._msg: Any = None

    def message(self) -> Any | None:
        """The decoded pymavlink message (cached), or None for unknown ids or an undecodable payload."""
        if self._msg is None and self.known:
            try:
                self._msg = _decoder(self._dialect).decode(bytearray(self.raw))
            except Exception:  # pymavlink raises MAVError and struct errors; the frame stays raw
                self.known = False
                return None
        return self._msg

    def __repr__(self) -> str:
        return (
            f"Frame(v{self.version} msgid={self.msgid} seq={self.seq} "
            f"src={self.src_system}/{self.src_component} "
            f"target={self.target_system}/{self.target_component} len={len(self.raw)}"
            f"{' verified' if self.verified else ' signed' if self.signed else ''}{'' if self.known else ' unknown'})"
        )


_DECODERS: dict[str, Any] = {}


def _decoder(dialect: ModuleType) -> Any:
    mav = _DECODERS.get(dialect.__name__)
    if mav is None:
        mav = dialect.MAVLink(None)
        _DECODERS[dialect.__name__] = mav
    return mav


_TARGET_OFFSETS: dict[tuple[str, int], tuple[int | None, int | None]] = {}


def target_offsets(msg_class: Any) -> tuple[int | None, int | None]:
    """Byte offsets of target_system and target_component in the wire payload (None if absent).

    Fields go on the wire in `ordered_fieldnames` order (sorted by type size, extensions last); the
    class's struct format has exactly one token per ordered field, so the offsets are its prefix sums.
    """
    key = (msg_class.__module__, msg_class.id)
    cached = _TARGET_OFFSETS.get(key)
    if cached is not None:
        return cached
    fmt = msg_class.unpacker.format
    if isinstance(fmt, bytes):
        fmt = fmt.decode()
    offsets: dict[str, int] = {}
    offset = 0
    tokens = _FORMAT_TOKEN.findall(fmt.lstrip("<>=!@"))
    for name, (count, code) in zip(msg_class.ordered_fieldnames, tokens):
        offsets[name] = offset
        offset += struct.calcsize("<" + count + code)
    result = (offsets.get("target_system"), offsets.get("target_component"))
    _TARGET_OFFSETS[key] = result
    return result


def _find_magic(buf: bytearray, start: int) -> int:
    a = buf.find(MAGIC_V2, start)
    b = buf.find(MAGIC_V1, start)
    if a < 0:
        return b
    if b < 0:
        return a
    return a if a < b else b


class FrameSplitter:
    """Turns arbitrary byte chunks into complete, CRC-checked frames; resynchronises after garbage.

    Stream links (serial, TCP) call `feed(chunk)`: a frame cut at the chunk end waits for more bytes.
    Datagram links call `feed(datagram, final=True)`: MAVLink over UDP never splits a frame across
    datagrams, so whatever cannot complete inside the datagram is discarded.

    On a bad CRC only the magic byte is skipped and the scan resumes, so a frame hidden behind a
    corrupted length byte is still found. An unknown-id frame has no CRC to check, so it is trusted
    only while the splitter is in sync (nothing discarded since the last CRC-valid frame, or at the
    start of a stream or datagram) and when it ends at the end of the data or right before a
    CRC-valid (or not yet complete) frame; otherwise a stray 0xFD in line noise, read as a frame of some unknown id, would
    swallow the real frames after it.
    """

    def __init__(self, dialect: ModuleType = _default_dialect, stats: SplitStats | None = None) -> None:
        self.dialect = dialect
        self.stats = stats if stats is not None else SplitStats()
        self._map = dialect.mavlink_map
        self._crc = dialect.x25crc
        self._buf = bytearray()
        self._synced = True

    def reset(self) -> None:
        """Forget a partial frame (a reconnected stream starts fresh)."""
        self._buf.clear()
        self._synced = True

    @property
    def pending_bytes(self) -> int:
        return len(self._buf)

    def _candidate(self, buf: bytearray, i: int, n: int) -> tuple[int, tuple[Any, ...]]:
        """Read the frame that a magic byte at `i` announces.

        Returns (_NEED_MORE, ()), (_REJECT, ()) for a header that cannot start a frame, (_BAD_CRC, ())
        or (_OK, (end, version, msgid, seq, sys, comp, signed, msg_class_or_None, header_len,
        payload_len))."""
        if buf[i] == MAGIC_V2:
            header_len = HEADER_LEN_V2
            if n - i < header_len:
                return _NEED_MORE, ()
            payload_len = buf[i + 1]
            incompat = buf[i + 2]
            if incompat & ~_KNOWN_IFLAGS & 0xFF:
                return _REJECT, ()  # the spec: a frame with an incompatibility flag we don't know is dropped
            signed = bool(incompat & IFLAG_SIGNED)
            total = header_len + payload_len + CRC_LEN + (SIGNATURE_LEN if signed else 0)
            seq, src_sys, src_comp = buf[i + 4], buf[i + 5], buf[i + 6]
            msgid = buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16)
            version = 2
        else:
            header_len = HEADER_LEN_V1
            if n - i < header_len:
                return _NEED_MORE, ()
            payload_len = buf[i + 1]
            signed = False
            total = header_len + payload_len + CRC_LEN
            seq, src_sys, src_comp, msgid = buf[i + 2], buf[i + 3], buf[i + 4], buf[i + 5]
            version = 1
        if n - i < total:
            return _NEED_MORE, ()
        msg_class = self._map.get(msgid)
        if msg_class is not None:
            payload_end = i + header_len + payload_len
            crc_calc = self._crc(bytes(buf[i + 1 : payload_end]) + bytes((msg_class.crc_extra,))).crc
            if crc_calc != buf[payload_end] | (buf[payload_end + 1] << 8):
                return _BAD_CRC, ()
        return _OK, (i + total, version, msgid, seq, src_sys, src_comp, signed, msg_class, header_len,
                     payload_len)

    def _plausible_next(self, buf: bytearray, i: int, n: int, final: bool) -> bool:
        """After an unchecked (unknown-id) frame: does a valid (or, on a stream, still incomplete)
        frame start at i?"""
        if buf[i] != MAGIC_V2 and buf[i] != MAGIC_V1:
            return False
        status, info = self._candidate(buf, i, n)
        return (status == _NEED_MORE and not final) or (status == _OK and info[7] is not None)

    def _valid_frame_after(self, buf: bytearray, i: int, n: int) -> bool:
        """Is there a complete, CRC-valid known frame starting at some magic byte after `i`?"""
        k = _find_magic(buf, i + 1)
        while k >= 0:
            status, info = self._candidate(buf, k, n)
            if status == _OK and info[7] is not None:
                return True
            k = _find_magic(buf, k + 1)
        return False

    def feed(self, data: bytes, final: bool = False) -> list[Frame]:
        buf = self._buf
        buf += data
        stats = self.stats
        frames: list[Frame] = []
        n = len(buf)
        i = 0
        synced = self._synced
        while i < n:
            j = _find_magic(buf, i)
            if j < 0:
                stats.parse_errors += n - i
                i = n
                synced = False
                break
            if j > i:
                stats.parse_errors += j - i
                synced = False
            i = j
            status, info = self._candidate(buf, i, n)
            if status == _NEED_MORE:
                # Wait for the rest, unless this cannot be a frame: the datagram is over, or a
                # complete valid frame already follows inside the bytes it claims (a truncated frame
                # or a stray magic byte would otherwise hold up the link until its length arrives).
                if not final and not self._valid_frame_after(buf, i, n):
                    break
                status = _REJECT
            if status == _BAD_CRC:
                stats.crc_errors += 1
                synced = False
                i += 1
                continue
            if status == _REJECT:
                stats.parse_errors += 1
                synced = False
                i += 1
                continue
            end, version, msgid, seq, src_sys, src_comp, signed, msg_class, header_len, payload_len = info
            if msg_class is None:
                if not synced or (end < n and not self._plausible_next(buf, end, n, final)):
                    stats.parse_errors += 1
                    synced = False
                    i += 1
                    continue
                stats.unknown_msgs += 1
                frames.append(Frame(bytes(buf[i:end]), version, msgid, seq, src_sys, src_comp,
                                    signed=signed, known=False, dialect=self.dialect))
            else:
                ts_off, tc_off = target_offsets(msg_class)
                base = i + header_len
                target_sys = buf[base + ts_off] if ts_off is not None and ts_off < payload_len else 0
                target_comp = buf[base + tc_off] if tc_off is not None and tc_off < payload_len else 0
                frames.append(Frame(bytes(buf[i:end]), version, msgid, seq, src_sys, src_comp,
                                    target_sys, target_comp, signed=signed, known=True,
                                    dialect=self.dialect))
                synced = True
            i = end
        if final:
            if i < n:
                stats.parse_errors += n - i
                i = n
            synced = True  # the next datagram starts on a frame boundary
        self._synced = synced
        del buf[:i]
        return frames


def parse_frame(raw: bytes, dialect: ModuleType = _default_dialect) -> Frame | None:
    """The single frame that `raw` is exactly, or None (bad CRC, truncated, extra bytes)."""
    frames = FrameSplitter(dialect).feed(raw, final=True)
    if len(frames) == 1 and len(frames[0].raw) == len(raw):
        return frames[0]
    return None
