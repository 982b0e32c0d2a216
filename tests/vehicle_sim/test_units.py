"""The pure parts: PX4 mode encoding, setpoint validation, the state machine's timers on
an injected clock, the fleet physics against the paper's model, config validation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from columba.gcs.mavlink.modes import FlightMode, decode_custom_mode, encode_custom_mode, mode_from_px4
from columba.planner.swarm.dynamics import step
from columba.vehicle_sim.config import ConfigError, SimConfig, VehicleLimits, default_grid_ned, parse_origin
from columba.vehicle_sim.fleet import Fleet
from columba.vehicle_sim.vehicle import Guidance, MavResult, SetpointRejected, Vehicle, parse_setpoint

NAN = math.nan


def test_px4_custom_mode_encoding():
    assert FlightMode.OFFBOARD.custom_mode == 0x00060000
    assert FlightMode.HOLD.custom_mode == 0x03040000
    assert FlightMode.LAND.custom_mode == 0x06040000
    assert FlightMode.TAKEOFF.custom_mode == 0x02040000
    assert decode_custom_mode(encode_custom_mode(4, 5)) == (4, 5)
    assert mode_from_px4(6, 0) is FlightMode.OFFBOARD and mode_from_px4(4, 3) is FlightMode.HOLD
    assert mode_from_px4(1, 0) is None and mode_from_px4(4, 4) is None  # manual, mission
    assert FlightMode.HOLD.base_mode(True) & 129 == 129


def _sp(mask, pos=(NAN, NAN, NAN), vel=(0.0, 0.0, 0.0), frame=1, yaw=0.0, yaw_rate=0.0):
    return parse_setpoint(frame, mask, pos, vel, (NAN, NAN, NAN), yaw, yaw_rate)


def test_setpoint_masks():
    v = _sp(0x9C7, vel=(1.0, 2.0, -0.5), yaw=0.3)
    assert v.ne_position_m is None and v.ne_velocity_m_s == (1.0, 2.0) and v.yaw_rad == 0.3
    v = _sp(0xDC7, vel=(1.0, 2.0, 0.0), yaw=NAN)  # yaw ignored: NaN is fine
    assert v.yaw_rad is None and v.yaw_rate_rad_s is None
    p = _sp(0xDF8, pos=(1.0, 2.0, -3.0), vel=(NAN, NAN, NAN), yaw=NAN)
    assert p.ne_position_m == (1.0, 2.0) and p.down_position_m == -3.0
    both = _sp(0xDC0, pos=(1.0, 2.0, -3.0), vel=(0.5, 0.0, 0.0), yaw=NAN)
    assert both.ne_position_m == (1.0, 2.0) and both.ne_velocity_m_s == (0.5, 0.0)
    for bad in (dict(mask=0x9C7, vel=(NAN, 0, 0)), dict(mask=0x9C7, frame=8), dict(mask=0xDFF),
                dict(mask=0x9C7, vel=(0, 0, 1e4)), dict(mask=0x9C7, yaw=math.inf),
                dict(mask=0x9C7 | 0x200), dict(mask=0x9C6, pos=(1.0, NAN, NAN))):
        with pytest.raises(SetpointRejected):
            _sp(**bad)


# Mostly-valid masks, frames and values as well as arbitrary ones: arbitrary ones alone are
# (nearly) never accepted, and the property is about the accepted ones.
_MASKS = st.one_of(st.sampled_from([0x9C7, 0xDC7, 0x5C7, 0xDF8, 0xDC0, 0x9C0, 0xDF8 | 0x400, 0xDC7 | 0x800]),
                   st.integers(0, 0xFFFF))
_FRAMES = st.one_of(st.just(1), st.integers(0, 30))
_VALUES = st.one_of(st.floats(-50.0, 50.0), st.floats(allow_nan=True, allow_infinity=True))


def test_accepted_setpoints_are_always_finite():
    accepted = []

    @settings(max_examples=300, deadline=None)
    @given(_MASKS, st.lists(_VALUES, min_size=8, max_size=8), _FRAMES)
    def check(mask, values, frame):
        try:
            sp = parse_setpoint(frame, mask, tuple(values[:3]), tuple(values[3:6]), (0.0, 0.0, 0.0),
                                values[6], values[7])
        except SetpointRejected:
            return
        accepted.append(sp)
        used = [*sp.ne_velocity_m_s, sp.down_velocity_m_s, *(sp.ne_position_m or ()),
                *([] if sp.down_position_m is None else [sp.down_position_m])]
        assert all(math.isfinite(x) for x in used)
        assert sp.yaw_rad is None or math.isfinite(sp.yaw_rad)
        assert sp.yaw_rate_rad_s is None or math.isfinite(sp.yaw_rate_rad_s)

    check()
    assert len(accepted) >= 5, f"only {len(accepted)} accepted setpoints were checked"


def _vehicle(**cfg):
    return Vehicle(1, SimConfig(count=1, **cfg), (0.0, 0.0, 0.0))


def test_offboard_entry_and_loss_on_an_injected_clock():
    v = _vehicle(offboard_loss_timeout_s=1.0, failsafe_land_delay_s=2.0)
    here, still = (0.0, 0.0, -3.0), (0.0, 0.0, 0.0)
    v.landed = False
    v.armed = True
    sp = _sp(0x9C7, vel=(1.0, 0.0, 0.0))
    v.on_setpoint(sp, 10.0)
    assert v.set_mode(FlightMode.OFFBOARD, 10.0, here, still) is MavResult.TEMPORARILY_REJECTED
    for k in range(1, 6):
        v.on_setpoint(sp, 10.0 + 0.1 * k)
    assert v.set_mode(FlightMode.OFFBOARD, 10.55, here, still) is MavResult.ACCEPTED
    assert v.guidance.ne_velocity_m_s == (1.0, 0.0)
    v.update(11.4, here, still)  # 0.9 s after the last setpoint: still offboard
    assert v.mode is FlightMode.OFFBOARD and not v.failsafe
    v.update(11.6, here, still)  # 1.1 s: failsafe hold
    assert v.mode is FlightMode.HOLD and v.failsafe
    assert v.guidance.ne_velocity_m_s == (0.0, 0.0)
    v.update(13.5, here, still)
    assert v.mode is FlightMode.HOLD
    v.update(13.7, here, still)  # failsafe_land_delay_s after the loss: land
    assert v.mode is FlightMode.LAND and v.guidance.down_velocity_m_s > 0


def test_auto_disarm_timers():
    v = _vehicle(disarm_preflight_s=10.0, disarm_after_land_s=2.0)
    ground = (0.0, 0.0, 0.0)
    assert v.arm(True, False, 0.0) is MavResult.ACCEPTED
    v.update(9.9, ground, ground)
    assert v.armed
    v.update(10.1, ground, ground)
    assert not v.armed  # never took off: COM_DISARM_PRFLT
    v.arm(True, False, 20.0)
    v.takeoff(None, 20.0, ground)
    v.update(21.0, (0.0, 0.0, -1.0), (0.0, 0.0, -1.0))
    assert not v.landed
    v.set_mode(FlightMode.LAND, 22.0, (0.0, 0.0, -1.0), ground)
    v.update(23.0, ground, ground)
    assert v.landed and v.armed
    v.update(25.1, ground, ground)
    assert not v.armed  # COM_DISARM_LAND


def test_fleet_is_the_papers_model():
    """Horizontal motion equals columba.planner.swarm.dynamics.step; altitude follows its own loop."""
    lim = VehicleLimits(a_max_m_s2=None)
    f = Fleet([[0, 0, 0], [5, 5, 0]], [lim, lim])
    f.set_guidance(0, Guidance(ne_velocity_m_s=(1.5, -0.5), down_velocity_m_s=0.0, pinned=False))
    f.set_guidance(1, Guidance(pinned=True))
    p = np.zeros((1, 2))
    v = np.zeros((1, 2))
    for _ in range(200):
        f.step(0.01)
        p, v = step(p, v, [[1.5, -0.5]], lim.gain_l, lim.v_max_m_s, 0.01)
    assert np.allclose(f.position_ned[0, :2], p[0]) and np.allclose(f.velocity_ned[0, :2], v[0])
    assert np.allclose(f.position_ned[1], [5, 5, 0]) and np.allclose(f.velocity_ned[1], 0)
    # altitude: climbs to a target within the climb limit, never below ground
    f.set_guidance(0, Guidance(down_position_m=-2.0, pinned=False))
    vz = []
    for _ in range(600):
        f.step(0.01)
        vz.append(f.velocity_ned[0, 2])
    assert abs(f.position_ned[0, 2] + 2.0) < 0.05 and min(vz) >= -lim.climb_max_m_s - 1e-9
    f.set_guidance(0, Guidance(down_velocity_m_s=5.0, pinned=False))
    for _ in range(400):
        f.step(0.01)
        assert f.position_ned[0, 2] <= 0.0


def test_config_validation():
    with pytest.raises(ConfigError, match="count"):
        SimConfig(count=256)
    with pytest.raises(ConfigError, match="rates_hz.NOPE"):
        SimConfig(rates_hz={"NOPE": 1.0})
    with pytest.raises(ConfigError, match="initial_positions_ned"):
        SimConfig(count=2, initial_positions_ned=((0, 0, 0),))
    with pytest.raises(ConfigError, match="v_max_m_s"):
        VehicleLimits(v_max_m_s=-1)
    with pytest.raises(ConfigError, match="origin"):
        parse_origin("1;2")
    assert parse_origin("47.1,8.2") == (47.1, 8.2, 0.0)
    grid = default_grid_ned(5, 2.0)
    assert len(set(grid)) == 5 and all(p[2] == 0 for p in grid)


def test_acceleration_limit_and_yaw():
    lim = VehicleLimits(a_max_m_s2=2.0)
    f = Fleet([[0, 0, 0]], [lim])
    f.set_guidance(0, Guidance(ne_velocity_m_s=(4.0, 0.0), yaw_rad=1.0, pinned=False))
    prev = 0.0
    for _ in range(100):
        f.step(0.01)
        v = f.velocity_ned[0, 0]
        assert v - prev <= 2.0 * 0.01 + 1e-12  # |dv| <= a_max dt
        prev = v
    assert prev == pytest.approx(2.0, abs=1e-9)  # one second at 2 m/s^2
    assert f.yaw_rad[0] == pytest.approx(1.0, abs=1e-6)  # 90 deg/s reaches 1 rad within 1 s
    assert f.pitch_rad[0] < 0  # nose down while accelerating north
    # yaw ignored (0x0DC7): the heading stays where it is
    f.set_guidance(0, Guidance(ne_velocity_m_s=(0.0, 1.0), pinned=False))
    for _ in range(50):
        f.step(0.01)
    assert f.yaw_rad[0] == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("name, values", [
    ("HEARTBEAT", (2, 12, 29, 0x03040000, 3, 3)),
    ("LOCAL_POSITION_NED", (1234, 1.5, -2.0, -3.25, 0.5, 0.0, 0.0)),
    ("HOME_POSITION", (473977420, 85455940, 488000, 1.0, 2.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 99)),
    ("PARAM_VALUE", (b"COM_OF_LOSS_T", 1.0, 9, 9, 0)),
    ("COMMAND_ACK", (400, 0, 0, 0, 255, 190)),
])
@pytest.mark.parametrize("signed", [False, True])
def test_frame_encoder_is_byte_identical_to_pymavlink(name, values, signed):
    from pymavlink.dialects.v20 import common as mavlink

    from columba.gcs.mavlink.codec import FrameEncoder, MessageCodec
    from columba.gcs.mavlink.signing import Signer, signing_timestamp

    key = bytes(range(32))
    now = 1.8e9
    signer = Signer(key, link_id=2) if signed else None
    enc = FrameEncoder(7, 1, signer)
    enc.seq = 42
    ours = enc.encode(MessageCodec().spec(name), values, now)
    mav = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    mav.seq = 42
    if signed:
        mav.signing.secret_key, mav.signing.sign_outgoing, mav.signing.link_id = key, True, 2
        mav.signing.timestamp = signing_timestamp(now)
    theirs = getattr(mavlink, f"MAVLink_{name.lower()}_message")(*values).pack(mav)
    assert ours == theirs
    assert MessageCodec().decode(ours).get_type() == name


def test_initial_positions_are_the_missions_start_formation():
    from columba.planner.mission.schema import loads_mission
    from columba.planner.path.planning import plan_mission
    from columba.planner.swarm.formation import start_positions
    from columba.vehicle_sim.config import initial_positions_from_mission

    mission = loads_mission("""
id = "start"
[environment]
bounds = [0, 30, -10, 10]
[route]
start = [0, 0]
goal = [30, 0]
[tube.given]
centerline = [[0, 0], [10, 4], [30, 0]]
radius = [3, 3, 3]
[swarm]
count = 6
""")
    ned = np.array(initial_positions_from_mission(mission, 6))
    xy = start_positions(plan_mission(mission).tube, 6, mission.swarm.formation)
    assert np.allclose(ned[:, 0], xy[:, 1]) and np.allclose(ned[:, 1], xy[:, 0])  # north = y, east = x
    assert np.all(ned[:, 2] == 0.0)


_FLOATS = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32), st.just(0.0))


@settings(max_examples=150, deadline=None)
@given(
    values=st.tuples(
        st.integers(0, 2**32 - 1), st.integers(0, 255), st.integers(0, 255), st.integers(0, 255),
        st.integers(0, 2**16 - 1), *[_FLOATS] * 11,
    ),
    seq=st.integers(0, 255), src=st.integers(1, 255), flip=st.one_of(st.none(), st.integers(1, 200)),
)
def test_setpoint_fast_decode_is_pymavlinks_decode(values, seq, src, flip):
    """The codec's own decode of SET_POSITION_TARGET_LOCAL_NED gives pymavlink's message
    (fields, header), truncated payloads included; a corrupted frame is refused as
    pymavlink refuses it."""
    from pymavlink.dialects.v20 import common as mavlink

    from columba.gcs.mavlink.codec import MessageCodec

    mav = mavlink.MAVLink(None, srcSystem=src, srcComponent=190)
    mav.seq = seq
    frame = bytes(mavlink.MAVLink_set_position_target_local_ned_message(*values).pack(mav))
    codec = MessageCodec()
    if flip is not None:
        bad = bytearray(frame)
        k = 1 + flip % (len(frame) - 1)  # never the marker
        bad[k] ^= 0x5A
        bad = bytes(bad)
        try:
            want = mavlink.MAVLink(None).decode(bytearray(bad))
        except Exception:
            want = None
        if want is None:
            with pytest.raises(Exception):
                codec.decode(bad)
            return
        frame = bad  # e.g. a changed length byte: both go the general way
    ref = mavlink.MAVLink(None).decode(bytearray(frame))
    got = codec.decode(frame)
    assert type(got) is type(ref)
    assert got.get_srcSystem() == ref.get_srcSystem() and got.get_seq() == ref.get_seq()
    for name in ref.get_fieldnames():
        a, b = getattr(got, name), getattr(ref, name)
        assert (a == b) or (isinstance(a, float) and math.isnan(a) and math.isnan(b)), name
