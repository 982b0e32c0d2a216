"""The capacity bound (planner/swarm/capacity.py) against hand-computed cases, the lane
pattern it counts as a real arrangement, and the bound in ``columba simulate --json``."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.distance import pdist

from columba.planner.swarm.capacity import capacity_bound, lanes_across
from columba.planner.tube import Tube

CONFIGS = Path(__file__).resolve().parents[3] / "configs"
R_P, V = 0.25, 3.0
D = 2 * R_P


@pytest.mark.parametrize(
    ("width", "lanes", "gap", "headway", "per_s"),
    [
        (0.5, 1, 0.0, 0.5, 6.0),  # exactly one disc wide: single file, d / v apart
        (0.8, 2, 0.3, 0.8, 7.5),  # Table 2's waist: band 0.3 m, zigzag 2 sqrt(0.25 - 0.09) = 0.8 m
        (0.5 + math.sqrt(3) / 2 * D, 2, math.sqrt(3) / 2 * D, 0.5, 12.0),  # hexagonal rows: P = d
        (2.0, 7, 0.25, math.sqrt(3) / 2, 7 * 3 / (math.sqrt(3) / 2)),  # 7 lanes d/2 apart beat 4 at P = d
        (3.2, 7, 0.45, 0.5, 42.0),  # the sine tube's waist: 7 hexagonal lanes
        (0.4, 0, 0.0, math.inf, 0.0),  # narrower than a disc: nothing passes
    ],
)
def test_lanes_across_hand_computed_sections(width: float, lanes: int, gap: float, headway: float,
                                             per_s: float) -> None:
    got = lanes_across(width, R_P, V)
    assert got.lanes == lanes
    assert got.lane_gap_m == pytest.approx(gap)
    assert got.headway_m == pytest.approx(headway)
    assert got.vehicles_per_s == pytest.approx(per_s)


@pytest.mark.parametrize("width", [0.5, 0.55, 0.8, 1.0, 1.3, 2.0, 3.2, 4.7])
def test_the_lane_pattern_is_a_real_arrangement(width: float) -> None:
    """The counted lanes, laid out for 6 headways, keep every centre 2 r_p from every
    other and every disc inside the section; their flux is lanes v / headway."""
    lanes = lanes_across(width, R_P, V)
    b = lanes.band_m
    pts = []
    for j in range(lanes.lanes):
        y = 0.0 if lanes.lanes == 1 else -b / 2 + j * lanes.lane_gap_m
        for m in range(6):
            pts.append((m * lanes.headway_m + (j % 2) * lanes.headway_m / 2, y))
    pts_a = np.array(pts)
    assert np.all(np.abs(pts_a[:, 1]) + R_P <= width / 2 + 1e-9)
    if len(pts_a) > 1:
        assert pdist(pts_a).min() >= D - 1e-9
    assert lanes.vehicles_per_s == pytest.approx(lanes.lanes * V / lanes.headway_m)
    # and one more lane, equally spaced, never fits at the same headway
    k = lanes.lanes + 1
    if k >= 2:
        g = b / (k - 1)
        assert g < D / 2 - 1e-9 or 2 * math.sqrt(max(D * D - g * g, 0)) > lanes.headway_m * k / lanes.lanes - 1e-9


def waist_tube() -> Tube:
    """10 m straight, 2 m wide, narrowing linearly to one disc wide (0.5 m) at x = 5."""
    x = np.linspace(0.0, 10.0, 2001)
    r = R_P + 0.15 * np.abs(x - 5.0)
    return Tube.from_samples(np.column_stack([x, np.zeros_like(x)]), r)


def test_capacity_bound_of_a_single_file_waist_by_hand() -> None:
    """10 vehicles from x = 2 .. 0.2: the first reaches the waist (x = 5) in 3 m / 3 m/s = 1 s,
    the other 9 follow 0.5 m apart (1.5 s), the last flies the 4.75 m beyond the waist's
    edge to the finishing line (1.583 s): 4.083 s, above the distance bound 9.8 / 3."""
    start = np.column_stack([np.linspace(2.0, 0.2, 10), np.zeros(10)])
    cap = capacity_bound(waist_tube(), start, V, R_P)
    assert cap.narrowest.lanes == 1 and cap.narrowest.width_m == pytest.approx(0.5)
    assert cap.section_along_m == pytest.approx(5.0)
    assert cap.to_section_s == pytest.approx(1.0)
    assert cap.crossing_s == pytest.approx(1.5)
    assert cap.after_section_s == pytest.approx(4.75 / 3)
    assert cap.distance_bound_s == pytest.approx(9.8 / 3)
    assert cap.bound_s == pytest.approx(1.0 + 1.5 + 4.75 / 3)
    one = capacity_bound(waist_tube(), start[:1], V, R_P)
    assert one.crossing_s == 0.0 and one.bound_s == pytest.approx(8.0 / 3)  # a lone vehicle: distance


def test_capacity_bound_of_a_straight_tube_by_hand() -> None:
    """A straight tube 1.6 m in radius (the sine tube's waist, 7 hexagonal lanes, two
    groups of 4 and 3 every P / 2v = 1/12 s): 10 vehicles cross in 2 half-steps; 30 in
    8 (4+3+4+3+4+3+4+3 = 28 < 30 <= 32)."""
    tube = Tube.from_samples([[0.0, 0.0], [20.0, 0.0]], [1.6, 1.6])
    for n, steps in ((10, 2), (30, 8), (7, 1), (4, 0)):
        start = np.column_stack([np.zeros(n), np.linspace(-1.0, 1.0, n)])
        cap = capacity_bound(tube, start, V, R_P)
        assert cap.narrowest.lanes == 7
        assert cap.crossing_s == pytest.approx(steps / 12)


def test_no_flight_beats_the_capacity_bound() -> None:
    """Columba's defaults on Table 2 (a 0.8 m waist: two staggered lanes) take at least the bound."""
    from columba.planner.mission.loading import load_mission
    from columba.planner.swarm.simulation import simulate

    m = simulate(load_mission(CONFIGS / "paper_table2.toml"), record=False).metrics
    assert m["completed"] and m["pass_through_time_s"] >= m["capacity_bound_s"] > m["lower_bound_distance_s"]
    assert m["ratio_to_capacity_bound"] == pytest.approx(m["pass_through_time_s"] / m["capacity_bound_s"])
    assert m["capacity"]["lanes"] == 2 and m["capacity"]["vehicles_per_s"] == pytest.approx(7.5, abs=0.1)


def test_simulate_json_carries_the_capacity_bound() -> None:
    from columba.gcs.commands.simulate import main, summary

    out = main(CONFIGS / "sine_tube.toml")
    cap = out["capacity"]
    assert out["capacity_bound_s"] == pytest.approx(cap["bound_s"]) and cap["lanes"] == 7
    assert out["capacity_bound_s"] >= out["lower_bound_distance_s"]
    assert "capacity bound" in summary(out)


def test_vehicles_starting_past_the_waist_do_not_cross_it() -> None:
    """A pack strung along the tube (Table 2's is): 7 vehicles before the waist at
    x = 4.7 .. 3.5 (0.2 m apart: closer than 2 r_p, which the bound does not need),
    3 past it at x = 6, 6.5, 7.  The first of the 7 reaches the waist in 0.1 s, they
    cross in 6 x 0.5 / 3 = 1 s, the last flies 4.75 m on: 0.1 + 1.0 + 1.583 s, above
    the distance bound 6.5 / 3."""
    before = np.linspace(4.7, 3.5, 7)
    start = np.column_stack([np.concatenate([before, [6.0, 6.5, 7.0]]), np.zeros(10)])
    cap = capacity_bound(waist_tube(), start, V, R_P)
    assert cap.n == 10 and cap.crossing_n == 7
    assert cap.to_section_s == pytest.approx(0.3 / 3)
    assert cap.crossing_s == pytest.approx(1.0)
    assert cap.distance_bound_s == pytest.approx(6.5 / 3)
    assert cap.bound_s == pytest.approx(0.1 + 1.0 + 4.75 / 3)
    ahead = capacity_bound(waist_tube(), start[7:], V, R_P)  # all past it: only the distance bound
    assert ahead.crossing_n == 0 and ahead.bound_s == pytest.approx(ahead.distance_bound_s) == pytest.approx(4.0 / 3)
