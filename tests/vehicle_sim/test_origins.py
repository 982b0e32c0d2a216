"""Each simulated vehicle has its own EKF origin, as PX4 does (real UDP, pymavlink client).

LOCAL_POSITION_NED, HOME_POSITION's x/y/z, POSITION_TARGET_LOCAL_NED and local position
setpoints are about the vehicle's origin (GPS_GLOBAL_ORIGIN); GLOBAL_POSITION_INT and
HOME_POSITION's latitude/longitude are the true geodetic position.
"""

from __future__ import annotations

import math
import time

import pytest

from columba.planner.mission.frames import Geodetic, Projection
from columba.vehicle_sim.config import ConfigError, SimConfig

pytestmark = pytest.mark.timeout(60)

NAN = math.nan
START = (4.0, -3.0, 0.0)  # world NED [m]


def test_origins_are_the_starts_by_default_offset_by_seed_or_shared() -> None:
    starts = [(0.0, 0.0, 0.0), (4.0, -3.0, 0.0), (10.0, 2.0, 0.0)]
    assert SimConfig(count=3).ekf_origins_ned(starts) == starts
    assert SimConfig(count=3, shared_origin=True).ekf_origins_ned(starts) == [(0.0, 0.0, 0.0)] * 3
    offset = SimConfig(count=3, origin_offset_m=40.0, origin_seed=5)
    a = offset.ekf_origins_ned(starts)
    assert a == SimConfig(count=3, origin_offset_m=40.0, origin_seed=5).ekf_origins_ned(starts)  # seeded
    assert a != SimConfig(count=3, origin_offset_m=40.0, origin_seed=6).ekf_origins_ned(starts)
    assert all(20.0 <= math.dist(o, s) <= 40.0 for o, s in zip(a, starts))
    where = Projection(Geodetic(*SimConfig().origin)).to_geodetic(-7.0, 5.0, -2.0)
    given = SimConfig(count=3, vehicle_origins={2: where}).ekf_origins_ned(starts)
    assert given[1] == pytest.approx((-7.0, 5.0, -2.0), abs=1e-6) and given[0] == starts[0]


@pytest.mark.parametrize(("fields", "name"), [
    ({"origin_offset_m": -1.0}, "origin_offset_m"),
    ({"origin_offset_m": math.inf}, "origin_offset_m"),
    ({"shared_origin": True, "origin_offset_m": 5.0}, "shared_origin"),
    ({"vehicle_origins": {3: (47.0, 8.0, 400.0)}}, "vehicle_origins"),
    ({"vehicle_origins": {1: (95.0, 8.0, 400.0)}}, "lat_deg"),
])
def test_bad_origin_settings_name_the_field(fields: dict, name: str) -> None:
    with pytest.raises(ConfigError, match=name):
        SimConfig(count=2, **fields)


def test_local_frames_are_about_the_vehicles_own_origin(make_sim, make_client, wait_until) -> None:
    sim = make_sim(1, initial_positions_ned=(START,), origin_offset_m=30.0, origin_seed=2)
    client = make_client(port=sim.config.base_port)
    to = sim.local_address(1)
    origin_ned = sim.telemetry.ekf_origin_ned[0]
    assert math.dist(origin_ned, START) > 14.0
    world = Projection(Geodetic(*sim.config.origin))

    lpn = client.wait("LOCAL_POSITION_NED", 3.0, 1)
    assert (lpn.x, lpn.y, lpn.z) == pytest.approx(tuple(s - o for s, o in zip(START, origin_ned)), abs=1e-4)
    gpi = client.wait("GLOBAL_POSITION_INT", 3.0, 1)
    assert world.to_ned(gpi.lat / 1e7, gpi.lon / 1e7)[:2] == pytest.approx(START[:2], abs=0.02)  # true position
    assert client.command(to, 1, 512, 49) == 0  # MAV_CMD_REQUEST_MESSAGE GPS_GLOBAL_ORIGIN
    gpo = client.wait("GPS_GLOBAL_ORIGIN", 2.0, 1)
    assert gpo is not None
    assert world.to_ned(gpo.latitude / 1e7, gpo.longitude / 1e7)[:2] == pytest.approx(origin_ned[:2], abs=1e-6)
    assert gpo.altitude == round(sim.config.origin[2] * 1000)
    assert client.command(to, 1, 410) == 0  # MAV_CMD_GET_HOME_POSITION
    home = client.wait("HOME_POSITION", 2.0, 1)
    assert (home.x, home.y) == pytest.approx((lpn.x, lpn.y), abs=1e-4)
    assert world.to_ned(home.latitude / 1e7, home.longitude / 1e7)[:2] == pytest.approx(START[:2], abs=0.02)

    # a local position setpoint is a point of the vehicle's own frame
    assert client.command(to, 1, 400, 1) == 0
    assert client.command(to, 1, 22, NAN, NAN, NAN, NAN, NAN, NAN, sim.config.origin[2] + 2.0) == 0
    assert wait_until(lambda: not sim.vehicle_state(1).landed and sim.vehicle_state(1).position_ned[2] < -1.9, 10.0)
    target_local = (lpn.x + 1.5, lpn.y - 1.0, -2.5)
    target_world = tuple(t + o for t, o in zip(target_local, origin_ned))
    client.stream_setpoints(to, 1, 0.4, pos=target_local)
    assert client.command(to, 1, 176, 129, 6, 0) == 0  # offboard
    end = time.monotonic() + 10.0
    while time.monotonic() < end:
        client.stream_setpoints(to, 1, 0.25, pos=target_local)
        st = sim.vehicle_state(1)
        if math.dist(st.position_ned, target_world) < 0.1 and math.hypot(*st.velocity_ned) < 0.1:
            break
    assert math.dist(st.position_ned, target_world) < 0.1, (st.position_ned, target_world)
    client.drain()
    client.send(client.setpoint_msg(1, pos=target_local), to)
    echo = client.wait("POSITION_TARGET_LOCAL_NED", 1.0, 1)
    assert echo is not None and (echo.x, echo.y, echo.z) == pytest.approx(target_local, abs=1e-4)
