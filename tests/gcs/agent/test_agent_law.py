"""The agents of one process stay logically separate when their law runs in one batch.

An agent process computes the law of all its agents whose steps are due together in
one call (``columba.gcs.agent.agent.step_commands``).  What must hold: each agent's command is
exactly the one it computes alone, and that is ``columba.planner.swarm.control.pigeon_command`` of
its own state and its own view of the others -- every other vehicle as heard (fresh
ones carried forward, silent ones as the path they sweep, never-heard ones at their
plan start), never its own reports, and only its own leaders that are not lost.
"""

from __future__ import annotations

import numpy as np
import pytest

from columba.gcs.agent.agent import Agent, AgentConfig, Heard, ParsedPlans, step_commands
from columba.gcs.agent.link import Telemetry
from columba.gcs.clock import ManualClock
from columba.gcs.protocol import FLAG_OFFBOARD, AgentState, SwarmPlan, VehiclePlan
from columba.planner.swarm.control import DEFAULTS, local_commands, pigeon_command
from columba.planner.swarm.hierarchy import Hierarchy
from columba.planner.swarm.neighbours import coast_points, degraded, heard_view
from columba.planner.tube import Tube

NOW = 1_700_000_000.0  # the agents' wall clock [Unix s]


def _setup(seed: int, n: int = 24):
    rng = np.random.default_rng(seed)
    tube = Tube.from_samples([[0.0, 0.0], [12.0, 2.0], [24.0, 0.0]], [2.5, 2.0, 2.5])
    ids = list(range(1, n + 1))
    hier = Hierarchy.auto(ids)
    s = rng.uniform(0.5, 10.0, n)
    p = tube.point_at(s) + rng.uniform(-1.2, 1.2, (n, 2))
    plan = SwarmPlan(
        mission_id="batch", version=1, issued_at=NOW, altitude_m=3.0,
        tube=tube.to_dict(), controller=DEFAULTS.to_dict(),
        vehicles=[VehiclePlan(sysid=i, level=0, leaders=list(hier.leaders[i]), start_xy=tuple(p[i - 1] - [0.3, 0.0]))
                  for i in ids],
    )
    heard = Heard()
    v = rng.normal(scale=1.0, size=(n, 2))
    kind = rng.choice(["fresh", "stale", "never"], size=n, p=[0.7, 0.2, 0.1])
    for k, i in enumerate(ids):
        if kind[k] == "never":
            continue
        # silent ones still coasting or braking: at rest (past coast_s + REST_AFTER_S, 1.3 s)
        # they are also stepped around (planner/swarm/detour.py, its own tests), which
        # the spec below does not model
        age = rng.uniform(0.0, 0.1) if kind[k] == "fresh" else rng.uniform(0.6, 1.25)
        xi = p[k] + v[k] / DEFAULTS.gain_l
        heard.record_state(AgentState(i, NOW - age, tuple(xi), tuple(v[k]), tuple(p[k]), float(s[k]), FLAG_OFFBOARD,
                                tuple(rng.normal(size=2))))
        heard.set_alive(i, kind[k] == "fresh" or rng.random() < 0.5)
    return tube, plan, heard, p, v, ids, kind


def _agents(plan, heard, ids, p, v):
    plans = ParsedPlans()
    clock = ManualClock(wall_s=NOW)
    out = []
    for k, i in enumerate(ids):
        a = Agent(i, None, heard, lambda _b: None, AgentConfig(), clock=clock, plans=plans)
        a.stepper = lambda _a: None  # steps are run by the test
        a.set_plan(plan)
        a.phase = "flying"
        a.on_telemetry(Telemetry(tuple(p[k]), tuple(v[k]), 3.0, 0.0, clock.monotonic()))
        out.append(a)
    return out


@pytest.mark.parametrize("seed", range(6))
def test_a_batch_gives_each_agent_the_command_it_computes_alone(seed: int) -> None:
    tube, plan, heard, p, v, ids, kind = _setup(seed)
    agents = _agents(plan, heard, ids, p, v)
    # the agents this process runs: every other vehicle (the rest are heard only)
    mine = agents[::2]
    steps = [a.begin_step() for a in mine]
    assert all(st.wants_law for st in steps)
    batch = step_commands(steps)
    alone = [step_commands([st])[0] for st in steps]
    np.testing.assert_allclose(np.array(batch), np.array(alone), rtol=0, atol=1e-12)

    # ... and alone is the law of the agent's own view, built here from the spec
    config = AgentConfig()
    flight = agents[0].flight
    view = heard_view(heard, flight.ids, flight.starts, NOW, stale_after_s=config.stale_after_s,
                      coast_s=config.coast_s, gain_l=flight.params.gain_l)
    starts = {vp.sysid: np.array(vp.start_xy) for vp in plan.vehicles}
    for st, cmd in zip(steps, batch):
        me = st.agent.sysid
        nb, lost, ages = [], set(), [0.0]
        for k, j in enumerate(ids):
            age = NOW - heard.stamp[j]
            if np.isfinite(age) and age <= config.stale_after_s and heard.alive[j]:
                ages.append(age)  # the oldest fresh state sets the latency margin, own included
        # its own reports stay in the list, marked as its own (skipped by the law), and
        # the points come in the view's order (every vehicle's point, then the silent
        # ones' later coast points): the law's safety filter resolves near-equal
        # constraints in source order, and a silent vehicle's three coast points can lie
        # within millimetres of each other
        nb_id, later, later_id = [], [[], []], []
        for k, j in enumerate(ids):
            age = NOW - heard.stamp[j]
            nb_id.append(j)
            if np.isfinite(age) and age <= config.stale_after_s and heard.alive[j]:
                nb.append(heard.xi[j] + heard.v_cmd[j] * age)  # in offboard: on the command it sent
                continue
            if j != me:
                lost.add(j)
            if not np.isfinite(age):
                nb.append(starts[j])
                continue
            pts = coast_points(heard.p[j:j + 1], heard.v[j:j + 1], heard.v_cmd[j:j + 1], np.array([age]),
                               DEFAULTS.gain_l, config.coast_s)
            nb.append(pts[0][0])
            later[0].append(pts[1][0])
            later[1].append(pts[2][0])
            later_id.append(j)
        nb = [*nb, *later[0], *later[1]]
        nb_id = [*nb_id, *later_id, *later_id]
        h = Hierarchy.from_leaders({vp.sysid: tuple(vp.leaders) for vp in plan.vehicles})
        for j in sorted(lost):
            h = h.without(j)
        leaders = [le for le in h.leaders.get(me, ()) if le not in lost]
        lx = np.array([heard.xi[le] + heard.v_cmd[le] * (NOW - heard.stamp[le]) for le in leaders]).reshape(-1, 2)
        lv = heard.v[leaders].reshape(-1, 2)
        # the tube as the agent holds it (parsed from the plan message: rounded to 1 um)
        params = degraded(DEFAULTS, max(s.hold_s for s in steps), max(ages))
        assert params.latency_margin_s >= max(ages) and params.dt == DEFAULTS.dt
        want = local_commands(np.array([st.xi]), np.array([st.v]), st.flight.tube, params,
                              agent_ids=np.array([me]), sources_xi=np.array(nb), sources_id=np.array(nb_id),
                              leader_owner=np.zeros(len(lx), dtype=np.intp), leaders_xi=lx, leaders_v=lv,
                              finished=np.array([False]))[0]
        np.testing.assert_allclose(cmd, want, rtol=0, atol=1e-9)
        assert view.lost - {me} == lost


def test_an_agent_never_avoids_its_own_reports() -> None:
    """Its own last state, heard back on Zenoh, stands where the vehicle is: were it not
    skipped, the agent would be repelled by itself (the barrier is huge at gap 0)."""
    tube, plan, heard, p, v, ids, kind = _setup(7, n=2)
    for k, i in enumerate(ids):
        xi = p[k] + v[k] / DEFAULTS.gain_l
        heard.record_state(AgentState(i, NOW, tuple(xi), tuple(v[k]), tuple(p[k]), 1.0, FLAG_OFFBOARD, (0.0, 0.0)))
        heard.set_alive(i, True)
    a = _agents(plan, heard, ids, p, v)[0]
    st = a.begin_step()
    got = step_commands([st])[0]
    other = np.array([heard.xi[2]])
    lv = heard.v[[2]] if 2 in plan.vehicles[0].leaders else np.zeros((0, 2))
    lx = other if len(lv) else np.zeros((0, 2))
    want = pigeon_command(st.xi, st.v, st.flight.tube, DEFAULTS, neighbours_xi=other, leaders_xi=lx, leaders_v=lv,
                          finished=False)
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_a_late_loop_makes_the_law_more_cautious_never_less() -> None:
    """Held longer than dt, or hearing older states than planned for, the safety filter
    is given the measured hold time and age (rounded up), so its per-step bound still
    holds; on time, the plan's parameters are used unchanged."""
    assert degraded(DEFAULTS, 0.05, 0.03) is DEFAULTS
    late = degraded(DEFAULTS, 0.083, 0.21)
    assert late.dt == pytest.approx(0.085) and late.latency_margin_s == pytest.approx(0.21)
    assert late.v_max * late.dt == pytest.approx(DEFAULTS.v_max * DEFAULTS.dt)  # no further per step
    assert degraded(DEFAULTS, 0.083, 0.21) is late  # cached: one kernel parameter set per level
    # the filter then allows less approach speed towards a neighbour per step
    tube = Tube.from_samples([[0.0, 0.0], [20.0, 0.0]], [3.0, 3.0])
    xi, nb = np.array([5.0, 0.0]), np.array([[6.2, 0.0]])
    none = np.zeros((0, 2))
    on_time = pigeon_command(xi, np.zeros(2), tube, DEFAULTS, neighbours_xi=nb, leaders_xi=none, leaders_v=none)
    slow = pigeon_command(xi, np.zeros(2), tube, late, neighbours_xi=nb, leaders_xi=none, leaders_v=none)
    assert 0 <= slow[0] < on_time[0]


def test_the_disturbance_unseen_over_the_links_round_trip_grows_the_position_margin() -> None:
    """The Smith predictor carries the own commands over the round trip, not the wind: a
    plan that declares a disturbance keeps ``w x rtt`` more per vehicle (rounded up to
    10 ms); a calm plan is unchanged by any round trip."""
    import dataclasses

    assert degraded(DEFAULTS, 0.05, 0.03, 0.4) is DEFAULTS  # calm: nothing to add
    gusty = dataclasses.replace(DEFAULTS, position_margin_m=0.02, disturbance_m_s=1.25)
    assert degraded(gusty, 0.05, 0.03, 0.0) is gusty
    slow_link = degraded(gusty, 0.05, 0.03, 0.161)
    assert slow_link.position_margin_m == pytest.approx(0.02 + 1.25 * 0.17)
    assert slow_link.v_max == gusty.v_max and slow_link.dt == gusty.dt


def test_the_station_held_before_the_go_is_the_averaged_position_not_one_noisy_sample() -> None:
    """Standing on the ground, the station is the position averaged over 0.5 s: one sample
    of 0.02 m noise put stations of Table 2's 0.55 m pack up to 0.05 m closer (a conflict
    at 0.499 m while climbing).  A vehicle that moved restarts the average; in the air (a
    resumed flight) the station is where it is."""
    rng = np.random.default_rng(4)
    clock = ManualClock(wall_s=NOW)
    agent = Agent(1, None, Heard(), lambda _b: None, AgentConfig(), clock=clock)
    agent.stepper = lambda _a: None
    truth = np.array([3.0, 4.0])
    last = None
    for k in range(60):  # 2 s at 30 Hz
        last = truth + rng.normal(scale=0.02, size=2)
        agent.on_telemetry(Telemetry(tuple(last), (0.0, 0.0), 0.0, 0.0, k / 30.0))
    station = agent._station(standing=True)
    assert np.linalg.norm(station - truth) < 0.01
    np.testing.assert_allclose(agent._station(standing=False), last)
    moved = truth + [1.0, 0.0]
    agent.on_telemetry(Telemetry(tuple(moved), (0.0, 0.0), 0.0, 0.0, 61 / 30.0))
    np.testing.assert_allclose(agent._station(standing=True), moved)
