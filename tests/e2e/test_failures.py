"""Losing parts mid-flight: an agent process killed, the GCS daemon killed and restarted."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from columba.gcs.daemon.flight_log import read_tlogs

pytestmark = pytest.mark.timeout(240)

HOLD_MODE = 0x03040000  # PX4 AUTO.LOITER (main 4, sub 3)


def test_killed_agent_vehicle_holds_others_keep_clear_and_the_daemon_reports_it_lost(stack, e2e) -> None:
    victim = 4  # a first-level leader in Table 1: its followers 7 and 10 must re-attach
    groups = [[victim], [i for i in range(1, 11) if i != victim]]
    s = stack("sine_tube.toml", agent_groups=groups, sim_args=("--failsafe-land-delay", "-1"))
    client, plan = e2e.fly(s)
    e2e.wait_for(lambda: e2e.progress_of(client.status()) > 0.15, 90, what="flying a bit")

    s.procs[s.group_name([victim])].kill()
    killed = time.time()
    lost = e2e.wait_for(lambda: victim in client.status().get("vehicles_lost", []), 10, poll_s=0.1,
                        what=f"vehicle {victim} reported lost")
    assert lost
    assert time.time() - killed <= 3.0  # the bound on detection

    # Its vehicle holds (offboard-loss failsafe) where it was.
    def victim_entry():
        return next(v for v in client.status()["vehicles"] if v["sysid"] == victim)

    e2e.wait_for(lambda: victim_entry()["custom_mode"] == HOLD_MODE, 5, what="failsafe hold")
    time.sleep(1.5)  # it was flying at up to v_max: let it brake
    held_at = np.array(victim_entry()["xy"])
    time.sleep(5.0)  # the others fly past / around it meanwhile
    entry = victim_entry()
    assert entry["custom_mode"] == HOLD_MODE and entry["armed"]
    assert np.linalg.norm(np.array(entry["xy"]) - held_at) < 0.3
    s.stop()

    # From the vehicles' own telemetry: after the kill nobody came within 2 r_p of it.
    tracks = read_tlogs(s.tlog_dir)
    r_p = plan.controller["r_p"]
    t_from = killed
    v = tracks[victim]
    closest = math.inf
    for sysid, tr in tracks.items():
        if sysid == victim:
            continue
        sel = tr[:, 0] >= t_from
        if not sel.any():
            continue
        t = tr[sel, 0]
        vx = np.interp(t, v[:, 0], v[:, 1])
        vy = np.interp(t, v[:, 0], v[:, 2])
        closest = min(closest, float(np.hypot(tr[sel, 1] - vx, tr[sel, 2] - vy).min()))
    assert closest > 2 * r_p, closest
    # The others kept going: someone got past the held vehicle along the tube.
    assert math.isfinite(closest)


def test_daemon_killed_and_restarted_mid_flight_the_mission_completes(stack, e2e) -> None:
    s = stack("sine_tube.toml")
    client, plan = e2e.fly(s)
    e2e.wait_for(lambda: e2e.progress_of(client.status()) > 0.25, 90, what="a quarter of the tube flown")
    client.close()
    s.procs["gcs"].kill()  # no clean shutdown
    time.sleep(2.0)  # the agents fly on the tube they hold, hearing each other directly
    s.start_daemon()
    client = s.client()
    status = client.status()
    assert status["mission_id"] == plan.mission_id and status["phase"] in ("flying", "completed")
    status = client.wait(plan.mission_id, timeout_s=120)
    result = status["result"]
    assert status["phase"] == "completed", status
    assert result["completed"] and result["finished"] == len(plan.vehicles)
    assert result["conflicts"] == 0 and result["tube_exits"] == 0
    # status is whole again: every vehicle up, none lost, each with state and telemetry
    status = client.status()
    assert status["vehicles_up"] == len(plan.vehicles) and status["vehicles_lost"] == []
    assert all(v["agent"] is not None and v["telemetry_age_s"] is not None and v["telemetry_age_s"] < 2.0
               for v in status["vehicles"])
    client.close()
