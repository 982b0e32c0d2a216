"""The paper's safety and efficiency metrics of one swarm passage, one instant at a time.

:class:`PassageMetrics` is the one model of these metrics: it is handed the positions
[m] of the vehicles at successive instants and keeps running minima, latches and
counts (no history).  Two observers are built on it: :class:`PassageRecorder` (the
offline simulator's, every physics step, with the lower bounds and the JSON summary)
and the daemon's :class:`columba.gcs.daemon.monitor.SafetyMonitor` (live telemetry), so
a simulated run, a live mission and a replay of its tlogs are judged alike.

Definitions (positions are vehicle centres ``p``; ``r_p`` is the physical radius):

* passed: a vehicle has *passed* once its centre first crosses the finishing line
  (``Projection.past_finish``); it stays passed.  ``pass_through_time_s`` is the time the
  last vehicle passed; ``completed`` says whether that happened before the time limit.
* ``min_separation_m``: minimum over the run of the minimum pairwise centre distance,
  all vehicles (passed or not), with the time and the pair.
* ``conflicts``: pair-events closer than ``2 r_p`` (two discs of radius ``r_p`` touch):
  a pair entering that distance counts once per entry, however long it stays.
  ``conflicts_rp`` is the same with the paper's own criterion ``r_p``.
* ``min_boundary_clearance_m``: minimum over the run of ``Projection.boundary_distance``
  of the vehicles that have not passed yet (a vehicle is judged up to and including the
  instant it passes: beyond the finishing line the tube has ended).  Negative means a
  centre left the tube.
* ``tube_exits``: how many vehicles ever had their centre outside the tube before
  passing.  An *exit* is a judged vehicle going from inside to outside (``< 0``); it is
  back inside once its clearance is ``> 0``.
* lower bound of the pass-through time (physical, ignoring acceleration; straight
  lines, because a vehicle may cut the inside of a bend):
  ``lower_bound_distance_s = max_i dist(p_i, finishing line) / v_max`` (the last
  vehicle's distance at full speed) and ``lower_bound_capacity_s``: every vehicle
  must cross the narrowest cross-section (width ``w = 2 r_min``); discs kept ``2 r_p``
  apart can only cross it so fast (a packing bound, :func:`_crossing_time`); add the
  first vehicle's distance to that section and the section's distance to the
  finishing line.
  ``lower_bound_time_s`` is the larger of the two.

Separation is measured on whatever coordinates the observer passes (the plane for the
simulator; the plane plus altitude for the monitor, so a landed vehicle is no conflict
for one flying over it); tube keeping always on the plane.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from columba.planner.tube import Projection, Tube

FloatArray = NDArray[np.float64]


def _section(tube: Tube, k: int) -> tuple[FloatArray, FloatArray]:
    """End points of the cross-section at centre-line sample ``k``."""
    off = tube.normal[k] * tube.radius[k]
    return tube.centerline[k] + off, tube.centerline[k] - off


def _distance_to_segment(p: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    ab = b - a
    u = np.clip(((p - a) @ ab) / float(ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + u[:, None] * ab), axis=1)


def lower_bounds(tube: Tube, start: ArrayLike, v_max: float, r_p: float) -> tuple[float, float]:
    """(distance bound, capacity bound) of the pass-through time [s] (module docstring)."""
    p = np.asarray(start, dtype=float).reshape(-1, 2)
    n = p.shape[0]
    finish = _section(tube, len(tube.s) - 1)
    to_finish = _distance_to_segment(p, *finish)
    dist_bound = float(np.max(to_finish)) / v_max
    k = int(np.argmin(tube.radius))
    narrow = _section(tube, k)
    width = 2.0 * float(tube.radius[k])
    first = float(np.min(_distance_to_segment(p, *narrow))) if tube.s[k] > 0 else 0.0
    mid = (narrow[0] + narrow[1]) / 2.0
    last_leg = max(0.0, float(_distance_to_segment(mid[None, :], *finish)[0]) - width / 2.0)
    cap_bound = (first + last_leg) / v_max + _crossing_time(n, width, v_max, 2.0 * r_p)
    return dist_bound, cap_bound


def _crossing_time(n: int, width: float, v_max: float, spacing: float) -> float:
    """Least time between the first and the last of ``n`` vehicles crossing a segment of
    length ``width`` at speeds <= ``v_max``, centres always >= ``spacing`` apart.

    Whoever crosses within ``T`` after the first was, at the first crossing, within
    ``v_max T`` of the segment on its upstream side: in the convex region ``K`` = the
    segment swept ``v_max T`` upstream plus two quarter discs at its ends (area
    ``A = w vT + pi (vT)^2 / 2``, perimeter ``P = w + (2 + pi) vT``).  By Groemer's
    (Oler's) inequality at most ``2 A / (sqrt(3) d^2) + P / (2 d) + 1`` points ``d``
    apart fit in ``K``; solve for the smallest ``T`` that admits ``n``.
    """
    if n <= 1:
        return 0.0
    d = spacing
    a2 = (2.0 / (math.sqrt(3.0) * d * d)) * (math.pi / 2.0)  # coefficient of (vT)^2
    a1 = (2.0 / (math.sqrt(3.0) * d * d)) * width + (2.0 + math.pi) / (2.0 * d)
    a0 = width / (2.0 * d) + 1.0 - n
    if a0 >= 0:
        return 0.0
    x = (-a1 + math.sqrt(a1 * a1 - 4.0 * a2 * a0)) / (2.0 * a2)
    return x / v_max


_NONE = np.empty(0, dtype=np.intp)


class PassageStep(NamedTuple):
    """What one observed instant showed.

    ``exits`` and ``conflicts`` are rows (indices into ``PassageMetrics.ids``): the
    vehicles that went outside the tube at this instant, and the pairs ``(a, b)``,
    ``a < b``, that came closer than ``2 r_p`` (sorted).
    """

    separation_m: float  # min pairwise distance now (inf with fewer than two vehicles)
    clearance_m: float  # min boundary clearance of the judged vehicles now (inf: none)
    projection: Projection
    exits: NDArray[np.intp]
    conflicts: list[tuple[int, int]]


@dataclass
class PassageMetrics:
    """The running passage metrics of the module docstring; pure (no clock, no I/O).

    Feed :meth:`observe` the vehicles' positions at successive instants.  The public
    fields are the metrics so far; an observer restoring a snapshot may set them.
    """

    tube: Tube
    ids: tuple[int, ...]
    r_p: float
    passed: NDArray[np.bool_] = field(init=False)
    passed_at: FloatArray = field(init=False)  # [s]; nan if not passed (or not known when)
    outside: NDArray[np.bool_] = field(init=False)  # centre outside the tube now
    min_separation_m: float = field(init=False, default=math.inf)
    min_separation_time_s: float | None = field(init=False, default=None)
    min_separation_pair: tuple[int, int] | None = field(init=False, default=None)
    min_boundary_clearance_m: float = field(init=False, default=math.inf)
    min_boundary_time_s: float | None = field(init=False, default=None)
    conflicts: int = field(init=False, default=0)
    conflicts_rp: int = field(init=False, default=0)
    exited: set[int] = field(init=False, default_factory=set)
    time_s: float = field(init=False, default=0.0)  # the last instant observed
    _in_2rp: set[tuple[int, int]] = field(init=False, default_factory=set)
    _in_rp: set[tuple[int, int]] = field(init=False, default_factory=set)
    _all: NDArray[np.intp] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.ids = tuple(int(i) for i in self.ids)
        n = len(self.ids)
        self.passed = np.zeros(n, dtype=bool)
        self.passed_at = np.full(n, np.nan)
        self.outside = np.zeros(n, dtype=bool)
        self._all = np.arange(n)

    @property
    def completed(self) -> bool:
        return bool(np.all(self.passed))

    def observe(
        self,
        t: float,
        xy: FloatArray,
        *,
        rows: NDArray[np.intp] | None = None,
        points: FloatArray | None = None,
    ) -> PassageStep:
        """Record the vehicles at time ``t`` [s].

        Args:
            xy: plane positions [m; (M, 2)] of the vehicles ``rows``.
            rows: which vehicles (indices into ``ids``, ascending); default all, in order.
            points: the coordinates [m; (M, d)] separation is measured on; default ``xy``.
        """
        rows = self._all if rows is None else np.asarray(rows, dtype=np.intp)
        points = xy if points is None else points
        self.time_s = t
        proj = self.tube.project(xy)
        was = self.passed[rows]
        newly = proj.past_finish & ~was
        if newly.any():
            self.passed[rows[newly]] = True
            self.passed_at[rows[newly]] = t
        # tube keeping: only vehicles still in the tube (not passed before now)
        judged = np.flatnonzero(~was) if was.any() else None
        if judged is not None:
            self.outside[rows[was]] = False
        clearance = math.inf
        exits = _NONE
        bd = proj.boundary_distance if judged is None else proj.boundary_distance[judged]
        if bd.size:
            clearance = float(bd.min())
            if clearance < self.min_boundary_clearance_m:
                self.min_boundary_clearance_m, self.min_boundary_time_s = clearance, t
            at = rows if judged is None else rows[judged]
            if clearance < 0.0 or self.outside[at].any():
                out = bd < 0.0
                exits = at[out & ~self.outside[at]]
                self.outside[at[out]] = True
                self.outside[at[bd > 0.0]] = False
                self.exited.update(self.ids[r] for r in exits.tolist())
        sep = math.inf
        conflicts: list[tuple[int, int]] = []
        if len(rows) > 1:
            tree = cKDTree(points)
            d, nn = tree.query(points, k=2)
            i = int(np.argmin(d[:, 1]))
            sep = float(d[i, 1])
            if sep < self.min_separation_m:
                a, b = self.ids[rows[i]], self.ids[rows[int(nn[i, 1])]]
                self.min_separation_m, self.min_separation_time_s = sep, t
                self.min_separation_pair = (min(a, b), max(a, b))
            if sep < 2.0 * self.r_p:
                conflicts = self._count_conflicts(tree, rows, sep)
            else:
                self._in_2rp, self._in_rp = set(), set()
        return PassageStep(sep, clearance, proj, exits, conflicts)

    def _count_conflicts(self, tree: cKDTree, rows: NDArray[np.intp], sep: float) -> list[tuple[int, int]]:
        """Pairs closer than 2 r_p (and than r_p) now; count those that were not already."""
        close = _pairs_closer_than(tree, rows, 2.0 * self.r_p)
        close_rp = _pairs_closer_than(tree, rows, self.r_p) if sep < self.r_p else set()
        new = close - self._in_2rp
        self.conflicts += len(new)
        self.conflicts_rp += len(close_rp - self._in_rp)
        self._in_2rp, self._in_rp = close, close_rp
        return sorted(new)


def _pairs_closer_than(tree: cKDTree, rows: NDArray[np.intp], limit: float) -> set[tuple[int, int]]:
    """Row pairs ``(a, b)``, ``a < b``, of the tree's points closer than ``limit``
    (``query_pairs`` includes pairs at exactly its radius)."""
    pairs = tree.query_pairs(float(np.nextafter(limit, 0.0)), output_type="ndarray")
    return {(a, b) for a, b in rows[pairs].tolist()}  # rows ascending: a < b


@dataclass
class PassageRecorder:
    """The offline simulator's observer: :class:`PassageMetrics` plus the lower bounds
    and the summary; feed :meth:`observe` every step."""

    tube: Tube
    ids: tuple[int, ...]
    r_p: float
    v_max: float
    start: FloatArray
    passage: PassageMetrics = field(init=False)

    def __post_init__(self) -> None:
        self.start = np.asarray(self.start, dtype=float)
        self.passage = PassageMetrics(self.tube, self.ids, self.r_p)

    @property
    def completed(self) -> bool:
        return self.passage.completed

    def observe(self, t: float, p: FloatArray) -> tuple[float, float]:
        """Record positions ``p`` [m; (N, 2)] at time ``t`` [s].

        Returns this step's (min pairwise distance, min boundary clearance) for the
        time series plots (``inf`` when undefined).
        """
        step = self.passage.observe(t, p)
        return step.separation_m, step.clearance_m

    def summary(self) -> dict[str, Any]:
        """The JSON-able metrics (keys as in ``columba simulate --json``)."""
        m = self.passage
        dist_lb, cap_lb = lower_bounds(self.tube, self.start, self.v_max, self.r_p)
        lb = max(dist_lb, cap_lb)
        done = m.completed
        ptt = float(np.max(m.passed_at)) if done else None
        return {
            "n": len(self.ids),
            "completed": done,
            "passed": int(np.sum(m.passed)),
            "pass_through_time_s": ptt,
            "lower_bound_time_s": lb,
            "lower_bound_distance_s": dist_lb,
            "lower_bound_capacity_s": cap_lb,
            "ratio_to_lower_bound": (ptt / lb) if done and lb > 0 else None,
            "min_separation_m": None if math.isinf(m.min_separation_m) else m.min_separation_m,
            "min_separation_time_s": m.min_separation_time_s,
            "min_separation_pair": list(m.min_separation_pair) if m.min_separation_pair else None,
            "r_p_m": self.r_p,
            "conflicts": m.conflicts,
            "conflicts_rp": m.conflicts_rp,
            "min_boundary_clearance_m": None if math.isinf(m.min_boundary_clearance_m) else m.min_boundary_clearance_m,
            "min_boundary_time_s": m.min_boundary_time_s,
            "tube_exits": len(m.exited),
            "exited_vehicles": sorted(m.exited),
            "simulated_time_s": m.time_s,
        }
