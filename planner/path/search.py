"""What every population planner shares: the search box, the initial flock, the polish.

PIO and its rivals (PSO, GA, PPPIO) differ only in their operators.  So that Table 3
compares operators and nothing else, they all start from the same
:func:`initial_population` and finish with the same polish, on the same
:class:`~columba.planner.path.cost.PathCost` and the same evaluation budget (the operators may use
``OPERATOR_SHARE`` of it; the polish spends the rest).

Decision variables: ``D`` free 2-D waypoints [m; (D, 2)] inside the environment
bounds.  (The classic PIO formulation optimises only lateral offsets at equally spaced
stations on the start-goal line; on the Table 2 scenario that formulation cannot do
better than about 1.0035 of the exact optimum with 8 waypoints, because the stations
cannot crowd around the one arc that matters, so Columba uses full 2-D waypoints.)

Initialisation -- stated plainly, because it is a large part of why planning is fast
and reliable: part of the flock (``seeded_fraction``, half by default) is the *exact
reference path* (see :mod:`columba.planner.path.exact`) resampled at ``D`` equally spaced
arc-length stations and perturbed with Gaussian noise; the first seeded pigeon is the
unperturbed resample.  Its chords cut the arcs, so it is first made feasible by
:func:`repair_path` (waypoints pushed out of the clearance zone) -- otherwise a
feasible detour in another homotopy class can beat it on cost and take the flock.
The repaired resample is feasible and in the right homotopy class but not optimal for
``D`` waypoints (equal stations waste waypoints on the straight tangent runs, and the
pushed waypoints overshoot), so the operators still have to move the waypoints.  The rest of the flock is random: the start-goal line bent by a random
lateral bump plus per-waypoint noise, which keeps other homotopy classes in play.
Without a reference the whole flock is random (``benchmarks/planners.py`` reports
that variant too).

The polish, also stated plainly because on Table 2 it does most of the last 1 %:

1. :func:`sqp_polish` -- SLSQP on the best path: minimise the length subject to every
   (segment, obstacle) clearance, with the length's analytic gradient and a
   forward-difference constraint Jacobian scored as one vectorised population of
   ``2 D + 1`` paths, all charged to the budget;
2. :func:`compass_polish` -- a compass (pattern) search with what is left: every
   waypoint tries a step in each of the four axis directions, all ``4 D`` trials are
   scored in one vectorised call, improving moves are taken, the step halves when
   nothing improves.

The benchmark prints every planner with and without the polish, so what the
operators achieve on their own is on the record.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from columba.planner.path.cost import BudgetExhausted, PathCost

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class SearchResult:
    """Outcome of one population planner run.

    Attributes:
        planner: algorithm name.
        waypoints: best intermediate waypoints [m; (D, 2)].
        cost: its cost.
        length_m: its length [m] (start and goal included).
        feasible: whether every segment keeps the clearance.
        evaluations: paths evaluated (operators plus polish).
        history: best cost after each operator iteration (non-increasing).
    """

    planner: str
    waypoints: FloatArray
    cost: float
    length_m: float
    feasible: bool
    evaluations: int
    history: tuple[float, ...]


@dataclass(frozen=True)
class SearchSpace:
    """Box of the decision variables: every waypoint inside the environment bounds."""

    lo: FloatArray  # (D, 2)
    hi: FloatArray  # (D, 2)

    @classmethod
    def for_cost(cls, cost: PathCost, waypoints: int) -> "SearchSpace":
        x0, x1, y0, y1 = cost.bounds
        lo = np.tile([x0, y0], (waypoints, 1)).astype(float)
        hi = np.tile([x1, y1], (waypoints, 1)).astype(float)
        return cls(lo, hi)

    @property
    def dims(self) -> int:
        return int(self.lo.shape[0])

    @property
    def span(self) -> FloatArray:
        return self.hi - self.lo

    def clip(self, x: FloatArray) -> FloatArray:
        return np.clip(x, self.lo, self.hi)


#: Share of the evaluation budget the operators may use when the polish is on.
OPERATOR_SHARE = 0.75


def operator_budget(cost: PathCost, polish: bool) -> int:
    """Evaluations the operators of any planner may use before the polish takes over."""
    if cost.budget is None:
        return 1 << 60
    share = OPERATOR_SHARE if polish else 1.0
    return int(share * cost.budget)


def resample_polyline(points: ArrayLike, count: int) -> FloatArray:
    """``count`` interior points at equally spaced arc length along a polyline."""
    p = np.asarray(points, dtype=float)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    u = np.linspace(0.0, s[-1], count + 2)[1:-1]
    return np.column_stack([np.interp(u, s, p[:, 0]), np.interp(u, s, p[:, 1])])


def repair_path(cost: PathCost, waypoints: FloatArray, *, rounds: int = 40, samples: int = 33) -> FloatArray:
    """Push waypoints out of the clearance zone until every segment keeps the clearance.

    For each segment that intrudes, its deepest point (of ``samples`` along it) is found
    and the segment's interior end points are moved along the obstacle-distance
    gradient there by the missing clearance (plus 1 mm).  Used to make the resampled
    exact path a *feasible* seed in the right homotopy class; it is geometry, not a
    cost evaluation, and it does not optimise anything.  Returns the repaired
    waypoints (still intruding if ``rounds`` were not enough; the planners cope).
    """
    obs = cost.obstacles
    w = np.asarray(waypoints, dtype=float).copy()
    if obs.count == 0:
        return w
    u = np.linspace(0.0, 1.0, samples)
    h = 1e-6
    target = cost.clearance_m + 1e-3
    for _ in range(rounds):
        path = np.vstack([cost.start, w, cost.goal])
        margin = obs.segment_clearance(path[:-1], path[1:]) - cost.clearance_m
        bad = np.nonzero(margin < 0.0)[0]
        if bad.size == 0:
            break
        a, b = path[bad], path[bad + 1]
        pts = a[:, None, :] + u[None, :, None] * (b - a)[:, None, :]  # (B, S, 2)
        dist = obs.distance(pts.reshape(-1, 2)).reshape(bad.size, samples)
        worst = pts[np.arange(bad.size), dist.argmin(axis=1)]
        grad = np.column_stack([
            obs.distance(worst + [h, 0.0]) - obs.distance(worst - [h, 0.0]),
            obs.distance(worst + [0.0, h]) - obs.distance(worst - [0.0, h]),
        ])
        grad /= np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-12)
        step = (target - dist.min(axis=1))[:, None] * grad
        move = np.zeros_like(path)
        np.add.at(move, bad, step)
        np.add.at(move, bad + 1, step)
        w = w + move[1:-1]
    return w


def initial_population(
    cost: PathCost,
    space: SearchSpace,
    size: int,
    rng: np.random.Generator,
    reference: ArrayLike | None = None,
    *,
    seeded_fraction: float = 0.5,
    seed_sigma_m: float | None = None,
) -> FloatArray:
    """The initial flock ``(size, D, 2)``; see the module docstring for the recipe."""
    d = space.dims
    start, goal = cost.start, cost.goal
    chord = goal - start
    dist = float(np.linalg.norm(chord))
    normal = np.array([-chord[1], chord[0]]) / dist
    u = np.arange(1, d + 1) / (d + 1)
    width = float(np.linalg.norm(space.span[0])) / 2.0
    # Random part: start-goal line bent by a random bump, plus noise.
    amp = rng.uniform(-width, width, size=(size, 1))
    bump = np.sin(np.pi * u)[None, :] * amp
    noise = rng.normal(0.0, 0.05 * dist, size=(size, d))
    pop = start + u[None, :, None] * chord + (bump + noise)[..., None] * normal
    pop += rng.normal(0.0, 0.02 * dist, size=pop.shape)  # along-track jitter
    if reference is not None:
        n_seed = max(1, int(round(seeded_fraction * size)))
        sigma = 0.02 * dist if seed_sigma_m is None else seed_sigma_m
        base = repair_path(cost, resample_polyline(reference, d))
        pop[:n_seed] = base + rng.normal(0.0, sigma, size=(n_seed, d, 2))
        pop[0] = base
    return space.clip(pop)


def compass_polish(
    cost: PathCost,
    space: SearchSpace,
    best: FloatArray,
    best_cost: float,
    *,
    step_m: float | None = None,
    min_step_m: float = 1e-5,
) -> tuple[FloatArray, float]:
    """Compass search from ``best`` until the step is tiny or the budget is spent."""
    d = space.dims
    x = best.copy()
    f = float(best_cost)
    h = 0.01 * float(np.linalg.norm(cost.goal - cost.start)) if step_m is None else step_m
    dirs = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    while h >= min_step_m and cost.remaining >= 4 * d + 1:
        # Trial k*4 + j moves waypoint k by h * dirs[j].
        trials = np.repeat(x[None], 4 * d, axis=0)
        idx = np.arange(4 * d)
        trials[idx, idx // 4] += h * dirs[idx % 4]
        trials = space.clip(trials)
        try:
            ft = cost(trials)
        except BudgetExhausted:
            break
        gain = f - ft.reshape(d, 4)
        best_dir = gain.argmax(axis=1)
        improving = gain[np.arange(d), best_dir] > 0.0
        if not improving.any():
            h *= 0.5
            continue
        # Take every waypoint's best improving move at once, if that combination helps;
        # otherwise take only the single best move (neighbouring waypoints interact).
        combo = x.copy()
        combo[improving] += h * dirs[best_dir[improving]]
        combo = space.clip(combo)
        k_best = int(np.argmin(ft))
        if improving.sum() > 1:
            try:
                fc = float(cost(combo)[0])
            except BudgetExhausted:
                fc = np.inf
            if fc < ft[k_best]:
                x, f = combo, fc
                continue
        x, f = trials[k_best], float(ft[k_best])
    return x, f


class _OutOfBudget(Exception):
    pass


def sqp_polish(
    cost: PathCost,
    space: SearchSpace,
    best: FloatArray,
    best_cost: float,
    *,
    margin_m: float = 1e-4,
    max_iterations: int = 40,
) -> tuple[FloatArray, float]:
    """Local refinement by SLSQP: minimise length s.t. every segment keeps the clearance.

    Length has an analytic gradient; the constraints are every (segment, obstacle)
    clearance minus ``clearance_m + margin_m`` (the margin absorbs SLSQP's constraint
    tolerance) with a forward-difference Jacobian computed in one vectorised call of
    ``2 D + 1`` paths.  Every path whose geometry is evaluated is charged to the
    budget.  The best *feasible* iterate seen is returned (``best`` if none beats it).
    """
    from scipy.optimize import minimize
    from threadpoolctl import threadpool_limits

    d = space.dims
    n = 2 * d
    start, goal = cost.start, cost.goal
    h = 1e-7
    keep = [best.copy(), float(best_cost)]

    def full(x: FloatArray) -> FloatArray:
        return np.vstack([start, x.reshape(d, 2), goal])

    def length(x: FloatArray) -> tuple[float, FloatArray]:
        p = full(x)
        seg = np.diff(p, axis=0)
        lens = np.linalg.norm(seg, axis=1)
        unit = seg / np.maximum(lens, 1e-12)[:, None]
        return float(lens.sum()), (unit[:-1] - unit[1:]).ravel()

    def margins(xs: FloatArray) -> FloatArray:
        w = xs.reshape(xs.shape[0], d, 2)
        return cost.segment_margins(w).reshape(xs.shape[0], -1) - margin_m

    def fun(x: FloatArray) -> tuple[float, FloatArray]:
        if cost.remaining < 1:
            raise _OutOfBudget
        cost.charge(1)
        return length(x)

    def con(x: FloatArray) -> FloatArray:
        return margins(x[None])[0]  # same path as fun(x): charged there

    def con_jac(x: FloatArray) -> FloatArray:
        if cost.remaining < n:
            raise _OutOfBudget
        cost.charge(n)
        xs = np.vstack([x, x + h * np.eye(n)])
        m = margins(xs)
        return ((m[1:] - m[0]) / h).T

    def remember(x: FloatArray) -> None:
        w = space.clip(x.reshape(d, 2))
        if cost.margins_ok(w) and (f := length(w.ravel())[0]) < keep[1]:
            keep[0], keep[1] = w.copy(), f

    if cost.obstacles.count == 0 or cost.remaining < n + 2:
        return best, best_cost
    bounds = list(zip(space.lo.ravel(), space.hi.ravel()))
    # SLSQP solves tiny least-squares problems through LAPACK/BLAS.  A multi-threaded
    # OpenBLAS wakes worker threads for them, which on a loaded 2-core machine made
    # the whole plan 5-10x slower (the workers spin after each call and steal the
    # CPU from the operators too); one thread is also simply faster at this size.
    try:
        with threadpool_limits(limits=1, user_api="blas"):
            res = minimize(
                fun, best.ravel(), jac=True, method="SLSQP", bounds=bounds,
                constraints=[{"type": "ineq", "fun": con, "jac": con_jac}],
                callback=remember, options={"maxiter": max_iterations, "ftol": 1e-12},
            )
        remember(res.x)
    except _OutOfBudget:
        pass
    return keep[0], keep[1]


def finish(
    name: str,
    cost: PathCost,
    space: SearchSpace,
    best: FloatArray,
    best_cost: float,
    history: list[float],
    *,
    polish: bool = True,
) -> SearchResult:
    """Polish (optionally) and package the best path of a run."""
    if polish:
        best, best_cost = sqp_polish(cost, space, best, best_cost)
        best, best_cost = compass_polish(cost, space, best, best_cost)
    return SearchResult(
        planner=name,
        waypoints=best,
        cost=float(best_cost),
        length_m=float(cost.length(best[None])[0]),
        feasible=bool(cost.feasible(best[None])[0]),
        evaluations=cost.evaluations,
        history=tuple(history),
    )
