"""Replanning in flight, the pure parts: the mission edits, the new tube from where the
swarm is, the store's plan history, the monitor's switch and the agent's hold-first."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from columba.gcs.daemon import replan
from columba.gcs.daemon.compile import compile_mission, compile_replan, read_mission
from columba.gcs.daemon.monitor import SafetyMonitor
from columba.gcs.daemon.store import Store
from columba.gcs.protocol import AgentState, version_code
from columba.planner.mission.geometry import Obstacles
from columba.planner.mission.schema import MissionError

CONFIGS = Path(__file__).resolve().parents[3] / "configs"
CORRIDOR = (CONFIGS / "corridor.toml").read_text()


@pytest.fixture(scope="module")
def flying():
    """The corridor mission's plan and a swarm of 4 flying 3-4.5 m down its tube."""
    mission = read_mission(CORRIDOR, "corridor.toml")
    plan = compile_mission(mission, "corridor.toml", issued_at=0.0).plan
    tube = plan.tube.to_tube()
    along = {1: 4.5, 2: 4.0, 3: 3.5, 4: 3.0}
    lateral = {1: 0.0, 2: 0.4, 3: -0.4, 4: 0.0}
    positions = {i: (float(tube.point_at(a)[0]), float(tube.point_at(a)[1] + lateral[i])) for i, a in along.items()}
    return mission, plan, tube, positions, along


def t2_radius_holds(tube, xy, r_p: float) -> bool:
    """The disc of radius ``r_p`` at ``xy`` is inside ``tube``."""
    return bool(tube.project(np.array(xy)).boundary_distance[0] >= r_p)


def _clear(tube, obstacles: Obstacles) -> float:
    """The smallest gap between a centre-line sample's disc of its radius and an obstacle."""
    return float(np.min(obstacles.distance(tube.centerline) - tube.radius))


# ------------------------------------------------------------------ input
@pytest.mark.parametrize("x, y, r, why", [
    (40.0, 0.0, 1.0, "outside environment.bounds"),
    (math.nan, 0.0, 1.0, "finite"),
    (5.0, 0.0, math.inf, "finite"),
    (5.0, 0.0, -1.0, "positive"),
])
def test_a_bad_obstacle_is_refused_naming_the_field(x, y, r, why) -> None:
    with pytest.raises(MissionError) as err:
        replan.add_obstacle(CORRIDOR, "cli", x, y, r)
    assert err.value.field == "obstacle" and why in str(err.value)


@pytest.mark.parametrize("x, y, why", [
    (50.0, 0.0, "outside environment.bounds"),
    (math.nan, 1.0, "finite"),
])
def test_a_bad_goal_is_refused_naming_the_field(x, y, why) -> None:
    with pytest.raises(MissionError) as err:
        replan.move_goal(CORRIDOR, "cli", x, y)
    assert err.value.field == "route.goal" and why in str(err.value)


def test_a_goal_inside_an_obstacle_is_refused() -> None:
    text = replan.add_obstacle(CORRIDOR, "cli", 12.0, 2.0, 1.0).text
    with pytest.raises(MissionError) as err:
        replan.move_goal(text, "cli", 12.0, 2.5)
    assert err.value.field == "route.goal" and "inside" in str(err.value)


def test_a_new_file_keeps_the_id_and_the_swarm() -> None:
    current = read_mission(CORRIDOR, "corridor.toml")
    with pytest.raises(MissionError) as err:
        replan.new_file(CORRIDOR.replace('id = "corridor"', 'id = "other"'), "new.toml", current)
    assert err.value.field == "id"
    with pytest.raises(MissionError) as err:
        replan.new_file(CORRIDOR.replace("count = 4", "count = 5"), "new.toml", current)
    assert err.value.field == "swarm.count"
    with pytest.raises(MissionError) as err:  # a given tube has nothing to replan
        replan.new_file((CONFIGS / "sine_tube.toml").read_text().replace('"sine-tube"', '"corridor"')
                        .replace("count = 10", "count = 4").replace('hierarchy = "table1"', 'hierarchy = "auto"'),
                        "new.toml", current)
    assert err.value.field == "tube"


def test_the_changed_text_is_the_mission_plus_the_change() -> None:
    for name in ("paper_table2.toml", "corridor.toml"):
        text = (CONFIGS / name).read_text()
        data = tomllib.loads(text)
        assert tomllib.loads(replan.dumps_toml(data, "header")) == data  # the writer loses nothing
    new = tomllib.loads(replan.add_obstacle(CORRIDOR, "cli", 9.0, 0.2, 0.8).text)
    assert new["environment"]["obstacles"] == [{"center": [9.0, 0.2], "radius": 0.8}]
    assert tomllib.loads(replan.move_goal(CORRIDOR, "cli", 16.0, 2.5).text)["route"]["goal"] == [16.0, 2.5]


# ------------------------------------------------------------------ the new tube
def test_an_obstacle_ahead_gives_a_tube_from_the_swarm_around_it(flying) -> None:
    mission, plan, tube, positions, along = flying
    update = replan.add_obstacle(CORRIDOR, "cli", 9.0, 0.2, 0.8)
    new = compile_replan(update, plan, positions, along, issued_at=1.0, source="cli")
    t2 = new.plan.tube.to_tube()
    obstacles = Obstacles.from_environment(update.mission.environment)
    # obstacle-free at the clearance: every centre-line sample's disc of its radius is clear,
    # and the radius never goes below tube.min_radius_m
    assert _clear(t2, obstacles) >= -1e-6
    assert t2.min_radius >= mission.tube.min_radius_m - 1e-9
    # it starts behind the rearmost vehicle and ends at the goal
    assert t2.project(np.array(positions[4])).along[0] > 0.5
    assert np.allclose(t2.end, mission.route.goal, atol=1e-3)
    # where the swarm is, it is the old tube: every disc inside, the centre line within a mm
    assert new.summary["hold"] == []
    for p in positions.values():
        proj = t2.project(np.array(p))
        assert proj.boundary_distance[0] > plan.controller.r_p
        assert abs(proj.offset[0] - tube.project(np.array(p)).offset[0]) < 1e-3
    # the same vehicles and roles, each starting where it is now; the plan is the next version
    assert [v.sysid for v in new.plan.vehicles] == [v.sysid for v in plan.vehicles]
    assert [v.leaders for v in new.plan.vehicles] == [v.leaders for v in plan.vehicles]
    assert {v.sysid: v.start_xy for v in new.plan.vehicles} == positions
    assert new.plan.version == plan.version + 1 and new.plan.controller == plan.controller


def test_a_moved_goal_gives_a_tube_to_the_new_goal(flying) -> None:
    mission, plan, tube, positions, along = flying
    update = replan.move_goal(CORRIDOR, "cli", 16.0, 2.5)
    t2 = compile_replan(update, plan, positions, along, issued_at=1.0, source="cli").plan.tube.to_tube()
    assert np.allclose(t2.end, (16.0, 2.5), atol=1e-3)
    # where the swarm is the radius is the old one: the new route's fit does not narrow it
    for p in positions.values():
        proj = t2.project(np.array(p))
        assert proj.radius[0] >= tube.project(np.array(p)).radius[0] - 1e-3
    assert all(t2.project(np.array(p)).boundary_distance[0] > plan.controller.r_p for p in positions.values())


def test_a_vehicle_inside_the_new_obstacles_clearance_holds_first(flying) -> None:
    mission, plan, tube, positions, along = flying
    # dropped just beside vehicle 3 (at y = -0.4): the tube's wall (the obstacle's surface,
    # 0.63 m from the centre line) runs through its disc; the others' discs are clear
    x3, y3 = positions[3]
    update = replan.add_obstacle(CORRIDOR, "cli", x3, y3 - 0.73, 0.5)
    new = compile_replan(update, plan, positions, along, issued_at=1.0, source="cli")
    assert 3 in new.summary["hold"] and 1 not in new.summary["hold"]
    obstacles = Obstacles.from_environment(update.mission.environment)
    assert _clear(new.plan.tube.to_tube(), obstacles) >= -1e-6
    # its way back in: a centre-line point of the new tube, reached clear of every obstacle
    way = {v.sysid: v.rejoin_xy for v in new.plan.vehicles}
    assert way[1] is None and way[3] is not None and new.summary["no_way_back"] == []
    start = float(obstacles.distance(np.array(positions[3]))[0])  # the disc overlaps it by 2 cm ...
    assert start < 0.25 and float(obstacles.segment_clearance(np.array(positions[3]), np.array(way[3]))) >= start - 1e-6
    assert t2_radius_holds(new.plan.tube.to_tube(), way[3], 0.25)  # ... the way leads onto the centre line


def test_an_update_that_closes_every_route_is_no_route(flying) -> None:
    mission, plan, tube, positions, along = flying
    update = replan.add_obstacle(CORRIDOR, "cli", 10.0, 0.0, 4.5)  # the whole corridor
    with pytest.raises(replan.NoRoute) as err:
        compile_replan(update, plan, positions, along, issued_at=1.0, source="cli")
    assert "no route" in err.value.reason
    # the obstacle over the whole swarm: not even a start
    with pytest.raises(replan.NoRoute):
        compile_replan(replan.add_obstacle(CORRIDOR, "cli", 4.0, 0.0, 3.0), plan, positions, along,
                       issued_at=1.0, source="cli")


# ------------------------------------------------------------------ the store and the wire
def test_the_store_keeps_every_plan_version_and_the_log(tmp_path, flying) -> None:
    mission, plan, tube, positions, along = flying
    store = Store(tmp_path / "gcs.sqlite3")
    try:
        v1 = store.save_plan(mission_id="corridor", name="c", toml=CORRIDOR, sha256="a",
                             plan=plan.model_dump(mode="json"), summary={}, now=1.0)
        store.set_phase("corridor", "flying", now=2.0, started_at=2.0, metrics={"samples": 5})
        update = replan.add_obstacle(CORRIDOR, "cli", 9.0, 0.2, 0.8)
        new = compile_replan(update, plan, positions, along, issued_at=3.0, source="cli")
        v2 = store.save_replan(mission_id="corridor", kind="obstacle", name="c", toml=update.text, sha256="b",
                               plan=new.plan.model_dump(mode="json"), summary=new.summary, from_version=v1, now=3.0)
        store.note_replan_failure(mission_id="corridor", kind="obstacle", from_version=v2, reason="no route: x",
                                  detail={"obstacle": [10, 0, 4.5]}, toml=update.text, now=4.0)
        record = store.mission("corridor")
        assert (v1, v2) == (1, 2) and store.plan_versions("corridor") == [1, 2]
        assert record.version == 2 and record.phase == "flying" and record.started_at == 2.0
        assert record.metrics == {"samples": 5} and record.toml == update.text
        assert store.plan("corridor", 1).plan["tube"] == plan.model_dump(mode="json")["tube"]  # v1 stays
        log = store.replans("corridor")
        assert [(e["from_version"], e["version"], e["ok"]) for e in log] == [(1, 2, True), (2, None, False)]
        assert log[1]["reason"] == "no route: x"
    finally:
        store.close()


def test_an_agent_state_carries_the_plan_version() -> None:
    for version in (None, 1, 7, 255, 256, 1000):
        flags = AgentState.flags_with_plan(0b1011, version)
        state = AgentState.decode(AgentState(3, 1.0, (0, 0), (0, 0), (0, 0), flags=flags).encode())
        assert state.plan_code == version_code(version) and state.flags & 0xFF == 0b1011
        assert state.finished  # the low flags read as before
    assert version_code(256) == 1 and version_code(None) == 0


# ------------------------------------------------------------------ the monitor and the agent
def test_the_monitor_judges_against_the_version_then_active(flying) -> None:
    mission, plan, tube, positions, along = flying
    update = replan.add_obstacle(CORRIDOR, "cli", *positions[3], 0.3)  # onto vehicle 3
    monitor = SafetyMonitor(tube, r_p=0.25, sysids=[1, 2, 3, 4], obstacles=Obstacles.from_environment(mission.environment))
    monitor.activate()
    for t in (0.0, 0.05):
        for i, (x, y) in positions.items():
            monitor.observe(i, t, y, x, -2.0)  # NED: north = y, east = x
        monitor.evaluate(t)
    new_tube = tube  # the same tube, the new obstacle: a contact the operator made, not the flight
    outside = monitor.switch_plan(new_tube, Obstacles.from_environment(update.mission.environment), version=2,
                                  now_s=0.06)
    assert outside == [] and monitor.plan_version == 2
    monitor.evaluate(0.1)
    assert monitor.obstacle_contacts == 0 and monitor.metrics()["plan_version"] == 2
    assert monitor.passage.min_disc_obstacle_gap_m < 0  # measured all the same
    # moved off and back onto it: that approach counts
    for t, dx in ((0.2, 1.5), (0.3, 0.0)):
        x, y = positions[3]
        monitor.observe(3, t, y, x + dx, -2.0)
        monitor.evaluate(t)
    assert monitor.obstacle_contacts == 1
    assert [e["kind"] for e in monitor.events].count("plan_switch") == 1


def test_an_agent_outside_the_new_tube_holds_then_steps_back_in(flying) -> None:
    from columba.gcs.agent.agent import Agent, Heard, PendingStep
    from columba.gcs.agent.link import Telemetry

    mission, plan, tube, positions, along = flying
    agent = Agent(3, None, Heard(), lambda _b: None)  # the law alone: no link
    agent.set_plan(plan)
    agent.phase = "flying"
    p = np.array([5.0, -1.3])  # inside the old tube (radius 1.2) by its centre, not by its disc
    new = compile_replan(replan.add_obstacle(CORRIDOR, "cli", 5.0, -2.7, 0.6), plan, {3: tuple(p)}, {3: 5.0},
                         issued_at=1.0, source="cli").plan
    t2 = new.tube.to_tube()
    assert t2.project(p).boundary_distance[0] < plan.controller.r_p  # the new tube does not hold its disc

    def step(v: np.ndarray) -> np.ndarray:
        sample = Telemetry(p_xy=tuple(p), v_xy=tuple(v), altitude_m=2.0, climb_m_s=0.0, received_mono=0.0)
        pending = PendingStep(agent, sample, agent.flight, p, v, p, True, True)
        return agent._rejoin_command(pending, np.array([3.0, 0.0]))

    agent._last_sample = Telemetry(p_xy=tuple(p), v_xy=(3.0, 0.0), altitude_m=2.0, climb_m_s=0.0, received_mono=0.0)
    agent.set_plan(new)
    assert agent.flight.plan.version == 2 and agent.rejoins == 1
    assert np.allclose(step(np.array([3.0, 0.0])), 0.0)  # hold first: zero while it moves
    cmd = step(np.array([0.05, 0.0]))  # at rest: back towards the new centre line, slowly
    foot = t2.project(p).foot[0]
    assert np.hypot(*cmd) <= Agent.REJOIN_SPEED_M_S + 1e-9 and np.dot(cmd, foot - p) > 0.99 * np.hypot(*cmd) * np.hypot(*(foot - p))
    p = foot + (p - foot) * 0.2  # back inside: the law flies it
    assert np.allclose(step(np.zeros(2)), [3.0, 0.0]) and agent._rejoin is None
