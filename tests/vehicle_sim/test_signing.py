"""MAVLink 2 signing: unsigned, wrongly signed, replayed and forged-timestamp frames are
rejected, while the genuine signed client keeps working.

The forgery is pymavlink's weakness: it records a stream's timestamp before checking the
signature, so one forged frame with a timestamp near 2**48 locks the real client out.
The simulator verifies first; the same frame is shown to lock out a pymavlink receiver.
"""

from __future__ import annotations

import os
import struct

import pytest
from pymavlink.dialects.v20 import common as mavlink

from columba.gcs.mavlink.signing import SignatureVerifier, Signer, Verdict, signature, signing_timestamp
from columba.vehicle_sim.config import ConfigError, load_signing_key, parse_signing_key

pytestmark = pytest.mark.timeout(60)

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))


def _forge_huge_timestamp(genuine: bytes) -> bytes:
    """The genuine frame's stream (sysid, compid, link), timestamp 2**48 - 1, a made-up signature."""
    body = genuine[:-13]
    link_id = genuine[-13]
    return body + struct.pack("<BQ", link_id, 2**48 - 1)[:7] + os.urandom(6)


def test_verifier_checks_signature_before_recording_the_timestamp():
    now = 1.8e9
    signer = Signer(KEY, link_id=3)
    frame = b"\xfd\x09\x01\x00\x07\xff\xbe\x00\x00\x00" + bytes(9) + b"\x12\x34"
    genuine = frame + signer.sign(frame, now)
    v = SignatureVerifier(KEY, now)
    assert v.check(genuine) is Verdict.OK
    assert v.check(genuine) is Verdict.REPLAY
    forged = _forge_huge_timestamp(genuine)
    assert v.check(forged) is Verdict.BAD_SIGNATURE
    later = frame + signer.sign(frame, now + 0.01)
    assert v.check(later) is Verdict.OK  # the forgery moved nothing
    assert v.check(frame[:2] + b"\x00" + frame[3:]) is Verdict.UNSIGNED
    assert v.check(frame) is Verdict.BAD_SIGNATURE  # flagged signed, no trailer
    other = frame + Signer(OTHER_KEY).sign(frame, now + 0.02)
    assert v.check(other) is Verdict.BAD_SIGNATURE
    # a new stream far in the past is refused (MAVLink: more than a minute behind)
    old = frame[:5] + b"\x01" + frame[6:]
    old_signed = old + Signer(KEY).sign(old, now - 120.0)
    assert v.check(old_signed) is Verdict.STALE
    # the trailer layout: link id, 48-bit timestamp, sha256[:6]
    ts = int.from_bytes(later[-12:-6], "little")
    assert later[-6:] == signature(KEY, later[:-13], 3, ts) and ts >= signing_timestamp(now)


def test_pymavlink_has_the_flaw_the_simulator_avoids():
    """Documenting the weakness: pymavlink's own receiver is locked out by one forgery."""
    sender = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    sender.signing.secret_key, sender.signing.sign_outgoing = KEY, True
    sender.signing.timestamp = signing_timestamp(1.8e9)
    receiver = mavlink.MAVLink(None)
    receiver.signing.secret_key = KEY
    hb = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)
    assert receiver.decode(bytearray(hb.pack(sender))) is not None
    forged = _forge_huge_timestamp(hb.pack(sender))
    with pytest.raises(mavlink.MAVError):
        receiver.decode(bytearray(forged))
    with pytest.raises(mavlink.MAVError):  # the genuine sender is now a "replay"
        receiver.decode(bytearray(hb.pack(sender)))
    # the simulator's verifier is not fooled
    v = SignatureVerifier(KEY, 1.8e9)
    assert v.check(hb.pack(sender)) is Verdict.OK
    assert v.check(_forge_huge_timestamp(hb.pack(sender))) is Verdict.BAD_SIGNATURE
    assert v.check(hb.pack(sender)) is Verdict.OK


def test_signing_key_formats(tmp_path):
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    hexkey = tmp_path / "hex.key"
    hexkey.write_text(KEY.hex() + "\n")
    b64 = tmp_path / "b64.key"
    import base64

    b64.write_text(base64.b64encode(KEY).decode())
    assert load_signing_key(raw) == load_signing_key(hexkey) == load_signing_key(b64) == KEY
    bad = tmp_path / "bad.key"
    bad.write_text("not a key")
    with pytest.raises(ConfigError, match="bad.key"):
        load_signing_key(bad)
    with pytest.raises(ConfigError, match="missing.key"):
        load_signing_key(tmp_path / "missing.key")
    with pytest.raises(ConfigError):
        parse_signing_key(b"\x00" * 31)


def test_signed_vehicle_rejects_everything_but_the_genuine_client(make_sim, make_client, wait_until):
    sim = make_sim(2, signing_key=KEY)
    base = sim.config.base_port
    genuine = make_client(port=base, signing_key=KEY, link_id=1)
    to = sim.local_address(1)

    # the vehicle's own stream is signed: a pymavlink receiver with the key accepts it
    hb = genuine.wait("HEARTBEAT", 3.0, 1)
    assert hb is not None and hb.get_header().incompat_flags & 1
    assert genuine.command(to, 1, 512, 148) == 0

    # unsigned: ignored (no ACK, no effect), counted -- the count shows the frame arrived
    unsigned = make_client(sysid=254)
    unsigned.send(unsigned.command_msg(1, 400, 1), to)
    assert wait_until(lambda: sim.counters(1)["rx_unsigned_rejected"] >= 1, 2.0), sim.counters(1)
    assert unsigned.wait("COMMAND_ACK", 0.5) is None
    # wrong key
    wrong = make_client(sysid=253, signing_key=OTHER_KEY)
    wrong.send(wrong.command_msg(1, 400, 1), to)
    assert wait_until(lambda: sim.counters(1)["rx_bad_signature"] >= 1, 2.0), sim.counters(1)
    assert wrong.wait("COMMAND_ACK", 0.5) is None
    assert not sim.vehicle_state(1).armed

    # the genuine client arms; then disarms; a replay of its arm frame must not re-arm
    assert genuine.command(to, 1, 400, 1) == 0
    arm_frame = genuine.sent[-1]
    assert sim.vehicle_state(1).armed
    assert genuine.command(to, 1, 400, 0) == 0
    attacker = make_client(sysid=252)
    attacker.send_raw(arm_frame, to)
    assert wait_until(lambda: sim.counters(1)["rx_replay"] >= 1, 2.0), sim.counters(1)
    assert attacker.wait("COMMAND_ACK", 0.5) is None
    assert not sim.vehicle_state(1).armed

    # the huge-timestamp forgery on the genuine client's own stream id
    bad_before = sim.counters(1)["rx_bad_signature"]
    attacker.send_raw(_forge_huge_timestamp(genuine.sent[-1]), to)
    assert wait_until(lambda: sim.counters(1)["rx_bad_signature"] > bad_before, 2.0), sim.counters(1)
    assert attacker.wait("COMMAND_ACK", 0.5) is None
    # ... and the genuine client is not locked out
    assert genuine.command(to, 1, 400, 1) == 0
    assert sim.vehicle_state(1).armed
    assert genuine.command(to, 1, 400, 0) == 0
    # unsigned setpoints do not count as a stream (all 12 arrived, none accepted); signed ones do
    rejected = sim.counters(1)["rx_unsigned_rejected"]
    for _ in range(12):
        unsigned.send(unsigned.setpoint_msg(1, vel=(1.0, 0.0, 0.0)), to)
    assert wait_until(lambda: sim.counters(1)["rx_unsigned_rejected"] == rejected + 12, 2.0), sim.counters(1)
    assert sim.counters(1)["setpoints_accepted"] == 0
    for _ in range(12):
        genuine.send(genuine.setpoint_msg(1, vel=(1.0, 0.0, 0.0)), to)
    assert wait_until(lambda: sim.counters(1)["setpoints_accepted"] == 12, 2.0), sim.counters(1)
    assert sim.counters()["handler_errors"] == 0


def test_per_vehicle_keys(make_sim, make_client, wait_until):
    sim = make_sim(2, vehicle_signing_keys={2: KEY})
    base = sim.config.base_port
    c1 = make_client(port=base)  # vehicle 1 unsigned
    c2 = make_client(port=base + 1, signing_key=KEY)
    assert c1.command(sim.local_address(1), 1, 512, 148) == 0
    assert c2.command(sim.local_address(2), 2, 512, 148) == 0
    c3 = make_client()  # unsigned, to the signed vehicle 2
    c3.send(c3.command_msg(2, 512, 148), sim.local_address(2))
    assert wait_until(lambda: sim.counters(2)["rx_unsigned_rejected"] >= 1, 2.0), sim.counters(2)
    assert c3.wait("COMMAND_ACK", 0.5) is None
