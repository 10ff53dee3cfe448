"""MAVLink 2 message signing per endpoint: what arrives is verified, what the daemon sends is signed.

The MAVLink signing spec (mavlink.io/en/guide/message_signing.html), as implemented here:

    signed frame = a MAVLink 2 frame with incompat_flags bit 0x01 set (the CRC covers that bit),
                   followed by 13 bytes: link_id (1) | timestamp (6, little endian) | signature (6)
    signature    = the first 6 bytes of SHA-256(secret_key (32 bytes) + the frame from its magic
                   byte through the timestamp)
    timestamp    = 10 us ticks since 2015-01-01 00:00 UTC (Unix time 1420070400), strictly
                   increasing on every frame a sender sends on a link

Receiving (`LinkSigning.admit`), on an endpoint that has a key:
- a signed frame is accepted when its signature matches the key and its timestamp is newer than the
  last one accepted from the same stream (link_id, system id, component id); the first frame of a
  stream may be at most one minute (6,000,000 ticks) behind the daemon's own clock;
- the stream's timestamp, and the daemon's clock, advance only after both checks pass, so a frame
  with a forged signature and a far-future timestamp cannot lock out the real stream (pymavlink's
  `MAVLink.check_signature` records the timestamp before it compares the signature);
- streams are shared by every endpoint with the same key, so a frame captured on one link and
  replayed into another is refused as well;
- an unsigned frame is accepted only for the message ids the endpoint allows (RADIO_STATUS by
  default: telemetry radios inject it unsigned, the spec's own suggestion); everything else unsigned
  is refused.
Refused frames are counted per endpoint and logged at most once per `log_period_s` per reason; the
relay then neither learns their source, nor offers them to the setpoint filter, nor forwards them.

Sending (`relay_bytes`, `LinkSigning.sign`), on an endpoint that has a key:
- the daemon's own frames (heartbeat, filtered setpoints, STATUSTEXT, NAMED_VALUE_FLOAT,
  COMMAND_ACK) are signed with that endpoint's key and link id;
- a relayed frame that is already signed keeps its exact bytes when it came from an endpoint with
  the same key, or from one without a key (end-to-end signing: the receiver checks the originator's
  own signature and stream); a frame verified under a *different* key is signed again for this
  endpoint, since the original signature could not be checked here;
- an unsigned frame from a trusted source (the vehicle link) is signed for the endpoint, so a GCS
  that enforces signing sees a vehicle whose own link is unsigned (a wire on the drone);
- any other unsigned frame (from a GCS endpoint without a key) is relayed as it is: the daemon never
  vouches for a frame it could not authenticate, so a vehicle that enforces signing still refuses a
  GCS that does not sign.

Keys: 32 bytes. QGroundControl and MAVProxy (`signing setup PASSPHRASE`) derive them as the SHA-256 of
the passphrase (`key_from_passphrase`).
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import os
import re
import struct
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from types import ModuleType

import structlog

from companion.link.frames import (
    CRC_LEN,
    HEADER_LEN_V2,
    IFLAG_SIGNED,
    MAGIC_V2,
    SIGNATURE_LEN,
    Frame,
    _default_dialect,
)
from companion.service.throttle import Throttle

log = structlog.get_logger("safer_splat")

MAVLINK_EPOCH_UNIX_S = 1420070400  # 2015-01-01 00:00:00 UTC
TICKS_PER_S = 100_000  # the timestamp counts 10 us ticks
NEW_STREAM_WINDOW_TICKS = 60 * TICKS_PER_S  # a new stream may be one minute behind our clock
TIMESTAMP_MAX = (1 << 48) - 1
KEY_LEN = 32


def key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte key of a passphrase: SHA-256 of its UTF-8 bytes, as QGroundControl
    (MAVLinkSigning.cc, QCryptographicHash::Sha256) and MAVProxy (`signing setup`) derive it."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def key_from_hex(text: str, what: str = "the key") -> bytes:
    """32 bytes from 64 hex characters, not all zeros. Errors (ValueError) never show the key."""
    if not re.fullmatch(r"[0-9A-Fa-f]{64}", text):
        raise ValueError(f"{what} must be 64 hex characters (32 bytes), got {len(text)} characters"
                         + ("" if re.fullmatch(r"[0-9A-Fa-f]*", text) else " with non-hex characters"))
    return _nonzero(bytes.fromhex(text))


def key_from_file(path: str) -> bytes:
    """The key in a key file: 64 hex characters (surrounding whitespace ignored) or 32 raw bytes, in a file
    not readable by every user. Errors (ValueError) never show the key."""
    try:
        st = os.stat(path)
        data = Path(path).read_bytes()
    except OSError as exc:
        raise ValueError(f"{path!r}: cannot read the key file: {exc.strerror}") from exc
    if st.st_mode & 0o004:
        raise ValueError(f"{path!r}: the key file is readable by every user: `chmod 600 {path}` "
                         "(and owned by the service user)")
    if len(data) == KEY_LEN and not re.fullmatch(rb"\s*[0-9A-Fa-f]*\s*", data):
        return _nonzero(data)
    try:
        text = data.decode("ascii").strip()
    except UnicodeDecodeError:
        raise ValueError(f"{path!r}: must hold 64 hex characters or exactly {KEY_LEN} raw bytes, "
                         f"got {len(data)} bytes") from None
    return key_from_hex(text, f"{path!r}: the key file")


def _nonzero(key: bytes) -> bytes:
    if not any(key):
        raise ValueError("is all zeros (SETUP_SIGNING's \"signing off\"): use a random key, "
                         "e.g. `openssl rand -hex 32`")
    return key


def ticks_from_unix(t_unix_s: float) -> int:
    """A signing timestamp from Unix time: 10 us ticks since 2015-01-01, clamped to [0, 2^48 - 1]."""
    return min(max(0, int((t_unix_s - MAVLINK_EPOCH_UNIX_S) * TICKS_PER_S)), TIMESTAMP_MAX)


# ---------------------------------------------------------------------------------------------------
# frames


def is_signed(raw: bytes) -> bool:
    return len(raw) > 2 and raw[0] == MAGIC_V2 and bool(raw[2] & IFLAG_SIGNED)


def signature_fields(raw: bytes) -> tuple[int, int]:
    """(link_id, timestamp) of a signed frame."""
    link_id = raw[-SIGNATURE_LEN]
    low, high = struct.unpack("<IH", raw[-SIGNATURE_LEN + 1:-6])
    return link_id, low | (high << 32)


def compute_signature(key: bytes, signed_part: bytes) -> bytes:
    """The 6 signature bytes of a frame whose bytes up to and including the timestamp are `signed_part`."""
    return hashlib.sha256(key + signed_part).digest()[:6]


def _crc_step(crc: int, byte: int) -> int:
    """One byte of CRC-16/MCRF4XX (MAVLink's x25 CRC)."""
    tmp = byte ^ (crc & 0xFF)
    tmp = (tmp ^ (tmp << 4)) & 0xFF
    return ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF


def _crc_extra(body: bytes, crc: int, msgid: int, dialect: ModuleType) -> int | None:
    """CRC_EXTRA of the frame's message: from the dialect, or, for an id the dialect does not know,
    the one byte that makes the frame's own CRC match (one byte of CRC input maps one-to-one onto the
    CRC, so exactly one value does). None: the frame's CRC does not match the dialect's CRC_EXTRA."""
    state = dialect.x25crc(body).crc
    msg_class = dialect.mavlink_map.get(msgid)
    if msg_class is not None:
        return msg_class.crc_extra if _crc_step(state, msg_class.crc_extra) == crc else None
    for extra in range(256):
        if _crc_step(state, extra) == crc:
            return extra
    return None  # pragma: no cover - unreachable: the map above is a bijection


def _reframe(raw: bytes, signed: bool, dialect: ModuleType) -> bytes | None:
    """The MAVLink 2 frame `raw` without its signature, with incompat bit 0x01 set or cleared and
    the CRC recomputed; None for a MAVLink 1 frame or one whose CRC does not check."""
    if len(raw) < HEADER_LEN_V2 + CRC_LEN or raw[0] != MAGIC_V2:
        return None
    end = HEADER_LEN_V2 + raw[1]
    if len(raw) != end + CRC_LEN + (SIGNATURE_LEN if raw[2] & IFLAG_SIGNED else 0):
        return None
    msgid = raw[7] | (raw[8] << 8) | (raw[9] << 16)
    crc = raw[end] | (raw[end + 1] << 8)
    extra = _crc_extra(raw[1:end], crc, msgid, dialect)
    if extra is None:
        return None
    flags = (raw[2] | IFLAG_SIGNED) if signed else (raw[2] & ~IFLAG_SIGNED & 0xFF)
    body = bytes((raw[1], flags)) + raw[3:end]
    return bytes((MAGIC_V2,)) + body + struct.pack("<H", _crc_step(dialect.x25crc(body).crc, extra))


def sign_frame(raw: bytes, key: bytes, link_id: int, timestamp: int,
               dialect: ModuleType = _default_dialect) -> bytes | None:
    """`raw` (a MAVLink 2 frame, signed or not) signed with `key` at `timestamp` on `link_id`.
    None for a MAVLink 1 frame (it has no signature) or a frame whose CRC does not check."""
    frame = _reframe(raw, True, dialect)
    if frame is None:
        return None
    signed_part = frame + bytes((link_id,)) + struct.pack("<Q", timestamp)[:6]
    return signed_part + compute_signature(key, signed_part)


def strip_signature(raw: bytes, dialect: ModuleType = _default_dialect) -> bytes:
    """`raw` without its signature (incompat bit cleared, CRC recomputed), as the spec asks of
    telemetry logs; anything unsigned, or that cannot be re-framed, is returned as it is."""
    if not is_signed(raw):
        return raw
    frame = _reframe(raw, False, dialect)
    return frame if frame is not None else raw


# ---------------------------------------------------------------------------------------------------
# the clock


class SigningClock:
    """The daemon's signing timestamp, shared by every signed endpoint.

    `next()` is strictly increasing and never behind the wall clock; `observe(ts)` moves it up to a
    correctly signed incoming timestamp (the spec's rule, so that a daemon booted with a wrong clock
    catches up with its peers). With `path`, the clock survives restarts without going backwards: it
    writes a reservation `reserve_s` ahead of the newest timestamp used (atomically: temporary file,
    fsync, rename) before using any timestamp beyond the last reservation, and starts from
    max(wall clock, the stored reservation). A failed write is counted and logged, never raised: a
    clock that may go backwards after a restart only makes peers refuse our frames for a while.
    """

    def __init__(self, path: str | Path | None = None, *, wall: Callable[[], float] = time.time,
                 reserve_s: float = 60.0) -> None:
        self.path = Path(path) if path is not None else None
        self._wall = wall
        self._reserve_ticks = int(reserve_s * TICKS_PER_S)
        self.persist_errors = 0
        stored = self._load()
        self._last = max(ticks_from_unix(wall()), stored)
        self._reserved = self._last
        if self.path is not None:
            self._reserve(self._last)

    def now(self) -> int:
        """The current timestamp (nothing is used up)."""
        return max(ticks_from_unix(self._wall()), self._last)

    def next(self) -> int:
        """A timestamp for one outgoing frame."""
        t = min(max(ticks_from_unix(self._wall()), self._last + 1), TIMESTAMP_MAX)
        self._last = t
        if t >= self._reserved:
            self._reserve(t)
        return t

    def observe(self, timestamp: int) -> None:
        """A correctly signed frame arrived with `timestamp`."""
        if timestamp > self._last:
            self._last = min(timestamp, TIMESTAMP_MAX)
            if self._last >= self._reserved:
                self._reserve(self._last)

    def _load(self) -> int:
        if self.path is None:
            return 0
        try:
            text = self.path.read_text(encoding="ascii").strip()
        except FileNotFoundError:
            return 0
        except (OSError, UnicodeDecodeError) as exc:
            log.warning("signing_timestamp_unreadable", path=str(self.path), error=str(exc))
            return 0
        if not text.isdigit():
            log.warning("signing_timestamp_unreadable", path=str(self.path), error="not a decimal integer")
            return 0
        return min(int(text), TIMESTAMP_MAX)

    def _reserve(self, t: int) -> None:
        reserved = min(t + self._reserve_ticks, TIMESTAMP_MAX)
        self._reserved = reserved  # also on failure: retry once per reservation, not on every frame
        if self.path is None:
            return
        tmp = self.path.with_name(self.path.name + ".tmp")
        try:
            with open(tmp, "w", encoding="ascii") as f:
                f.write(f"{reserved}\n")
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)
        except OSError as exc:
            self.persist_errors += 1
            log.error("signing_timestamp_persist_failed", path=str(self.path), error=str(exc))


class StreamTable:
    """Last accepted timestamp per (key, link_id, system, component), shared by all endpoints."""

    def __init__(self) -> None:
        self._last: dict[tuple[bytes, int, int, int], int] = {}

    def get(self, key_id: bytes, link_id: int, sys_id: int, comp_id: int) -> int | None:
        return self._last.get((key_id, link_id, sys_id, comp_id))

    def set(self, key_id: bytes, link_id: int, sys_id: int, comp_id: int, timestamp: int) -> None:
        self._last[(key_id, link_id, sys_id, comp_id)] = timestamp

    def __len__(self) -> int:
        return len(self._last)


# ---------------------------------------------------------------------------------------------------
# one endpoint


class Admission(str, enum.Enum):
    """What `LinkSigning.check` decided about one received frame."""

    SIGNED = "signed"  # signature matches, timestamp fresh: accepted
    UNSIGNED_ALLOWED = "unsigned_allowed"  # no signature, but a message the endpoint accepts unsigned
    BAD_SIGNATURE = "bad_signature"  # wrong key, or the frame was altered
    REPLAYED = "replayed"  # timestamp not newer than the stream's last
    STALE_STREAM = "stale_stream"  # a new stream more than a minute behind our clock
    UNSIGNED = "unsigned"  # no signature

    @property
    def accepted(self) -> bool:
        return self in (Admission.SIGNED, Admission.UNSIGNED_ALLOWED)


@dataclass
class SigningCounters:
    """Per signed endpoint; they only ever grow.

    signed_rx: frames accepted with a valid signature. unsigned_accepted: unsigned frames of a
    message the endpoint accepts unsigned (RADIO_STATUS). signature_errors: signed frames whose
    signature did not match (wrong key, altered). replays: correctly signed frames refused for
    their timestamp (not newer than the stream's last, or a new stream over a minute behind).
    unsigned_rejected: unsigned frames refused. signed_tx: frames the daemon signed for this
    endpoint. unsignable_tx: frames that should have been signed but could not be (MAVLink 1), sent
    as they were. link_id_collisions: relayed frames signed by the vehicle's own system with this
    endpoint's link id (the receiver sees two senders in one stream: give the endpoint another link_id).
    """

    signed_rx: int = 0
    unsigned_accepted: int = 0
    signature_errors: int = 0
    replays: int = 0
    unsigned_rejected: int = 0
    signed_tx: int = 0
    unsignable_tx: int = 0
    link_id_collisions: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


_COUNTER_OF = {
    Admission.SIGNED: "signed_rx",
    Admission.UNSIGNED_ALLOWED: "unsigned_accepted",
    Admission.BAD_SIGNATURE: "signature_errors",
    Admission.REPLAYED: "replays",
    Admission.STALE_STREAM: "replays",
    Admission.UNSIGNED: "unsigned_rejected",
}


class LinkSigning:
    """Signing on one endpoint: `admit` what it receives, `sign` what goes out on it.

    key: 32 bytes; link_id: 0..255, the link id of the frames the daemon signs here; clock and
    streams: shared by the daemon's endpoints; accept_unsigned_ids: message ids accepted without a
    signature; system_id: the vehicle's system id, whose frames the daemon also signs (its own 191 and
    refusal acks), to notice a link id shared with the vehicle's own signing.
    """

    def __init__(self, endpoint: str, key: bytes, link_id: int, clock: SigningClock,
                 streams: StreamTable | None = None, accept_unsigned_ids: Iterable[int] = (),
                 *, system_id: int | None = None, dialect: ModuleType = _default_dialect,
                 log_period_s: float = 5.0, monotonic: Callable[[], float] = time.monotonic) -> None:
        if len(key) != KEY_LEN:
            raise ValueError(f"a MAVLink signing key is {KEY_LEN} bytes, got {len(key)}")
        if not 0 <= link_id <= 255:
            raise ValueError(f"link_id must be in 0..255, got {link_id}")
        self.endpoint = endpoint
        self.key = key
        self.key_id = hashlib.sha256(b"stream table" + key).digest()[:16]  # never the key itself
        self.link_id = link_id
        self.clock = clock
        self.streams = streams if streams is not None else StreamTable()
        self.accept_unsigned_ids = frozenset(accept_unsigned_ids)
        self.system_id = system_id
        self.dialect = dialect
        self.counters = SigningCounters()
        self._monotonic = monotonic
        self._log_throttle = Throttle(log_period_s)

    def same_key(self, other: LinkSigning) -> bool:
        return hmac.compare_digest(self.key, other.key)

    # -- receiving ---------------------------------------------------------------------------------

    def check(self, frame: Frame) -> Admission:
        """The verdict on one received frame; a SIGNED verdict advances its stream and the clock."""
        raw = frame.raw
        if not is_signed(raw):
            return Admission.UNSIGNED_ALLOWED if frame.msgid in self.accept_unsigned_ids else Admission.UNSIGNED
        if len(raw) < HEADER_LEN_V2 + CRC_LEN + SIGNATURE_LEN:
            return Admission.BAD_SIGNATURE
        if not hmac.compare_digest(compute_signature(self.key, raw[:-6]), raw[-6:]):
            return Admission.BAD_SIGNATURE
        link_id, timestamp = signature_fields(raw)
        last = self.streams.get(self.key_id, link_id, frame.src_system, frame.src_component)
        if last is not None:
            if timestamp <= last:
                return Admission.REPLAYED
        elif timestamp + NEW_STREAM_WINDOW_TICKS < self.clock.now():
            return Admission.STALE_STREAM
        self.streams.set(self.key_id, link_id, frame.src_system, frame.src_component, timestamp)
        self.clock.observe(timestamp)
        return Admission.SIGNED

    def admit(self, frame: Frame) -> bool:
        """Check, count and (rate-limited) log one received frame; True if it may go on."""
        verdict = self.check(frame)
        counter = _COUNTER_OF[verdict]
        setattr(self.counters, counter, getattr(self.counters, counter) + 1)
        frame.verified = verdict is Admission.SIGNED
        if not verdict.accepted:
            self._log_refusal(verdict, frame)
        return verdict.accepted

    def _log_refusal(self, verdict: Admission, frame: Frame) -> None:
        reason = verdict.value
        refused = self._log_throttle.due(reason, self._monotonic())
        if not refused:
            return
        log.warning("frame_refused_by_signing", endpoint=self.endpoint, reason=reason, msgid=frame.msgid,
                    src_system=frame.src_system, src_component=frame.src_component, refused_since_last_line=refused,
                    **{k: getattr(self.counters, k) for k in ("signature_errors", "replays", "unsigned_rejected")})

    # -- sending -----------------------------------------------------------------------------------

    def sign(self, raw: bytes) -> bytes:
        """`raw` signed for this endpoint (a MAVLink 1 frame cannot be and goes as it is, counted)."""
        signed = sign_frame(raw, self.key, self.link_id, self.clock.next(), self.dialect)
        if signed is None:
            self.counters.unsignable_tx += 1
            return raw
        self.counters.signed_tx += 1
        return signed

    def note_raw_signed(self, frame: Frame) -> None:
        """A frame relayed here with its own signature: does it share our link id for a system we sign for?"""
        if self.system_id is None or frame.src_system != self.system_id:
            return
        if signature_fields(frame.raw)[0] != self.link_id:
            return
        self.counters.link_id_collisions += 1
        if self.counters.link_id_collisions == 1:
            log.warning("signing_link_id_shared", endpoint=self.endpoint, link_id=self.link_id,
                        src_system=frame.src_system, src_component=frame.src_component,
                        advice="give this endpoint a signing.link_id the vehicle does not sign with")


def relay_bytes(frame: Frame, source: LinkSigning | None, dest: LinkSigning | None, source_trusted: bool) -> bytes:
    """The bytes a relayed frame goes out with on an endpoint (rules in the module docstring).

    source / dest: the signing of the endpoint it came from / goes to (None: no key there);
    source_trusted: it came from the vehicle link, whose traffic the daemon vouches for."""
    if dest is None:
        return frame.raw
    if frame.signed:
        if source is None or source.same_key(dest):
            dest.note_raw_signed(frame)
            return frame.raw
        return dest.sign(frame.raw)  # verified under the source's key on the way in
    if source_trusted:
        return dest.sign(frame.raw)
    return frame.raw
