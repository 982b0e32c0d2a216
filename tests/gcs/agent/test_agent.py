"""One agent process against real parts: the simulator in-process, a Zenoh router in the test.

No daemon: the test's own router session plays the GCS side of the protocol (``gcs_side``
in conftest.py: answers ``plan/current`` and ``swarm/command`` queries, publishes the
command), so what is tested
is the agent alone -- MAVSDK lifecycle, setpoints reaching the vehicle, and the law fed
only by what the agent hears.  The agent itself runs as ``python -m columba.gcs.cli agent run``
(a real process, stopped in ``finally``).
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from columba.gcs.agent.runner import parse_sysids
from columba.gcs.harness import free_tcp_port, free_udp_block
from columba.gcs.protocol import FLAG_OFFBOARD, AgentState, SwarmPlan, VehiclePlan
from columba.planner.mission.frames import ned_to_plane
from columba.planner.swarm.control import DEFAULTS
from columba.planner.tube import Tube
from columba.vehicle_sim.config import SimConfig, positions_from_plane
from columba.vehicle_sim.server import SimServer


def test_parse_sysids() -> None:
    assert parse_sysids("3") == (3,)
    assert parse_sysids("1-4,7,9-10") == (1, 2, 3, 4, 7, 9, 10)
    assert parse_sysids("254-256") == (254, 255, 256)  # vehicle ids past one MAVLink network
    for bad in ("", "0", "8129", "4-2", "a", "1-x"):
        with pytest.raises(ValueError, match="sysids"):
            parse_sysids(bad)


@pytest.mark.timeout(120)
def test_agent_flies_past_a_ghost_leader_standing_in_its_way(tmp_path: Path, wait_for, gcs_side) -> None:
    """Vehicle 1's only leader, vehicle 2, was heard once, standing in the tube ahead of
    it, and then fell silent (no liveliness token, its state goes stale).  The agent
    must treat it as a stationary obstacle where it was last seen -- never closer than
    2 r_p -- drop it as a leader (otherwise it would stop at the ghost), and fly the tube
    to the end, its setpoints arriving at the vehicle."""
    tube = Tube.from_samples([[0.0, 0.0], [14.0, 0.0]], [2.0, 2.0])
    start = (0.5, 0.0)
    ghost = np.array([6.0, 0.5])  # off the centre line: a way around it exists
    params = DEFAULTS
    plan = SwarmPlan(
        mission_id="ghost", version=1, issued_at=time.time(), altitude_m=3.0,
        tube=tube.to_dict(), controller=params.to_dict(),
        vehicles=[VehiclePlan(sysid=1, level=1, leaders=[2], start_xy=start),
                  VehiclePlan(sysid=2, level=0, leaders=[], start_xy=tuple(ghost))],
    )
    base = free_udp_block(1)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    cfg = SimConfig(count=1, base_port=base, gcs_port=None, initial_positions_ned=positions_from_plane([start]))
    gcs = gcs_side(endpoint, plan)
    agent = None
    try:
        with SimServer(cfg) as sim:
            log = open(tmp_path / "agent.log", "wb")
            agent = subprocess.Popen(
                [sys.executable, "-m", "columba.gcs.cli", "-v", "agent", "run", "--sysid", "1", "--base-port", str(base),
                 "--zenoh", endpoint, *gcs.agent_args], stdout=log, stderr=subprocess.STDOUT)
            assert wait_for(lambda: 1 in gcs.states, 30), (tmp_path / "agent.log").read_text()
            # the ghost: one state, in offboard, then silence
            gcs.put_state(AgentState(2, time.time(), tuple(ghost), (0.0, 0.0), tuple(ghost), 6.0, FLAG_OFFBOARD))
            gcs.issue("start", seq=1)
            closest = np.inf
            reached = False
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:  # sampled at 20 Hz until past the finishing line
                st = sim.vehicle_state(1)
                p = ned_to_plane(st.position_ned[:2])
                if -st.position_ned[2] > 2.0:
                    closest = min(closest, float(np.linalg.norm(p - ghost)))
                if tube.project(p).past_finish[0]:
                    reached = True
                    break
                time.sleep(0.05)
            agent_log = (tmp_path / "agent.log").read_text()
            assert reached, f"vehicle stopped at {p}\n{agent_log[-3000:]}"
            assert np.isfinite(closest), "never sampled in flight (above 2 m)"
            assert closest > 2 * params.r_p, closest
            assert "leader(s) [2] lost" in agent_log
            assert st.mode.name == "OFFBOARD" and abs(-st.position_ned[2] - plan.altitude_m) < 0.5
            gaps = np.diff(sim.setpoint_times(1))
            assert len(gaps) > 100 and np.median(gaps) < 0.1  # a stream, not a trickle
            assert gcs.states[1].flags & FLAG_OFFBOARD
    finally:
        if agent is not None:
            agent.terminate()
            try:
                agent.wait(15)
            except subprocess.TimeoutExpired:
                agent.kill()
