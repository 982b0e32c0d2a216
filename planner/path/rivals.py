"""The paper's rival planners (Table 3): PSO, GA and predator-prey PIO (PPPIO).

All three optimise the same :class:`~columba.planner.path.cost.PathCost` as :func:`columba.planner.path.pio.pio`
over the same decision variables (``D`` free 2-D waypoints), start from the same
:func:`~columba.planner.path.search.initial_population`, are charged against the same evaluation
budget and end with the same :func:`~columba.planner.path.search.compass_polish`; only the operators
differ.  The operators may spend at most ``OPERATOR_SHARE`` of the budget when the
polish is on (all of it otherwise); PIO obeys the same cap (see
:func:`columba.planner.path.search.operator_budget`).

* PSO: the constriction-factor particle swarm of Clerc and Kennedy (w = 0.7298,
  c1 = c2 = 1.49618), velocities clamped to 20 % of the box.
* GA: real-coded; binary tournaments, blend crossover (BLX-0.5) with probability 0.9,
  Gaussian mutation (per coordinate with probability 1/n, sigma shrinking from 5 % of
  the box to 0.5 %), two elites kept.
* PPPIO: PIO whose map-and-compass phase adds a predator-prey operator: the flock's
  worst pigeon acts as the predator and every other pigeon is pushed away from it
  with a strength that decays with distance and over the iterations, which keeps the
  flock diverse for longer; the landmark phase is PIO's.  The paper gives no
  equations for PPPIO; this follows the idea of Zhang and Duan's predator-prey PIO,
  and the constants are ours.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from columba.planner.path.cost import PathCost
from columba.planner.path.pio import PIOParams, pio
from columba.planner.path.search import SearchResult, SearchSpace, finish, initial_population, operator_budget


def pso(
    cost: PathCost,
    waypoints: int,
    rng: np.random.Generator,
    *,
    population: int = 30,
    iterations: int = 200,
    polish: bool = True,
    reference: ArrayLike | None = None,
    seeded_fraction: float = 0.5,
) -> SearchResult:
    """Constriction-factor particle swarm optimisation."""
    space = SearchSpace.for_cost(cost, waypoints)
    limit = operator_budget(cost, polish)
    w, c1, c2 = 0.7298, 1.49618, 1.49618
    vmax = 0.2 * space.span
    x = initial_population(cost, space, population, rng, reference, seeded_fraction=seeded_fraction)
    v = rng.uniform(-1.0, 1.0, size=x.shape) * 0.1 * space.span
    f = cost(x)
    pbest, pcost = x.copy(), f.copy()
    g = int(np.argmin(f))
    gbest, gcost = x[g].copy(), float(f[g])
    history = [gcost]
    for _ in range(iterations):
        if cost.evaluations + population > limit:
            break
        r1 = rng.random(x.shape)
        r2 = rng.random(x.shape)
        v = w * v + c1 * r1 * (pbest - x) + c2 * r2 * (gbest[None] - x)
        v = np.clip(v, -vmax, vmax)
        x = space.clip(x + v)
        f = cost(x)
        better = f < pcost
        pbest[better], pcost[better] = x[better], f[better]
        g = int(np.argmin(pcost))
        if pcost[g] < gcost:
            gbest, gcost = pbest[g].copy(), float(pcost[g])
        history.append(gcost)
    return finish("pso", cost, space, gbest, gcost, history, polish=polish)


def ga(
    cost: PathCost,
    waypoints: int,
    rng: np.random.Generator,
    *,
    population: int = 30,
    iterations: int = 200,
    polish: bool = True,
    reference: ArrayLike | None = None,
    seeded_fraction: float = 0.5,
    elites: int = 2,
) -> SearchResult:
    """Real-coded genetic algorithm (tournament, BLX-0.5, Gaussian mutation, elitism)."""
    space = SearchSpace.for_cost(cost, waypoints)
    limit = operator_budget(cost, polish)
    x = initial_population(cost, space, population, rng, reference, seeded_fraction=seeded_fraction)
    f = cost(x)
    n_genes = x.shape[1] * x.shape[2]
    g = int(np.argmin(f))
    gbest, gcost = x[g].copy(), float(f[g])
    history = [gcost]
    n_child = population - elites
    for it in range(iterations):
        if cost.evaluations + n_child > limit:
            break
        # Binary tournaments pick two parents per child.
        a = rng.integers(0, population, size=(n_child, 2))
        b = rng.integers(0, population, size=(n_child, 2))
        parents = np.where(f[a] <= f[b], a, b)
        p1, p2 = x[parents[:, 0]], x[parents[:, 1]]
        lo, hi = np.minimum(p1, p2), np.maximum(p1, p2)
        spread = hi - lo
        child = rng.uniform(lo - 0.5 * spread, hi + 0.5 * spread)
        no_cross = rng.random(n_child) >= 0.9
        child[no_cross] = p1[no_cross]
        frac = it / max(1, iterations - 1)
        sigma = (0.05 * (1.0 - frac) + 0.005 * frac) * space.span
        mutate = rng.random(child.shape) < 1.0 / n_genes
        child = child + mutate * rng.normal(0.0, 1.0, size=child.shape) * sigma
        child = space.clip(child)
        fc = cost(child)
        order = np.argsort(f, kind="stable")[:elites]
        x = np.concatenate([x[order], child])
        f = np.concatenate([f[order], fc])
        g = int(np.argmin(f))
        if f[g] < gcost:
            gbest, gcost = x[g].copy(), float(f[g])
        history.append(gcost)
    return finish("ga", cost, space, gbest, gcost, history, polish=polish)


def predator_push(
    x: np.ndarray, f: np.ndarray, strength: float, scale_m: float, rng: np.random.Generator
) -> np.ndarray:
    """Push every pigeon away from the predator (the worst one); the best is left alone."""
    pred = x[int(np.argmax(f))]
    rel = x - pred[None]
    d = np.sqrt(np.einsum("pij,pij->p", rel, rel) / (x.shape[1] * x.shape[2]))  # RMS [m]
    push = strength * np.exp(-d / scale_m)[:, None, None] * rng.random(x.shape) * rel
    push[int(np.argmin(f))] = 0.0
    return x + push


def pppio(
    cost: PathCost,
    waypoints: int,
    rng: np.random.Generator,
    params: PIOParams = PIOParams(),
    reference: ArrayLike | None = None,
    *,
    predator_strength: float = 0.5,
) -> SearchResult:
    """Predator-prey PIO: PIO's two phases plus a predator-prey push in the first."""
    scale_m = 0.05 * float(np.linalg.norm(cost.goal - cost.start))

    def push(x: np.ndarray, f: np.ndarray, t: int) -> np.ndarray:
        strength = predator_strength * (1.0 - t / params.nc1)
        return predator_push(x, f, strength, scale_m, rng)

    return pio(cost, waypoints, rng, params, reference, name="pppio", disturb=push)
