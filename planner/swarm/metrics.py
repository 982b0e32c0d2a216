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
* the same for the vehicle's *disc* (radius ``r_p``), which is what must stay inside:
  ``min_disc_boundary_clearance_m`` is ``min_boundary_clearance_m - r_p`` (the centre
  within ``radius - r_p`` of the centre line means the disc is inside), and
  ``disc_exits`` counts disc exits per approach: a judged vehicle whose disc goes from
  inside to outside (disc clearance ``< 0``) counts once, and again only after its disc
  was back inside (``> 0``); ``disc_exited_vehicles`` are the vehicles that ever did.
* ``min_disc_obstacle_gap_m``: minimum over the run of the smallest distance between a
  vehicle's disc and an obstacle surface (the mission's discs and polygons,
  :class:`columba.planner.mission.geometry.Obstacles`: signed distance of the centre
  minus ``r_p``; negative = overlap), all vehicles, passed or not (an obstacle stands
  beyond the finishing line too).  ``obstacle_contacts``: a vehicle's disc touching an
  obstacle (gap ``< 0``), once per approach of that vehicle to that obstacle.  Without
  obstacles the gap is undefined (``None``) and there is no contact.
* at the instant a vehicle passes, its clearance is measured across the finishing line
  (``radius - |lateral|``: the cross-section it passes through), not to the line's end
  point.  A vehicle whose previous position is older than ``max_gap_s`` when it is
  first seen past the line (a telemetry gap, a restarted monitor) is latched passed but
  not judged at that instant: the crossing happened where nobody saw it, and its
  position now, in the run-out beyond the line, says nothing about the tube.  Its
  ``passed_at`` is then interpolated along the tube between the two samples.
* lower bound of the pass-through time (physical, ignoring acceleration; straight
  lines, because a vehicle may cut the inside of a bend):
  ``lower_bound_distance_s = max_i dist(p_i, finishing line) / v_max`` (the last
  vehicle's distance at full speed) and ``lower_bound_capacity_s``: every vehicle
  starting before the narrowest cross-section (width ``w = 2 r_min``) must cross it; discs kept ``2 r_p``
  apart can only cross it so fast (a packing bound, :func:`_crossing_time`); add the
  first vehicle's distance to that section and the section's distance to the
  finishing line.
  ``lower_bound_time_s`` is the larger of the two.
* the capacity bound (:mod:`columba.planner.swarm.capacity`): the narrowest section's
  throughput in lanes of vehicles ``2 r_p`` apart with their discs inside, at ``v_max``;
  ``capacity_bound_s`` is the least pass-through time it allows the start (never below
  the distance bound), ``capacity`` its parts (lanes, vehicles per second, ...),
  ``ratio_to_capacity_bound`` the run's time over it.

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

from columba.planner.mission.geometry import Obstacles
from columba.planner.swarm.capacity import capacity_bound, distance_to_segment, section
from columba.planner.tube import Projection, Tube

FloatArray = NDArray[np.float64]


def lower_bounds(tube: Tube, start: ArrayLike, v_max: float, r_p: float) -> tuple[float, float]:
    """(distance bound, capacity bound) of the pass-through time [s] (module docstring)."""
    p = np.asarray(start, dtype=float).reshape(-1, 2)
    n = p.shape[0]
    finish = section(tube, len(tube.s) - 1)
    to_finish = distance_to_segment(p, *finish)
    dist_bound = float(np.max(to_finish)) / v_max
    k = int(np.argmin(tube.radius))
    narrow = section(tube, k)
    width = 2.0 * float(tube.radius[k])
    if tube.s[k] > 0:  # only the vehicles that start before the section cross it
        p = p[tube.project(p).along < tube.s[k]]
        n = p.shape[0]
        if n == 0:
            return dist_bound, 0.0
    first = float(np.min(distance_to_segment(p, *narrow))) if tube.s[k] > 0 else 0.0
    mid = (narrow[0] + narrow[1]) / 2.0
    last_leg = max(0.0, float(distance_to_segment(mid[None, :], *finish)[0]) - width / 2.0)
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

    ``exits``, ``disc_exits`` and ``conflicts`` are rows (indices into
    ``PassageMetrics.ids``): the vehicles whose centre / disc went outside the tube at
    this instant, and the pairs ``(a, b)``, ``a < b``, that came closer than ``2 r_p``
    (sorted).  ``contacts`` are the new ``(row, obstacle index)`` contacts (obstacle
    indices as :meth:`columba.planner.mission.geometry.Obstacles.describe` counts them:
    discs first, then polygons; 0-based).
    """

    separation_m: float  # min pairwise distance now (inf with fewer than two vehicles)
    clearance_m: float  # min boundary clearance of the judged vehicles now (inf: none)
    projection: Projection
    exits: NDArray[np.intp]
    conflicts: list[tuple[int, int]]
    obstacle_gap_m: float = math.inf  # min disc-to-obstacle gap now (inf: no obstacles)
    disc_exits: NDArray[np.intp] = _NONE
    contacts: list[tuple[int, int]] = []
    obstacle_gaps_m: FloatArray | None = None  # per observed row, its nearest obstacle's gap


@dataclass
class PassageMetrics:
    """The running passage metrics of the module docstring; pure (no clock, no I/O).

    Feed :meth:`observe` the vehicles' positions at successive instants.  The public
    fields are the metrics so far; :meth:`snapshot` / :meth:`restore` carry them (and the
    approach state behind the counts) across a restart of the observer.

    ``obstacles``: the mission's obstacles (None: none); ``max_gap_s``: see the module
    docstring (default: any gap is bridged, as the offline simulator observes every step).
    """

    tube: Tube
    ids: tuple[int, ...]
    r_p: float
    obstacles: Obstacles | None = None
    max_gap_s: float = math.inf
    passed: NDArray[np.bool_] = field(init=False)
    passed_at: FloatArray = field(init=False)  # [s]; nan if not passed (or not known when)
    outside: NDArray[np.bool_] = field(init=False)  # centre outside the tube now
    disc_outside: NDArray[np.bool_] = field(init=False)  # disc (partly) outside the tube now
    seen_at: FloatArray = field(init=False)  # [s] the last sample of each vehicle (-inf: never)
    seen_along: FloatArray = field(init=False)  # [m] where along the tube it was then
    min_separation_m: float = field(init=False, default=math.inf)
    min_separation_time_s: float | None = field(init=False, default=None)
    min_separation_pair: tuple[int, int] | None = field(init=False, default=None)
    min_boundary_clearance_m: float = field(init=False, default=math.inf)
    min_boundary_time_s: float | None = field(init=False, default=None)
    min_disc_obstacle_gap_m: float = field(init=False, default=math.inf)
    min_disc_obstacle_time_s: float | None = field(init=False, default=None)
    min_disc_obstacle_vehicle: int | None = field(init=False, default=None)
    min_disc_obstacle_index: int | None = field(init=False, default=None)  # 0-based (discs, then polygons)
    conflicts: int = field(init=False, default=0)
    conflicts_rp: int = field(init=False, default=0)
    obstacle_contacts: int = field(init=False, default=0)
    disc_exits: int = field(init=False, default=0)
    exited: set[int] = field(init=False, default_factory=set)
    disc_exited: set[int] = field(init=False, default_factory=set)
    contact_vehicles: set[int] = field(init=False, default_factory=set)
    time_s: float = field(init=False, default=0.0)  # the last instant observed
    _in_2rp: set[tuple[int, int]] = field(init=False, default_factory=set)
    _in_rp: set[tuple[int, int]] = field(init=False, default_factory=set)
    _in_contact: set[tuple[int, int]] = field(init=False, default_factory=set)  # (row, obstacle)
    _all: NDArray[np.intp] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.ids = tuple(int(i) for i in self.ids)
        n = len(self.ids)
        self.passed = np.zeros(n, dtype=bool)
        self.passed_at = np.full(n, np.nan)
        self.outside = np.zeros(n, dtype=bool)
        self.disc_outside = np.zeros(n, dtype=bool)
        self.seen_at = np.full(n, -np.inf)
        self.seen_along = np.full(n, np.nan)
        self._all = np.arange(n)
        if self.obstacles is not None and self.obstacles.count == 0:
            self.obstacles = None

    @property
    def completed(self) -> bool:
        return bool(np.all(self.passed))

    @property
    def min_disc_boundary_clearance_m(self) -> float:
        """The smallest clearance of a judged vehicle's disc to the tube wall [m] (inf: none)."""
        return self.min_boundary_clearance_m - self.r_p

    def observe(
        self,
        t: float,
        xy: FloatArray,
        *,
        rows: NDArray[np.intp] | None = None,
        points: FloatArray | None = None,
        stamps: FloatArray | None = None,
        grounded: NDArray[np.bool_] | None = None,
    ) -> PassageStep:
        """Record the vehicles at time ``t`` [s].

        Args:
            xy: plane positions [m; (M, 2)] of the vehicles ``rows``; finite.
            rows: which vehicles (indices into ``ids``, ascending); default all, in order.
            points: the coordinates [m; (M, d)] separation is measured on; default ``xy``.
            stamps: when each position was measured [s; (M,)] (default ``t``): what
                the gap rule of the module docstring compares.
            grounded: which vehicles stand on the ground [(M,)] (flown: the daemon's
                monitor); a pair of two such is not judged (parked vehicles do not
                collide, and their position noise would say they do), a pair with one
                vehicle off the ground is.
        """
        rows = self._all if rows is None else np.asarray(rows, dtype=np.intp)
        points = xy if points is None else points
        stamp = np.full(len(rows), float(t)) if stamps is None else np.asarray(stamps, dtype=float)
        self.time_s = t
        proj = self.tube.project(xy)
        was = self.passed[rows]
        newly = proj.past_finish & ~was
        unseen = np.zeros(len(rows), dtype=bool)
        if newly.any():
            unseen = newly & (stamp - self.seen_at[rows] > self.max_gap_s)
            r_new = rows[newly]
            self.passed[r_new] = True
            self.passed_at[r_new] = t
            if unseen.any():
                self.passed_at[rows[unseen]] = self._crossing_time(rows[unseen], stamp[unseen],
                                                                   proj.along[unseen], t)
        self.seen_at[rows] = stamp
        self.seen_along[rows] = proj.along
        # tube keeping: only vehicles still in the tube (not passed before now, and a
        # crossing that was seen), measured across the finishing line when passing now
        skip = was | unseen
        judged = np.flatnonzero(~skip) if skip.any() else None
        if skip.any():
            self.outside[rows[skip]] = False
            self.disc_outside[rows[skip]] = False
        bd_all = proj.boundary_distance
        if newly.any():
            bd_all = bd_all.copy()
            bd_all[newly] = proj.radius[newly] - np.abs(proj.lateral[newly])
        clearance = math.inf
        exits = disc_exits = _NONE
        bd = bd_all if judged is None else bd_all[judged]
        if bd.size:
            clearance = float(bd.min())
            if clearance < self.min_boundary_clearance_m:
                self.min_boundary_clearance_m, self.min_boundary_time_s = clearance, t
            at = rows if judged is None else rows[judged]
            exits = self._transitions(bd, at, self.outside, self.exited, 0.0)
            disc_exits = self._transitions(bd, at, self.disc_outside, self.disc_exited, self.r_p)
            self.disc_exits += len(disc_exits)
        gap_now, gaps, contacts = self._obstacles(t, xy, rows)
        sep = math.inf
        conflicts: list[tuple[int, int]] = []
        ground = None if grounded is None or not np.any(grounded) else np.asarray(grounded, dtype=bool)
        air = np.arange(len(rows)) if ground is None else np.flatnonzero(~ground)
        if len(rows) > 1 and air.size:
            tree = cKDTree(points)
            d, nn = tree.query(points[air] if ground is not None else points, k=2)
            i = int(np.argmin(d[:, 1]))
            sep = float(d[i, 1])
            if sep < self.min_separation_m:
                a, b = self.ids[rows[air[i]]], self.ids[rows[int(nn[i, 1])]]
                self.min_separation_m, self.min_separation_time_s = sep, t
                self.min_separation_pair = (min(a, b), max(a, b))
            if sep < 2.0 * self.r_p:
                on_ground = None if ground is None else set(rows[ground].tolist())
                conflicts = self._count_conflicts(tree, rows, sep, on_ground)
            else:
                self._in_2rp, self._in_rp = set(), set()
        else:
            self._in_2rp, self._in_rp = set(), set()
        return PassageStep(sep, clearance, proj, exits, conflicts, gap_now, disc_exits, contacts, gaps)

    def _transitions(self, bd: FloatArray, at: NDArray[np.intp], state: NDArray[np.bool_],
                     ever: set[int], margin: float) -> NDArray[np.intp]:
        """Rows going outside (``bd < margin``) now; ``state`` updated (back inside at ``> margin``)."""
        if not (bd.min() < margin or state[at].any()):
            return _NONE
        out = bd < margin
        new = at[out & ~state[at]]
        state[at[out]] = True
        state[at[bd > margin]] = False
        ever.update(self.ids[r] for r in new.tolist())
        return new

    def _crossing_time(self, rows: NDArray[np.intp], stamp: FloatArray, along: FloatArray, t: float) -> FloatArray:
        """When vehicles first seen past the line after a gap crossed it: interpolated
        along the tube between their last sample and this one (``t`` if unknown)."""
        t0, s0 = self.seen_at[rows], self.seen_along[rows]
        length = self.tube.length
        ok = np.isfinite(t0) & np.isfinite(s0) & (along > s0) & (s0 < length)
        with np.errstate(invalid="ignore", divide="ignore"):
            frac = np.clip((length - s0) / (along - s0), 0.0, 1.0)
        return np.where(ok, t0 + frac * (stamp - t0), t)

    def _obstacles(self, t: float, xy: FloatArray, rows: NDArray[np.intp]
                   ) -> tuple[float, FloatArray | None, list[tuple[int, int]]]:
        """Disc-to-obstacle gaps now: (min, per row, new contacts)."""
        if self.obstacles is None or not len(rows):
            return math.inf, None, []
        each = self.obstacles.distances_each(xy) - self.r_p  # (M, obstacles)
        nearest = each.argmin(axis=1)
        gaps = each[np.arange(len(rows)), nearest]
        k = int(np.argmin(gaps))
        gap = float(gaps[k])
        if gap < self.min_disc_obstacle_gap_m:
            self.min_disc_obstacle_gap_m, self.min_disc_obstacle_time_s = gap, t
            self.min_disc_obstacle_vehicle = self.ids[int(rows[k])]
            self.min_disc_obstacle_index = int(nearest[k])
        contacts: list[tuple[int, int]] = []
        if gap < 0.0 or self._in_contact:
            mine = set(rows.tolist())
            r, o = np.nonzero(each < 0.0)
            now = {(int(rows[a]), int(b)) for a, b in zip(r.tolist(), o.tolist())}
            # vehicles not observed now keep their contact state
            kept = {c for c in self._in_contact if c[0] not in mine}
            contacts = sorted(now - self._in_contact)
            self.obstacle_contacts += len(contacts)
            self.contact_vehicles.update(self.ids[a] for a, _ in contacts)
            self._in_contact = now | kept
        return gap, gaps, contacts

    def _count_conflicts(self, tree: cKDTree, rows: NDArray[np.intp], sep: float,
                         on_ground: set[int] | None = None) -> list[tuple[int, int]]:
        """Pairs closer than 2 r_p (and than r_p) now, but for pairs of two rows
        ``on_ground``; count those that were not already."""
        close = _pairs_closer_than(tree, rows, 2.0 * self.r_p)
        close_rp = _pairs_closer_than(tree, rows, self.r_p) if sep < self.r_p else set()
        if on_ground:
            close = {q for q in close if not (q[0] in on_ground and q[1] in on_ground)}
            close_rp = {q for q in close_rp if not (q[0] in on_ground and q[1] in on_ground)}
        new = close - self._in_2rp
        self.conflicts += len(new)
        self.conflicts_rp += len(close_rp - self._in_rp)
        self._in_2rp, self._in_rp = close, close_rp
        return sorted(new)

    # ------------------------------------------------------------------ restart
    def snapshot(self) -> dict[str, Any]:
        """Everything :meth:`restore` needs to continue exactly, JSON-able, by sysid."""
        ids = self.ids

        def num(x: float) -> float | None:
            return float(x) if math.isfinite(x) else None

        def pairs(rows: set[tuple[int, int]]) -> list[list[int]]:
            return sorted([ids[a], ids[b]] for a, b in rows)

        return {
            "time_s": self.time_s,
            "passed_at": [[ids[r], num(self.passed_at[r])] for r in np.flatnonzero(self.passed).tolist()],
            "seen": [[ids[r], float(self.seen_at[r]), num(self.seen_along[r])]
                     for r in np.flatnonzero(np.isfinite(self.seen_at)).tolist()],
            "outside": [ids[r] for r in np.flatnonzero(self.outside).tolist()],
            "disc_outside": [ids[r] for r in np.flatnonzero(self.disc_outside).tolist()],
            "min_separation": [num(self.min_separation_m), self.min_separation_time_s,
                               list(self.min_separation_pair) if self.min_separation_pair else None],
            "min_boundary": [num(self.min_boundary_clearance_m), self.min_boundary_time_s],
            "min_obstacle": [num(self.min_disc_obstacle_gap_m), self.min_disc_obstacle_time_s,
                             self.min_disc_obstacle_vehicle, self.min_disc_obstacle_index],
            "conflicts": [self.conflicts, self.conflicts_rp],
            "obstacle_contacts": self.obstacle_contacts,
            "disc_exits": self.disc_exits,
            "exited": sorted(self.exited),
            "disc_exited": sorted(self.disc_exited),
            "contact_vehicles": sorted(self.contact_vehicles),
            "close_pairs": pairs(self._in_2rp),
            "close_pairs_rp": pairs(self._in_rp),
            "contacts": sorted([ids[r], o] for r, o in self._in_contact),
        }

    def restore(self, snap: dict[str, Any]) -> None:
        """Continue from a :meth:`snapshot` (vehicles not among ``ids`` are ignored)."""
        row = {sysid: k for k, sysid in enumerate(self.ids)}

        def inf(x: Any) -> float:
            return math.inf if x is None else float(x)

        def known(items: Any) -> list[Any]:
            return [x for x in items if (x[0] if isinstance(x, list) else x) in row]

        self.time_s = float(snap.get("time_s", 0.0))
        for sysid, at in known(snap.get("passed_at", [])):
            self.passed[row[sysid]] = True
            self.passed_at[row[sysid]] = math.nan if at is None else float(at)
        for sysid, at, along in known(snap.get("seen", [])):
            self.seen_at[row[sysid]] = float(at)
            self.seen_along[row[sysid]] = math.nan if along is None else float(along)
        for name in ("outside", "disc_outside"):
            flags = getattr(self, name)
            for sysid in known(snap.get(name, [])):
                flags[row[sysid]] = True
        sep, sep_t, pair = snap.get("min_separation", [None, None, None])
        self.min_separation_m, self.min_separation_time_s = inf(sep), sep_t
        self.min_separation_pair = tuple(pair) if pair else None  # type: ignore[assignment]
        bd, bd_t = snap.get("min_boundary", [None, None])
        self.min_boundary_clearance_m, self.min_boundary_time_s = inf(bd), bd_t
        gap, gap_t, gap_v, gap_k = snap.get("min_obstacle", [None, None, None, None])
        self.min_disc_obstacle_gap_m, self.min_disc_obstacle_time_s = inf(gap), gap_t
        self.min_disc_obstacle_vehicle, self.min_disc_obstacle_index = gap_v, gap_k
        self.conflicts, self.conflicts_rp = (int(x) for x in snap.get("conflicts", [0, 0]))
        self.obstacle_contacts = int(snap.get("obstacle_contacts", 0))
        self.disc_exits = int(snap.get("disc_exits", 0))
        self.exited = {int(i) for i in snap.get("exited", [])}
        self.disc_exited = {int(i) for i in snap.get("disc_exited", [])}
        self.contact_vehicles = {int(i) for i in snap.get("contact_vehicles", [])}

        def rows(pairs: Any) -> set[tuple[int, int]]:
            out = set()
            for a, b in pairs:
                if a in row and b in row:
                    ra, rb = sorted((row[a], row[b]))
                    out.add((ra, rb))
            return out

        self._in_2rp = rows(snap.get("close_pairs", []))
        self._in_rp = rows(snap.get("close_pairs_rp", []))
        self._in_contact = {(row[s], int(o)) for s, o in known(snap.get("contacts", []))}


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
    obstacles: Obstacles | None = None
    passage: PassageMetrics = field(init=False)

    def __post_init__(self) -> None:
        self.start = np.asarray(self.start, dtype=float)
        self.passage = PassageMetrics(self.tube, self.ids, self.r_p, self.obstacles)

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
        capacity = capacity_bound(self.tube, self.start, self.v_max, self.r_p)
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
            "capacity_bound_s": _finite(capacity.bound_s),
            "ratio_to_capacity_bound": (ptt / capacity.bound_s) if done and 0 < capacity.bound_s < math.inf else None,
            "capacity": capacity.to_dict(),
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
            **disc_figures(m),
            "simulated_time_s": m.time_s,
        }


def _finite(value: float) -> float | None:
    return None if math.isinf(value) else value


def disc_figures(m: PassageMetrics, digits: int | None = None) -> dict[str, Any]:
    """The disc figures of a passage (keys as in ``columba simulate --json`` and the
    daemon's status): disc-to-obstacle gap and contacts, disc clearance to the tube wall
    and disc exits; ``None`` where undefined (no obstacles, nothing judged yet)."""
    def num(x: float) -> float | None:
        v = _finite(x)
        return v if v is None or digits is None else round(v, digits)

    return {
        "min_disc_obstacle_gap_m": num(m.min_disc_obstacle_gap_m),
        "min_disc_obstacle_time_s": m.min_disc_obstacle_time_s,
        "min_disc_obstacle_vehicle": m.min_disc_obstacle_vehicle,
        "min_disc_obstacle": (None if m.min_disc_obstacle_index is None
                              else m.min_disc_obstacle_index + 1),  # 1-based, discs then polygons
        "obstacle_contacts": m.obstacle_contacts,
        "contact_vehicles": sorted(m.contact_vehicles),
        "min_disc_boundary_clearance_m": num(m.min_disc_boundary_clearance_m),
        "disc_exits": m.disc_exits,
        "disc_exited_vehicles": sorted(m.disc_exited),
    }
