"""A vehicle whose agent froze or died mid-flight: lost within 3 s, the swarm gets past
it (or, where the tube is too narrow beside it, the mission ends in a stated safe state
with the reason), judged from the vehicles' own telemetry."""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest

from columba.gcs.daemon.flight_log import read_tlogs
from columba.planner.swarm.detour import passage_room

pytestmark = pytest.mark.timeout(240)

HOLD_MODE = 0x03040000  # PX4 AUTO.LOITER
LAND_MODE = 0x06040000  # PX4 AUTO.LAND


def _entry(status, sysid):
    return next(v for v in status["vehicles"] if v["sysid"] == sysid)


def _closest_after(tracks, victim: int, since: float) -> float:
    v = tracks[victim]
    worst = np.inf
    for sysid, tr in tracks.items():
        if sysid == victim:
            continue
        sel = tr[:, 0] >= since
        t = tr[sel, 0]
        vx, vy = np.interp(t, v[:, 0], v[:, 1]), np.interp(t, v[:, 0], v[:, 2])
        vz = np.interp(t, v[:, 0], v[:, 3]) if tr.shape[1] > 3 else np.zeros_like(t)
        airborne = vz > 0.3 if tr.shape[1] > 3 else np.ones_like(t, bool)  # a landed one is no conflict
        if np.any(airborne):
            worst = min(worst, float(np.hypot(tr[sel, 1][airborne] - vx[airborne],
                                              tr[sel, 2][airborne] - vy[airborne]).min()))
    return worst


@pytest.mark.parametrize("fault, land_delay", [("sigstop", "5"), ("sigkill", "-1")],
                         ids=["frozen-agent-vehicle-lands", "killed-agent-vehicle-holds-in-the-air"])
def test_the_swarm_gets_past_a_vehicle_whose_agent_froze_or_died(stack, e2e, fault: str, land_delay: str) -> None:
    victim = 4  # a first-level leader in Table 1: its followers re-attach
    groups = [[victim], [i for i in range(1, 11) if i != victim]]
    s = stack("sine_tube.toml", agent_groups=groups, sim_args=("--failsafe-land-delay", land_delay))
    client, plan = e2e.fly(s)
    e2e.wait_for(lambda: e2e.progress_of(client.status()) > 0.15, 90, what="flying a bit")

    s.signal_agent(victim, signal.SIGSTOP if fault == "sigstop" else signal.SIGKILL)
    hit = time.time()
    e2e.wait_for(lambda: victim in client.status().get("vehicles_lost", []), 10, poll_s=0.1,
                 what=f"vehicle {victim} reported lost")
    assert time.time() - hit <= 3.0  # the bound, whatever the telemetry says
    entry = _entry(client.status(), victim)
    assert entry["lost_reason"], entry
    if fault == "sigstop":  # its token lives on for the Zenoh lease: the states stopping is what told
        assert entry["lost_reason"].startswith("agent silent"), entry

    # Every other vehicle, from ahead of it and from behind, passes the finishing line --
    # unless it holds in the air where the tube leaves no lane beside it: then the
    # mission ends 'stalled' with that reason (the sine tube is about 3.2 m wide, a
    # vehicle held near its centre line leaves two lanes of about 1.3 m, just under the
    # 1.5 m needed).
    status = client.wait(plan.mission_id, timeout_s=150)
    result = status["result"]
    assert result["lost_vehicles"] == [victim]
    assert result["conflicts"] == 0
    kinds = [f["kind"] for f in result["failures"]]
    assert "time_limit" not in kinds, result["failures"]
    held = _entry(client.status(), victim)
    room = passage_room(plan.tube.to_tube(), np.array([held["xy"]]), plan.controller.to_params())[0]
    if fault == "sigstop" or room.passable:  # landed (no obstacle), or a lane beside it
        assert result["finished"] == len(plan.vehicles) - 1, (room, result)
        assert "stalled" not in kinds, result["failures"]
    else:
        stalled = next(f for f in result["failures"] if f["kind"] == "stalled")
        assert f"vehicle {victim} stands in the tube" in stalled["reason"] and "too narrow" in stalled["reason"]
    s.stop()

    tracks = read_tlogs(s.tlog_dir)
    assert _closest_after(tracks, victim, hit) > 2 * plan.controller.r_p


NARROW = """
id = "narrow"
name = "A straight tube 2.4 m wide: one lane of safety discs beside a vehicle held in its middle is too narrow"
[environment]
bounds = [-2.0, 26.0, -3.0, 3.0]
[route]
start = [0.0, 0.0]
goal = [24.0, 0.0]
[tube.sine]
length_m = 24.0
amplitude_m = 0.0
radius_mean_m = 1.2
radius_amplitude_m = 0.01
[swarm]
count = 6
altitude_m = 2.5
[swarm.formation]
kind = "grid"
spacing_m = 0.8
"""


def test_where_the_tube_is_too_narrow_to_pass_the_mission_ends_stalled_with_the_reason(stack, e2e, tmp_path) -> None:
    """A vehicle held in the air in the middle of a narrow tube blocks the ones behind:
    the daemon ends the mission (stalled, the swarm lands) seconds after the queue
    stopped, not at its time limit, and says which vehicle stands where and why that is
    too narrow."""
    mission = tmp_path / "narrow.toml"
    mission.write_text(NARROW)
    s = stack(str(mission), agent_groups=[[i] for i in range(1, 7)], sim_args=("--failsafe-land-delay", "-1"),
              daemon_args=("--stall-timeout", "5"))
    client, plan = e2e.fly(s)
    e2e.wait_for(lambda: e2e.progress_of(client.status()) > 0.15, 90, what="flying a bit")
    status = client.status()
    victim = max(status["vehicles"], key=lambda v: v["along_m"] or -1.0)["sysid"]  # the front-runner
    s.signal_agent(victim, signal.SIGKILL)
    hit = time.time()
    status = client.wait(plan.mission_id, timeout_s=120)
    ended = time.time() - hit
    result = status["result"]
    kinds = [f["kind"] for f in result["failures"]]
    assert "time_limit" not in kinds, result
    assert result["conflicts"] == 0, result
    held = _entry(client.status(), victim)
    room = passage_room(plan.tube.to_tube(), np.array([held["xy"]]), plan.controller.to_params())[0]
    if room.passable:  # held off-centre, leaving a lane: then everybody must get past
        assert result["finished"] == len(plan.vehicles) - 1, (room, result)
    else:  # blocked: stated, with the reason, seconds after the queue stopped
        stalled = next(f for f in result["failures"] if f["kind"] == "stalled")
        assert f"vehicle {victim} stands in the tube" in stalled["reason"], stalled
        assert "too narrow to pass" in stalled["reason"], stalled
        assert ended < 40.0, ended
        # the stated safe state: every other vehicle lands (LAND mode, or down and disarmed)
        e2e.wait_for(lambda: all(v["custom_mode"] == LAND_MODE or not v["armed"]
                                 for v in client.status()["vehicles"] if v["sysid"] != victim),
                     10, what="the others landing")
    s.stop()
    assert _closest_after(read_tlogs(s.tlog_dir), victim, hit) > 2 * plan.controller.r_p
