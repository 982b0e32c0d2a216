"""The one MAVLink splitter (codec.split_frames), used by the simulator and the monitor.

Property tests put random garbage around valid MAVLink 1, MAVLink 2 and signed
MAVLink 2 frames: with garbage that holds no start marker every frame is found once, in
order, and nothing else; with any garbage (fake headers included) the splitter finds
exactly the frames pymavlink's own parser finds.  Unit cases pin each rule and counter.
"""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v10 import common as mavlink1
from pymavlink.dialects.v20 import common as mavlink2

from columba.gcs.mavlink.codec import (
    CRC_EXTRA,
    HEADER_V2,
    FrameEncoder,
    LinkCounters,
    MessageCodec,
    frame_crc,
    split_frames,
)

MARKERS = (0xFD, 0xFE)


def _messages(m, v2: bool) -> list:
    msgs = [
        m.heartbeat_encode(2, 12, 129, 6 << 16, 4),
        m.local_position_ned_encode(1234, 1.0, -2.5, -5.0, 0.1, 3.0, 0.0),
        m.attitude_encode(1, 0.1, -0.2, 3.1, 0.0, 0.0, 0.0),
        m.command_long_encode(1, 1, 400, 0, 1.0, 21196.0, 0, 0, 0, 0, 0),
        m.param_value_encode(b"MPC_XY_VEL_MAX", 12.0, 9, 100, 3),
    ]
    if v2:
        msgs.append(m.statustext_encode(6, b"offboard", 0, 0))
    return msgs


def _pool() -> list[tuple[bytes, int, bool]]:
    """(frame, version, signed) from pymavlink and from the codec's own encoder."""
    v2 = mavlink2.MAVLink(None, srcSystem=5, srcComponent=1)
    signed = mavlink2.MAVLink(None, srcSystem=6, srcComponent=190)
    signed.signing.secret_key = bytes(range(32))
    signed.signing.sign_outgoing = True
    signed.signing.link_id = 1
    signed.signing.timestamp = 1
    v1 = mavlink1.MAVLink(None, srcSystem=7, srcComponent=1)
    pool = [(bytes(msg.pack(v2)), 2, False) for msg in _messages(v2, True)]
    pool += [(bytes(msg.pack(signed)), 2, True) for msg in _messages(signed, True)]
    pool += [(bytes(msg.pack(v1)), 1, False) for msg in _messages(v1, False)]
    codec = MessageCodec()
    enc = FrameEncoder(9)
    pool.append((enc.encode(codec.spec("HEARTBEAT"), (0, 0, 0, 0, 0, 3)), 2, False))  # zero payload, truncated to 1 byte
    return pool


POOL = _pool()
frames = st.lists(st.sampled_from(range(len(POOL))), max_size=6)
clean_garbage = st.binary(max_size=24).map(lambda b: bytes(x for x in b if x not in MARKERS))
fake_header = st.tuples(st.sampled_from(MARKERS), st.binary(min_size=0, max_size=14)).map(lambda t: bytes((t[0],)) + t[1])
any_garbage = st.lists(st.one_of(st.binary(max_size=12), fake_header), max_size=3).map(b"".join)


def _split(data: bytes) -> tuple[list, LinkCounters]:
    counters = LinkCounters()
    return list(split_frames(data, counters)), counters


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.lists(st.tuples(clean_garbage, st.sampled_from(range(len(POOL)))), max_size=6), clean_garbage,
       st.one_of(st.none(), st.tuples(st.sampled_from(range(len(POOL))), st.integers(1, 60))))
def test_every_valid_frame_is_found_once_and_nothing_else(chunks, tail, cut) -> None:
    data = b"".join(g + POOL[k][0] for g, k in chunks) + tail
    if cut is not None:  # a frame cut short by the end of the datagram
        frame = POOL[cut[0]][0]
        data += frame[: min(cut[1], len(frame) - 1)]
    got, c = _split(data)
    assert [(f.data, f.version, f.signed) for f in got] == [POOL[k] for _, k in chunks]
    for f in got:
        ids_at = 3 if f.version == 1 else 5
        assert (f.sysid, f.compid) == (f.data[ids_at], f.data[ids_at + 1])
    assert c.rx_garbage_bytes == sum(len(g) for g, _ in chunks) + len(tail)
    assert c.rx_truncated == (cut is not None)
    assert c.rx_bad_crc == c.rx_unknown_msgid == 0
    assert c.rx_mavlink1 == sum(POOL[k][1] == 1 for _, k in chunks)


def _pymavlink_frames(data: bytes) -> list[bytes]:
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    msgs = parser.parse_buffer(data) or []
    return [bytes(m.get_msgbuf()) for m in msgs if m.get_type() != "BAD_DATA" and not m.get_type().startswith("UNKNOWN")]


@settings(max_examples=500, deadline=None, derandomize=True)
@given(st.lists(st.tuples(any_garbage, st.sampled_from(range(len(POOL)))), max_size=6), any_garbage)
def test_with_any_garbage_the_splitter_finds_what_pymavlink_finds(chunks, tail) -> None:
    """Fake headers make frames disappear (a claimed length swallows what follows, as
    in every MAVLink parser), but nothing is found that pymavlink does not find, and
    nothing it finds is missed."""
    data = b"".join(g + POOL[k][0] for g, k in chunks) + tail
    got, _ = _split(data)
    assert [f.data for f in got] == _pymavlink_frames(data)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.binary(max_size=400).map(lambda b: b.replace(b"\xfd", b"\xfd\x01", 3)))
def test_arbitrary_bytes_never_raise_and_only_checked_frames_come_out(data: bytes) -> None:
    """(Some start markers get a 1-byte length, so candidates complete and reach the CRC.)"""
    got, c = _split(data)
    at = 0
    for f in got:  # pieces of the datagram, in order, that pymavlink decodes the same
        at = data.index(f.data, at) + len(f.data)
        msg = mavlink2.MAVLink(None).decode(bytearray(f.data))
        assert (msg.get_msgId(), msg.get_srcSystem(), msg.get_srcComponent()) == (f.msgid, f.sysid, f.compid)
    assert c.rx_garbage_bytes <= len(data)


# ------------------------------------------------------------------ one rule each
V2 = mavlink2.MAVLink(None, srcSystem=3, srcComponent=1)
POS = bytes(V2.local_position_ned_encode(1, 1.0, 2.0, -5.0, 0.0, 0.0, 0.0).pack(V2))
HB = bytes(V2.heartbeat_encode(2, 12, 129, 0, 4).pack(V2))


def _v2(msgid: int, payload: bytes, flags: int = 0) -> bytes:
    body = HEADER_V2.pack(0xFD, len(payload), flags, 0, 0, 3, 1, msgid & 0xFFFF, msgid >> 16) + payload
    extra = CRC_EXTRA.get(msgid, b"\x00")
    return body + frame_crc(body, 1, len(body), extra).to_bytes(2, "little")


def test_a_bad_crc_drops_the_frame_whole_and_the_scan_goes_on_after_it() -> None:
    bad = bytearray(POS)
    bad[12] ^= 0x01
    got, c = _split(bytes(bad) + HB)
    assert [f.data for f in got] == [HB] and c.rx_bad_crc == 1 and c.rx_garbage_bytes == 0


def test_unknown_incompatibility_flags_discard_the_frame_even_with_a_valid_crc() -> None:
    odd = _v2(0, HB[10:-2], flags=0x02)
    got, c = _split(odd + HB)
    assert [f.data for f in got] == [HB] and c.rx_bad_crc == 1


def test_an_unknown_message_id_is_counted_not_checked_nor_returned() -> None:
    assert 0xABCDE not in CRC_EXTRA
    got, c = _split(_v2(0xABCDE, b"\x01\x02\x03") + HB)
    assert [f.data for f in got] == [HB] and c.rx_unknown_msgid == 1 and c.rx_bad_crc == 0


def test_a_fake_header_swallows_what_its_length_claims_as_in_pymavlink() -> None:
    fake = b"\xfd\x20\x00" + bytes(7)  # claims a 32-byte payload: the heartbeat after it
    data = fake + HB + bytes(32 + 2 - len(HB)) + POS
    got, c = _split(data)
    assert [f.data for f in got] == [POS] == _pymavlink_frames(data) and c.rx_bad_crc == 1


def test_a_truncated_frame_ends_the_datagram() -> None:
    long = bytearray(POS)
    long[1] += 40  # a corrupted length byte claims more than the datagram holds
    got, c = _split(HB + bytes(long) + HB)
    assert [f.data for f in got] == [HB] and c.rx_truncated == 1


@pytest.mark.parametrize("cut", [1, 2, 3, 9, 10, 20])
def test_header_fragments_at_the_end_are_truncated_frames(cut: int) -> None:
    got, c = _split(HB + POS[:cut])
    assert [f.data for f in got] == [HB] and c.rx_truncated == 1 and c.rx_garbage_bytes == 0


def test_the_signature_belongs_to_the_frame() -> None:
    """A signed frame's 13 trailing bytes are not scanned for markers (the CRC covers
    header and payload only; SignatureVerifier checks the trailer)."""
    signed_hb = next(f for f, version, signed in POOL if signed)
    trailer_with_marker = signed_hb[:-13] + b"\x01\xfd" + signed_hb[-11:]  # an unverified signature
    got, c = _split(trailer_with_marker + HB)
    assert [f.data for f in got] == [trailer_with_marker, HB] and got[0].signed
    assert c.rx_garbage_bytes == 0
