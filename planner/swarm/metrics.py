"""The paper's safety and efficiency metrics of one swarm passage, sampled every step.

:class:`PassageRecorder` is an observer: the simulator hands it the positions [m] of
every vehicle at every physics step and it keeps running minima and counts (no history
kept here; the simulator records trajectories separately).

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
  of the vehicles that have not passed yet (beyond the finishing line the tube has
  ended).  Negative means a centre left the tube.
* ``tube_exits``: how many vehicles ever had their centre outside the tube before
  passing.
* lower bound of the pass-through time (physical, ignoring acceleration; straight
  lines, because a vehicle may cut the inside of a bend):
  ``lower_bound_distance_s = max_i dist(p_i, finishing line) / v_max`` (the last
  vehicle's distance at full speed) and ``lower_bound_capacity_s``: every vehicle
  must cross the narrowest cross-section (width ``w = 2 r_min``); discs kept ``2 r_p``
  apart can only cross it so fast (a packing bound, :func:`_crossing_time`); add the
  first vehicle's distance to that section and the section's distance to the
  finishing line.
  ``lower_bound_time_s`` is the larger of the two.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from columba.planner.tube import Tube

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


@dataclass
class PassageRecorder:
    """Running metrics of one passage; feed :meth:`observe` every step."""

    tube: Tube
    ids: tuple[int, ...]
    r_p: float
    v_max: float
    start: FloatArray
    passed_at: FloatArray = field(init=False)
    min_separation_m: float = field(init=False, default=math.inf)
    min_separation_time_s: float | None = field(init=False, default=None)
    min_separation_pair: tuple[int, int] | None = field(init=False, default=None)
    min_boundary_clearance_m: float = field(init=False, default=math.inf)
    min_boundary_time_s: float | None = field(init=False, default=None)
    conflicts: int = field(init=False, default=0)
    conflicts_rp: int = field(init=False, default=0)
    exited: set[int] = field(init=False, default_factory=set)
    _in_2rp: set[tuple[int, int]] = field(init=False, default_factory=set)
    _in_rp: set[tuple[int, int]] = field(init=False, default_factory=set)
    time_s: float = field(init=False, default=0.0)

    def __post_init__(self) -> None:
        self.passed_at = np.full(len(self.ids), np.nan)
        self.start = np.asarray(self.start, dtype=float)

    @property
    def passed(self) -> NDArray[np.bool_]:
        return ~np.isnan(self.passed_at)

    @property
    def completed(self) -> bool:
        return bool(np.all(self.passed))

    def observe(self, t: float, p: FloatArray) -> tuple[float, float]:
        """Record positions ``p`` [m; (N, 2)] at time ``t`` [s].

        Returns this step's (min pairwise distance, min boundary clearance) for the
        time series plots (``inf`` when undefined).
        """
        self.time_s = t
        proj = self.tube.project(p)
        newly = proj.past_finish & ~self.passed
        self.passed_at[newly] = t
        # boundary: only vehicles still in the tube (not yet passed)
        active = ~self.passed | newly
        clearance = math.inf
        if np.any(active):
            bd = proj.boundary_distance[active]
            clearance = float(bd.min())
            if clearance < self.min_boundary_clearance_m:
                self.min_boundary_clearance_m, self.min_boundary_time_s = clearance, t
            out = np.flatnonzero(active)[bd < 0.0]
            self.exited.update(int(self.ids[k]) for k in out)
        sep = math.inf
        n = p.shape[0]
        if n > 1:
            tree = cKDTree(p)
            d, k = tree.query(p, k=2)
            i = int(np.argmin(d[:, 1]))
            sep = float(d[i, 1])
            if sep < self.min_separation_m:
                j = int(k[i, 1])
                self.min_separation_m, self.min_separation_time_s = sep, t
                self.min_separation_pair = (min(self.ids[i], self.ids[j]), max(self.ids[i], self.ids[j]))
            if sep < 2.0 * self.r_p:
                pairs = {tuple(x) for x in tree.query_pairs(2.0 * self.r_p, output_type="ndarray").tolist()}
                self.conflicts += len(pairs - self._in_2rp)
                self._in_2rp = pairs
                close = {q for q in pairs if np.hypot(*(p[q[0]] - p[q[1]])) < self.r_p}
                self.conflicts_rp += len(close - self._in_rp)
                self._in_rp = close
            else:
                self._in_2rp, self._in_rp = set(), set()
        return sep, clearance

    def summary(self) -> dict[str, Any]:
        """The JSON-able metrics (keys as in ``columba simulate --json``)."""
        dist_lb, cap_lb = lower_bounds(self.tube, self.start, self.v_max, self.r_p)
        lb = max(dist_lb, cap_lb)
        done = self.completed
        ptt = float(np.max(self.passed_at)) if done else None
        return {
            "n": len(self.ids),
            "completed": done,
            "passed": int(np.sum(self.passed)),
            "pass_through_time_s": ptt,
            "lower_bound_time_s": lb,
            "lower_bound_distance_s": dist_lb,
            "lower_bound_capacity_s": cap_lb,
            "ratio_to_lower_bound": (ptt / lb) if done and lb > 0 else None,
            "min_separation_m": None if math.isinf(self.min_separation_m) else self.min_separation_m,
            "min_separation_time_s": self.min_separation_time_s,
            "min_separation_pair": list(self.min_separation_pair) if self.min_separation_pair else None,
            "r_p_m": self.r_p,
            "conflicts": self.conflicts,
            "conflicts_rp": self.conflicts_rp,
            "min_boundary_clearance_m": None if math.isinf(self.min_boundary_clearance_m) else self.min_boundary_clearance_m,
            "min_boundary_time_s": self.min_boundary_time_s,
            "tube_exits": len(self.exited),
            "exited_vehicles": sorted(self.exited),
            "simulated_time_s": self.time_s,
        }
