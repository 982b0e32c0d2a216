"""The simulator's geofence: PX4's fence protocol over real UDP (pymavlink and MAVSDK as
clients), its geometry, and its enforcement (a vehicle flown across the fence is held).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from columba.gcs.mavlink.modes import FlightMode
from columba.planner.mission.frames import Geodetic, Projection
from columba.vehicle_sim import fence as gf

NAN = math.nan
ACCEPTED = 0
FENCE = gf.MAV_MISSION_TYPE_FENCE
GEOFENCE_BIT = mavlink.MAV_SYS_STATUS_GEOFENCE


def _latlon(sim, north: float, east: float) -> tuple[float, float]:
    lat, lon, _ = Projection(Geodetic(*sim.config.origin)).to_geodetic(north, east)
    return lat, lon


def _polygon_items(sim, corners_ne, command=gf.CMD_FENCE_POLYGON_INCLUSION, first_seq=0, frame=6):
    items = []
    for k, (n, e) in enumerate(corners_ne):
        lat, lon = _latlon(sim, n, e)
        items.append(mavlink.MAVLink_mission_item_int_message(
            1, 1, first_seq + k, frame, command, 0, 0, float(len(corners_ne)), 0, 0, 0,
            int(round(lat * 1e7)), int(round(lon * 1e7)), 0.0, FENCE))
    return items


def _circle_item(sim, seq, center_ne, radius_m, command=gf.CMD_FENCE_CIRCLE_EXCLUSION):
    lat, lon = _latlon(sim, *center_ne)
    return mavlink.MAVLink_mission_item_int_message(
        1, 1, seq, 5, command, 0, 0, radius_m, 0, 0, 0, int(round(lat * 1e7)), int(round(lon * 1e7)), 0.0, FENCE)


def _upload(client, to, items, skip_first_request=False, timeout_s=3.0):
    """Upload ``items`` as a fence; returns (the ACK's result or None, requests seen)."""
    client.drain()
    client.send(mavlink.MAVLink_mission_count_message(1, 1, len(items), FENCE), to)
    requests, skipped = [], not skip_first_request
    for m in client.messages(timeout_s):
        kind = m.get_type()
        if kind == "MISSION_REQUEST_INT" and m.mission_type == FENCE:
            requests.append(m.seq)
            if not skipped:
                skipped = True  # lose this one: the vehicle must ask again
                continue
            client.send(items[m.seq], to)
        elif kind == "MISSION_ACK" and m.mission_type == FENCE:
            return m.type, requests
    return None, requests


def _download(client, to, timeout_s=3.0):
    client.drain()
    client.send(mavlink.MAVLink_mission_request_list_message(1, 1, FENCE), to)
    count = client.wait("MISSION_COUNT", timeout_s, cond=lambda m: m.mission_type == FENCE)
    assert count is not None, "no MISSION_COUNT for the fence"
    items = []
    for seq in range(count.count):
        client.send(mavlink.MAVLink_mission_request_int_message(1, 1, seq, FENCE), to)
        item = client.wait("MISSION_ITEM_INT", timeout_s, cond=lambda m, s=seq: m.seq == s)
        assert item is not None, f"no MISSION_ITEM_INT {seq}"
        items.append(item)
    client.send(mavlink.MAVLink_mission_ack_message(1, 1, 0, FENCE), to)
    return items


# ---- geometry (pure) ---------------------------------------------------------------


def _square_fence(half=5.0, hole=None):
    items = [gf.FenceItem(k, 6, gf.CMD_FENCE_POLYGON_INCLUSION, 4, 0, 0, 0, n, e, 0)
             for k, (n, e) in enumerate([(-half, -half), (-half, half), (half, half), (half, -half)])]
    if hole is not None:
        items.append(gf.FenceItem(4, 6, gf.CMD_FENCE_CIRCLE_EXCLUSION, hole[2], 0, 0, 0, hole[0], hole[1], 0))
    # degrees stand for metres here: the conversion is the identity
    return gf.Geofence.build(items, lambda lat, lon: (lat, lon))


def test_clearance_is_the_signed_distance_to_the_boundary_that_matters():
    fence = _square_fence(5.0, hole=(2.0, 0.0, 1.0))
    assert fence.contains(0.0, 0.0) and fence.clearance_m(0.0, 0.0) == pytest.approx(1.0)  # 1 m from the hole
    assert fence.clearance_m(-4.0, -3.0) == pytest.approx(1.0)  # 1 m from the south edge
    assert not fence.contains(6.0, 0.0) and fence.clearance_m(6.0, 0.0) == pytest.approx(-1.0)
    assert not fence.contains(2.0, 0.5) and fence.clearance_m(2.0, 0.5) == pytest.approx(-0.5)  # in the hole
    rng = np.random.default_rng(3)
    for n, e in rng.uniform(-7, 7, (200, 2)):
        assert (fence.clearance_m(n, e) > 0) == fence.contains(n, e)


@pytest.mark.parametrize("items, result, field", [
    ([gf.FenceItem(0, 6, 5001, 4, 0, 0, 0, 0, 0, 0)] * 3, gf.MISSION_INVALID_PARAM1, "3 vertices for 4"),
    ([gf.FenceItem(0, 6, 5001, 2, 0, 0, 0, 0, 0, 0)] * 2, gf.MISSION_INVALID_PARAM1, "2 vertices"),
    ([gf.FenceItem(0, 6, 5003, 0.0, 0, 0, 0, 0, 0, 0)], gf.MISSION_INVALID_PARAM1, "zero radius"),
    ([gf.FenceItem(0, 6, 16, 0.0, 0, 0, 0, 0, 0, 0)], gf.MISSION_UNSUPPORTED, "a waypoint"),
    ([gf.FenceItem(0, 1, 5003, 5.0, 0, 0, 0, 0, 0, 0)], gf.MISSION_UNSUPPORTED_FRAME, "LOCAL_NED"),
    ([gf.FenceItem(0, 6, 5003, 5.0, 0, 0, 0, 91.0, 0, 0)], gf.MISSION_INVALID, "latitude 91"),
])
def test_malformed_fences_are_refused_with_px4s_result(items, result, field):
    with pytest.raises(gf.FenceRejected) as err:
        gf.Geofence.build(items, lambda lat, lon: (lat, lon))
    assert err.value.result == result, field


# ---- the protocol, with pymavlink ------------------------------------------------------


@pytest.mark.timeout(60)
def test_fence_upload_download_clear_with_pymavlink(make_sim, make_client):
    sim = make_sim(1)
    client = make_client(port=sim.config.base_port)
    to = sim.local_address(1)
    assert client.heartbeats({1}, 3.0) == {1}
    status = client.wait("SYS_STATUS", 2.0)
    assert status.onboard_control_sensors_present & GEOFENCE_BIT == 0, "no fence yet, none reported present"
    assert status.onboard_control_sensors_health & GEOFENCE_BIT, "no fence: healthy (no breach), as PX4 reports"

    square = [(-10.0, -10.0), (-10.0, 10.0), (10.0, 10.0), (10.0, -10.0)]
    items = _polygon_items(sim, square) + [_circle_item(sim, 4, (5.0, 5.0), 2.0)]
    result, requests = _upload(client, to, items, skip_first_request=True)
    assert result == gf.MISSION_ACCEPTED
    assert requests[:2] == [0, 0], f"an unanswered request is sent again: {requests}"
    assert sorted(set(requests)) == list(range(len(items)))
    assert sim.fence_status(1)["areas"] == 2
    # as PX4: the last item again (our ACK was lost) is acknowledged again; another is an error
    for item, expected in ((items[-1], gf.MISSION_ACCEPTED), (items[0], gf.MISSION_ERROR)):
        client.drain()
        client.send(item, to)
        ack = client.wait("MISSION_ACK", 2.0, cond=lambda m: m.mission_type == FENCE)
        assert ack is not None and ack.type == expected, (item.seq, ack)

    got = _download(client, to)
    assert [(m.command, m.param1, m.x, m.y, m.frame) for m in got] == \
        [(m.command, m.param1, m.x, m.y, m.frame) for m in items]
    status = client.wait("SYS_STATUS", 2.0)
    bits = (status.onboard_control_sensors_present, status.onboard_control_sensors_enabled,
            status.onboard_control_sensors_health)
    assert all(b & GEOFENCE_BIT for b in bits), f"a fence with GF_ACTION hold: present, enabled, healthy: {bits}"

    # a polygon whose param1 disagrees with its run is refused, and the fence is kept
    bad = _polygon_items(sim, square[:3])
    bad[2].param1 = 4.0
    assert _upload(client, to, bad)[0] == gf.MISSION_INVALID_PARAM1
    assert len(_download(client, to)) == len(items)

    client.send(mavlink.MAVLink_mission_clear_all_message(1, 1, FENCE), to)
    ack = client.wait("MISSION_ACK", 2.0, cond=lambda m: m.mission_type == FENCE)
    assert ack is not None and ack.type == gf.MISSION_ACCEPTED
    assert _download(client, to) == []
    assert sim.fence_status(1)["areas"] == 0


@pytest.mark.timeout(60)
def test_area_without_home_is_dropped_as_px4_does(make_sim, make_client):
    sim = make_sim(1)
    client = make_client(port=sim.config.base_port)
    to = sim.local_address(1)
    assert client.heartbeats({1}, 3.0) == {1}
    away = [(20.0, 20.0), (20.0, 30.0), (30.0, 30.0), (30.0, 20.0)]  # home is (0, 0)
    result, _ = _upload(client, to, _polygon_items(sim, away))
    assert result == gf.MISSION_ACCEPTED  # stored, as PX4's mission manager acks it ...
    text = client.wait("STATUSTEXT", 2.0, cond=lambda m: "Home" in m.text)
    assert text is not None and text.text.startswith("Geofence invalid")  # ... but not enforced
    assert sim.fence_status(1)["areas"] == 0
    assert len(_download(client, to)) == 4


# ---- enforcement -------------------------------------------------------------------------


@pytest.mark.timeout(90)
@pytest.mark.parametrize("margin_m", [0.0, 1.0])
def test_vehicle_flown_across_the_fence_is_held_at_it(make_sim, make_client, wait_until, margin_m):
    """Offboard at 2 m/s north towards the fence's north edge (3 m): held within the margin."""
    speed, edge = 2.0, 3.0
    sim = make_sim(1, geofence_margin_m=margin_m, disarm_preflight_s=None)
    client = make_client(port=sim.config.base_port)
    to = sim.local_address(1)
    assert client.heartbeats({1}, 3.0) == {1}
    square = [(-8.0, -8.0), (-8.0, 8.0), (edge, 8.0), (edge, -8.0)]
    assert _upload(client, to, _polygon_items(sim, square))[0] == gf.MISSION_ACCEPTED

    assert client.command(to, 1, 400, 1) == ACCEPTED
    assert client.command(to, 1, 22, NAN, NAN, NAN, NAN, NAN, NAN, sim.config.origin[2] + 2.0) == ACCEPTED
    assert wait_until(lambda: sim.vehicle_state(1).mode is FlightMode.HOLD and
                      sim.vehicle_state(1).position_ned[2] < -1.9, 10.0), sim.vehicle_state(1)
    client.stream_setpoints(to, 1, 1.0, vel=(speed, 0.0, 0.0))
    assert client.command(to, 1, 176, 1, 6, 0) == ACCEPTED
    client.drain()
    north_max, held_at, texts, unhealthy = -math.inf, None, [], False
    for _ in range(70):  # 3.5 s of setpoints at 20 Hz: unheld, the vehicle would be 7 m further north
        client.send(client.setpoint_msg(1, vel=(speed, 0.0, 0.0)), to)
        for m in client.messages(0.05):
            if m.get_type() == "STATUSTEXT":
                texts.append(m.text)
            elif m.get_type() == "SYS_STATUS" and not m.onboard_control_sensors_health & GEOFENCE_BIT:
                unhealthy = True
        st = sim.vehicle_state(1)
        north_max = max(north_max, st.position_ned[0])
        if held_at is None and st.mode is FlightMode.HOLD:
            held_at = st.position_ned[0]
    st = sim.vehicle_state(1)
    assert st.mode is FlightMode.HOLD and not st.landed, f"the breach holds the vehicle: {st}"
    assert any(t.startswith("Geofence breached, action: hold") for t in texts), texts
    assert sim.fence_status(1)["breaches"] == 1
    # detected within one 200 ms check (run on the 20 Hz supervisor tick: 0.25 s) of
    # crossing edge - margin, then braked (time constant 1/l = 0.25 s)
    trigger, detect_s = edge - margin_m, 0.25
    # seen holding within that, plus this loop's sampling (0.1 s)
    assert held_at is not None and held_at <= trigger + speed * (detect_s + 0.1), held_at
    assert north_max <= trigger + speed * (detect_s + 0.25) + 0.1, f"overshot to {north_max:.2f} m"
    # it holds where the breach was detected: back within a check's travel of the trigger line
    assert wait_until(lambda: abs(sim.vehicle_state(1).velocity_ned[0]) < 0.05, 5.0)
    final = sim.vehicle_state(1).position_ned[0]
    assert trigger - 0.05 <= final <= trigger + speed * detect_s + 0.05, final
    assert unhealthy, "a breach clears SYS_STATUS's geofence health bit"
    if margin_m > 0.0:
        assert north_max < edge, "with a margin the vehicle never leaves the fence"


# ---- the protocol, with MAVSDK's Geofence plugin -------------------------------------------


@pytest.mark.timeout(60)
def test_fence_round_trip_with_mavsdk_geofence_plugin(make_sim, free_ports):
    from mavsdk import ComponentType, Configuration, ConnectionResult, Mavsdk
    from mavsdk.plugins.geofence import Circle, FenceType, Geofence, GeofenceData, GeofenceResult, Point, Polygon

    base = free_ports(1)
    sim = make_sim(1, base_port=base)
    drone = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        assert drone.add_any_connection(f"udpin://127.0.0.1:{base}") == ConnectionResult.SUCCESS
        system = drone.first_autopilot(10.0)
        assert system is not None, "MAVSDK saw no autopilot"
        geofence = Geofence(system)
        corners = [_latlon(sim, n, e) for n, e in [(-10.0, -10.0), (-10.0, 10.0), (10.0, 10.0), (10.0, -10.0)]]
        hole = _latlon(sim, 5.0, 5.0)
        data = GeofenceData([Polygon([Point(*c) for c in corners], FenceType.INCLUSION)],
                            [Circle(Point(*hole), 2.0, FenceType.EXCLUSION)])
        assert geofence.upload_geofence(data) == GeofenceResult.SUCCESS
        assert sim.fence_status(1)["areas"] == 2
        assert [(i.command, i.param1) for i in sim.fence_items(1)] == [(5001, 4.0)] * 4 + [(5004, 2.0)]

        got = geofence.download_geofence()
        assert len(got.polygons) == 1 and len(got.circles) == 1
        assert got.polygons[0].fence_type == FenceType.INCLUSION
        for p, (lat, lon) in zip(got.polygons[0].points, corners):
            assert (p.latitude_deg, p.longitude_deg) == pytest.approx((lat, lon), abs=2e-7)  # degE7 on the wire
        circle = got.circles[0]
        assert circle.fence_type == FenceType.EXCLUSION and circle.radius == pytest.approx(2.0)
        assert (circle.point.latitude_deg, circle.point.longitude_deg) == pytest.approx(hole, abs=2e-7)

        assert geofence.clear_geofence() == GeofenceResult.SUCCESS
        assert sim.fence_items(1) == () and sim.fence_status(1)["areas"] == 0
        empty = geofence.download_geofence()
        assert not empty.polygons and not empty.circles
    finally:
        geofence = None
        drone.destroy()
