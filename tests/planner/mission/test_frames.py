"""Frames as PX4 has them: geodetic <-> local NED, and one vehicle's frame in the plane.

The MAVLink case flies nothing: a real simulator streams over real UDP, with each
vehicle's EKF origin at its own start position (as PX4 SITL instances each start at
(0, 0) of their own frame), and the test reads what any ground station reads.
"""

from __future__ import annotations

import math
import socket
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from columba.planner.mission.frames import DEFAULT_ANCHOR, Geodetic, LocalFrame, Projection
from columba.planner.mission.loading import loads_mission
from columba.planner.mission.schema import MissionError


def test_px4_projection_round_trips_and_keeps_distances() -> None:
    p = Projection(DEFAULT_ANCHOR)
    rng = np.random.default_rng(3)
    for north, east in rng.uniform(-2000.0, 2000.0, size=(50, 2)):
        lat, lon, alt = p.to_geodetic(north, east, -4.0)
        n, e, d = p.to_ned(lat, lon, alt)
        assert (n, e, d) == pytest.approx((north, east, -4.0), abs=1e-6)
    # 1e-5 deg of latitude is 1.112 m on PX4's sphere (R = 6,371,000 m)
    n, e, _ = p.to_ned(DEFAULT_ANCHOR.lat_deg + 1e-5, DEFAULT_ANCHOR.lon_deg)
    assert n == pytest.approx(math.radians(1e-5) * 6_371_000.0, rel=1e-6) and abs(e) < 1e-9


def test_a_local_frame_maps_through_its_origin_and_back() -> None:
    anchor = Geodetic(47.0, 8.0, 400.0)
    origin = Geodetic(*Projection(anchor).to_geodetic(25.0, -40.0))  # 25 m north, 40 m west of the anchor
    frame = LocalFrame(origin, anchor)
    assert frame.offset_ned == pytest.approx((25.0, -40.0), abs=1e-6)
    x, y, up = frame.to_plane(1.0, 2.0, -3.0)  # local NED
    assert (x, y, up) == pytest.approx((2.0 - 40.0, 1.0 + 25.0, 3.0), abs=1e-3)
    assert frame.from_plane(x, y, up) == pytest.approx((1.0, 2.0, -3.0), abs=1e-6)
    shared = LocalFrame(anchor, anchor)
    assert shared.to_plane(1.0, 2.0, -3.0) == (2.0, 1.0, 3.0)


def test_geodetic_points_are_validated_naming_the_field() -> None:
    for bad, name in (((91.0, 0.0), "lat_deg"), ((0.0, 181.0), "lon_deg"), ((0.0, 0.0, math.nan), "alt_m")):
        with pytest.raises(ValueError, match=name):
            Geodetic(*bad)


MISSION = """
id = "anchored"
[environment]
bounds = [0.0, 10.0, 0.0, 6.0]
{anchor}
[route]
start = [1.0, 3.0]
goal = [9.0, 3.0]
"""


def test_a_mission_is_anchored_on_earth_by_default_at_px4_sitl_home() -> None:
    m = loads_mission(MISSION.format(anchor=""))
    assert m.environment.anchor.as_tuple() == DEFAULT_ANCHOR.as_tuple()
    m = loads_mission(MISSION.format(anchor="anchor = { lat_deg = 52.5, lon_deg = 13.4, alt_m = 34.0 }"))
    assert m.environment.anchor.as_tuple() == (52.5, 13.4, 34.0)
    with pytest.raises(MissionError, match="environment.anchor.lat_deg"):
        loads_mission(MISSION.format(anchor="anchor = { lat_deg = 95.0, lon_deg = 13.4 }"))


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.timeout(30)
def test_local_positions_are_not_plane_coordinates() -> None:
    """Two vehicles standing 6 m apart, each EKF origin at its own start (the default)
    and one also moved 35 m: their LOCAL_POSITION_NED read as plane coordinates would put
    them both near (0, 0) -- on top of each other, far from where they stand; mapped
    through each one's GPS_GLOBAL_ORIGIN they are where they are."""
    from columba.vehicle_sim.config import SimConfig, positions_from_plane
    from columba.vehicle_sim.server import SimServer

    starts = {1: (1.0, 3.0), 2: (7.0, 3.0)}
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.settimeout(0.2)
    cfg = SimConfig(count=2, base_port=_free_port(), gcs_port=gcs.getsockname()[1],
                    initial_positions_ned=positions_from_plane([starts[1], starts[2]]),
                    vehicle_origins={2: Projection(DEFAULT_ANCHOR).to_geodetic(3.0 + 35.0, 7.0)})
    mav = mavlink2.MAVLink(None)
    local: dict[int, tuple[float, float, float]] = {}
    origin: dict[int, Geodetic] = {}
    with SimServer(cfg):
        deadline = time.monotonic() + 15.0
        while (len(local) < 2 or len(origin) < 2) and time.monotonic() < deadline:
            try:
                data, address = gcs.recvfrom(65535)
            except socket.timeout:
                continue
            for msg in mav.parse_buffer(data) or []:
                sysid = msg.get_srcSystem()
                if msg.get_type() == "LOCAL_POSITION_NED":
                    local[sysid] = (msg.x, msg.y, msg.z)
                elif msg.get_type() == "HEARTBEAT" and sysid not in origin:
                    # PX4 sends GPS_GLOBAL_ORIGIN on change or when asked: ask
                    ask = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
                    gcs.sendto(ask.command_long_encode(sysid, 1, 512, 0, 49, 0, 0, 0, 0, 0, 0).pack(ask), address)
                elif msg.get_type() == "GPS_GLOBAL_ORIGIN":
                    origin[sysid] = Geodetic.from_mavlink(msg.latitude, msg.longitude, msg.altitude)
    gcs.close()
    assert set(local) == set(origin) == {1, 2}, (local, origin)
    as_plane = {i: (local[i][1], local[i][0]) for i in local}  # what a shared-origin reader assumes
    mapped = {i: LocalFrame(origin[i], DEFAULT_ANCHOR).to_plane(*local[i])[:2] for i in local}
    for i, start in starts.items():
        assert math.dist(mapped[i], start) < 0.01, (i, mapped[i], start)
    # read as plane coordinates: vehicle 1 at (0, 0) instead of (1, 3), vehicle 2 35 m off,
    # and the pair's distance wrong by tens of metres
    assert math.dist(as_plane[1], starts[1]) > 3.0 and math.dist(as_plane[2], starts[2]) > 30.0
    assert abs(math.dist(as_plane[1], as_plane[2]) - math.dist(starts[1], starts[2])) > 20.0
