"""The faster rows of the fault matrix (``benchmarks/faults.py``), asserted.

Each test flies the small sine-tube mission (10 vehicles) once on the whole loopback
stack with one fault, through :func:`columba.gcs.harness.fly_under_fault` (the code the
benchmark runs), and asserts what the issue expects of every row: no conflict, no
obstacle contact and no disc leaving the tube, the mission completed or ended in a
stated safe state (every vehicle landed or holding, with the daemon's reasons), the
daemon's status answered within 2 s throughout (deliberate outages of the daemon or
the router aside), and nothing stored lost (the mission, its plan, start command,
final phase, result and metrics, a tlog per vehicle).

The daemon's kill -9 and restart is the matrix's ``daemon-kill`` row only (36 s here);
``tests/e2e/test_failures.py`` kills and restarts the daemon mid-flight and checks the
completed verdict against the tlogs.
"""

from __future__ import annotations

import json

import pytest

from columba.gcs.harness import FaultFlight, LoopbackStack, StatusWatch, fly_under_fault

pytestmark = pytest.mark.timeout(200)

MISSION = "sine_tube.toml"
VICTIM = 9  # Table 1: a third-level follower that leads nobody, in the middle of the swarm
STATUS_BOUND_S = 2.0
FLIGHT_TIMEOUT_S = 120.0  # start command to verdict; the mission's own limits end it sooner


def assert_row_as_expected(flight: FaultFlight, *, must_complete: bool) -> None:
    assert flight.error is None, flight.error
    r = flight.result
    assert r, f"no result: {flight.final}"
    assert r["conflicts"] == 0, r
    assert r.get("obstacle_contacts", 0) == 0, r
    assert r.get("disc_exits", 0) == 0 and r["tube_exits"] == 0, r
    assert r["min_separation_m"] is not None and r["min_separation_m"] > r["conflict_distance_m"], r
    if must_complete:
        assert r["completed"] and r["finished"] == r["count"], r
    elif not r["completed"]:  # a stated safe state: reasons given, every vehicle landed or holding
        assert r["failures"] and all(f.get("kind") for f in r["failures"]), r
        assert flight.end_state and not flight.end_state["flying"], flight.end_state
    assert flight.end_state["flying"] == [], flight.end_state
    assert flight.status_queries > 20
    assert flight.status_unanswered == 0
    assert flight.status_worst_s <= STATUS_BOUND_S, flight.status_worst_s
    assert flight.store_problems == []


def test_twenty_percent_loss_on_every_link_completes_or_ends_safe(stack, tmp_path) -> None:
    stats = tmp_path / "sim-stats.json"
    s = stack(MISSION, sim_args=("--loss", "0.2", "--link-seed", "1", "--stats-file", str(stats)))
    flight = fly_under_fault(s, timeout_s=FLIGHT_TIMEOUT_S)
    assert_row_as_expected(flight, must_complete=False)
    link = json.loads(stats.read_text())["link"]  # written by the simulator at exit
    dropped = sum(v for d in link.values() for k, v in d.items() if k.startswith("dropped"))
    assert dropped > 1000, link  # the loss really was there


def test_law_exception_in_one_agent_holds_it_and_ends_safe(stack) -> None:
    s = stack(MISSION, agent_args=("--fault", f"law-raise:2:{VICTIM}"))  # in vehicle 9's agent only
    flight = fly_under_fault(s, timeout_s=FLIGHT_TIMEOUT_S)
    assert_row_as_expected(flight, must_complete=False)


def test_router_restart_mid_flight_the_mission_completes_or_ends_safe(stack) -> None:
    def fault(st: LoopbackStack, watch: StatusWatch) -> str:
        with watch.outage():
            st.restart_router(down_s=1.0)
            st.client(timeout_s=60.0).close()
        return "router restart"

    s = stack(MISSION, router=True)
    assert "--zenoh-connect" in s.procs["gcs"].argv  # the daemon is a client of the router process
    flight = fly_under_fault(s, fault, timeout_s=FLIGHT_TIMEOUT_S)
    assert flight.fault_note.startswith("router restart")
    assert_row_as_expected(flight, must_complete=False)
