"""MAVLink 2 signing: verify and sign, with pymavlink's own signing as the independent reference."""

from __future__ import annotations

import hashlib
import time

import pytest
from pymavlink.dialects.v10 import ardupilotmega as mav1
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.link.frames import parse_frame
from companion.link.signing import (
    NEW_STREAM_WINDOW_TICKS,
    TICKS_PER_S,
    Admission,
    LinkSigning,
    SigningClock,
    StreamTable,
    is_signed,
    key_from_passphrase,
    sign_frame,
    signature_fields,
    strip_signature,
    ticks_from_unix,
)

KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(101, 133))
NOW_S = 1_750_000_000.0  # a fixed wall clock, 2025
NOW = ticks_from_unix(NOW_S)


def signer(key=KEY, link_id=7, timestamp=NOW, sys_id=245, comp_id=190):
    """A pymavlink encoder that signs (the reference implementation)."""
    mav = mav2.MAVLink(None, srcSystem=sys_id, srcComponent=comp_id)
    mav.signing.secret_key = key
    mav.signing.link_id = link_id
    mav.signing.timestamp = timestamp
    mav.signing.sign_outgoing = True
    return mav


def verifier(key=KEY, timestamp=NOW, allow_unsigned=None):
    """A pymavlink decoder that checks signatures (raises MAVError on a refused frame)."""
    mav = mav2.MAVLink(None)
    mav.signing.secret_key = key
    mav.signing.timestamp = timestamp
    mav.signing.allow_unsigned_callback = allow_unsigned
    return mav


def setpoint(mav, afx=0.5):
    raw = mav2.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 1, 3135, 0, 0, 0, 0, 0, 0, afx, 0.0, 0.0, 0, 0).pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return raw


def endpoint(key=KEY, *, streams=None, accept=(mav2.MAVLINK_MSG_ID_RADIO_STATUS,), wall=lambda: NOW_S, name="gcs"):
    return LinkSigning(name, key, 200, SigningClock(wall=wall), streams, accept)


def check(ep, raw):
    return ep.check(parse_frame(raw))


# --- keys and timestamps


def test_passphrase_key_is_the_sha256_qgroundcontrol_and_mavproxy_use():
    assert key_from_passphrase("secret") == hashlib.sha256(b"secret").digest()
    assert key_from_passphrase("sécret") == hashlib.sha256("sécret".encode("utf-8")).digest()


def test_timestamp_is_ten_microsecond_ticks_since_2015():
    assert ticks_from_unix(1420070400.0) == 0
    assert ticks_from_unix(1420070401.5) == 150_000
    assert ticks_from_unix(0.0) == 0  # a clock that was never set does not go negative


# --- receiving: pymavlink signs, we verify


def test_a_frame_signed_by_pymavlink_is_accepted():
    ep = endpoint()
    raw = setpoint(signer())
    assert is_signed(raw) and check(ep, raw) is Admission.SIGNED
    assert signature_fields(raw) == (7, NOW)


def test_tampered_payload_wrong_key_and_unsigned_frames_are_refused():
    ep = endpoint()
    raw = bytearray(setpoint(signer()))
    raw[10 + 28] ^= 0x01  # one bit of afx, and a CRC fixed up as an attacker would
    end = len(raw) - 13 - 2
    crc = mav2.x25crc(bytes(raw[1:end]) + bytes((mav2.MAVLink_set_position_target_local_ned_message.crc_extra,)))
    raw[end:end + 2] = crc.crc.to_bytes(2, "little")
    tampered = bytes(raw)
    assert parse_frame(tampered) is not None and parse_frame(tampered).message().afx != 0.5
    assert check(ep, tampered) is Admission.BAD_SIGNATURE
    assert check(ep, setpoint(signer(key=OTHER_KEY))) is Admission.BAD_SIGNATURE
    assert check(ep, setpoint(mav2.MAVLink(None, srcSystem=245, srcComponent=190))) is Admission.UNSIGNED
    resigned_timestamp = bytearray(setpoint(signer(timestamp=NOW + 100)))
    resigned_timestamp[-7] ^= 0x01  # a later timestamp pasted onto a valid signature
    assert check(ep, bytes(resigned_timestamp)) is Admission.BAD_SIGNATURE


def test_a_replayed_frame_and_an_older_timestamp_are_refused():
    ep = endpoint()
    mav = signer()
    first, second = setpoint(mav), setpoint(mav)
    assert check(ep, first) is Admission.SIGNED and check(ep, second) is Admission.SIGNED
    assert check(ep, second) is Admission.REPLAYED  # the very same frame again
    assert check(ep, first) is Admission.REPLAYED  # an older one of the same stream
    # another link id of the same sender is another stream
    assert check(ep, setpoint(signer(link_id=8, timestamp=NOW - 10))) is Admission.SIGNED


def test_a_new_stream_more_than_a_minute_behind_our_clock_is_refused():
    ep = endpoint()
    old = NOW - NEW_STREAM_WINDOW_TICKS - 1
    assert check(ep, setpoint(signer(timestamp=old))) is Admission.STALE_STREAM
    assert check(ep, setpoint(signer(timestamp=old + 2, sys_id=246))) is Admission.SIGNED


def test_a_forged_frame_with_a_future_timestamp_does_not_lock_out_the_real_stream():
    ep = endpoint()
    real = signer()
    assert check(ep, setpoint(real)) is Admission.SIGNED
    forged = setpoint(signer(key=OTHER_KEY, timestamp=NOW + 10**9))  # same stream, wrong key
    assert check(ep, forged) is Admission.BAD_SIGNATURE
    assert check(ep, setpoint(real)) is Admission.SIGNED
    assert ep.clock.now() < NOW + 10**9  # nor does it drag our clock forward


def test_a_frame_captured_on_one_link_cannot_be_replayed_into_another():
    streams = StreamTable()
    wifi, radio = endpoint(streams=streams, name="wifi"), endpoint(streams=streams, name="radio")
    raw = setpoint(signer())
    assert check(wifi, raw) is Admission.SIGNED
    assert check(radio, raw) is Admission.REPLAYED


def test_radio_status_is_the_only_unsigned_message_accepted_by_default():
    ep = endpoint()
    plain = mav2.MAVLink(None, srcSystem=51, srcComponent=68)
    radio = mav2.MAVLink_radio_status_message(200, 180, 90, 10, 12, 0, 0).pack(plain)
    hb = mav2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(plain)
    assert check(ep, radio) is Admission.UNSIGNED_ALLOWED
    assert check(ep, hb) is Admission.UNSIGNED
    assert check(endpoint(accept=()), radio) is Admission.UNSIGNED
    v1 = mav1.MAVLink(None, srcSystem=51, srcComponent=68)
    assert check(ep, mav1.MAVLink_radio_status_message(200, 180, 90, 10, 12, 0, 0).pack(v1)) is \
        Admission.UNSIGNED_ALLOWED  # SiK radios still speak MAVLink 1
    assert check(ep, mav1.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(v1)) is Admission.UNSIGNED


def test_admit_counts_per_endpoint_and_marks_verified_frames():
    ep = endpoint()
    good = parse_frame(setpoint(signer()))
    assert ep.admit(good) and good.verified
    bad = parse_frame(setpoint(signer(key=OTHER_KEY)))
    assert not ep.admit(bad) and not bad.verified
    assert not ep.admit(parse_frame(good.raw))
    assert not ep.admit(parse_frame(setpoint(mav2.MAVLink(None))))
    c = ep.counters
    assert (c.signed_rx, c.signature_errors, c.replays, c.unsigned_rejected) == (1, 1, 1, 1)


def test_refusals_are_logged_at_most_once_per_period():
    from structlog.testing import capture_logs

    t = [0.0]
    ep = LinkSigning("gcs", KEY, 200, SigningClock(wall=lambda: NOW_S), accept_unsigned_ids=(),
                     log_period_s=5.0, monotonic=lambda: t[0])
    unsigned = mav2.MAVLink(None, srcSystem=9, srcComponent=9)
    with capture_logs() as lines:
        for _ in range(100):
            ep.admit(parse_frame(setpoint(unsigned)))
        t[0] = 6.0
        ep.admit(parse_frame(setpoint(unsigned)))
    refused = [ev for ev in lines if ev.get("event") == "frame_refused_by_signing"]
    assert len(refused) == 2 and refused[1]["refused_since_last_line"] == 100
    assert refused[0]["reason"] == "unsigned" and refused[0]["endpoint"] == "gcs"
    assert ep.counters.unsigned_rejected == 101


# --- sending: we sign, pymavlink verifies


def test_a_frame_we_sign_verifies_in_pymavlink_and_fails_with_another_key():
    plain = setpoint(mav2.MAVLink(None, srcSystem=1, srcComponent=191))
    signed = sign_frame(plain, KEY, 200, NOW)
    assert len(signed) == len(plain) + 13 and signature_fields(signed) == (200, NOW)
    msg = verifier().decode(bytearray(signed))
    assert msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and msg.afx == 0.5
    with pytest.raises(mav2.MAVError, match="signature"):
        verifier(key=OTHER_KEY).decode(bytearray(signed))
    # and our own verifier agrees with pymavlink's signer
    assert check(endpoint(), signed) is Admission.SIGNED


def test_link_signing_signs_with_a_strictly_increasing_timestamp():
    ep = endpoint()
    plain = setpoint(mav2.MAVLink(None, srcSystem=1, srcComponent=191))
    stamps = [signature_fields(ep.sign(plain))[1] for _ in range(5)]
    assert stamps == sorted(set(stamps)) and stamps[0] >= NOW
    ref = verifier()
    for _ in range(3):
        ref.decode(bytearray(ep.sign(plain)))  # pymavlink's own replay check accepts each in turn
    assert ep.counters.signed_tx == 8


def test_a_signed_frame_is_signed_again_under_another_key():
    theirs = setpoint(signer(key=OTHER_KEY))
    ours = sign_frame(theirs, KEY, 200, NOW + 1)
    assert len(ours) == len(theirs) and signature_fields(ours) == (200, NOW + 1)
    assert verifier().decode(bytearray(ours)).afx == 0.5


def test_mavlink1_frames_cannot_be_signed_and_go_as_they_are():
    raw = mav1.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mav1.MAVLink(None, 1, 1))
    assert sign_frame(raw, KEY, 200, NOW) is None
    ep = endpoint()
    assert ep.sign(raw) == raw and ep.counters.unsignable_tx == 1


def test_an_unknown_message_id_is_signed_with_the_crc_extra_its_own_crc_implies():
    import struct

    payload, extra = b"\x01\x02\x03\x04", 0x5A
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 3, 9, 9, 0xBCDE, 0x0A)
    raw = header + payload + struct.pack("<H", mav2.x25crc(header[1:] + payload + bytes((extra,))).crc)
    signed = sign_frame(raw, KEY, 200, NOW)
    assert signed is not None and strip_signature(signed) == raw
    body_end = len(signed) - 13 - 2
    assert mav2.x25crc(signed[1:body_end] + bytes((extra,))).crc == struct.unpack("<H", signed[body_end:body_end + 2])[0]


def test_stripped_signature_leaves_the_frame_pymavlink_would_have_packed_unsigned():
    mav = signer(sys_id=1, comp_id=1)
    signed = setpoint(mav)
    plain = strip_signature(signed)
    assert not is_signed(plain) and len(plain) == len(signed) - 13
    unsigned = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    assert plain == setpoint(unsigned)  # same seq 0, same bytes
    assert strip_signature(plain) == plain


# --- the clock


def test_clock_is_strictly_increasing_and_never_behind_the_wall_clock():
    t = [NOW_S]
    clock = SigningClock(wall=lambda: t[0])
    a, b = clock.next(), clock.next()
    assert a >= NOW and b == a + 1
    t[0] += 1.0
    assert clock.next() >= NOW + TICKS_PER_S
    t[0] -= 100.0  # the wall clock steps back (NTP)
    c = clock.next()
    assert c > NOW + TICKS_PER_S
    clock.observe(c + 10**6)  # a correctly signed peer is ahead: follow it
    assert clock.next() == c + 10**6 + 1


def test_clock_never_goes_back_across_a_restart_even_when_the_wall_clock_does(tmp_path):
    path = tmp_path / "signing-timestamp"
    first = SigningClock(path, wall=lambda: NOW_S, reserve_s=60.0)
    used = [first.next() for _ in range(1000)]
    first.observe(NOW + 30 * TICKS_PER_S)  # adopted from a peer, beyond the wall clock
    used.append(first.next())
    # restart with a clock that was never set (no RTC): 1970
    second = SigningClock(path, wall=lambda: 0.0)
    assert second.next() > max(used)
    # the reservation moves ahead before a timestamp beyond it is used
    reserved = int(path.read_text())
    second.observe(reserved + 5)
    assert int(path.read_text()) > reserved + 5


def test_clock_keeps_working_when_its_file_cannot_be_written(tmp_path):
    path = tmp_path / "missing-dir" / "signing-timestamp"
    clock = SigningClock(path, wall=time.time)
    assert clock.persist_errors == 1
    assert clock.next() < clock.next()


def test_clock_file_that_is_corrupt_is_ignored(tmp_path):
    path = tmp_path / "signing-timestamp"
    path.write_text("garbage\n")
    assert SigningClock(path, wall=lambda: NOW_S).next() >= NOW


# --- the daemon on a signed vehicle link (no sockets)


def test_daemon_takes_no_state_from_unsigned_vehicle_frames_and_signs_what_it_sends_the_vehicle():
    from companion.config import config_from_dict
    from companion.daemon import VEHICLE, Daemon
    from companion.control.setpoints import acceleration_setpoint

    cfg = config_from_dict({"vehicle": {"url": "udpin:127.0.0.1:14989", "signing": {"key_hex": KEY.hex()}},
                            "ground_stations": [{"name": "gcs", "url": "udpin:127.0.0.1:14988"}]})
    daemon = Daemon(cfg, None)
    sent = {VEHICLE: [], "gcs": []}

    class Sink:
        def __init__(self, name):
            self.name = name

        def send(self, raw):
            sent[self.name].append(raw)
            return True

    daemon.relay.endpoints = {n: Sink(n) for n in sent}

    def attitude(mav):
        return mav2.MAVLink_attitude_message(10, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0).pack(mav)

    spoofed = attitude(mav2.MAVLink(None, srcSystem=1, srcComponent=1))
    daemon.relay.handle(VEHICLE, parse_frame(spoofed))
    assert daemon.counters.state_messages == 0 and sent["gcs"] == []
    assert daemon.signing[VEHICLE].counters.unsigned_rejected == 1
    px4 = signer(sys_id=1, comp_id=1, link_id=0, timestamp=ticks_from_unix(time.time()))
    genuine = attitude(px4)
    daemon.relay.handle(VEHICLE, parse_frame(genuine))
    assert daemon.counters.state_messages == 1 and sent["gcs"] == [genuine]  # unsigned GCS: as received

    daemon._send_own(acceleration_setpoint([0.0, 0.5, 0.0], None, 0, 1, 1), VEHICLE)
    msg = verifier(timestamp=ticks_from_unix(time.time())).decode(bytearray(sent[VEHICLE][-1]))
    assert msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and msg.afy == 0.5 and msg.get_srcComponent() == 191
    assert signature_fields(sent[VEHICLE][-1])[0] == 200


def test_setup_signing_is_never_relayed_nor_logged(tmp_path):
    from companion.config import config_from_dict
    from companion.daemon import Daemon

    tlog = tmp_path / "flight.tlog"
    cfg = config_from_dict({"vehicle": {"url": "udpin:127.0.0.1:14985"},
                            "ground_stations": [{"name": "gcs", "url": "udpin:127.0.0.1:14984"}],
                            "telemetry": {"tlog_path": str(tlog)}})
    daemon = Daemon(cfg, None)
    sent = []

    class Sink:
        def __init__(self, name):
            self.name = name

        def send(self, raw):
            sent.append((self.name, raw))
            return True

    daemon.relay.endpoints = {n: Sink(n) for n in ("vehicle", "gcs")}
    gcs = mav2.MAVLink(None, srcSystem=245, srcComponent=190)
    setup = mav2.MAVLink_setup_signing_message(1, 1, list(KEY), NOW).pack(gcs)
    assert daemon.relay.handle("gcs", parse_frame(setup)) == []
    daemon.tlog.close()
    assert sent == [] and daemon.counters.refused == {"setup_signing": 1}
    assert KEY not in tlog.read_bytes()
