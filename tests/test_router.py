"""Framing, the routing decision and the relay, without sockets."""

from __future__ import annotations

import asyncio
import logging
import random
import struct

import pytest
from structlog.testing import capture_logs
from pymavlink.dialects.v10 import ardupilotmega as mav1
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.link.frames import FrameSplitter, parse_frame, target_offsets
from companion.link.router import Relay, RelayCloseError, RouteTable, destinations

GCS1, GCS2, VEHICLE = "gcs1", "gcs2", "vehicle"
ALL = [GCS1, GCS2, VEHICLE]


def encoder(sys_id: int, comp_id: int, v1: bool = False, key: bytes | None = None):
    mav = (mav1 if v1 else mav2).MAVLink(None, srcSystem=sys_id, srcComponent=comp_id)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.link_id = 7
        mav.signing.sign_outgoing = True
    return mav


def pack(msg, mav) -> bytes:
    """Pack with the encoder's next sequence number (pymavlink only advances it in send())."""
    raw = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return raw


def heartbeat(mav, dialect=mav2) -> bytes:
    return pack(dialect.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), mav)


def command_long(mav, target_sys: int, target_comp: int) -> bytes:
    return pack(mav2.MAVLink_command_long_message(target_sys, target_comp, 400, 0, 1, 0, 0, 0, 0, 0, 0), mav)


def accel_setpoint(mav, target_sys: int = 1, target_comp: int = 1) -> bytes:
    return pack(mav2.MAVLink_set_position_target_local_ned_message(
        0, target_sys, target_comp, 1, 0x0C38, 0, 0, 0, 0, 0, 0, 0.5, -0.25, 0.0, 0, 0
    ), mav)


def raw_v2(msgid: int, payload: bytes, crc_extra: int | None, seq: int = 0, sys_id: int = 9, comp_id: int = 9,
           incompat: int = 0) -> bytes:
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), incompat, 0, seq, sys_id, comp_id,
                         msgid & 0xFFFF, msgid >> 16)
    body = header[1:] + payload
    crc = mav2.x25crc(body + bytes((crc_extra,))).crc if crc_extra is not None else 0x1234
    return header + payload + struct.pack("<H", crc)


# ---------------------------------------------------------------- framing


def test_back_to_back_v1_and_v2_frames_come_out_exactly():
    frames_in = [heartbeat(encoder(1, 1, v1=True), mav1), command_long(encoder(255, 190), 1, 1),
                 heartbeat(encoder(1, 1))]
    sp = FrameSplitter()
    out = sp.feed(b"".join(frames_in))
    assert [f.raw for f in out] == frames_in
    assert [f.version for f in out] == [1, 2, 2]
    assert (out[1].src_system, out[1].src_component, out[1].target_system, out[1].target_component) == (255, 190, 1, 1)
    assert sp.stats.crc_errors == sp.stats.parse_errors == 0


def test_frames_split_across_arbitrary_chunks_are_reassembled():
    mav = encoder(1, 1)
    frames_in = [heartbeat(mav) if i % 2 else accel_setpoint(mav) for i in range(20)]
    stream = b"".join(frames_in)
    sp = FrameSplitter()
    out = []
    rng = random.Random(3)
    i = 0
    while i < len(stream):
        n = rng.randint(1, 17)
        out += sp.feed(stream[i:i + n])
        i += n
    assert [f.raw for f in out] == frames_in
    assert [f.seq for f in out] == list(range(20))


def test_garbage_without_magic_bytes_is_counted_byte_for_byte():
    hb = heartbeat(encoder(1, 1))
    sp = FrameSplitter()
    out = sp.feed(b"\x00" * 7 + hb + b"hello" + hb)
    assert [f.raw for f in out] == [hb, hb]
    assert sp.stats.parse_errors == 12


@pytest.mark.parametrize("final", [False, True])
def test_resynchronises_after_random_garbage_with_false_magic_bytes(final):
    rng = random.Random(11)
    mav = encoder(1, 1)
    stream, expected = b"", []
    for _ in range(200):
        # line noise, two thirds of it magic bytes; the leading non-magic byte stands for the one
        # corrupted byte that tells the splitter it lost sync (a well-formed frame of an unknown id
        # right after a good one is indistinguishable from traffic and is passed on, as it should be)
        junk = b"\x55" + bytes(rng.choice([0xFD, 0xFE, rng.randrange(256)]) for _ in range(rng.randrange(0, 30)))
        frame = accel_setpoint(mav) if rng.random() < 0.5 else heartbeat(mav)
        stream += junk + frame
        expected.append(frame)
    out = FrameSplitter().feed(stream, final=final)
    assert [f.raw for f in out] == expected


@pytest.mark.parametrize("final", [False, True])
def test_resynchronises_after_uniform_random_noise(final):
    rng = random.Random(12)
    mav = encoder(1, 1)
    stream, expected = b"", []
    for _ in range(300):
        stream += bytes(rng.randrange(256) for _ in range(rng.randrange(0, 40)))
        frame = accel_setpoint(mav) if rng.random() < 0.5 else heartbeat(mav)
        stream += frame
        expected.append(frame)
    assert [f.raw for f in FrameSplitter().feed(stream, final=final)] == expected


def test_bad_crc_is_counted_and_dropped_and_next_frame_survives():
    mav = encoder(1, 1)
    bad = bytearray(accel_setpoint(mav))
    bad[20] ^= 0x40
    good = heartbeat(mav)
    sp = FrameSplitter()
    out = sp.feed(bytes(bad) + good)
    assert [f.raw for f in out] == [good]
    assert sp.stats.crc_errors == 1


def test_corrupted_length_byte_does_not_swallow_the_following_frames():
    mav = encoder(1, 1)
    bad = bytearray(heartbeat(mav))
    bad[1] = 200  # claims far more payload than it has
    good = [heartbeat(mav) for _ in range(10)]
    out = FrameSplitter().feed(bytes(bad) + b"".join(good) + b"\x00" * 300)
    assert [f.raw for f in out] == good


def test_truncated_frame_waits_for_the_rest_on_a_stream():
    sp_frame = accel_setpoint(encoder(1, 1))
    sp = FrameSplitter()
    assert sp.feed(sp_frame[:30]) == []
    assert sp.pending_bytes == 30
    out = sp.feed(sp_frame[30:])
    assert [f.raw for f in out] == [sp_frame]


def test_truncated_frame_in_a_datagram_is_dropped_and_the_rest_kept():
    mav = encoder(1, 1)
    cut = accel_setpoint(mav)[:25]
    good = heartbeat(mav)
    sp = FrameSplitter()
    out = sp.feed(cut + good, final=True)
    assert [f.raw for f in out] == [good]
    assert sp.feed(cut, final=True) == []
    assert sp.pending_bytes == 0
    assert sp.stats.parse_errors == 50


def test_unknown_message_id_passes_through_raw_with_broadcast_target():
    unknown = raw_v2(0xABCDE, bytes(range(12)), crc_extra=None, seq=5)
    hb = heartbeat(encoder(1, 1))
    sp = FrameSplitter()
    out = sp.feed(unknown + hb)
    assert [f.raw for f in out] == [unknown, hb]
    f = out[0]
    assert (f.msgid, f.known, f.seq, f.target_system, f.target_component) == (0xABCDE, False, 5, 0, 0)
    assert f.message() is None
    assert sp.stats.unknown_msgs == 1


def test_signed_frame_keeps_its_signature_bytes():
    signed = accel_setpoint(encoder(255, 190, key=b"k" * 32))
    plain = accel_setpoint(encoder(255, 190))
    assert len(signed) == len(plain) + 13
    out = FrameSplitter().feed(signed + plain)
    assert [f.raw for f in out] == [signed, plain]
    assert [f.signed for f in out] == [True, False]


def test_unknown_incompatibility_flag_is_dropped():
    frame = raw_v2(0, bytes(9), crc_extra=mav2.MAVLink_heartbeat_message.crc_extra, incompat=0x02)
    sp = FrameSplitter()
    assert sp.feed(frame, final=True) == []
    assert sp.stats.parse_errors == len(frame)


def test_trimmed_mavlink2_payload_reads_missing_target_as_zero():
    ack = mav2.MAVLink_command_ack_message(400, 0, 0, 0, 0, 0).pack(encoder(1, 1))
    f = parse_frame(ack)
    assert f is not None and (f.target_system, f.target_component) == (0, 0)
    ack = mav2.MAVLink_command_ack_message(400, 0, 0, 0, 255, 190).pack(encoder(1, 1))
    f = parse_frame(ack)
    assert f is not None and (f.target_system, f.target_component) == (255, 190)


def test_target_offsets_agree_with_pymavlink_decode_for_every_targeted_message():
    rng = random.Random(5)
    checked = 0
    for msgid, cls in mav2.mavlink_map.items():
        ts_off, tc_off = target_offsets(cls)
        if ts_off is None and tc_off is None:
            continue
        payload = bytes(rng.randrange(1, 256) for _ in range(cls.unpacker.size))
        frame = parse_frame(raw_v2(msgid, payload, cls.crc_extra))
        assert frame is not None, cls.msgname
        msg = frame.message()
        assert msg is not None, cls.msgname
        if ts_off is not None:
            assert frame.target_system == msg.target_system, cls.msgname
        if tc_off is not None:
            assert frame.target_component == msg.target_component, cls.msgname
        checked += 1
    assert checked > 50


def test_known_frame_decodes_to_the_pymavlink_message():
    f = parse_frame(accel_setpoint(encoder(255, 190)))
    msg = f.message()
    assert msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert (msg.afx, msg.afy, msg.type_mask) == (0.5, -0.25, 0x0C38)
    assert f.message() is msg


# ---------------------------------------------------------------- routing decision


def learned(*pairs: tuple[str, int, int]) -> RouteTable:
    t = RouteTable()
    for ep, s, c in pairs:
        t.learn(ep, s, c)
    return t


def test_broadcast_goes_to_every_other_endpoint_never_back():
    t = learned((VEHICLE, 1, 1), (GCS1, 255, 190))
    assert destinations(t, GCS1, 255, 190, 0, 0, ALL) == [GCS2, VEHICLE]
    assert destinations(t, VEHICLE, 1, 1, 0, 0, ALL) == [GCS1, GCS2]


def test_known_target_goes_only_where_it_was_heard():
    t = learned((VEHICLE, 1, 1), (GCS1, 255, 190), (GCS2, 254, 190))
    assert destinations(t, GCS1, 255, 190, 1, 1, ALL) == [VEHICLE]
    assert destinations(t, VEHICLE, 1, 1, 255, 190, ALL) == [GCS1]
    assert destinations(t, VEHICLE, 1, 1, 254, 0, ALL) == [GCS2]


def test_component_zero_means_any_component_of_the_system():
    t = learned((VEHICLE, 1, 1), (VEHICLE, 1, 100), (GCS1, 255, 190))
    assert destinations(t, GCS1, 255, 190, 1, 0, ALL) == [VEHICLE]


def test_unheard_component_of_a_known_system_goes_to_that_systems_link():
    t = learned((VEHICLE, 1, 1), (GCS1, 255, 190))
    assert destinations(t, GCS1, 255, 190, 1, 100, ALL) == [VEHICLE]


def test_unknown_target_system_is_flooded_to_all_others():
    t = learned((GCS1, 255, 190))
    assert destinations(t, GCS1, 255, 190, 1, 1, ALL) == [GCS2, VEHICLE]
    assert destinations(RouteTable(), GCS1, 255, 190, 1, 1, ALL) == [GCS2, VEHICLE]


def test_target_that_lives_only_behind_the_sender_goes_nowhere():
    t = learned((GCS1, 255, 190), (GCS1, 255, 1), (VEHICLE, 1, 1))
    assert destinations(t, GCS1, 255, 190, 255, 1, ALL) == []


def test_two_gcs_with_the_same_system_id_both_get_replies():
    t = learned((GCS1, 255, 190), (GCS2, 255, 190), (VEHICLE, 1, 1))
    assert destinations(t, VEHICLE, 1, 1, 255, 190, ALL) == [GCS1, GCS2]
    assert destinations(t, GCS1, 255, 190, 255, 190, ALL) == [GCS2]


def test_no_duplicate_destinations():
    t = learned((VEHICLE, 1, 1), (VEHICLE, 1, 2))
    assert destinations(t, GCS1, 255, 190, 0, 0, ALL + ALL) == [GCS2, VEHICLE]
    assert destinations(t, GCS1, 255, 190, 1, 0, ALL + [VEHICLE]) == [VEHICLE]


def test_own_message_may_go_to_every_endpoint():
    t = learned((VEHICLE, 1, 1))
    assert destinations(t, None, 1, 191, 0, 0, ALL) == ALL
    assert destinations(t, None, 1, 191, 1, 1, ALL) == [VEHICLE]


def test_learning_reports_new_sources_once():
    t = RouteTable()
    assert t.learn(GCS1, 255, 190) is True
    assert t.learn(GCS1, 255, 190) is False
    t.forget(GCS1)
    assert not t.carries_system(GCS1, 255)


# ---------------------------------------------------------------- relay, with fake links


class FakeLink:
    def __init__(self, name: str, accept: bool = True) -> None:
        self.name = name
        self.accept = accept
        self.sent: list[bytes] = []

    async def start(self) -> None: ...

    async def close(self) -> None: ...

    def send(self, raw: bytes) -> bool:
        if self.accept:
            self.sent.append(raw)
        return self.accept

    async def frames(self):
        return
        yield


def fake_relay(intercept=None):
    links = {n: FakeLink(n) for n in ALL}
    return Relay(list(links.values()), intercept=intercept), links


def test_relay_forwards_raw_bytes_to_destinations_only():
    relay, links = fake_relay()
    hb = heartbeat(encoder(1, 1))
    relay.handle(VEHICLE, parse_frame(hb))
    assert links[GCS1].sent == [hb] and links[GCS2].sent == [hb] and links[VEHICLE].sent == []
    hb_gcs = heartbeat(encoder(255, 190))
    relay.handle(GCS1, parse_frame(hb_gcs))
    cmd = command_long(encoder(255, 190), 1, 1)
    relay.handle(GCS1, parse_frame(cmd))
    assert links[VEHICLE].sent == [hb_gcs, cmd]
    assert links[GCS2].sent == [hb, hb_gcs]
    ack = mav2.MAVLink_command_ack_message(400, 0, 0, 0, 255, 190).pack(encoder(1, 1))
    relay.handle(VEHICLE, parse_frame(ack))
    assert links[GCS1].sent == [hb, ack]
    assert relay.counters.frames_in == 4 and relay.counters.forwarded == 6


def test_intercepted_frame_is_not_forwarded_but_its_source_is_learned():
    claimed = []

    def take_setpoints(frame, endpoint):
        if frame.msgid == mav2.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
            claimed.append((frame.message().afx, endpoint))
            return True
        return False

    relay, links = fake_relay(take_setpoints)
    relay.handle(GCS1, parse_frame(accel_setpoint(encoder(255, 190))))
    assert links[VEHICLE].sent == [] and claimed == [(0.5, GCS1)]
    assert relay.counters.intercepted == 1
    assert relay.table.carries(GCS1, 255, 190)


def test_frame_is_dropped_when_the_intercept_raises():
    def broken(frame, endpoint):
        raise RuntimeError("filter crashed")

    relay, links = fake_relay(broken)
    relay.handle(GCS1, parse_frame(accel_setpoint(encoder(255, 190))))
    assert all(link.sent == [] for link in links.values())
    assert relay.counters.intercept_errors == 1


def test_an_intercept_that_keeps_raising_is_counted_every_time_and_logged_once_a_second(caplog):
    def broken(frame, endpoint):
        raise RuntimeError("filter crashed")

    relay, _ = fake_relay(broken)
    with caplog.at_level(logging.ERROR, logger="companion.link.router"):
        for _ in range(100):
            relay.handle(GCS1, parse_frame(accel_setpoint(encoder(255, 190))))
    assert relay.counters.intercept_errors == 100
    failed = [r for r in caplog.records if r.getMessage().startswith("intercept_failed")]
    assert len(failed) == 1 and failed[0].exc_info is not None


def test_own_messages_go_by_target_or_to_one_endpoint():
    relay, links = fake_relay()
    relay.handle(VEHICLE, parse_frame(heartbeat(encoder(1, 1))))
    for link in links.values():
        link.sent.clear()
    own = encoder(1, 191)
    sp = accel_setpoint(own, 1, 1)
    assert relay.send_own(sp) == [VEHICLE]
    hb = heartbeat(own)
    assert relay.send_own(hb) == ALL
    text = mav2.MAVLink_statustext_message(4, b"braking").pack(own)
    assert relay.send_own(text, endpoint=GCS2) == [GCS2]
    assert links[VEHICLE].sent == [sp, hb] and links[GCS2].sent == [hb, text]
    assert relay.send_own(b"\xfd\x00garbage") == []
    assert relay.counters.own_sent == 3 and relay.counters.own_unparsable == 1


def test_link_that_refuses_is_counted():
    relay, links = fake_relay()
    links[GCS2].accept = False
    relay.handle(VEHICLE, parse_frame(heartbeat(encoder(1, 1))))
    assert relay.counters.forwarded == 1 and relay.counters.tx_refused == 1


class ClosingLink(FakeLink):
    def __init__(self, name: str, fails: bool = False) -> None:
        super().__init__(name)
        self.fails = fails
        self.closed = False

    async def close(self) -> None:
        self.closed = True
        if self.fails:
            raise OSError(f"{self.name} socket broke")


def test_close_closes_every_endpoint_when_some_raise_and_reports_each_failure():
    links = [ClosingLink(GCS1, fails=True), ClosingLink(GCS2), ClosingLink(VEHICLE, fails=True)]
    relay = Relay(links)
    with capture_logs() as lines, pytest.raises(RelayCloseError) as raised:
        asyncio.run(relay.close())
    assert all(link.closed for link in links)
    failed = [(e["endpoint"], e["error"], e["log_level"]) for e in lines if e["event"] == "endpoint_close_failed"]
    assert failed == [(GCS1, "OSError: gcs1 socket broke", "error"), (VEHICLE, "OSError: vehicle socket broke", "error")]
    assert list(raised.value.failures) == [GCS1, VEHICLE]
    assert str(raised.value) == ("2 endpoints failed to close: gcs1 (OSError: gcs1 socket broke), "
                                 "vehicle (OSError: vehicle socket broke)")


def test_close_with_no_failing_endpoint_raises_nothing():
    links = [ClosingLink(n) for n in ALL]
    asyncio.run(Relay(links).close())
    assert all(link.closed for link in links)


def test_duplicate_endpoint_names_are_refused():
    with pytest.raises(ValueError):
        Relay([FakeLink(GCS1), FakeLink(GCS1)])


# ---------------------------------------------------------------- relay with MAVLink 2 signing

KEY_G, KEY_V = bytes(range(1, 33)), bytes(range(50, 82))


def signed_relay(keys: dict, intercept=None):
    """A relay whose endpoints in `keys` sign with those keys (one clock, one stream table, as the
    daemon builds them); the vehicle link is trusted."""
    from companion.link.signing import LinkSigning, SigningClock, StreamTable

    clock, streams = SigningClock(), StreamTable()
    signing = {name: LinkSigning(name, key, 200, clock, streams, [mav2.MAVLINK_MSG_ID_RADIO_STATUS], system_id=1)
               for name, key in keys.items()}
    links = {n: FakeLink(n) for n in ALL}
    return Relay(list(links.values()), intercept=intercept, signing=signing, trusted=(VEHICLE,)), links


def pymavlink_verifies(raw: bytes, key: bytes):
    """The message pymavlink decodes from `raw` when it checks signatures with `key` (raises if refused)."""
    mav = mav2.MAVLink(None)
    mav.signing.secret_key = key
    return mav.decode(bytearray(raw))


def signing_encoder(sys_id, comp_id, key):
    import time

    from companion.link.signing import ticks_from_unix

    mav = encoder(sys_id, comp_id, key=key)
    mav.signing.timestamp = ticks_from_unix(time.time())
    return mav


def test_on_a_signed_endpoint_unsigned_or_badly_signed_frames_go_nowhere():
    seen = []
    relay, links = signed_relay({GCS1: KEY_G}, intercept=lambda f, e: seen.append(f) and False)
    relay.handle(VEHICLE, parse_frame(heartbeat(encoder(1, 1))))
    for link in links.values():
        link.sent.clear()
    seen.clear()
    injected = [accel_setpoint(encoder(66, 190)),                       # unsigned
                accel_setpoint(signing_encoder(67, 190, KEY_V)),          # another key
                command_long(encoder(68, 190), 1, 1)]                     # unsigned command
    for raw in injected:
        assert relay.handle(GCS1, parse_frame(raw)) == []
    assert seen == [] and links[VEHICLE].sent == [] and links[GCS2].sent == []
    assert not any(relay.table.carries_system(GCS1, s) for s in (66, 67, 68))
    c = relay.signing[GCS1].counters
    assert (c.unsigned_rejected, c.signature_errors) == (2, 1) and relay.counters.unauthenticated == 3
    good = accel_setpoint(signing_encoder(245, 190, KEY_G))
    relay.handle(GCS1, parse_frame(good))
    assert len(seen) == 1 and seen[0].verified and links[VEHICLE].sent == [good]  # kept its own signature


def test_own_frames_are_signed_for_each_signed_endpoint_with_its_own_key():
    relay, links = signed_relay({GCS1: KEY_G, VEHICLE: KEY_V})
    hb = heartbeat(encoder(1, 191))
    assert relay.send_own(hb) == ALL
    assert links[GCS2].sent == [hb]  # no key there: as packed
    assert pymavlink_verifies(links[GCS1].sent[0], KEY_G).get_type() == "HEARTBEAT"
    assert pymavlink_verifies(links[VEHICLE].sent[0], KEY_V).get_type() == "HEARTBEAT"
    sp = accel_setpoint(encoder(1, 191))
    relay.send_own(sp, endpoint=VEHICLE)
    assert pymavlink_verifies(links[VEHICLE].sent[-1], KEY_V).afx == 0.5


def test_unsigned_vehicle_traffic_is_signed_for_a_signed_gcs():
    relay, links = signed_relay({GCS1: KEY_G})
    hb = heartbeat(encoder(1, 1))
    relay.handle(VEHICLE, parse_frame(hb))
    assert links[GCS2].sent == [hb]
    out = links[GCS1].sent[0]
    assert len(out) == len(hb) + 13 and pymavlink_verifies(out, KEY_G).get_srcComponent() == 1


def test_signed_frames_keep_their_own_signature_when_both_ends_share_the_key():
    relay, links = signed_relay({GCS1: KEY_G, VEHICLE: KEY_G})
    from_px4 = heartbeat(signing_encoder(1, 1, KEY_G))
    relay.handle(VEHICLE, parse_frame(from_px4))
    assert links[GCS1].sent == [from_px4]
    relay.handle(GCS1, parse_frame(heartbeat(signing_encoder(245, 190, KEY_G))))
    cmd = command_long(signing_encoder(245, 190, KEY_G), 1, 1)
    relay.handle(GCS1, parse_frame(cmd))
    assert links[VEHICLE].sent[-1] == cmd


def test_a_frame_verified_under_one_key_is_signed_again_for_a_link_with_another():
    relay, links = signed_relay({GCS1: KEY_G, VEHICLE: KEY_V})
    relay.handle(VEHICLE, parse_frame(heartbeat(signing_encoder(1, 1, KEY_V))))
    assert pymavlink_verifies(links[GCS1].sent[0], KEY_G).get_type() == "HEARTBEAT"
    cmd = command_long(signing_encoder(245, 190, KEY_G), 1, 1)
    relay.handle(GCS1, parse_frame(cmd))
    assert pymavlink_verifies(links[VEHICLE].sent[-1], KEY_V).command == 400


def test_frames_from_an_unsigned_gcs_are_never_vouched_for_toward_a_signed_vehicle():
    relay, links = signed_relay({VEHICLE: KEY_V})
    relay.handle(VEHICLE, parse_frame(heartbeat(signing_encoder(1, 1, KEY_V))))
    cmd = command_long(encoder(245, 190), 1, 1)
    relay.handle(GCS1, parse_frame(cmd))
    assert links[VEHICLE].sent == [cmd]  # unsigned as received: a PX4 that enforces signing refuses it
    with pytest.raises(mav2.MAVError):
        pymavlink_verifies(links[VEHICLE].sent[0], KEY_V)


def test_signing_for_an_endpoint_that_does_not_exist_is_refused():
    from companion.link.signing import LinkSigning, SigningClock

    with pytest.raises(ValueError, match="do not exist"):
        Relay([FakeLink(GCS1)], signing={"nope": LinkSigning("nope", KEY_G, 1, SigningClock())})
