"""The safety filter's gap shares and the bend margin (issue 14's law changes).

* ``ahead_share`` / ``side_share``: each agent of a pair may close only its share of the
  gap in one period; the shares follow where the two are along the tube and, for agents
  whose tangents differ by less than 40 degrees, never add up to more than the whole gap.
* ``bend_margin``: the vehicle flies inside its filtered position in a bend by
  :func:`~columba.planner.swarm.control.bend_cut`; the law keeps ``xi`` that much more
  from the inner wall.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from columba.planner.mission.schema import SineTube
from columba.planner.swarm.control import DEFAULTS, bend_cut, pigeon_commands
from columba.planner.swarm.dynamics import step
from columba.planner.tube import Tube


def _pulled_together(seed: int) -> tuple[np.ndarray, np.ndarray, Tube, object]:
    """Pairs of agents in a winding tube, each pulled hard towards the other (they are
    each other's leaders), in every orientation to the tube."""
    tube = Tube.from_sine(SineTube(length_m=30.0, amplitude_m=2.0, wavelength_m=20.0, radius_mean_m=2.0,
                                   radius_amplitude_m=0.4, radius_wavelength_m=15.0))
    rng = np.random.default_rng(seed)
    p = dataclasses.replace(DEFAULTS, k4=50.0, k5=0.0, follow_cap=None, filter_gamma=0.5, latency_margin_s=0.0)
    pairs = []
    while len(pairs) < 40:
        s = rng.uniform(3.0, 27.0)
        a = tube.point_at(s) + rng.uniform(-0.8, 0.8) * np.array([-tube.tangent_at(s)[1], tube.tangent_at(s)[0]])
        angle = rng.uniform(0, 2 * np.pi)
        b = a + rng.uniform(2 * p.r_s + 0.02, 1.2) * np.array([np.cos(angle), np.sin(angle)])
        if tube.project(np.array([a, b])).boundary_distance.min() > p.wall_offset_m + 0.05:
            pairs.append((a, b))
    return np.array(pairs), rng.normal(scale=1.0, size=(len(pairs), 2, 2)), tube, p


@pytest.mark.parametrize("seed", range(3))
def test_a_pair_never_closes_more_than_gamma_of_its_gap_in_one_period(seed: int) -> None:
    pairs, vel, tube, p = _pulled_together(seed)
    edges = (np.array([0, 1]), np.array([1, 0]))
    for (a, b), v in zip(pairs, vel):
        xi = np.array([a, b])
        cmd = pigeon_commands(xi, v, tube, p, edges=edges)
        nxt = xi + p.dt * cmd
        g0 = np.linalg.norm(xi[0] - xi[1]) - 2 * p.r_p
        g1 = np.linalg.norm(nxt[0] - nxt[1]) - 2 * p.r_p
        assert g1 >= (1 - p.filter_gamma) * g0 - 1e-9, (a, b, cmd)


def test_the_one_behind_takes_its_share_of_the_gap_to_one_ahead() -> None:
    """A follower on the centre line of a straight tube, a stationary neighbour ahead of it
    0.1 m beyond the safety discs and the latency allowance: it closes ``ahead_share``
    gamma of that per period (the even split closes half); the one ahead closes its
    ``1 - ahead_share`` back towards the follower."""
    tube = Tube.from_samples([[0.0, 0.0], [20.0, 0.0]], [2.0, 2.0])
    gap = 0.1
    for share in (0.5, 0.8):
        p = dataclasses.replace(DEFAULTS, ahead_share=share, k3=0.0, k1=1.0, k4=50.0, k5=0.0)
        d = 2 * p.r_s + p.v_max * p.latency_margin_s + gap
        xi = np.array([[5.0, 0.0], [5.0 + d, 0.0]])
        follower = pigeon_commands(xi, np.zeros((2, 2)), tube, p)[0]
        assert follower[0] == pytest.approx(share * p.filter_gamma * gap / p.dt, rel=1e-6)
        # the one ahead, pulled back towards the follower (it follows it), closes the rest,
        # measured from the discs 2 r_p (towards a neighbour clearly behind)
        back = pigeon_commands(xi, np.zeros((2, 2)), tube, dataclasses.replace(p, k1=0.0),
                               edges=(np.array([1]), np.array([0])))[1]
        gap_p = d - 2 * p.r_p - p.v_max * p.latency_margin_s
        assert back[0] == pytest.approx(-(1 - share) * p.filter_gamma * gap_p / p.dt, rel=1e-6)


def test_bend_cut_is_how_far_inside_its_filtered_position_a_vehicle_flies() -> None:
    """xi on a circle of radius R at speed u: the vehicle model's p settles on a circle
    ``bend_cut(u, R, l)`` smaller."""
    l, r, u = 4.0, 1.1, 2.8
    w = u / r
    h = 1e-3
    p = np.array([[r, 0.0]])
    v = np.zeros((1, 2))
    radii = []
    for k in range(int(6.0 / h)):
        t = k * h
        xi_dot = u * np.array([[-np.sin(w * t), np.cos(w * t)]])  # the command is xi's velocity
        p, v = step(p, v, xi_dot, l, 100.0, h, None)
        if t > 4.0:
            radii.append(float(np.linalg.norm(p)))
    assert r - np.mean(radii) == pytest.approx(float(bend_cut(u, r, l)), abs=2e-3)
    assert float(bend_cut(u, np.inf, l)) == 0.0 and float(bend_cut(0.0, r, l)) == 0.0


@pytest.mark.parametrize("field,value", [("ahead_share", 1.0), ("ahead_share", 0.4), ("side_share", 0.6),
                                         ("side_share", 0.0), ("bend_margin", -1.0)])
def test_bad_shares_and_margins_are_refused_naming_the_field(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=f"controller.{field}"):
        dataclasses.replace(DEFAULTS, **{field: value})
