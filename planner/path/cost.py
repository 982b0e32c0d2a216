"""The shared path cost: length plus an obstacle penalty, checked continuously per segment.

Every planner (PIO and its rivals, and scipy's differential evolution in the
benchmark) minimises the same :class:`PathCost` and is charged for every path it
evaluates: :attr:`PathCost.evaluations` counts them and :attr:`PathCost.budget`
bounds them, which is what makes "the same evaluation budget" a fact rather than a
promise.

A candidate is ``D`` intermediate waypoints [m; (D, 2)]; the path is
``start -> w_1 -> ... -> w_D -> goal``.  A population is ``(P, D, 2)`` and is scored in
one vectorised call: the segment-to-disc (and segment-to-polygon) clearance of every
segment of every path is computed at once by :meth:`Obstacles.segment_clearances_each`,
so obstacle feasibility is checked continuously along each segment, not only at the
waypoints (the paper's Table 3 lengths are shorter than any collision-free path, see
METHOD.md section 5).

cost = length + ``penalty_per_m`` * (total intrusion depth into the clearance zone and
outside the bounds) + ``infeasible_cost_m`` if there is any intrusion at all.

The linear part is an exact penalty (its weight exceeds the largest rate at which
length can fall by intruding), so the penalised optimum is feasible; the constant part
makes every infeasible path worse than feasible neighbours, so a population's best
is feasible as soon as any member ever was.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from columba.planner.mission.geometry import Obstacles

FloatArray = NDArray[np.float64]

#: Intrusion below this depth [m] counts as touching, not colliding (floating point).
FEASIBILITY_TOL_M = 1e-9


class BudgetExhausted(RuntimeError):
    """Raised by :meth:`PathCost.__call__` when asked to exceed its evaluation budget."""


@dataclass(eq=False)
class PathCost:
    """Length-plus-penalty cost of waypoint paths, with an evaluation counter.

    Attributes:
        obstacles: the obstacles to keep clear of.
        start, goal: route end points [m].
        clearance_m: the clearance every segment must keep [m].
        bounds: ``(xmin, xmax, ymin, ymax)`` [m]; waypoints outside are penalised.
        penalty_per_m: weight of the intrusion depth [cost per m].
        infeasible_cost_m: added once to any path with an intrusion.
        budget: maximum number of path evaluations (None: unlimited).
        evaluations: paths evaluated so far.
    """

    obstacles: Obstacles
    start: FloatArray
    goal: FloatArray
    clearance_m: float
    bounds: tuple[float, float, float, float]
    penalty_per_m: float = 100.0
    infeasible_cost_m: float = 10.0
    budget: int | None = None
    evaluations: int = field(default=0)

    def __post_init__(self) -> None:
        self.start = np.asarray(self.start, dtype=float)
        self.goal = np.asarray(self.goal, dtype=float)

    # ------------------------------------------------------------------ budget
    @property
    def remaining(self) -> int:
        """Evaluations left in the budget (a large number when unlimited)."""
        if self.budget is None:
            return 1 << 60
        return max(0, self.budget - self.evaluations)

    # ------------------------------------------------------------------ paths
    def full_paths(self, waypoints: ArrayLike) -> FloatArray:
        """Waypoints ``(P, D, 2)`` -> full paths ``(P, D + 2, 2)`` with start and goal."""
        w = np.asarray(waypoints, dtype=float)
        p = w.shape[0]
        s = np.broadcast_to(self.start, (p, 1, 2))
        g = np.broadcast_to(self.goal, (p, 1, 2))
        return np.concatenate([s, w, g], axis=1)

    def parts(self, waypoints: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """(length [m], total violation depth [m]) of each path of a population."""
        w = np.asarray(waypoints, dtype=float)
        if w.ndim == 2:
            w = w[None]
        path = self.full_paths(w)
        a, b = path[:, :-1], path[:, 1:]
        length = np.linalg.norm(b - a, axis=2).sum(axis=1)
        if self.obstacles.count:
            clear = self.obstacles.segment_clearance(a, b)  # (P, D + 1)
            violation = np.maximum(0.0, self.clearance_m - clear).sum(axis=1)
        else:
            violation = np.zeros(w.shape[0])
        x0, x1, y0, y1 = self.bounds
        out = (
            np.maximum(0.0, x0 - w[..., 0]) + np.maximum(0.0, w[..., 0] - x1)
            + np.maximum(0.0, y0 - w[..., 1]) + np.maximum(0.0, w[..., 1] - y1)
        )
        return length, violation + out.sum(axis=1)

    def charge(self, n: int) -> None:
        """Count ``n`` path evaluations made outside :meth:`__call__` (e.g. gradients)."""
        if self.budget is not None and self.evaluations + n > self.budget:
            raise BudgetExhausted(f"budget of {self.budget} evaluations exhausted")
        self.evaluations += n

    def segment_margins(self, waypoints: ArrayLike) -> FloatArray:
        """Clearance minus the required clearance, per segment and obstacle.

        ``(P, D + 1, C + polygons)`` [m] for a population ``(P, D, 2)``; not counted
        (callers :meth:`charge` for it).  Non-negative everywhere means feasible.
        """
        path = self.full_paths(np.asarray(waypoints, dtype=float))
        if not self.obstacles.count:
            return np.zeros((path.shape[0], path.shape[1] - 1, 0))
        each = self.obstacles.segment_clearances_each(path[:, :-1], path[:, 1:])
        return each - self.clearance_m

    def __call__(self, waypoints: ArrayLike) -> FloatArray:
        """Cost of each path of a population ``(P, D, 2)`` (or one path ``(D, 2)``)."""
        w = np.asarray(waypoints, dtype=float)
        single = w.ndim == 2
        if single:
            w = w[None]
        n = w.shape[0]
        self.charge(n)
        length, violation = self.parts(w)
        cost = length + self.penalty_per_m * violation + np.where(
            violation > FEASIBILITY_TOL_M, self.infeasible_cost_m, 0.0
        )
        return cost[0:1] if single else cost

    def scalar(self, flat: ArrayLike) -> float:
        """Cost of one path given as a flat vector of ``2 D`` numbers (for scipy)."""
        w = np.asarray(flat, dtype=float).reshape(1, -1, 2)
        return float(self(w)[0])

    # ------------------------------------------------------------------ verdicts
    def feasible(self, waypoints: ArrayLike) -> NDArray[np.bool_]:
        """Whether each path keeps the clearance on every segment (not counted)."""
        _, violation = self.parts(waypoints)
        return violation <= FEASIBILITY_TOL_M

    def margins_ok(self, waypoints: ArrayLike) -> bool:
        """Whether one path ``(D, 2)`` keeps the clearance and the bounds (not counted)."""
        return bool(self.feasible(np.asarray(waypoints, dtype=float)[None])[0])

    def length(self, waypoints: ArrayLike) -> FloatArray:
        """Length [m] of each path (not counted as an evaluation)."""
        return self.parts(waypoints)[0]
