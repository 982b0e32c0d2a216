"""Fuzz: garbage at every vehicle never stops the simulator.

Hypothesis-generated datagrams (random bytes, truncated and bit-flipped frames, frames
with a valid CRC but arbitrary content, structured commands and setpoints with NaN,
infinities and extreme values) and a seeded random flood go to every vehicle.  After
that every vehicle still sends its heartbeat, no handler raised, the junk was counted,
and the next valid command is accepted.
"""

from __future__ import annotations

import random
import socket
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from columba.gcs.mavlink.codec import CRC_EXTRA, HEADER_V2, FrameEncoder, MessageCodec, frame_crc

pytestmark = pytest.mark.timeout(120)

COUNT = 3
MSG_IDS = sorted(mavlink.mavlink_map)
COMMANDS = [16, 17, 20, 21, 22, 176, 178, 179, 192, 400, 410, 511, 512, 519, 520, 0, 65535]
floats = st.floats(allow_nan=True, allow_infinity=True, width=32)


def _frame(msgid: int, payload: bytes, sysid: int, compid: int, seq: int, signed: bool) -> bytes:
    """A MAVLink 2 frame with a correct CRC around arbitrary payload bytes."""
    payload = payload[:255] or b"\x00"
    body = HEADER_V2.pack(0xFD, len(payload), 1 if signed else 0, 0, seq, sysid, compid,
                          msgid & 0xFFFF, msgid >> 16) + payload
    frame = body + frame_crc(body, 1, len(body), CRC_EXTRA[msgid]).to_bytes(2, "little")
    return frame + (bytes(13) if signed else b"")


valid_crc_frames = st.builds(
    _frame, st.sampled_from(MSG_IDS), st.binary(max_size=80), st.integers(0, 255), st.integers(0, 255),
    st.integers(0, 255), st.booleans(),
)


def _command(target: int, command: int, params: list[float]) -> bytes:
    m = mavlink.MAVLink(None, srcSystem=200, srcComponent=1)
    return mavlink.MAVLink_command_long_message(target, 1, command, 0, *params).pack(m)


def _setpoint(target: int, frame: int, mask: int, values: list[float]) -> bytes:
    m = mavlink.MAVLink(None, srcSystem=200, srcComponent=1)
    return mavlink.MAVLink_set_position_target_local_ned_message(0, target, 1, frame, mask, *values).pack(m)


def _mutate(data: bytes, cut: int, flips: list[int]) -> bytes:
    b = bytearray(data[: max(0, len(data) - cut)])
    for f in flips:
        if b:
            b[f % len(b)] ^= 1 << (f % 8)
    return bytes(b)


commands = st.builds(_command, st.integers(0, COUNT + 1), st.sampled_from(COMMANDS), st.lists(floats, min_size=7, max_size=7))
setpoints = st.builds(_setpoint, st.integers(0, COUNT + 1), st.integers(0, 25), st.integers(0, 0xFFFF),
                      st.lists(floats, min_size=11, max_size=11))
mutated = st.builds(_mutate, st.one_of(commands, setpoints, valid_crc_frames), st.integers(0, 20),
                    st.lists(st.integers(0, 10_000), max_size=4))
datagrams = st.one_of(
    st.binary(max_size=300),
    valid_crc_frames,
    commands,
    setpoints,
    mutated,
    st.lists(st.one_of(valid_crc_frames, commands, setpoints, st.binary(max_size=20)), min_size=2, max_size=5).map(b"".join),
)


def test_fuzzed_datagrams_never_stop_the_simulator(make_sim, make_client, wait_until):
    sim = make_sim(COUNT, disarm_preflight_s=None)
    base = sim.config.base_port
    clients = [make_client(port=base + i) for i in range(COUNT)]
    targets = [sim.local_address(i + 1) for i in range(COUNT)]
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = [0]
    try:
        @settings(max_examples=400, deadline=None, suppress_health_check=list(HealthCheck), database=None)
        @given(datagrams, st.integers(0, COUNT - 1))
        def fire(data: bytes, which: int) -> None:
            sender.sendto(data, targets[which])
            sent[0] += 1

        fire()
        # a seeded random flood on top, at every vehicle
        rng = random.Random(7)
        codec = MessageCodec()
        lpn = codec.spec("LOCAL_POSITION_NED")
        for k in range(3000):
            to = targets[k % COUNT]
            kind = rng.random()
            if kind < 0.4:
                data = rng.randbytes(rng.randint(0, 200))
            elif kind < 0.7:
                frame = FrameEncoder(rng.randint(0, 255)).encode(lpn, (1, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0))
                data = _mutate(frame, rng.randint(0, 5), [rng.randint(0, 999)])
            else:
                data = b"\xfd" + rng.randbytes(rng.randint(0, 40))
            sender.sendto(data, to)
            sent[0] += 1
            if k % 500 == 0:
                time.sleep(0.01)
    finally:
        sender.close()

    # the simulator has read the whole burst (loopback may drop some of it: not asserted)
    wait_until(lambda: sum(sim.counters(i + 1)["rx_datagrams"] for i in range(COUNT)) >= sent[0], 5.0)
    for c in clients:
        c.drain()
    # every vehicle keeps its heartbeat and answers the next valid command
    for i, c in enumerate(clients):
        sysid = i + 1
        assert c.wait("HEARTBEAT", 3.0, sysid) is not None, f"vehicle {sysid} went silent"
        assert c.command(targets[i], sysid, 512, 148) == 0, f"vehicle {sysid} stopped accepting commands"
    counters = sim.counters()
    assert counters["handler_errors"] == 0
    assert sim.error is None and sim.running
    junk = counters["rx_garbage_bytes"] + counters["rx_bad_crc"] + counters["rx_truncated"]
    assert junk > 1000
    assert counters["rx_wrong_target"] > 0 and counters["setpoints_rejected"] > 0
    for i in range(COUNT):
        assert sim.counters(i + 1)["rx_datagrams"] > 500


def _flood(target: tuple[str, int], seconds: float, seed: int) -> None:
    rng = random.Random(seed)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    junk = [rng.randbytes(rng.randint(1, 280)) for _ in range(64)]
    end = time.monotonic() + seconds
    try:
        while time.monotonic() < end:
            for j in junk:
                sock.sendto(j, target)
    finally:
        sock.close()


def test_a_flood_at_one_vehicle_does_not_silence_the_others(make_sim, make_client, wait_until):
    import multiprocessing

    sim = make_sim(2)
    other = make_client(port=sim.config.base_port + 1)
    flood = multiprocessing.get_context("fork").Process(target=_flood, args=(sim.local_address(1), 2.5, 3))
    flood.start()
    try:
        assert wait_until(lambda: sim.counters(1)["rx_datagrams"] > 100, 5.0), "the flood never arrived"
        other.drain()
        stamps = [m.time_boot_ms / 1000.0 for m in other.messages(1.8) if m.get_type() == "LOCAL_POSITION_NED"]
    finally:
        flood.join(timeout=10)
        if flood.is_alive():
            flood.kill()
    assert sim.counters(1)["rx_datagrams"] > 1000  # the flood did arrive
    assert len(stamps) > 10
    gaps = [b - a for a, b in zip(stamps, stamps[1:])]
    assert max(gaps) < 0.5, "vehicle 2's telemetry stalled during the flood at vehicle 1"
    assert other.command(sim.local_address(2), 2, 512, 148) == 0
    assert sim.counters()["handler_errors"] == 0
