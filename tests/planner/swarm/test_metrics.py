"""The one model of the passage metrics (PassageMetrics), on hand-made instants.

The offline recorder and the daemon's monitor are both built on it; these cases pin
the definitions they share: subsets of vehicles, exits as transitions, the judged
window, strict conflicts, separation on the caller's coordinates.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from columba.planner.swarm.metrics import PassageMetrics
from columba.planner.tube import Tube

R_P = 0.25


def tube() -> Tube:
    return Tube.from_samples([[0.0, 0.0], [10.0, 0.0]], [1.0, 1.0])


def _ids(m: PassageMetrics, rows) -> list[int]:
    return [m.ids[r] for r in rows]


def test_a_subset_of_rows_is_judged_as_those_vehicles_alone() -> None:
    """Observing rows (1, 3) of five vehicles gives what a model of just those two gives."""
    rng = np.random.default_rng(3)
    full = PassageMetrics(tube(), (10, 11, 12, 13, 14), R_P)
    pair = PassageMetrics(tube(), (11, 13), R_P)
    for k in range(200):
        xy = rng.uniform([0.0, -1.3], [10.5, 1.3], size=(2, 2))
        a = full.observe(float(k), xy, rows=np.array([1, 3]))
        b = pair.observe(float(k), xy)
        assert (a.separation_m, a.clearance_m) == (b.separation_m, b.clearance_m)
        assert _ids(full, a.exits) == _ids(pair, b.exits)
        assert [_ids(full, p) for p in a.conflicts] == [_ids(pair, p) for p in b.conflicts]
    assert full.conflicts == pair.conflicts > 0 and full.exited == pair.exited != set()
    assert full.min_separation_pair == pair.min_separation_pair == (11, 13)
    assert full.passed.tolist() == [False, True, False, True, False]
    assert not np.any(full.outside[[0, 2, 4]])


def test_an_exit_is_a_transition_and_tube_exits_count_vehicles() -> None:
    m = PassageMetrics(tube(), (1, 2), R_P)
    exits = []
    for k, y in enumerate([0.0, 1.2, 1.3, 0.5, 1.1, 1.0, 1.2]):  # out, stays, in, out, on the line, out
        exits.append(m.observe(float(k), np.array([[5.0, y], [2.0, 0.0]])).exits.tolist())
    # y = 1.0 is on the boundary (clearance 0): neither back inside nor a new exit
    assert exits == [[], [0], [], [], [0], [], []]
    assert m.exited == {1} and m.min_boundary_clearance_m == pytest.approx(-0.3)
    assert m.min_boundary_time_s == 2.0


def test_a_vehicle_is_judged_up_to_the_instant_it_passes() -> None:
    m = PassageMetrics(tube(), (1,), R_P)
    m.observe(0.0, np.array([[9.0, 0.0]]))
    step = m.observe(1.0, np.array([[10.2, 1.5]]))  # passes, outside the (extended) tube
    assert step.exits.tolist() == [0] and m.passed_at.tolist() == [1.0]
    step = m.observe(2.0, np.array([[12.0, 4.0]]))  # beyond the line: no longer judged
    assert step.clearance_m == math.inf and step.exits.tolist() == []
    assert m.exited == {1} and m.completed and m.passed_at.tolist() == [1.0]


def test_conflicts_are_strictly_closer_than_two_radii_once_per_entry() -> None:
    m = PassageMetrics(tube(), (1, 2, 3), R_P)
    new = []
    for gap in (0.5, 0.49, 0.3, 0.2, 0.5, 0.45):  # exactly 2 r_p is no conflict
        step = m.observe(0.0, np.array([[2.0, 0.0], [2.0 + gap, 0.0], [7.0, 0.0]]))
        new.append(step.conflicts)
    assert new == [[], [(0, 1)], [], [], [], [(0, 1)]]
    assert m.conflicts == 2 and m.conflicts_rp == 1


def test_separation_uses_the_callers_coordinates() -> None:
    """3-D points (plane + altitude): a vehicle on the ground under another is no conflict."""
    m = PassageMetrics(tube(), (1, 2), R_P)
    xy = np.array([[4.0, 0.0], [4.1, 0.0]])
    step = m.observe(0.0, xy, points=np.column_stack([xy, [0.0, 5.0]]))
    assert step.separation_m == pytest.approx(math.hypot(0.1, 5.0))
    assert step.conflicts == [] and m.conflicts == 0


@pytest.mark.parametrize("seed", range(10))
def test_new_conflicts_are_the_pairs_that_entered(seed: int) -> None:
    """Against brute force over a random walk: per instant, the new conflict pairs are
    exactly the pairs under 2 r_p now that were not at the previous instant."""
    rng = np.random.default_rng(seed)
    n = 8
    m = PassageMetrics(tube(), tuple(range(1, n + 1)), R_P)
    p = rng.uniform([0.0, -0.8], [3.0, 0.8], size=(n, 2))
    before: set[tuple[int, int]] = set()
    total = 0
    for k in range(100):
        p += rng.normal(0.0, 0.1, size=p.shape)
        step = m.observe(float(k), p)
        now = {(a, b) for a, b in itertools.combinations(range(n), 2) if math.dist(p[a], p[b]) < 2 * R_P}
        assert step.conflicts == sorted(now - before)
        total += len(now - before)
        before = now
    assert m.conflicts == total > 0
