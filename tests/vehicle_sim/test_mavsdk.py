"""MAVSDK 4.x (the native binding, a real MAVLink client) flies a simulated vehicle.

connect -> health -> arm -> take off -> offboard VelocityNedYaw -> the position moves
that way -> offboard stop (hold) -> land -> disarm.  The simulator runs with PX4's
default timings (COM_OF_LOSS_T = 1 s, takeoff altitude 2.5 m).
"""

from __future__ import annotations

import math

import pytest
from mavsdk import ComponentType, Configuration, ConnectionResult, Mavsdk
from mavsdk.plugins.action import Action
from mavsdk.plugins.offboard import Offboard, VelocityNedYaw
from mavsdk.plugins.telemetry import Telemetry

from columba.gcs.mavlink.modes import FlightMode


@pytest.mark.timeout(90)
def test_mavsdk_flies_offboard_velocity(make_sim, free_ports, wait_until):
    base = free_ports(2)
    sim = make_sim(2, base_port=base, disarm_after_land_s=30.0)
    drone = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        assert drone.add_any_connection(f"udpin://127.0.0.1:{base}") == ConnectionResult.SUCCESS
        system = drone.first_autopilot(10.0)
        assert system is not None, "MAVSDK saw no autopilot"
        assert system.get_system_id() == 1
        telemetry, action, offboard = Telemetry(system), Action(system), Offboard(system)

        health = wait_until(lambda: (h := telemetry.health()).is_armable and h.is_local_position_ok and h, 10.0)
        assert health, f"never armable: {telemetry.health()}"
        assert wait_until(telemetry.health_all_ok, 5.0)  # global position and home too

        action.set_takeoff_altitude(3.0)  # PARAM_SET MIS_TAKEOFF_ALT
        assert action.get_takeoff_altitude() == pytest.approx(3.0)
        action.arm()
        assert wait_until(telemetry.armed, 3.0)
        action.takeoff()
        assert wait_until(telemetry.in_air, 10.0), "takeoff never left the ground"
        # climbs to the 3 m just set and holds there
        def settled():
            pv = telemetry.position_velocity_ned()
            return pv.position.down_m < -2.9 and abs(pv.velocity.down_m_s) < 0.05

        assert wait_until(settled, 10.0)
        start = telemetry.position_velocity_ned().position

        # MAVSDK re-sends the setpoint at 20 Hz once set; PX4 wants the stream before the switch
        offboard.set_velocity_ned(VelocityNedYaw(1.0, -0.5, 0.0, 0.0))
        assert wait_until(lambda: sim.vehicle_state(1).offboard_available, 3.0), "no setpoint stream from MAVSDK"
        offboard.start()
        assert sim.vehicle_state(1).mode is FlightMode.OFFBOARD

        def flown_north():
            pv = telemetry.position_velocity_ned()
            return pv if pv.position.north_m - start.north_m > 2.5 else None

        moved = wait_until(flown_north, 6.0, 0.1)  # 1 m/s less the 0.25 s time constant: ~2.8 s
        assert moved, f"never flew 2.5 m north: {telemetry.position_velocity_ned()}"
        assert offboard.is_active()
        d_north = moved.position.north_m - start.north_m
        d_east = moved.position.east_m - start.east_m
        # along the commanded (1.0, -0.5) m/s: each axis has the same first-order lag
        assert abs(d_east + 0.5 * d_north) < 0.1, (d_north, d_east)
        assert math.isclose(moved.velocity.north_m_s, 1.0, abs_tol=0.05)
        assert math.isclose(moved.velocity.east_m_s, -0.5, abs_tol=0.05)
        assert abs(moved.position.down_m - start.down_m) < 0.2
        # the simulator saw the stream at MAVSDK's 20 Hz
        gaps = sim.setpoint_gap_stats(1)
        assert gaps["count"] > 40 and 0.03 < gaps["p50"] < 0.07

        offboard.stop()  # DO_SET_MODE (129, 4, 3): hold
        assert wait_until(lambda: sim.vehicle_state(1).mode is FlightMode.HOLD, 2.0)
        assert wait_until(lambda: abs(telemetry.position_velocity_ned().velocity.north_m_s) < 0.05, 3.0)

        action.land()
        assert wait_until(lambda: not telemetry.in_air(), 15.0), "never landed"
        action.disarm()
        assert wait_until(lambda: not telemetry.armed(), 3.0)
        state = sim.vehicle_state(1)
        assert not state.armed and state.landed and abs(state.position_ned[2]) < 0.05
        # vehicle 2 never moved: MAVSDK's commands were for system 1 only
        assert not sim.vehicle_state(2).armed
        assert sim.counters()["handler_errors"] == 0
    finally:
        drone.destroy()


@pytest.mark.timeout(60)
def test_links_sharing_one_mavsdk_instance_stay_separate(make_sim, wait_until):
    """Three links on one MavsdkHub: each hears only its own vehicle, and a setpoint
    sent through one reaches that vehicle alone; closing one link leaves the others."""
    import asyncio

    from columba.gcs.agent.link import MavsdkHub, VehicleLink

    sim = make_sim(3, initial_positions_ned=((0.0, 0.0, 0.0), (4.0, -2.0, 0.0), (-3.0, 5.0, 0.0)))
    base = sim.config.base_port

    async def until(pred, timeout_s: float):
        """The shared poll, in a thread: the event loop keeps running meanwhile."""
        return await asyncio.to_thread(wait_until, pred, timeout_s)

    async def scenario() -> None:
        hub = MavsdkHub()
        links = [VehicleLink(i, base_port=base, hub=hub) for i in (1, 2, 3)]
        heard: dict[int, list] = {1: [], 2: [], 3: []}
        try:
            await asyncio.gather(*(link.connect(15.0) for link in links))
            for link in links:
                link.set_anchor(None)  # the plan's anchor (the default): telemetry maps into the plane
                link.on_telemetry(heard[link.sysid].append)
            assert await until(lambda: all(heard.values()), 5.0), {i: len(h) for i, h in heard.items()}
            for link in links:
                state = sim.vehicle_state(link.sysid)
                north, east, _ = state.position_ned
                # plane = (east, north): each link reports its own vehicle's position
                assert heard[link.sysid][-1].p_xy == pytest.approx((east, north), abs=1e-3)
            for _ in range(10):
                links[1].send_velocity((0.5, -0.25), 0.0)
                await asyncio.sleep(0.05)  # a 20 Hz stream
            assert await until(lambda: len(sim.setpoint_times(2)) >= 10, 2.0), sim.setpoint_times(2)
            assert sim.setpoint_times(1) == [] and sim.setpoint_times(3) == []
            # nothing meant for one vehicle was sent over another vehicle's connection
            assert all(sim.counters(i)["rx_wrong_target"] == 0 for i in (1, 2, 3))
            links[0].close()
            before = len(heard[3])
            assert await until(lambda: len(heard[3]) > before, 2.0), "closing one link stopped another"
        finally:
            for link in links:
                link.close()
            hub.close()

    asyncio.run(scenario())
