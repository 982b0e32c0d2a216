"""The offline simulator and the passage metrics, on the shipped scenarios."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from columba.planner.mission.loading import load_mission
from columba.planner.mission.schema import FormationSpec
from columba.planner.swarm.control import DEFAULTS, PAPER, ControlParams
from columba.planner.swarm.dynamics import filtered_position
from columba.planner.swarm.hierarchy import Hierarchy
from columba.planner.swarm.metrics import PassageRecorder, _crossing_time, lower_bounds
from columba.planner.swarm.simulation import simulate
from columba.planner.tube import Tube

CONFIGS = Path(__file__).resolve().parents[3] / "configs"


@pytest.fixture(scope="module")
def fig6():
    mission = load_mission(CONFIGS / "paper_fig6.toml")
    return mission, simulate(mission)


def test_paper_fig6_with_the_papers_parameters(fig6) -> None:
    """Section 5.1: completes, no exits, min separation above r_p (the paper's own
    criterion) and boundary distance above 0.4 m.  Against 2 r_p the paper's
    parameters do let discs overlap -- reported, not hidden."""
    mission, r = fig6
    assert r.params.barrier == "paper" and (r.params.r_c, r.params.r_d, r.params.r_p) == (0.4, 0.4, 0.25)
    assert r.hierarchy == Hierarchy.table1()
    m = r.metrics
    assert m["completed"] and m["tube_exits"] == 0
    assert m["min_separation_m"] > r.params.r_p and m["conflicts_rp"] == 0
    assert m["min_boundary_clearance_m"] > 0.4
    assert m["pass_through_time_s"] >= m["lower_bound_time_s"]
    # the honest 2 r_p figure: closer than two touching discs
    assert m["min_separation_m"] < 2 * r.params.r_p and m["conflicts"] > 0


@pytest.mark.parametrize("name", ["sine_tube.toml", "paper_table2.toml"])
def test_columba_defaults_fly_the_shipped_missions_without_conflict(name: str) -> None:
    mission = load_mission(CONFIGS / name)
    assert all(getattr(mission.controller, f) is None for f in ("k1", "r_p", "r_s", "r_c", "v_max"))
    r = simulate(mission)
    assert r.params == DEFAULTS
    m = r.metrics
    assert m["completed"], m
    assert m["conflicts"] == 0 and m["min_separation_m"] >= 2 * DEFAULTS.r_p, m
    assert m["tube_exits"] == 0 and m["min_boundary_clearance_m"] > 0, m
    assert m["pass_through_time_s"] >= m["lower_bound_time_s"]


def test_defaults_with_50_ms_old_neighbour_states_at_20_hz() -> None:
    mission = load_mission(CONFIGS / "sine_tube.toml")
    r = simulate(mission, latency_s=0.05)
    assert r.params.dt == 0.05
    m = r.metrics
    assert m["completed"] and m["conflicts"] == 0 and m["tube_exits"] == 0, m


@pytest.mark.parametrize("name", ["sine_tube.toml", "paper_table2.toml"])
def test_defaults_like_the_mavlink_stack_flies_them(name: str) -> None:
    """The MAVLink simulator limits acceleration to 15 m/s^2; an agent sees its own state
    ~30 ms late and the others' ~50 ms late (extrapolated by their velocity)."""
    mission = load_mission(CONFIGS / name)
    r = simulate(mission, latency_s=0.05, own_latency_s=0.03, a_max=15.0)
    m = r.metrics
    assert m["completed"] and m["conflicts"] == 0 and m["tube_exits"] == 0, m


def test_same_inputs_same_run_and_the_seed_moves_the_jitter() -> None:
    tube = Tube.from_samples([[0.0, 0.0], [12.0, 0.0]], [1.5, 1.5])
    spec = FormationSpec(spacing_m=0.9, jitter_m=0.1)
    a = simulate(tube=tube, count=6, formation=spec, seed=3)
    b = simulate(tube=tube, count=6, formation=spec, seed=3)
    c = simulate(tube=tube, count=6, formation=spec, seed=4)
    assert a.metrics == b.metrics
    np.testing.assert_array_equal(a.positions, b.positions)
    assert not np.allclose(a.positions[0], c.positions[0])
    assert a.seed == 3


def test_recorded_states_follow_the_vehicle_model() -> None:
    """xi = p + v / l moves exactly at the held command: its displacement over a control
    period never exceeds v_max * dt."""
    tube = Tube.from_samples([[0.0, 0.0], [10.0, 0.0]], [1.5, 1.5])
    r = simulate(tube=tube, count=5, formation=FormationSpec(spacing_m=0.9))
    xi = filtered_position(r.positions.reshape(-1, 2), r.velocities.reshape(-1, 2), DEFAULTS.gain_l)
    xi = xi.reshape(r.positions.shape)
    steps = np.linalg.norm(np.diff(xi, axis=0), axis=2)
    dts = np.diff(r.times_s)
    assert np.all(steps <= DEFAULTS.v_max * dts[:, None] + 1e-9)
    assert np.all(np.linalg.norm(r.velocities, axis=2) <= DEFAULTS.v_max + 1e-9)


def test_a_lone_vehicle_takes_about_the_distance_over_v_max() -> None:
    tube = Tube.from_samples([[0.0, 0.0], [30.0, 0.0]], [1.0, 1.0])
    r = simulate(tube=tube, count=1, params=PAPER)
    m = r.metrics
    travel = 30.0 - r.positions[0, 0, 0]
    # velocity lag of a first-order vehicle from rest: about 1 / l behind the command
    assert m["pass_through_time_s"] == pytest.approx(travel / PAPER.v_max + 1.0 / PAPER.gain_l, abs=0.05)
    assert m["lower_bound_time_s"] == pytest.approx(travel / PAPER.v_max, abs=1e-6)


def test_flocking_runs_through_the_same_simulator(fig6) -> None:
    mission, _ = fig6
    r = simulate(mission, controller="flocking")
    assert r.controller == "flocking" and r.flocking is not None
    assert r.to_dict()["controller"] == "flocking"
    assert np.all(np.linalg.norm(r.velocities, axis=2) <= r.params.v_max + 1e-9)


def test_time_limit_stops_an_unfinished_run() -> None:
    tube = Tube.from_samples([[0.0, 0.0], [60.0, 0.0]], [1.0, 1.0])
    r = simulate(tube=tube, count=3, time_limit_s=2.0)
    assert not r.completed and r.metrics["pass_through_time_s"] is None
    assert r.metrics["simulated_time_s"] == pytest.approx(2.0)


# ---------------------------------------------------------------- the recorder itself
def _recorder(n: int) -> PassageRecorder:
    tube = Tube.from_samples([[0.0, 0.0], [10.0, 0.0]], [1.0, 1.0])
    return PassageRecorder(tube, tuple(range(1, n + 1)), r_p=0.25, v_max=2.0,
                           start=np.column_stack([np.linspace(1, 2, n), np.zeros(n)]))


def test_conflicts_count_pair_events_not_samples() -> None:
    rec = _recorder(3)
    far = np.array([[1.0, 0.0], [3.0, 0.0], [6.0, 0.0]])
    close = np.array([[1.0, 0.0], [1.4, 0.0], [6.0, 0.0]])  # pair (1, 2) at 0.4 < 2 r_p
    very = np.array([[1.0, 0.0], [1.2, 0.0], [6.0, 0.0]])  # and 0.2 < r_p
    t = 0.0
    for frame in (far, close, close, very, close, far, close, far):
        rec.observe(t, frame)
        t += 0.1
    s = rec.summary()
    assert s["conflicts"] == 2  # entered twice
    assert s["conflicts_rp"] == 1
    assert s["min_separation_m"] == pytest.approx(0.2)
    assert s["min_separation_time_s"] == pytest.approx(0.3)
    assert s["min_separation_pair"] == [1, 2]


def test_exits_boundary_and_pass_through() -> None:
    rec = _recorder(2)
    rec.observe(0.0, np.array([[1.0, 0.0], [2.0, 0.5]]))
    rec.observe(1.0, np.array([[5.0, 1.2], [6.0, 0.0]]))  # vehicle 1 outside by 0.2 m
    rec.observe(2.0, np.array([[10.5, 0.0], [9.0, 0.9]]))  # 1 passed
    rec.observe(3.0, np.array([[12.0, 3.0], [10.2, 0.0]]))  # beyond the line: no longer in the tube
    s = rec.summary()
    assert s["tube_exits"] == 1 and s["exited_vehicles"] == [1]
    assert s["min_boundary_clearance_m"] == pytest.approx(-0.2)
    assert s["completed"] and s["pass_through_time_s"] == 3.0


def test_lower_bounds_distance_and_capacity() -> None:
    tube = Tube.from_samples([[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]], [1.0, 0.3, 1.0], spacing=0.01)
    start = np.column_stack([np.linspace(0.5, 3.0, 6), np.zeros(6)])
    dist, cap = lower_bounds(tube, start, v_max=2.0, r_p=0.25)
    assert dist == pytest.approx(9.5 / 2.0)
    # narrowest section at x = 5, 0.6 m wide: the front vehicle's 2 m to it, the
    # section's 4.7 m to the line, and the packing-limited crossing of all six
    assert cap == pytest.approx((2.0 + 4.7) / 2.0 + _crossing_time(6, 0.6, 2.0, 0.5), rel=1e-3)
    times = [_crossing_time(n, 0.6, 2.0, 0.5) for n in (1, 2, 10, 100)]
    assert times[0] == 0.0 and times == sorted(times) and times[-1] > times[-2] > 0
    assert _crossing_time(100, 2.0, 2.0, 0.5) < times[-1]  # a wider section passes faster


def test_params_from_a_mission_fill_with_the_chosen_preset() -> None:
    mission = load_mission(CONFIGS / "paper_fig6.toml")
    params = ControlParams.from_spec(mission.controller)
    assert params.filter_gamma is None and params.pair_cap is None  # PAPER's, not DEFAULTS'
    assert params.saturation == "priority" and params.exit_distance_m == 3.0
