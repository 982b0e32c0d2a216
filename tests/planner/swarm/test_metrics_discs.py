"""The disc figures of PassageMetrics: a vehicle is a disc of radius r_p, and it is the
disc that must keep off the obstacles and inside the tube (not only its centre)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from columba.planner.mission.geometry import Obstacles
from columba.planner.swarm.metrics import PassageMetrics, PassageRecorder
from columba.planner.tube import Tube

R_P = 0.25


def tube(radius: float = 1.0) -> Tube:
    return Tube.from_samples([[0.0, 0.0], [10.0, 0.0]], [radius, radius])


def obstacles() -> Obstacles:
    """A disc below the tube (surface at y = -1.5) and a square above it (y = 1.5 .. 2.5)."""
    square = [[4.0, 1.5], [5.0, 1.5], [5.0, 2.5], [4.0, 2.5]]
    return Obstacles(np.array([[3.0, -2.0]]), np.array([0.5]), (np.array(square),))


def test_a_disc_touching_an_obstacle_is_a_contact_once_per_approach() -> None:
    m = PassageMetrics(tube(radius=2.0), (1, 2), R_P, obstacles())
    # vehicle 1 walks down towards the disc obstacle (surface y = -1.5) and back, twice
    contacts = []
    for k, y in enumerate([0.0, -1.2, -1.3, -1.2, 0.0, -1.4]):
        step = m.observe(float(k), np.array([[3.0, y], [8.0, 0.0]]))
        contacts.append(step.contacts)
    # gap = 1.5 - |y| - r_p: 0.05 at -1.2 (no contact), -0.05 at -1.3, -0.15 at -1.4
    assert contacts == [[], [], [(0, 0)], [], [], [(0, 0)]]
    assert m.obstacle_contacts == 2 and m.contact_vehicles == {1}
    assert m.min_disc_obstacle_gap_m == pytest.approx(1.5 - 1.4 - R_P)
    assert (m.min_disc_obstacle_vehicle, m.min_disc_obstacle_index, m.min_disc_obstacle_time_s) == (1, 0, 5.0)


def test_polygon_obstacles_count_like_discs_and_every_vehicle_is_measured() -> None:
    """The square's edge is 1.5 m from the centre line; a vehicle past the finishing line
    is measured too (obstacles do not end with the tube)."""
    m = PassageMetrics(tube(radius=2.0), (1, 2), R_P, obstacles())
    m.observe(0.0, np.array([[4.5, 1.3], [11.0, 0.0]]))  # gap to the square 0.2 - r_p < 0
    assert m.obstacle_contacts == 1 and m.min_disc_obstacle_index == 1
    assert m.min_disc_obstacle_gap_m == pytest.approx(0.2 - R_P)
    far = PassageMetrics(tube(radius=2.0), (1,), R_P, Obstacles(np.array([[12.0, 0.0]]), np.array([0.5])))
    far.observe(0.0, np.array([[9.0, 0.0]]))
    far.observe(1.0, np.array([[11.3, 0.0]]))  # past the line, into an obstacle there
    assert far.passed.all() and far.obstacle_contacts == 1


@pytest.mark.parametrize("seed", range(5))
def test_the_gap_is_the_brute_force_distance_from_every_disc_to_every_surface(seed: int) -> None:
    rng = np.random.default_rng(seed)
    obs = obstacles()
    m = PassageMetrics(tube(radius=3.0), tuple(range(1, 31)), R_P, obs)
    best = math.inf
    for k in range(20):
        xy = rng.uniform([0.0, -3.0], [10.0, 3.0], size=(30, 2))
        m.observe(float(k), xy)
        disc = float(np.min(np.linalg.norm(xy - [3.0, -2.0], axis=1))) - 0.5  # signed: centre distance - radius
        inside_sq = (xy[:, 0] > 4) & (xy[:, 0] < 5) & (xy[:, 1] > 1.5) & (xy[:, 1] < 2.5)
        dx = np.maximum(np.maximum(4.0 - xy[:, 0], xy[:, 0] - 5.0), 0.0)
        dy = np.maximum(np.maximum(1.5 - xy[:, 1], xy[:, 1] - 2.5), 0.0)
        sq = np.where(inside_sq, -np.minimum.reduce([xy[:, 0] - 4, 5 - xy[:, 0], xy[:, 1] - 1.5, 2.5 - xy[:, 1]]),
                      np.hypot(dx, dy))
        best = min(best, disc - R_P, float(sq.min()) - R_P)
    assert m.min_disc_obstacle_gap_m == pytest.approx(best, abs=1e-9)


def test_centre_inside_but_disc_outside_is_a_disc_exit() -> None:
    m = PassageMetrics(tube(radius=1.0), (1, 2), R_P)
    exits = []
    # vehicle 1's centre stays inside (|y| < 1), its disc pokes out beyond |y| = 1 - r_p
    for k, y in enumerate([0.0, 0.8, 0.9, 0.5, 0.8, 0.75, 0.8]):
        exits.append(m.observe(float(k), np.array([[5.0, y], [2.0, 0.0]])).disc_exits.tolist())
    # back inside only at a disc clearance > 0 (y = 0.75 is exactly on it: still out)
    assert exits == [[], [0], [], [], [0], [], []]
    assert m.disc_exits == 2 and m.disc_exited == {1}
    assert m.exited == set()  # the centre never left
    assert m.min_disc_boundary_clearance_m == pytest.approx(1.0 - 0.9 - R_P)
    assert m.min_boundary_clearance_m == pytest.approx(0.1)


def test_disc_exits_are_judged_like_tube_exits_until_the_finishing_line() -> None:
    m = PassageMetrics(tube(radius=1.0), (1,), R_P)
    m.observe(0.0, np.array([[9.9, 0.0]]))
    step = m.observe(0.05, np.array([[10.05, 0.9]]))  # passes with its disc out: judged
    assert step.disc_exits.tolist() == [0]
    step = m.observe(0.1, np.array([[11.0, 2.0]]))  # beyond the line: not judged
    assert step.disc_exits.tolist() == [] and m.disc_exits == 1


def test_the_crossing_is_measured_across_the_finishing_line() -> None:
    """Just past the line, the clearance is the cross-section's (radius - |lateral|), not
    the distance to the line's end point."""
    m = PassageMetrics(tube(radius=1.0), (1,), R_P)
    m.observe(0.0, np.array([[9.9, 0.5]]))
    step = m.observe(0.05, np.array([[10.1, 0.5]]))
    assert step.clearance_m == pytest.approx(0.5)


def test_a_crossing_after_a_gap_in_the_samples_is_latched_but_not_judged() -> None:
    """Seen last 2 s ago inside the tube, now 2.5 m beyond the line and off to the side:
    it passed while nobody saw it; its position now says nothing about the tube."""
    m = PassageMetrics(tube(radius=1.0), (1, 2), R_P, max_gap_s=0.5)
    m.observe(0.0, np.array([[8.0, 0.0], [5.0, 0.0]]))
    step = m.observe(2.0, np.array([[12.5, 1.8], [5.5, 0.0]]))
    assert step.exits.tolist() == [] and step.disc_exits.tolist() == []
    assert m.exited == set() and m.min_boundary_clearance_m == pytest.approx(1.0)
    assert m.passed.tolist() == [True, False]
    # interpolated along the tube: 2 m of 4.5 m flown between the samples
    assert m.passed_at[0] == pytest.approx(2.0 * 2.0 / 4.5)
    # a crossing seen in consecutive samples is judged as before
    step = m.observe(2.1, np.array([[12.6, 1.8], [10.1, 0.9]]))
    assert step.disc_exits.tolist() == [1]


def test_a_snapshot_restores_every_count_and_the_approach_state() -> None:
    obs = obstacles()
    a = PassageMetrics(tube(radius=2.0), (1, 2, 3, 4), R_P, obs, max_gap_s=0.5)
    # a contact (1), a conflict (2, 3), vehicle 2 out of the tube, 4 passing
    a.observe(0.0, np.array([[3.0, -1.3], [6.0, 1.6], [6.0, 1.3], [9.9, 0.0]]))
    a.observe(0.05, np.array([[3.0, -1.3], [6.0, 2.1], [6.0, 1.75], [10.2, 0.0]]))
    b = PassageMetrics(tube(radius=2.0), (1, 2, 3, 4), R_P, obs, max_gap_s=0.5)
    b.restore(a.snapshot())
    for m in (a, b):  # the same situation after the restore: nothing counts twice
        m.observe(0.1, np.array([[3.0, -1.3], [6.0, 2.2], [6.0, 1.8], [10.5, 0.0]]))
    assert a.snapshot() == b.snapshot()
    assert b.obstacle_contacts == 1 and b.conflicts == 1 and b.exited == {2} and b.disc_exits == 2
    assert b.passed_at[3] == pytest.approx(0.05) and b.min_separation_pair == (2, 3)


def test_the_recorder_reports_the_disc_figures() -> None:
    rec = PassageRecorder(tube(radius=1.0), (1,), R_P, 3.0, np.array([[0.5, 0.0]]), obstacles())
    rec.observe(0.0, np.array([[0.5, 0.0]]))
    rec.observe(1.0, np.array([[5.0, 0.8]]))
    s = rec.summary()
    assert s["disc_exits"] == 1 and s["disc_exited_vehicles"] == [1] and s["tube_exits"] == 0
    assert s["min_disc_boundary_clearance_m"] == pytest.approx(0.2 - R_P)
    # nearest surface: the square's lower edge (y = 1.5), 0.7 m above (5.0, 0.8)
    assert s["obstacle_contacts"] == 0 and s["min_disc_obstacle_gap_m"] == pytest.approx(0.7 - R_P)
    assert PassageRecorder(tube(), (1,), R_P, 3.0, np.zeros((1, 2))).summary()["min_disc_obstacle_gap_m"] is None
