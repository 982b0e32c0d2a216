"""Pigeon-inspired optimisation (PIO) of a waypoint path, as in METHOD.md section 3.

Two phases on a flock of ``Np`` pigeons, each a candidate path ``X_i`` (``D`` 2-D
waypoints, see :mod:`columba.planner.path.search`):

Map and compass operator, iterations ``t = 1..Nc1`` (``R`` = map-and-compass factor)::

    V_i(t) = V_i(t-1) * exp(-R t) + rand * (X_gbest - X_i(t-1))
    X_i(t) = X_i(t-1) + V_i(t)

Landmark operator, iterations ``t = Nc1+1..Nc1+Nc2``: sort by fitness, keep the better
half (``Np(t) = ceil(Np(t-1) / 2)``), and fly toward their fitness-weighted centre::

    X_c(t) = sum_i X_i(t) fitness(X_i(t)) / sum_i fitness(X_i(t))
    X_i(t) = X_i(t-1) + rand * (X_c(t-1) - X_i(t-1))

with ``fitness = 1 / (f + eps)``.  The raw paper text has an extra ``Np`` in the
denominator of ``X_c``; that is the well-known misprint of the PIO literature (it drags
the centre toward the origin) and is not reproduced.  ``rand`` is uniform in [0, 1),
drawn independently per pigeon and per coordinate from a seeded
:class:`numpy.random.Generator`, so a run is reproducible from its seed.  Once the
flock has halved down to one pigeon the landmark operator cannot move it any more
(``X_c`` is that pigeon), so the phase ends there and the remaining budget goes to the
polish.

What makes it fast and close to optimal (honestly):

* the whole flock is scored in one vectorised numpy call per iteration
  (:class:`columba.planner.path.cost.PathCost`: segment-to-disc distances of every segment of
  every path at once), so the operators' 4,500 evaluations take about 20 ms;
* half of the initial flock is seeded from the exact tangent-graph path resampled at
  equal arc length (:func:`columba.planner.path.search.initial_population`), so PIO searches the
  right homotopy class from the start; the resample is not feasible or optimal for
  ``D`` waypoints and PIO's job is to redistribute them;
* the budget the operators leave (a quarter) goes to an SLSQP + compass-search polish
  (:mod:`columba.planner.path.search`), which does most of the last percent on Table 2; the rivals
  get the same.  On their own (``polish=False``) the PIO operators reach about 1.013
  of the exact optimum there -- they converge early, because ``exp(-R t)`` erases the
  velocity memory within ~20 iterations and every move is then a random fraction of
  the way to the global best.  ``benchmarks/planners.py`` prints both.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from columba.planner.path.cost import PathCost
from columba.planner.path.search import SearchResult, SearchSpace, finish, initial_population, operator_budget

_EPS = 1e-12


@dataclass(frozen=True)
class PIOParams:
    """PIO settings: flock size ``Np``, phases ``Nc1``/``Nc2``, factor ``R``."""

    population: int = 30
    nc1: int = 150
    nc2: int = 50
    map_compass_factor: float = 0.2
    polish: bool = True
    seeded_fraction: float = 0.5


def map_compass_step(
    x: np.ndarray, v: np.ndarray, gbest: np.ndarray, t: int, r_factor: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """One map-and-compass iteration (returns new positions and velocities)."""
    v = v * np.exp(-r_factor * t) + rng.random(x.shape) * (gbest[None] - x)
    return x + v, v


def landmark_centre(x: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Fitness-weighted centre of the flock, fitness = 1 / (f + eps) (no Np misprint)."""
    fit = 1.0 / (f + _EPS)
    return np.einsum("p,pij->ij", fit, x) / fit.sum()


def landmark_step(
    x: np.ndarray, f: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """One landmark iteration: keep the better half, fly toward the weighted centre.

    Returns the surviving pigeons' new positions and their (pre-move) costs' order.
    """
    order = np.argsort(f, kind="stable")
    keep = order[: int(np.ceil(x.shape[0] / 2))]
    xs, fs = x[keep], f[keep]
    centre = landmark_centre(xs, fs)
    return xs + rng.random(xs.shape) * (centre[None] - xs), fs


Disturbance = Callable[[np.ndarray, np.ndarray, int], np.ndarray]
"""An extra operator applied after each map-and-compass move: ``(x, f, t) -> x``."""


def pio(
    cost: PathCost,
    waypoints: int,
    rng: np.random.Generator,
    params: PIOParams = PIOParams(),
    reference: ArrayLike | None = None,
    *,
    name: str = "pio",
    disturb: Disturbance | None = None,
) -> SearchResult:
    """Run PIO on ``cost`` with ``waypoints`` intermediate waypoints.

    ``disturb`` is the hook PPPIO uses (:func:`columba.planner.path.rivals.pppio`): it acts on the
    flock after every map-and-compass move, before clipping to the search box.
    """
    space = SearchSpace.for_cost(cost, waypoints)
    limit = operator_budget(cost, params.polish)
    np_ = params.population
    x = initial_population(cost, space, np_, rng, reference, seeded_fraction=params.seeded_fraction)
    f = cost(x)
    dist = float(np.linalg.norm(cost.goal - cost.start))
    v = rng.normal(0.0, 0.02 * dist, size=x.shape)
    g = int(np.argmin(f))
    gbest, gcost = x[g].copy(), float(f[g])
    history = [gcost]

    for t in range(1, params.nc1 + 1):
        if cost.evaluations + np_ > limit:
            break
        x, v = map_compass_step(x, v, gbest, t, params.map_compass_factor, rng)
        if disturb is not None:
            x = disturb(x, f, t)
        x = space.clip(x)
        f = cost(x)
        g = int(np.argmin(f))
        if f[g] < gcost:
            gbest, gcost = x[g].copy(), float(f[g])
        history.append(gcost)

    for _ in range(params.nc2):
        if x.shape[0] <= 1:
            break  # a single pigeon is its own centre: the landmark phase is over
        x, _ = landmark_step(x, f, rng)
        x = space.clip(x)
        if cost.evaluations + x.shape[0] > limit:
            break
        f = cost(x)
        g = int(np.argmin(f))
        if f[g] < gcost:
            gbest, gcost = x[g].copy(), float(f[g])
        history.append(gcost)

    return finish(name, cost, space, gbest, gcost, history, polish=params.polish)
