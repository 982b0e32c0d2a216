"""The pigeon-inspired distributed velocity command (paper section 4, METHOD.md section 4).

For agent ``i`` with filtered position ``xi_i = p_i + v_i / l_i`` [m] and velocity
``v_i`` [m/s]::

    v_c,i = v_l,i + v_t,i + v_m,i + v_f,i

    v_l,i = k1 * v_max * t_c(xi_i)                       migration (0 once finished)
    v_t,i = k2 * sum_sides (1/d - 1/r_d)^2 * (xi_i - xi_t,i) / |xi_i - xi_t,i|
    v_m,i = k3 * sum_{j: gap_ij <= r_c} (1/gap_ij - 1/r_c)^2 * xi_ij / |xi_ij|
    v_f,i = - sum_{le in leaders(i)} [ k4 (xi_i - xi_le) + k5 (v_i - v_le) ]

``k1`` does not appear in the paper's equations although section 5.1 sets it to 1; it
is read here as the migration gain (k1 = 1 is the paper's eq. 11).

Two choices the paper leaves open, made explicit as parameters:

``barrier`` -- what the repulsive terms measure.
    ``"paper"``: ``gap_ij = |xi_ij|`` and ``d`` = distance from ``xi_i`` to the boundary,
    exactly eq. 16 and 19: the barriers blow up when two filtered positions coincide,
    i.e. long after two discs of radius ``r_p`` have touched (at ``2 r_p``).
    ``"gap"`` (Columba's default): ``gap_ij = |xi_ij| - 2 r_s`` and
    ``d = (distance to boundary) - wall_offset_m``.  The same barrier functions, shifted
    so they blow up where the *safety discs* of radius ``r_s`` touch and where ``xi``
    comes within ``wall_offset_m`` of the wall.  ``r_s - r_p`` is the margin that covers
    ``|p - xi| = |v| / l`` and the staleness of neighbour states (control period plus
    telemetry latency); ``r_c`` and ``r_d`` are then the widths of the influence bands
    beyond those offsets.  A gap at or below zero is clamped to ``gap_floor_m`` so the
    term stays finite (and, being huge, wins the saturation below).

``saturation`` -- how the sum is kept within ``v_max`` (the vehicle cannot fly faster).
    ``"clip"`` (paper): the sum is scaled down to ``v_max`` as a whole, so a large
    migration or leader term can dilute the repulsion.
    ``"priority"`` (Columba's default): the terms are served in order of what they
    protect -- the tube wall ``v_t`` first (scaled to ``v_max`` if larger), then the
    inter-vehicle term ``v_m``, then the task ``v_l + v_f``; each lower tier is added
    with the largest factor in ``[0, 1]`` that keeps the total within ``v_max``, after
    removing its component against the wall term's direction while the wall term is
    active.  Repulsion is never diluted by the task, neighbours can never push a
    vehicle into the wall, and an agent at a barrier spends its whole speed budget
    moving away from it.

``filter_gamma`` -- a discrete-time safety filter applied last (Columba's addition;
    see :func:`_safety_filter`).  A command is held for a whole control period ``dt``;
    the barriers alone, however steep, cannot stop a vehicle that is one period away
    from contact at ``v_max``.  The filter bounds each agent's approach speed towards
    every neighbour, each tube wall and the start terminal so that no gap can shrink by
    more than the fraction ``gamma`` per period -- exact in ``xi``, because
    ``xi_{k+1} = xi_k + dt v_c`` under a held command.

Three more limits, also off in :data:`PAPER`: ``pair_cap`` bounds each inter-vehicle
term (so one deep intrusion does not drown every other term); ``follow_cap`` bounds
``|v_f|`` (leaders far ahead along a winding tube pull along a straight line, through
the wall; capped below ``v_max`` the migration term always keeps progress along the
tube); ``wall_step`` keeps the two walls' terms, which cancel on the centre line and
are very stiff near it in a narrow tube, from moving ``xi`` more than that fraction of
the way to the centre line in one control period (otherwise a command held for ``dt``
throws ``xi`` across the tube and back -- chattering without progress).

Past the finishing line an agent keeps migrating along the tube's final tangent for
``exit_distance_m`` (0 = the paper's eq. 11: stop at the line) so that the vehicles
behind are not met by a wall of stopped ones; the tube-boundary and leader-follower
terms end at the line.

Everything here is pure numpy; the per-agent :func:`pigeon_command` is what the
distributed agent calls at its control rate, :func:`pigeon_commands` the vectorised
form for simulation (KD-tree neighbour search).  They agree to rounding
(``tests/planner/test_control.py``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from planner.tube import Projection, Tube

if TYPE_CHECKING:  # pragma: no cover
    from planner.hierarchy import Hierarchy
    from planner.mission import ControllerSpec

FloatArray = NDArray[np.float64]

Barrier = Literal["paper", "gap"]
Saturation = Literal["clip", "priority"]


@dataclass(frozen=True)
class ControlParams:
    """Gains, radii and limits of the velocity command (units in the field comments)."""

    k1: float  # migration gain [-]
    k2: float  # tube-boundary repulsion gain [m^3/s]
    k3: float  # inter-vehicle repulsion gain [m^3/s]
    k4: float  # leader position-error gain [1/s]
    k5: float  # leader velocity-error gain [-]
    r_p: float  # physical radius of a vehicle [m]
    r_s: float  # safety radius [m] ("gap" barrier: safety discs must not touch)
    r_c: float  # inter-vehicle influence range [m] (beyond 2 r_s with "gap")
    r_d: float  # boundary influence range [m] (beyond wall_offset_m with "gap")
    v_max: float  # speed limit [m/s]
    gain_l: float  # velocity-tracking gain l of the vehicle model [1/s]
    dt: float  # control period / simulation step [s]
    time_limit_s: float  # simulation time limit [s]
    barrier: Barrier = "gap"
    saturation: Saturation = "priority"
    wall_offset_m: float = 0.0  # "gap" barrier: xi keeps this far from the wall [m]
    gap_floor_m: float = 1e-3  # barrier gaps are clamped to at least this [m]
    pair_cap: float | None = None  # each inter-vehicle term's magnitude is at most this [m/s]
    exit_distance_m: float = 0.0  # migration continues this far past the finishing line [m]
    follow_cap: float | None = None  # |v_f| is limited to this [m/s]; None = unlimited
    wall_step: float | None = None  # v_t may move xi at most this fraction of |lateral| per dt
    filter_gamma: float | None = None  # discrete safety filter rate (0, 1]; None = off
    filter_iterations: int = 4  # projection sweeps of the safety filter (then an exact shrink)
    latency_margin_s: float = 0.0  # assumed age of neighbour states for the filter [s]

    def __post_init__(self) -> None:
        for name in ("r_p", "r_s", "r_c", "r_d", "v_max", "gain_l", "dt", "time_limit_s", "gap_floor_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"controller.{name} must be a positive number, got {value!r}")
        for name in ("k1", "k2", "k3", "k4", "k5", "wall_offset_m", "exit_distance_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"controller.{name} must be a non-negative number, got {value!r}")
        if self.pair_cap is not None and not (np.isfinite(self.pair_cap) and self.pair_cap > 0):
            raise ValueError(f"controller.pair_cap must be a positive number or None, got {self.pair_cap!r}")
        if self.follow_cap is not None and not (np.isfinite(self.follow_cap) and self.follow_cap >= 0):
            raise ValueError(f"controller.follow_cap must be a non-negative number or None, got {self.follow_cap!r}")
        if self.wall_step is not None and not (0 < self.wall_step <= 2):
            raise ValueError(f"controller.wall_step must be in (0, 2] or None, got {self.wall_step!r}")
        if self.filter_gamma is not None and not (0 < self.filter_gamma <= 1):
            raise ValueError(f"controller.filter_gamma must be in (0, 1] or None, got {self.filter_gamma!r}")
        if self.filter_iterations < 1:
            raise ValueError("controller.filter_iterations must be at least 1")
        if not (np.isfinite(self.latency_margin_s) and self.latency_margin_s >= 0):
            raise ValueError("controller.latency_margin_s must be a non-negative number")
        if self.barrier not in ("paper", "gap"):
            raise ValueError(f"controller.barrier must be 'paper' or 'gap', got {self.barrier!r}")
        if self.saturation not in ("clip", "priority"):
            raise ValueError(f"controller.saturation must be 'clip' or 'priority', got {self.saturation!r}")

    # ------------------------------------------------------------ derived facts
    @property
    def pair_offset_m(self) -> float:
        """Distance between filtered positions at which the pair barrier blows up [m]."""
        return 2.0 * self.r_s if self.barrier == "gap" else 0.0

    @property
    def wall_offset_eff_m(self) -> float:
        return self.wall_offset_m if self.barrier == "gap" else 0.0

    @property
    def neighbour_range_m(self) -> float:
        """Filtered-position distance beyond which a neighbour has no influence [m]."""
        reach = self.pair_offset_m + self.r_c
        if self.filter_gamma is not None:
            # the filter's pair constraint can bind while gap < 2 dt v_max / gamma
            reach = max(reach, 2.0 * self.r_s + self.v_max * self.latency_margin_s
                        + 2.0 * self.dt * self.v_max / self.filter_gamma)
        return reach

    # ------------------------------------------------------------ exchange
    @classmethod
    def from_spec(cls, spec: "ControllerSpec | None", base: "ControlParams | None" = None) -> "ControlParams":
        """Parameters from a mission's ``[controller]``; fields left out take ``base``
        (default: :data:`PAPER` if the spec says ``preset = "paper"``, else Columba's
        :data:`DEFAULTS`)."""
        if base is None:
            base = PAPER if spec is not None and getattr(spec, "preset", "columba") == "paper" else DEFAULTS
        if spec is None:
            return base
        given = {
            f.name: getattr(spec, f.name)
            for f in dataclasses.fields(cls)
            if hasattr(spec, f.name) and getattr(spec, f.name) is not None
        }
        return dataclasses.replace(base, **given)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ControlParams":
        """Inverse of :meth:`to_dict`; missing keys take :data:`DEFAULTS`, unknown keys
        are an error (so a typo is not silently ignored)."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown controller parameter {unknown[0]!r}")
        return dataclasses.replace(DEFAULTS, **data)


# The paper's section 5.1 values, its barriers and a plain clip to v_max; everything
# Columba adds is off.  l, dt and the time limit are not in the paper.
PAPER = ControlParams(
    k1=1.0, k2=1.0, k3=1.0, k4=0.5, k5=0.5,
    r_p=0.25, r_s=0.25, r_c=0.4, r_d=0.4, v_max=3.0,
    gain_l=4.0, dt=0.01, time_limit_s=60.0,
    barrier="paper", saturation="clip",
)

# Columba's defaults: what a user gets for real flights (20 Hz control, ~50 ms state
# latency).  The paper's gains, vehicle size and speed; barriers measured from safety
# discs r_s = r_p + 0.1 m (2 r_s = 0.7 m between filtered positions) with 0.8 m / 0.6 m
# influence bands beyond them; xi kept 0.3 m from the walls (a vehicle's disc, r_p, plus
# a little: in a planned tube the wall is where the obstacle clearance runs out);
# priority saturation (wall > neighbours > task); the discrete safety filter
# at gamma = 0.5 per 50 ms period, with neighbour gaps shortened by 50 ms at v_max for
# stale states; leader pull capped at half of v_max; a 3 m run-out past the line.
# Chosen so the randomised safety test (tests/planner/test_safety_montecarlo.py: random
# tubes, 2..50 vehicles, jitter, fresh and 50 ms-old neighbour states) sees no pair
# closer than 2 r_p, no exit and every run completing.
DEFAULTS = ControlParams(
    k1=1.0, k2=1.0, k3=1.0, k4=0.5, k5=0.5,
    r_p=0.25, r_s=0.35, r_c=0.8, r_d=0.6, v_max=3.0,
    gain_l=4.0, dt=0.05, time_limit_s=120.0,
    barrier="gap", saturation="priority", wall_offset_m=0.3, pair_cap=6.0,
    exit_distance_m=3.0, follow_cap=1.5, wall_step=0.5, filter_gamma=0.5, latency_margin_s=0.05,
)


# ---------------------------------------------------------------- barrier pieces
def _barrier(gap: FloatArray, band: float, floor: float, cap: float = np.inf) -> FloatArray:
    """``(1/gap - 1/band)^2`` for ``gap < band``, 0 beyond; gaps clamped to ``floor``,
    the value to ``cap``."""
    g = np.maximum(gap, floor)
    return np.minimum(np.where(gap < band, (1.0 / g - 1.0 / band) ** 2, 0.0), cap)


def _cap3(params: ControlParams) -> float:
    if params.pair_cap is None or params.k3 == 0:
        return np.inf
    return params.pair_cap / params.k3


def _boundary_terms(proj: Projection, params: ControlParams, active: NDArray[np.bool_], tube: Tube) -> FloatArray:
    """v_t for every projected point: the nearest boundary point on each side.

    In 2-D the boundary points within range are the left one, at distance
    ``radius - lateral`` (repelling along ``-normal``), and the right one, at
    ``radius + lateral`` (repelling along ``+normal``).  With the ``"gap"`` barrier the
    start terminal is a wall too (at arc length ``along``, repelling along the initial
    tangent): a packed formation must not be pushed out of the tube backwards.
    """
    off = params.wall_offset_eff_m
    d_left = proj.radius - proj.lateral - off
    d_right = proj.radius + proj.lateral - off
    mag = _barrier(d_right, params.r_d, params.gap_floor_m) - _barrier(d_left, params.r_d, params.gap_floor_m)
    mag = np.where(active, params.k2 * mag, 0.0)
    if params.wall_step is not None:
        # The two walls' terms cancel on the centre line and are very stiff near it in a
        # narrow tube; held for a control period they would throw xi across the centre
        # line and back (chattering, no progress).  Never command more than wall_step
        # of the way to the centre line in one period.
        limit = params.wall_step * np.abs(proj.lateral) / params.dt
        mag = np.clip(mag, -limit, limit)
    out = mag[:, None] * proj.normal
    if params.barrier == "gap":
        rear = np.where(active, params.k2 * _barrier(proj.along - off, params.r_d, params.gap_floor_m), 0.0)
        out = out + rear[:, None] * tube.tangent[0]
    return out


def _add_within(base: FloatArray, extra: FloatArray, vmax: float) -> FloatArray:
    """``base + alpha * extra`` with the largest ``alpha in [0, 1]`` keeping the norm
    within ``vmax`` (``base`` already within it)."""
    uu = np.einsum("ij,ij->i", extra, extra)
    su = np.einsum("ij,ij->i", base, extra)
    ss = np.einsum("ij,ij->i", base, base)
    # root of |u|^2 a^2 + 2 s.u a + |s|^2 - vmax^2 = 0
    disc = np.maximum(su * su - uu * (ss - vmax * vmax), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        root = np.where(uu > 0, (-su + np.sqrt(disc)) / uu, 1.0)
    # a saturated higher tier takes the whole budget (else the far root of the quadratic
    # would let ``extra`` reverse it)
    root = np.where(ss >= vmax * vmax * (1.0 - 1e-12), 0.0, root)
    return base + np.clip(root, 0.0, 1.0)[:, None] * extra


def _not_against(x: FloatArray, unit: FloatArray, active: NDArray[np.bool_]) -> FloatArray:
    """Remove from ``x`` its component against ``unit`` where ``active``."""
    along = np.einsum("ij,ij->i", x, unit)
    return x - np.where(active & (along < 0), along, 0.0)[:, None] * unit


def _saturate(wall: FloatArray, mutual: FloatArray, task: FloatArray, params: ControlParams) -> FloatArray:
    """Combine the terms within v_max (see the module docstring)."""
    vmax = params.v_max
    if params.saturation == "clip":
        total = wall + mutual + task
        norm = np.linalg.norm(total, axis=1, keepdims=True)
        return total * (vmax / np.maximum(norm, vmax))
    w_norm = np.linalg.norm(wall, axis=1, keepdims=True)
    w = wall * (vmax / np.maximum(w_norm, vmax))
    active = w_norm[:, 0] > 0
    unit = wall / np.maximum(w_norm, 1e-300)
    out = _add_within(w, _not_against(mutual, unit, active), vmax)
    return _add_within(out, _not_against(task, unit, active), vmax)


def _safety_filter(
    cmd: FloatArray,
    proj: Projection,
    walls_on: NDArray[np.bool_],
    pair_i: NDArray[np.intp],
    pair_unit: FloatArray,
    pair_dist: FloatArray,
    params: ControlParams,
    tube: Tube,
) -> FloatArray:
    """Discrete-time safety filter (Columba's addition; off in :data:`PAPER`).

    Because ``xi_{k+1} = xi_k + dt v_c`` exactly under a command held for ``dt``, and
    ``|x + d| >= |x| + x.d/|x|``, a pair's gap ``g = |xi_ij| - 2 r_s`` cannot shrink
    below ``(1 - gamma) g`` in one period if each agent's approach speed towards the
    other is at most ``gamma g / (2 dt)``; likewise the wall gap ``d - wall_offset_m``
    with ``gamma d / dt`` towards the wall (first order in the wall's curvature), and the
    start terminal's cross-section.
    Neighbour gaps are reduced by ``v_max * latency_margin_s`` (the neighbour may have
    moved that far since its state was sent).  Each agent projects its command onto
    these half-planes in turn (``filter_iterations`` cyclic sweeps, which find a good
    direction), then shrinks what is still infeasible towards zero by exactly enough
    (for a bound ``b >= 0`` violated by ``u``, any scale ``<= b / (n.u)`` satisfies it),
    then scales to ``v_max`` -- which keeps every constraint whose bound is
    non-negative, since scaling towards zero never leaves such a half-plane.  Pair
    bounds are never negative (a pair already inside ``2 r_s`` is only forbidden to
    approach), nor are wall bounds (an agent already inside ``wall_offset_m`` is only
    forbidden to move further out; the wall barrier moves it back): the zero command is
    always feasible, so every constraint holds exactly after the shrink -- no crowd can
    make the filter give up, and none can deadlock it into demanding the impossible.
    """
    gamma, dt, vmax = float(params.filter_gamma), params.dt, params.v_max  # type: ignore[arg-type]
    n = cmd.shape[0]
    units = [pair_unit]
    # A pair already inside 2 r_s (a packed start) is only forbidden to approach -- the
    # barrier separates it -- so the zero command stays feasible however crowded it
    # is.  The latency margin tightens a positive gap.
    gap = np.maximum(pair_dist - 2.0 * params.r_s - vmax * params.latency_margin_s, 0.0)
    bounds = [gamma * gap / (2.0 * dt)]
    owners = [pair_i]
    rows = np.flatnonzero(walls_on)
    for side in (+1.0, -1.0):  # +1: left wall (outward = +normal), -1: right wall
        gap = proj.radius[rows] - side * proj.lateral[rows] - params.wall_offset_m
        units.append(side * proj.normal[rows])
        bounds.append(gamma * np.maximum(gap, 0.0) / dt)
        owners.append(rows)
    # the start terminal (arc length ``along``), towards it = against the initial tangent
    units.append(np.broadcast_to(-tube.tangent[0], (len(rows), 2)))
    bounds.append(gamma * np.maximum(proj.along[rows] - params.wall_offset_m, 0.0) / dt)
    owners.append(rows)
    kinds = [np.zeros(len(pair_i))] + [np.ones(len(rows))] * 3
    unit = np.concatenate(units)
    bound = np.concatenate(bounds)
    owner = np.concatenate(owners)
    kind = np.concatenate(kinds)
    keep = bound < vmax  # the others can never bind on a command within v_max
    unit, bound, owner, kind = unit[keep], bound[keep], owner[keep], kind[keep]
    out = cmd.copy()
    # only agents whose command violates a constraint need projecting (most, in flight,
    # violate none); they keep all their constraints
    violated = np.einsum("ij,ij->i", cmd[owner], unit) > bound + 1e-12
    if np.any(violated):
        involved = np.zeros(n, dtype=bool)
        involved[owner[violated]] = True
        sel = involved[owner]
        unit, bound, owner, kind = unit[sel], bound[sel], owner[sel], kind[sel]
        # Cyclic projections (Gauss-Seidel), vectorised over agents: slot k holds each
        # agent's k-th constraint in a canonical order (pairs by bound, then the walls
        # last, so every sweep ends on the walls) -- independent of neighbour order, so
        # the per-agent and vectorised forms agree.
        # one float key (cheaper than a lexsort): agent, then kind, then bound, then angle
        key = (owner * 2 + kind) * 8.0 + 4.0 + 2.0 * bound / vmax + 1e-4 * np.arctan2(unit[:, 1], unit[:, 0])
        order = np.argsort(key, kind="stable")
        unit, bound, owner = unit[order], bound[order], owner[order]
        starts = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])
        slot = np.arange(len(owner)) - np.repeat(starts, np.diff(np.r_[starts, len(owner)]))
        agents = owner[starts]
        row_of = np.full(n, -1)
        row_of[agents] = np.arange(len(agents))
        k_max = int(slot.max()) + 1
        m = len(agents)
        ux = np.zeros((k_max, m))
        uy = np.zeros((k_max, m))
        bk = np.full((k_max, m), np.inf)
        r = row_of[owner]
        ux[slot, r], uy[slot, r], bk[slot, r] = unit[:, 0], unit[:, 1], bound
        u0, u1 = out[agents, 0].copy(), out[agents, 1].copy()
        excess = np.empty(m)
        for _ in range(params.filter_iterations):
            worst = 0.0
            for k in range(k_max):
                np.multiply(ux[k], u0, out=excess)
                excess += uy[k] * u1
                excess -= bk[k]
                np.maximum(excess, 0.0, out=excess)
                u0 -= excess * ux[k]
                u1 -= excess * uy[k]
                worst = max(worst, float(excess.max()))
            if worst < 1e-9:
                break
        # What the sweeps left violated, a shrink towards zero fixes exactly: for a bound
        # b >= 0 violated by u (n.u > b), any scale <= b / (n.u) satisfies it.
        dots = ux * u0 + uy * u1
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where((dots > bk + 1e-12) & (bk >= 0.0), bk / dots, 1.0)
        scale = np.clip(ratio.min(axis=0), 0.0, 1.0)
        out[agents, 0], out[agents, 1] = u0 * scale, u1 * scale
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return out * (vmax / np.maximum(norm, vmax))


def _migration(proj: Projection, done: NDArray[np.bool_], tube: Tube, params: ControlParams) -> FloatArray:
    """v_l: ``k1 v_max t_c(xi)`` inside the tube; past the finishing line it continues
    along the tube's final tangent until ``exit_distance_m`` beyond the line, then 0."""
    running = ~done | ((params.exit_distance_m > 0) & (proj.along < tube.length + params.exit_distance_m))
    return np.where(running[:, None], params.k1 * params.v_max * proj.tangent, 0.0)


def _cap_follow(follow: FloatArray, params: ControlParams) -> FloatArray:
    if params.follow_cap is None:
        return follow
    norm = np.linalg.norm(follow, axis=1, keepdims=True)
    return follow * (params.follow_cap / np.maximum(norm, params.follow_cap))  # no-op when within


def _finished(
    proj: Projection, tube: Tube, xi: FloatArray, v: FloatArray, params: ControlParams,
    finished: ArrayLike | None,
) -> NDArray[np.bool_]:
    """Past the finishing line: the *vehicle* (``p = xi - v / l``), not its filtered
    position, which runs ``|v| / l`` ahead -- stopping on ``xi`` would leave ``p``
    creeping up to the line exponentially slowly."""
    if finished is None:
        # p = xi - v / l is within |v| / l of xi: only agents whose xi is that close to
        # the line need p projected
        reach = np.linalg.norm(v, axis=1) / params.gain_l
        done = proj.along >= tube.length + reach + 1e-9
        near = np.flatnonzero(~done & (proj.along >= tube.length - reach - 1e-9))
        if len(near):
            done[near] = tube.project(xi[near] - v[near] / params.gain_l).past_finish
        return done
    return np.broadcast_to(np.asarray(finished, dtype=bool), (xi.shape[0],)).copy()


# ---------------------------------------------------------------- one agent
def pigeon_command(
    xi: ArrayLike,
    v: ArrayLike,
    tube: Tube,
    params: ControlParams,
    *,
    neighbours_xi: ArrayLike,
    leaders_xi: ArrayLike,
    leaders_v: ArrayLike,
    finished: bool | None = None,
) -> FloatArray:
    """One agent's velocity command [m/s; (2,)].

    Args:
        xi: own filtered position ``p + v / l`` [m; (2,)].
        v: own velocity [m/s; (2,)].
        neighbours_xi: filtered positions of the other vehicles this agent knows of
            [m; (K, 2)] (any K, including vehicles out of range; stale ones may be
            passed as stationary obstacles).  Must not contain the agent itself.
        leaders_xi, leaders_v: filtered positions [m] and velocities [m/s] of this
            agent's leaders [(L, 2) each]; empty for the top leader.
        finished: whether the agent is past the finishing line; None = decide from
            its position ``p = xi - v / l``.  A finished agent keeps only inter-vehicle avoidance: no migration
            (paper eq. 11), no tube-boundary term (the tube ends at the finishing line)
            and no leader-follower term (the hierarchy guides the passage; a vehicle
            past the line no longer pulls itself back towards leaders that stopped).
    """
    xi = np.asarray(xi, dtype=float).reshape(1, 2)
    v = np.asarray(v, dtype=float).reshape(1, 2)
    nb = np.asarray(neighbours_xi, dtype=float).reshape(-1, 2)
    lx = np.asarray(leaders_xi, dtype=float).reshape(-1, 2)
    lv = np.asarray(leaders_v, dtype=float).reshape(-1, 2)
    if lx.shape != lv.shape:
        raise ValueError("leaders_xi and leaders_v must have the same shape")
    proj = tube.project(xi)
    done = _finished(proj, tube, xi, v, params, finished)
    migration = _migration(proj, done, tube, params)
    boundary = _boundary_terms(proj, params, ~done, tube)
    rel = xi - nb  # (K, 2)
    dist = np.linalg.norm(rel, axis=1)
    near = dist <= params.neighbour_range_m
    mutual = np.zeros((1, 2))
    if np.any(near):
        rel, dist = rel[near], dist[near]
        mag = params.k3 * _barrier(dist - params.pair_offset_m, params.r_c, params.gap_floor_m, _cap3(params))
        unit = rel / np.maximum(dist, 1e-12)[:, None]
        mutual = (mag[:, None] * unit).sum(axis=0, keepdims=True)
    follow = -(params.k4 * (xi - lx) + params.k5 * (v - lv)).sum(axis=0, keepdims=True)
    follow = np.where(done[:, None], 0.0, follow)
    follow = _cap_follow(follow, params)
    cmd = _saturate(boundary, mutual, migration + follow, params)
    if params.filter_gamma is not None:
        rel_all = xi - nb
        d_all = np.linalg.norm(rel_all, axis=1)
        close = d_all <= params.neighbour_range_m
        unit = -rel_all[close] / np.maximum(d_all[close], 1e-12)[:, None]  # towards the neighbour
        cmd = _safety_filter(cmd, proj, ~done, np.zeros(int(close.sum()), dtype=np.intp), unit, d_all[close], params, tube)
    return cmd[0]


# ---------------------------------------------------------------- all agents
def leader_edges(hierarchy: "Hierarchy", ids: ArrayLike) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """(follower row, leader row) index pairs for the rows ``ids`` (leaders not among
    ``ids`` -- e.g. lost vehicles -- are skipped)."""
    ids = [int(i) for i in np.asarray(ids).ravel()]
    row = {sysid: k for k, sysid in enumerate(ids)}
    fol: list[int] = []
    lead: list[int] = []
    for sysid in ids:
        for le in hierarchy.leaders.get(sysid, ()):
            if le in row:
                fol.append(row[sysid])
                lead.append(row[le])
    return np.asarray(fol, dtype=np.intp), np.asarray(lead, dtype=np.intp)


def pigeon_commands(
    xi: ArrayLike,
    v: ArrayLike,
    tube: Tube,
    params: ControlParams,
    hierarchy: "Hierarchy | None" = None,
    *,
    ids: ArrayLike | None = None,
    finished: ArrayLike | None = None,
    edges: tuple[NDArray[np.intp], NDArray[np.intp]] | None = None,
    obstacles_xi: ArrayLike | None = None,
    known_xi: ArrayLike | None = None,
    known_v: ArrayLike | None = None,
) -> FloatArray:
    """Every agent's command at once [m/s; (N, 2)].

    Args:
        xi, v: filtered positions [m] and velocities [m/s], (N, 2), row k = vehicle
            ``ids[k]``.
        hierarchy: leader sets; None = no leader-follower term.
        ids: sysid of each row; default the hierarchy's vehicles in ascending order
            (or 1..N without a hierarchy).
        finished: (N,) past-the-finishing-line flags; None = decide from the
            positions ``p = xi - v / l``.
        edges: precomputed :func:`leader_edges` (saves rebuilding it every step).
        obstacles_xi: extra stationary points every agent avoids like a neighbour
            [m; (K, 2)] (e.g. vehicles that have stopped reporting).
        known_xi, known_v: the other vehicles' states as the agents know them (e.g.
            delayed by telemetry latency), row-aligned with ``xi``; used for the
            neighbour and leader terms while each agent's own terms use ``xi``, ``v``.
            None = the true states.
    """
    xi = np.asarray(xi, dtype=float).reshape(-1, 2)
    v = np.asarray(v, dtype=float).reshape(-1, 2)
    n = xi.shape[0]
    proj = tube.project(xi)
    done = _finished(proj, tube, xi, v, params, finished)
    migration = _migration(proj, done, tube, params)
    boundary = _boundary_terms(proj, params, ~done, tube)

    # directed interactions (agent i, the point it avoids): rel = xi_i - point
    rng = params.neighbour_range_m
    owner: list[NDArray[np.intp]] = []
    rels: list[FloatArray] = []
    if known_xi is not None:
        kx = np.asarray(known_xi, dtype=float).reshape(-1, 2)
        kv = v if known_v is None else np.asarray(known_v, dtype=float).reshape(-1, 2)
        hits = cKDTree(xi).sparse_distance_matrix(cKDTree(kx), rng, output_type="ndarray")
        i, j = hits["i"].astype(np.intp), hits["j"].astype(np.intp)
        keep = i != j
        owner.append(i[keep])
        rels.append(xi[i[keep]] - kx[j[keep]])
    else:
        kx, kv = xi, v
        pairs = cKDTree(xi).query_pairs(rng, output_type="ndarray")
        if len(pairs):
            a, b = pairs[:, 0].astype(np.intp), pairs[:, 1].astype(np.intp)
            rel = xi[a] - xi[b]
            owner += [a, b]
            rels += [rel, -rel]
    if obstacles_xi is not None:
        obs = np.asarray(obstacles_xi, dtype=float).reshape(-1, 2)
        if len(obs):
            hits = cKDTree(xi).sparse_distance_matrix(cKDTree(obs), rng, output_type="ndarray")
            i, j = hits["i"].astype(np.intp), hits["j"].astype(np.intp)
            owner.append(i)
            rels.append(xi[i] - obs[j])
    pi = np.concatenate(owner) if owner else np.empty(0, dtype=np.intp)
    prel = np.concatenate(rels) if rels else np.empty((0, 2))
    pdist = np.linalg.norm(prel, axis=1)
    punit = prel / np.maximum(pdist, 1e-12)[:, None]  # away from the point
    mag = params.k3 * _barrier(pdist - params.pair_offset_m, params.r_c, params.gap_floor_m, _cap3(params))
    mutual = np.column_stack([
        np.bincount(pi, weights=mag * punit[:, 0], minlength=n),
        np.bincount(pi, weights=mag * punit[:, 1], minlength=n),
    ])

    follow = np.zeros((n, 2))
    if edges is None and hierarchy is not None:
        if ids is None:
            ids = sorted(hierarchy.leaders) if len(hierarchy.leaders) == n else np.arange(1, n + 1)
        edges = leader_edges(hierarchy, ids)
    if edges is not None and len(edges[0]):
        fol, lead = edges
        err = params.k4 * (xi[fol] - kx[lead]) + params.k5 * (v[fol] - kv[lead])
        follow = -np.column_stack([np.bincount(fol, weights=err[:, 0], minlength=n),
                                   np.bincount(fol, weights=err[:, 1], minlength=n)])
        follow[done] = 0.0
        follow = _cap_follow(follow, params)
    cmd = _saturate(boundary, mutual, migration + follow, params)
    if params.filter_gamma is not None:
        cmd = _safety_filter(cmd, proj, ~done, pi, -punit, pdist, params, tube)
    return cmd
