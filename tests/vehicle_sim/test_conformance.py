"""pymavlink conformance: what a PX4-speaking client sees from the simulator.

Heartbeat content and rate, an ACK for every command, setpoint system-id filtering,
telemetry consistent with the commanded motion, offboard entry rules and the failsafe
(hold after the stream stops, then land).  Real UDP on 127.0.0.1, free ports.
"""

from __future__ import annotations

import math
import time

import pytest

from columba.gcs.mavlink.modes import FlightMode, encode_custom_mode
from columba.planner.mission.frames import PX4_EARTH_RADIUS_M as EARTH_RADIUS_M

pytestmark = pytest.mark.timeout(60)

ACCEPTED, TEMP_REJECTED, DENIED, UNSUPPORTED = 0, 1, 2, 3
HOLD = encode_custom_mode(4, 3)
OFFBOARD = encode_custom_mode(6)
LAND = encode_custom_mode(4, 6)
NAN = math.nan


@pytest.fixture
def link(make_sim, make_client):
    """One vehicle (fast failsafe timings) and a client listening on its offboard port."""

    def build(count=1, **cfg):
        cfg.setdefault("offboard_loss_timeout_s", 0.5)
        cfg.setdefault("failsafe_land_delay_s", 0.5)
        cfg.setdefault("disarm_after_land_s", 0.3)
        sim = make_sim(count, **cfg)
        client = make_client(port=sim.config.base_port)
        return sim, client

    return build


@pytest.fixture
def wait_hover(wait_until):
    """``wait_hover(sim, sysid, altitude)``: until the takeoff is complete (holding, in the
    air, at the altitude)."""

    def wait(sim, sysid, altitude, timeout_s=10.0):
        def hovering():
            st = sim.vehicle_state(sysid)
            return st.mode is FlightMode.HOLD and not st.landed and abs(st.position_ned[2] + altitude) < 0.12

        assert wait_until(hovering, timeout_s), \
            f"vehicle {sysid} never hovered at {altitude} m: {sim.vehicle_state(sysid)}"

    return wait


@pytest.fixture
def fly_to_hover(wait_hover):
    """``fly_to_hover(sim, client, sysid, altitude)``: arm, take off, hover; returns the vehicle's address."""

    def fly(sim, client, sysid=1, altitude=2.0):
        to = sim.local_address(sysid)
        assert client.command(to, sysid, 400, 1) == ACCEPTED
        assert client.command(to, sysid, 22, NAN, NAN, NAN, NAN, NAN, NAN, sim.config.origin[2] + altitude) == ACCEPTED
        wait_hover(sim, sysid, altitude)
        return to

    return fly


def test_heartbeat_content_and_rate(link):
    sim, client = link(2)
    beats: dict[int, list] = {}
    for m in client.messages(3.3):  # a rate: measured over a fixed window
        if m.get_type() == "HEARTBEAT":
            beats.setdefault(m.get_srcSystem(), []).append((time.monotonic(), m))
    assert set(beats) <= {1}, "vehicle 2 streams to its own port, not vehicle 1's"
    assert len(beats.get(1, [])) >= 3, "vehicle 1 heartbeat below 1 Hz"
    t = [b[0] for b in beats[1]]
    assert all(0.5 < b - a < 1.5 for a, b in zip(t, t[1:]))
    hb = beats[1][-1][1]
    assert hb.get_srcComponent() == 1
    assert (hb.type, hb.autopilot, hb.mavlink_version) == (2, 12, 3)  # quadrotor, PX4
    assert hb.base_mode & 1 and not hb.base_mode & 128  # custom mode, disarmed
    assert hb.custom_mode == HOLD and hb.system_status == 3  # AUTO.LOITER, STANDBY
    assert hb.get_header().incompat_flags == 0 and hb.get_msgbuf()[0] == 0xFD  # MAVLink 2


def test_streams_and_prearm(link):
    sim, client = link()
    seen: dict[str, int] = {}
    last = {}
    for m in client.messages(2.0):
        seen[m.get_type()] = seen.get(m.get_type(), 0) + 1
        last[m.get_type()] = m
    assert seen.get("LOCAL_POSITION_NED", 0) >= 50  # 30 Hz
    for kind in ("SYS_STATUS", "EXTENDED_SYS_STATE", "ATTITUDE", "GLOBAL_POSITION_INT"):
        assert seen.get(kind, 0) >= 1, kind
    assert last["SYS_STATUS"].onboard_control_sensors_health & 0x10000000  # pre-arm check passed
    assert last["EXTENDED_SYS_STATE"].landed_state == 1  # on ground
    g = last["GLOBAL_POSITION_INT"]
    lat0, lon0, alt0 = sim.config.origin
    assert abs(g.lat / 1e7 - lat0) < 1e-6 and abs(g.lon / 1e7 - lon0) < 1e-6
    assert abs(g.alt - alt0 * 1000) < 10 and abs(g.relative_alt) < 10


def test_every_command_is_acked(link, wait_until):
    sim, client = link()
    to = sim.local_address(1)
    expect = [
        ((22, NAN, NAN, NAN, NAN, NAN, NAN, NAN), DENIED),  # takeoff while disarmed
        ((176, 129, 6, 0), TEMP_REJECTED),  # offboard without a setpoint stream
        ((176, 1, 1, 0), UNSUPPORTED),  # MANUAL: not flown
        ((176, 0, 4, 3), UNSUPPORTED),  # no custom-mode flag
        ((20,), DENIED),  # RTL on the ground
        ((400, 0), ACCEPTED),  # disarm while disarmed
        ((400, 1), ACCEPTED),
        ((400, 1), ACCEPTED),  # idempotent
        ((22, NAN, NAN, NAN, NAN, NAN, NAN, NAN), ACCEPTED),
        ((176, 129, 4, 3), ACCEPTED),  # hold
        ((400, 0), DENIED),  # disarm in the air without force
        ((178, 1, 2.0, -1), ACCEPTED),  # change speed
        ((179, 1), ACCEPTED),  # home here
        ((511, 32, 20_000), ACCEPTED),  # LOCAL_POSITION_NED at 50 Hz
        ((511, 0, -1), DENIED),  # heartbeat cannot be turned off
        ((511, 9999, 1000), UNSUPPORTED),
        ((512, 148), ACCEPTED),  # AUTOPILOT_VERSION
        ((512, 242), ACCEPTED),  # HOME_POSITION
        ((512, 397), UNSUPPORTED),  # COMPONENT_METADATA
        ((520, 1), ACCEPTED),
        ((410,), ACCEPTED),
        ((17,), ACCEPTED),  # loiter unlimited
        ((185, 1), UNSUPPORTED),  # flight termination
        ((31010,), UNSUPPORTED),  # user command
        ((21,), ACCEPTED),  # land
    ]
    for (cmd, *params), result in expect:
        if cmd == 176 and params == [129, 4, 3]:
            assert wait_until(lambda: not sim.vehicle_state(1).landed, 5.0)  # airborne first
        client.send(client.command_msg(1, cmd, *params), to)
        ack = client.wait("COMMAND_ACK", 2.0, 1, lambda m: m.command == cmd)
        assert ack is not None, f"no ACK for command {cmd}"
        assert ack.result == result, f"command {cmd} {params}: result {ack.result}, expected {result}"
        assert ack.get_srcComponent() == 1
        assert (ack.target_system, ack.target_component) == (255, 190)
        if cmd == 512 and params[0] == 148:
            av = client.wait("AUTOPILOT_VERSION", 1.0, 1)
            assert av is not None and av.capabilities & 0x2000  # MAVLink 2
        if cmd == 410:
            assert client.wait("HOME_POSITION", 1.0, 1) is not None
    # the requested 50 Hz LOCAL_POSITION_NED is honoured (>= 40 in a second, default is 30)
    count = sum(1 for m in client.messages(1.0) if m.get_type() == "LOCAL_POSITION_NED")
    assert count >= 40
    # COMMAND_INT is acked too
    from pymavlink.dialects.v20 import common as mavlink

    client.send(mavlink.MAVLink_command_int_message(1, 1, 0, 512, 0, 0, 148, 0, 0, 0, 0, 0, 0), to)
    ack = client.wait("COMMAND_ACK", 2.0, 1, lambda m: m.command == 512)
    assert ack is not None and ack.result == ACCEPTED


def test_reposition_and_return_to_launch(link, fly_to_hover, wait_until):
    """DO_REPOSITION (COMMAND_INT, relative altitude) flies there and holds; RTL comes home and lands."""
    from pymavlink.dialects.v20 import common as mavlink

    sim, client = link()
    to = fly_to_hover(sim, client)
    home = sim.vehicle_state(1).position_ned
    lat0, lon0, _ = sim.config.origin
    lat = lat0 + math.degrees((home[0] + 3.0) / EARTH_RADIUS_M)
    lon = lon0 + math.degrees((home[1] - 2.0) / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
    client.send(mavlink.MAVLink_command_int_message(1, 1, 6, 192, 0, 0, -1, 0, 0, NAN,
                                                    int(round(lat * 1e7)), int(round(lon * 1e7)), 3.0), to)
    ack = client.wait("COMMAND_ACK", 2.0, 1, lambda m: m.command == 192)
    assert ack is not None and ack.result == ACCEPTED
    there = (home[0] + 3.0, home[1] - 2.0, -3.0)
    assert wait_until(lambda: math.dist(sim.vehicle_state(1).position_ned, there) < 0.1, 10.0), \
        f"never reached {there}: {sim.vehicle_state(1).position_ned}"
    assert sim.vehicle_state(1).mode is FlightMode.HOLD
    assert client.command(to, 1, 20) == ACCEPTED
    assert client.wait("HEARTBEAT", 15.0, 1, lambda m: m.custom_mode == LAND) is not None
    assert client.wait("EXTENDED_SYS_STATE", 10.0, 1, lambda m: m.landed_state == 1) is not None
    st = sim.vehicle_state(1)
    assert math.dist(st.position_ned[:2], home[:2]) < 0.35 and st.position_ned[2] == 0.0


def test_other_clients_commands_and_requests(link, wait_hover):
    """TIMESYNC, parameters and mission count are answered to the requester."""
    from pymavlink.dialects.v20 import common as mavlink

    sim, client = link()
    to = sim.local_address(1)
    client.send(mavlink.MAVLink_timesync_message(0, 12345), to)
    ts = client.wait("TIMESYNC", 2.0, 1)
    assert ts is not None and ts.ts1 == 12345 and ts.tc1 > 0
    client.send(mavlink.MAVLink_param_request_list_message(1, 1), to)
    params = {}
    total = None
    for m in client.messages(3.0):
        if m.get_type() == "PARAM_VALUE":
            params[m.param_id] = m.param_value
            total = m.param_count
            if len(params) == total:
                break
    assert total is not None and len(params) == total, f"{len(params)} of {total} parameters"
    assert params["COM_OF_LOSS_T"] == pytest.approx(0.5)
    assert params["MIS_TAKEOFF_ALT"] == pytest.approx(2.5)
    # MIS_TAKEOFF_ALT is writable (MAVSDK's set_takeoff_altitude); others are read-only
    client.send(mavlink.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 4.0, 9), to)
    pv = client.wait("PARAM_VALUE", 2.0, 1, lambda m: m.param_id == "MIS_TAKEOFF_ALT")
    assert pv is not None and pv.param_value == pytest.approx(4.0)
    client.send(mavlink.MAVLink_param_set_message(1, 1, b"MPC_XY_VEL_MAX", 99.0, 9), to)
    pv = client.wait("PARAM_VALUE", 2.0, 1, lambda m: m.param_id == "MPC_XY_VEL_MAX")
    assert pv is not None and pv.param_value == pytest.approx(sim.config.limits.v_max_m_s)
    assert client.command(to, 1, 400, 1) == ACCEPTED
    assert client.command(to, 1, 22, NAN, NAN, NAN, NAN, NAN, NAN, NAN) == ACCEPTED
    wait_hover(sim, 1, 4.0)
    client.send(mavlink.MAVLink_mission_request_list_message(1, 1, 0), to)
    mc = client.wait("MISSION_COUNT", 2.0, 1)
    assert mc is not None and mc.count == 0


def test_setpoints_filtered_by_system_id(link):
    sim, client = link(2)
    to1 = sim.local_address(1)
    # setpoints addressed to vehicle 2 but sent to vehicle 1's socket: not a stream for 1
    client.stream_setpoints(to1, 2, 0.6, vel=(1.0, 0.0, 0.0))
    assert client.command(to1, 1, 176, 129, 6, 0) == TEMP_REJECTED
    c = sim.counters(1)
    assert c["rx_wrong_target"] >= 10 and c["setpoints_accepted"] == 0
    assert sim.counters(2)["setpoints_accepted"] == 0
    client.stream_setpoints(to1, 1, 0.6, vel=(1.0, 0.0, 0.0))
    assert client.command(to1, 1, 176, 129, 6, 0) == ACCEPTED
    assert sim.vehicle_state(1).mode is FlightMode.OFFBOARD
    assert sim.vehicle_state(2).mode is FlightMode.HOLD


def test_offboard_entry_needs_a_stream(link, wait_until):
    sim, client = link(offboard_loss_timeout_s=1.0)
    to = sim.local_address(1)
    client.send(client.setpoint_msg(1, vel=(1.0, 0, 0)), to)  # a single setpoint
    assert client.command(to, 1, 176, 129, 6, 0) == TEMP_REJECTED
    client.stream_setpoints(to, 1, 0.5, rate_hz=1.5)  # too slow: <= 2 Hz
    assert client.command(to, 1, 176, 129, 6, 0) == TEMP_REJECTED
    client.stream_setpoints(to, 1, 0.5, rate_hz=20.0)
    assert sim.vehicle_state(1).offboard_available
    # a stream that stopped is no stream
    assert wait_until(lambda: not sim.vehicle_state(1).offboard_available, 2.0), "stream still counted"
    assert client.command(to, 1, 176, 129, 6, 0) == TEMP_REJECTED
    client.stream_setpoints(to, 1, 0.5, rate_hz=20.0)
    assert client.command(to, 1, 176, 129, 6, 0) == ACCEPTED


def test_invalid_setpoints_rejected_and_do_not_keep_the_stream(link, wait_until):
    sim, client = link()
    to = sim.local_address(1)
    bad = [
        dict(vel=(NAN, 0.0, 0.0)),
        dict(vel=(math.inf, 0.0, 0.0)),
        dict(vel=(1.0, 0.0, 0.0), frame=0),  # MAV_FRAME_GLOBAL
        dict(vel=(1e6, 0.0, 0.0)),  # no multicopter flies at 1000 km/s
        dict(pos=(1e9, 0.0, -2.0)),
        dict(vel=(1.0, 0.0, 0.0), type_mask=0x0DFF),  # everything ignored
        dict(vel=(1.0, 0.0, 0.0), type_mask=0x09C7 | 0x200),  # force
        dict(pos=(1.0, 2.0, -2.0), type_mask=0x09C7 & ~0x1),  # x position used, y not: mixed
    ]
    for _ in range(8):
        for kw in bad:
            client.send(client.setpoint_msg(1, **kw), to)
        time.sleep(0.05)  # a stream over time, not one burst
    assert wait_until(lambda: sim.counters(1)["setpoints_rejected"] >= 8 * len(bad), 2.0), sim.counters(1)
    c = sim.counters(1)
    assert c["setpoints_accepted"] == 0 and c["setpoints_rejected"] == 8 * len(bad)
    assert "north and east" in sim.vehicle_state(1).last_setpoint_rejection  # the last one's reason
    assert client.command(to, 1, 176, 129, 6, 0) == TEMP_REJECTED


def test_velocity_tracking_matches_the_model(link, fly_to_hover):
    """After the switch, LOCAL_POSITION_NED velocity follows v_c (1 - exp(-l t))."""
    sim, client = link(offboard_loss_timeout_s=1.0)
    to = fly_to_hover(sim, client)
    l = sim.config.limits.gain_l
    vc = (1.2, -0.6)
    client.stream_setpoints(to, 1, 0.4, vel=(*vc, 0.0))
    client.send(client.command_msg(1, 176, 129, 6, 0), to)
    samples = []
    t_switch = None
    end = time.monotonic() + 2.0
    next_sp = 0.0
    while time.monotonic() < end:
        if time.monotonic() >= next_sp:
            client.send(client.setpoint_msg(1, vel=(*vc, 0.0)), to)
            next_sp = time.monotonic() + 0.05
        for m in client.messages(0.01):
            if m.get_type() == "LOCAL_POSITION_NED":
                samples.append((m.time_boot_ms / 1000.0, m.vx, m.vy, m.x, m.y, m.z))
            elif m.get_type() == "COMMAND_ACK" and m.command == 176:
                assert m.result == ACCEPTED
            elif m.get_type() == "HEARTBEAT" and t_switch is None and m.custom_mode == OFFBOARD:
                t_switch = True
    assert t_switch, "heartbeat never reported OFFBOARD"
    # the switch time: the last sample still at rest
    speeds = [math.hypot(s[1], s[2]) for s in samples]
    k0 = max(k for k, s in enumerate(speeds) if s < 0.01)
    t0 = samples[k0][0]
    target = math.hypot(*vc)
    # the switch happened between sample k0 (at rest) and k0 + 1, at a physics tick
    window = samples[k0 + 1][0] - t0 + 0.011
    assert len(samples) - k0 > 30, "under a second of samples after the switch"
    for t, vx, vy, *_ in samples[k0 + 1:]:
        tau = t - t0
        hi = target * (1 - math.exp(-l * tau))
        lo = target * (1 - math.exp(-l * max(tau - window, 0.0)))
        assert lo - 0.03 <= math.hypot(vx, vy) <= hi + 0.03, (tau, vx, vy)
        # direction is the command's
        assert abs(math.atan2(vy, vx) - math.atan2(vc[1], vc[0])) < 0.05
    final = samples[-1]
    assert abs(final[1] - vc[0]) < 0.02 and abs(final[2] - vc[1]) < 0.02  # reached within ~5 time constants
    assert abs(final[5] + 2.0) < 0.2  # altitude held
    # positions integrate the reported velocities
    pairs = [(a, b) for a, b in zip(samples[k0:], samples[k0 + 1:]) if 0 < b[0] - a[0] < 0.1]
    assert len(pairs) > 30
    for a, b in pairs:
        assert abs((b[3] - a[3]) - 0.5 * (a[1] + b[1]) * (b[0] - a[0])) < 0.02


def test_speed_is_clamped_and_position_setpoints_fly(link, fly_to_hover):
    sim, client = link(offboard_loss_timeout_s=1.0)
    to = fly_to_hover(sim, client)
    client.stream_setpoints(to, 1, 0.4, vel=(40.0, 0.0, 0.0))
    assert client.command(to, 1, 176, 129, 6, 0) == ACCEPTED
    v_max = sim.config.limits.v_max_m_s
    speeds = [0.0]

    def steady() -> bool:  # near v_max and no longer accelerating
        return speeds[-1] > 0.9 * v_max and abs(speeds[-1] - speeds[-2]) < 0.005 * v_max

    end = time.monotonic() + 5.0
    while time.monotonic() < end and not steady():
        client.stream_setpoints(to, 1, 0.05, vel=(40.0, 0.0, 0.0))
        speeds.append(math.hypot(*sim.vehicle_state(1).velocity_ned[:2]))
    assert steady(), f"no steady speed near v_max = {v_max}: {speeds[-5:]}"
    assert max(speeds) <= v_max + 1e-6  # all along, not only at the end
    # a position setpoint: fly back to a point and stop there (streaming it all along)
    target = (1.0, 2.0, -3.0)
    end = time.monotonic() + 10.0
    while time.monotonic() < end:
        client.stream_setpoints(to, 1, 0.25, pos=target)
        st = sim.vehicle_state(1)
        if math.dist(st.position_ned, target) < 0.1 and math.hypot(*st.velocity_ned) < 0.1:
            break
    assert math.dist(st.position_ned, target) < 0.1 and math.hypot(*st.velocity_ned) < 0.1, st
    client.drain()  # the echo of the active setpoint, not an old one
    client.send(client.setpoint_msg(1, pos=target), to)
    echo = client.wait("POSITION_TARGET_LOCAL_NED", 1.0, 1)
    assert echo is not None and (echo.x, echo.y, echo.z) == pytest.approx(target)


def test_failsafe_holds_then_lands_and_disarms(link, fly_to_hover):
    sim, client = link()
    to = fly_to_hover(sim, client)
    client.stream_setpoints(to, 1, 0.4, vel=(2.0, 0.0, 0.0))
    assert client.command(to, 1, 176, 129, 6, 0) == ACCEPTED
    client.stream_setpoints(to, 1, 1.0, vel=(2.0, 0.0, 0.0))
    assert sim.vehicle_state(1).velocity_ned[0] > 1.9
    stopped = time.monotonic()
    hb = client.wait("HEARTBEAT", 2.0, 1, lambda m: m.custom_mode == HOLD)
    assert hb is not None, "no hold after the setpoint stream stopped"
    assert time.monotonic() - stopped >= 0.5 - 0.05  # not before COM_OF_LOSS_T
    assert hb.system_status == 5  # CRITICAL: in failsafe
    state = sim.vehicle_state(1)
    assert state.failsafe and not state.landed
    # it brakes and holds (it does not keep flying at 2 m/s)
    pos = client.wait("LOCAL_POSITION_NED", 2.0, 1, lambda m: math.hypot(m.vx, m.vy) < 0.05)
    assert pos is not None
    # then lands after failsafe_land_delay_s, and disarms after landing
    assert client.wait("HEARTBEAT", 3.0, 1, lambda m: m.custom_mode == LAND) is not None
    assert client.wait("EXTENDED_SYS_STATE", 2.0, 1, lambda m: m.landed_state == 4) is not None  # landing
    assert client.wait("HEARTBEAT", 8.0, 1, lambda m: not m.base_mode & 128) is not None
    st = sim.vehicle_state(1)
    assert st.landed and not st.armed and abs(st.position_ned[2]) < 1e-6
    # the hold point is where the vehicle braked: it did not drift or fly on
    assert abs(st.position_ned[0] - pos.x) < 0.3


def test_default_offboard_loss_timeout_is_one_second(make_sim, make_client, fly_to_hover, wait_until):
    sim = make_sim(1)  # PX4 defaults: COM_OF_LOSS_T = 1.0 s
    client = make_client(port=sim.config.base_port)
    to = fly_to_hover(sim, client)
    client.stream_setpoints(to, 1, 0.4)
    assert client.command(to, 1, 176, 129, 6, 0) == ACCEPTED
    client.stream_setpoints(to, 1, 0.3)
    stopped = time.monotonic()
    offboard_seen = stopped  # the last time it was seen in offboard
    while (st := sim.vehicle_state(1)).mode is FlightMode.OFFBOARD and time.monotonic() < stopped + 3.0:
        offboard_seen = time.monotonic()
        time.sleep(0.01)
    hold_seen = time.monotonic()
    assert st.mode is FlightMode.HOLD and st.failsafe, st
    # the switch came between the two sightings: after 0.7 s (not at 0.5 s), by 1.5 s
    assert offboard_seen - stopped >= 0.7 and hold_seen - stopped <= 1.5, (offboard_seen - stopped, hold_seen - stopped)


def test_one_process_many_vehicles(make_sim, make_client, free_ports, fly_to_hover):
    """40 vehicles behind one selector: the GCS port sees all, each answers only for itself."""
    n = 40
    base = free_ports(n + 1)
    sim = make_sim(n, base_port=base, gcs_port=base + n, offboard_loss_timeout_s=1.0)
    gcs = make_client(port=base + n)
    last = make_client(port=base + n - 1)  # vehicle 40's offboard client
    assert gcs.heartbeats(set(range(1, n + 1)), 5.0) == set(range(1, n + 1))
    # a command to vehicle 17 through its own socket changes vehicle 17 only
    assert gcs.command(sim.local_address(17), 17, 400, 1) == ACCEPTED
    assert [sim.vehicle_state(i).armed for i in range(1, n + 1)].count(True) == 1
    assert sim.vehicle_state(17).armed
    # vehicle 40 flies offboard from its own client while the others idle
    to = fly_to_hover(sim, last, sysid=n)
    last.stream_setpoints(to, n, 0.4, vel=(0.0, 1.0, 0.0))
    assert last.command(to, n, 176, 129, 6, 0) == ACCEPTED
    last.stream_setpoints(to, n, 1.5, vel=(0.0, 1.0, 0.0))
    st = sim.vehicle_state(n)
    assert st.mode is FlightMode.OFFBOARD and st.velocity_ned[1] == pytest.approx(1.0, abs=0.02)
    assert all(sim.vehicle_state(i).velocity_ned == (0.0, 0.0, 0.0) for i in range(1, n))
    assert sim.counters()["handler_errors"] == 0
