"""The agent's link learns its vehicle's EKF origin from the vehicle (MAVSDK, real UDP)
and hands the agent plane coordinates through it; without an origin it does not arm."""

from __future__ import annotations

import asyncio
import math
import socket
import time

import pytest

from columba.gcs.agent.link import LinkError, VehicleLink
from columba.vehicle_sim.config import SimConfig, positions_from_plane
from columba.vehicle_sim.server import SimServer

pytestmark = pytest.mark.timeout(60)

START = (2.0, 5.0)  # plane (x, y) [m]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _sim(**kwargs: object) -> SimServer:
    cfg = SimConfig(count=1, base_port=_free_port(), gcs_port=None,
                    initial_positions_ned=positions_from_plane([START]), **kwargs)  # type: ignore[arg-type]
    return SimServer(cfg)


async def _until(predicate, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        await asyncio.sleep(0.05)
    return bool(predicate())


def test_telemetry_reaches_the_plane_through_the_vehicles_own_origin() -> None:
    with _sim(origin_offset_m=40.0, origin_seed=3) as sim:
        offset = sim.telemetry.ekf_origin_ned[0]
        assert math.hypot(offset[0] - START[1], offset[1] - START[0]) > 19.0  # the frames differ by tens of m

        async def run() -> None:
            link = VehicleLink(1, base_port=sim.config.base_port)
            try:
                await link.connect(timeout_s=10.0)
                # the origin arrives, but without the plan's anchor nothing is mapped yet
                assert await _until(lambda: link.origin is not None, 10.0), link.origin_error
                assert await _until(lambda: link.samples_unmapped > 3, 5.0)
                assert link.last is None
                link.set_anchor(None)  # a plan without an anchor: the documented default
                assert await _until(lambda: link.last is not None, 5.0)
                assert math.dist(link.last.p_xy, START) < 0.01, link.last
                assert link.to_local(START) == pytest.approx((-offset[0] + START[1], -offset[1] + START[0], 0.0),
                                                             abs=0.01)
                await link.wait_armable(timeout_s=5.0)
            finally:
                link.close()

        asyncio.run(run())


def test_a_vehicle_whose_origin_is_unknown_is_not_armed() -> None:
    with _sim(rates_hz={"GPS_GLOBAL_ORIGIN": 0.0}) as sim:
        del sim.telemetry.builders["GPS_GLOBAL_ORIGIN"]  # an autopilot without a GPS fix: no origin to send

        async def run() -> None:
            link = VehicleLink(1, base_port=sim.config.base_port)
            try:
                await link.connect(timeout_s=10.0)
                link.set_anchor(None)
                with pytest.raises(LinkError, match="not arming: EKF origin not known"):
                    await link.wait_armable(timeout_s=3.0)
                assert link.last is None and not sim.vehicle_state(1).armed
            finally:
                link.close()

        asyncio.run(run())
