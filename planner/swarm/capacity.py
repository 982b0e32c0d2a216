"""The capacity bound: how fast a tube's narrowest section lets a swarm through.

The distance bound of :mod:`columba.planner.swarm.metrics` (the last vehicle's straight
line to the finishing line at ``v_max``) says nothing about the crowd: 20 vehicles that
must pass a section one behind the other take longer than one.  This module counts what
the narrowest cross-section physically allows when every vehicle keeps its disc inside
the tube and no two centres come closer than the conflict distance ``d = 2 r_p``:

* the *centre band*: a disc of radius ``r_p`` is inside a section of width ``w`` only
  if its centre is within ``w / 2 - r_p`` of the centre line, so centres cross the
  section inside a band of width ``b = w - 2 r_p`` (``b < 0``: no vehicle fits);
* *lanes*: ``k`` streams across the band, equally spaced ``g = b / (k - 1)`` apart
  (one lane on the centre line for ``k = 1``).  Along a lane vehicles follow at a
  headway ``P``, neighbouring lanes staggered by ``P / 2``; the nearest vehicles of
  neighbouring lanes are ``sqrt((P/2)^2 + g^2)`` apart, so
  ``P = max(d, 2 sqrt(d^2 - g^2))`` (``P = d`` once ``g >= sqrt(3)/2 d``: the
  hexagonal packing).  Lanes two apart are level with each other and ``2 g`` apart,
  which needs ``g >= d / 2`` for ``k >= 3``;
* *throughput*: ``k v_max / P`` vehicles per second, the best over ``k``;
* the *minimum pass-through time* of ``N`` vehicles, of which ``M`` start before the
  section (the others start past it and only the distance bound holds them): the first
  of the ``M`` can reach the section no sooner than its straight-line distance at
  ``v_max``; the ``M`` then cross
  lane by lane (two staggered groups of lanes, one every ``P / (2 v_max)``; one lane:
  one vehicle every ``P / v_max``); the last vehicle still has the section's distance
  to the finishing line to fly.  The bound is never below the distance bound.

This is the throughput of the best *lane pattern*, what a stream of vehicles flying
abreast and staggered achieves: not a theorem about every possible arrangement (the
packing bound ``lower_bound_capacity_s`` of :mod:`~columba.planner.swarm.metrics` is
one, and is looser).  In a section just one disc wide (``b = 0``: single file) it is
exact: two vehicles crossing the same point ``d`` apart need ``d / v_max`` between
them; any wider band lets two staggered lanes (a zigzag) do better.

Pure: numpy only.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from columba.planner.tube import Tube

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Lanes:
    """The best lane pattern across one section (see the module docstring)."""

    width_m: float  # the section's width w = 2 r [m]
    band_m: float  # the centre band b = w - 2 r_p [m]
    spacing_m: float  # the conflict distance d [m]
    lanes: int  # k (0: not even one vehicle fits)
    lane_gap_m: float  # lateral distance between neighbouring lanes g [m] (0 for one lane)
    headway_m: float  # distance between successive vehicles of one lane P [m]
    vehicles_per_s: float  # k v_max / P

    def crossing_time_s(self, n: int, v_max: float) -> float:
        """Least time between the first and the last of ``n`` vehicles crossing [s]."""
        if n <= 1:
            return 0.0
        if self.lanes == 0:
            return math.inf
        if self.lanes == 1:
            return (n - 1) * self.headway_m / v_max
        # two staggered groups of lanes (ceil(k/2) and floor(k/2) lanes), P/2 apart
        big, small = (self.lanes + 1) // 2, self.lanes // 2
        per_period = big + small
        full, rest = divmod(n, per_period)
        if rest == 0:
            steps = 2 * full - 1  # the last period's second group
        else:
            steps = 2 * full + (0 if rest <= big else 1)
        return steps * self.headway_m / (2.0 * v_max)


def lanes_across(width_m: float, r_p: float, v_max: float, spacing_m: float | None = None) -> Lanes:
    """The lane pattern of most throughput across a section ``width_m`` wide.

    ``spacing_m``: the least centre distance (default ``2 r_p``, the conflict distance).
    """
    d = 2.0 * r_p if spacing_m is None else float(spacing_m)
    if not (width_m >= 0 and r_p > 0 and v_max > 0 and d > 0):
        raise ValueError(f"lanes_across needs width >= 0 and positive r_p, v_max, spacing; got "
                         f"{width_m}, {r_p}, {v_max}, {d}")
    band = width_m - 2.0 * r_p
    if band < 0:
        return Lanes(width_m, band, d, 0, 0.0, math.inf, 0.0)
    best = Lanes(width_m, band, d, 1, 0.0, d, v_max / d)
    k_max = 2 + int(math.floor(2.0 * band / d + 1e-12))  # k >= 3 needs g = b / (k - 1) >= d / 2
    for k in range(2, k_max + 1):
        g = band / (k - 1)
        if k >= 3 and g < d / 2.0 - 1e-12:
            break
        if g <= 0:
            continue
        headway = max(d, 2.0 * math.sqrt(max(d * d - g * g, 0.0)))
        flux = k * v_max / headway
        if flux > best.vehicles_per_s + 1e-12:
            best = Lanes(width_m, band, d, k, g, headway, flux)
    return best


@dataclass(frozen=True)
class Capacity:
    """The capacity bound of one start (module docstring); times [s], lengths [m]."""

    n: int
    crossing_n: int  # the vehicles that start before the narrowest section (the others are past it)
    v_max_m_s: float
    narrowest: Lanes  # the pattern at the narrowest section
    section_along_m: float  # where along the tube that section is
    to_section_s: float  # the first vehicle's straight line to it at v_max
    crossing_s: float  # first to last vehicle across it
    after_section_s: float  # from it to the finishing line at v_max
    distance_bound_s: float  # the last vehicle's straight line to the finishing line at v_max
    bound_s: float  # max(distance bound, to_section + crossing + after_section)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able, the keys of ``columba simulate --json``'s ``capacity``."""
        lanes = asdict(self.narrowest)
        return {
            "bound_s": self.bound_s if math.isfinite(self.bound_s) else None,
            "lanes": self.narrowest.lanes,
            "crossing_n": self.crossing_n,
            "vehicles_per_s": self.narrowest.vehicles_per_s,
            "width_m": self.narrowest.width_m,
            "band_m": self.narrowest.band_m,
            "lane_gap_m": lanes["lane_gap_m"],
            "headway_m": lanes["headway_m"] if math.isfinite(lanes["headway_m"]) else None,
            "spacing_m": self.narrowest.spacing_m,
            "section_along_m": self.section_along_m,
            "to_section_s": self.to_section_s,
            "crossing_s": self.crossing_s if math.isfinite(self.crossing_s) else None,
            "after_section_s": self.after_section_s,
            "distance_bound_s": self.distance_bound_s,
        }


def section(tube: Tube, k: int) -> tuple[FloatArray, FloatArray]:
    """End points of the cross-section at centre-line sample ``k``."""
    off = tube.normal[k] * tube.radius[k]
    return tube.centerline[k] + off, tube.centerline[k] - off


def distance_to_segment(p: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    """Distance of each point of ``p`` [(N, 2)] to the segment ``a``-``b``."""
    ab = b - a
    u = np.clip(((p - a) @ ab) / float(ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + u[:, None] * ab), axis=1)


def capacity_bound(tube: Tube, start: ArrayLike, v_max: float, r_p: float,
                   spacing_m: float | None = None) -> Capacity:
    """The capacity bound of a swarm starting at ``start`` [m; (N, 2)] (module docstring).

    The narrowest section is the centre-line sample of least radius (the first of
    equals); a start already past it (the section at ``s = 0``) is not flown to.
    """
    p = np.asarray(start, dtype=float).reshape(-1, 2)
    n = p.shape[0]
    finish = section(tube, len(tube.s) - 1)
    distance_bound = float(np.max(distance_to_segment(p, *finish))) / v_max if n else 0.0
    k = int(np.argmin(tube.radius))
    lanes = lanes_across(2.0 * float(tube.radius[k]), r_p, v_max, spacing_m)
    narrow = section(tube, k)
    # only the vehicles that start before the section cross it (a pack strung along a
    # narrow tube may start partly beyond its waist)
    before = p[tube.project(p).along < tube.s[k]] if n and tube.s[k] > 0 else p
    m = before.shape[0]
    to_section = float(np.min(distance_to_segment(before, *narrow))) / v_max if (m and tube.s[k] > 0) else 0.0
    mid = (narrow[0] + narrow[1]) / 2.0
    after = max(0.0, float(distance_to_segment(mid[None, :], *finish)[0]) - lanes.width_m / 2.0) / v_max
    crossing = lanes.crossing_time_s(m, v_max)
    bound = max(distance_bound, to_section + crossing + after) if m else distance_bound
    return Capacity(n, m, float(v_max), lanes, float(tube.s[k]), to_section, crossing, after, distance_bound, bound)
