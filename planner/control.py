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
    ``"priority"`` (Columba's default): the safety terms ``s = v_t + v_m`` are served
    first -- if ``|s| >= v_max`` the command is ``s`` scaled to ``v_max``; otherwise the
    task terms ``u = v_l + v_f`` are added with the largest ``alpha in [0, 1]`` such that
    ``|s + alpha u| <= v_max``.  Repulsion is therefore never scaled down because of
    the task, and an agent at a barrier spends its whole speed budget moving away.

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
    repulsion_cap: float = float("inf")  # each barrier term's magnitude is at most this [m/s]

    def __post_init__(self) -> None:
        for name in ("r_p", "r_s", "r_c", "r_d", "v_max", "gain_l", "dt", "time_limit_s", "gap_floor_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"controller.{name} must be a positive number, got {value!r}")
        for name in ("k1", "k2", "k3", "k4", "k5", "wall_offset_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"controller.{name} must be a non-negative number, got {value!r}")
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
        return self.pair_offset_m + self.r_c

    # ------------------------------------------------------------ exchange
    @classmethod
    def from_spec(cls, spec: "ControllerSpec | None", base: "ControlParams | None" = None) -> "ControlParams":
        """Parameters from a mission's ``[controller]``; fields left out take ``base``
        (Columba's :data:`DEFAULTS` unless given)."""
        base = DEFAULTS if base is None else base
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


# The paper's section 5.1 values.  l, dt and the time limit are not in the paper.
PAPER = ControlParams(
    k1=1.0, k2=1.0, k3=1.0, k4=0.5, k5=0.5,
    r_p=0.25, r_s=0.25, r_c=0.4, r_d=0.4, v_max=3.0,
    gain_l=4.0, dt=0.01, time_limit_s=60.0,
    barrier="paper", saturation="clip",
)

# Columba's defaults: what a user gets for real flights (20 Hz control, ~50 ms state
# latency).  Same vehicle size and speed as the paper; the barriers measured from the
# safety discs (r_s = r_p + 0.25 m: covers |v|/l for the relative velocities that
# occur near a conflict plus 100 ms of stale neighbour states at v_max), wider influence
# bands, and priority saturation.  Chosen so that the randomised safety test
# (tests/planner/test_safety_montecarlo.py) sees no pair closer than 2 r_p and no exit.
DEFAULTS = ControlParams(
    k1=1.0, k2=1.0, k3=1.0, k4=0.5, k5=0.5,
    r_p=0.25, r_s=0.35, r_c=0.8, r_d=0.6, v_max=3.0,
    gain_l=4.0, dt=0.05, time_limit_s=120.0,
    barrier="gap", saturation="priority", wall_offset_m=0.15, repulsion_cap=6.0,
)


# ---------------------------------------------------------------- barrier pieces
def _barrier(gap: FloatArray, band: float, floor: float, cap: float = np.inf) -> FloatArray:
    """``(1/gap - 1/band)^2`` for ``gap < band``, 0 beyond; gaps clamped to ``floor``,
    the value to ``cap``."""
    g = np.maximum(gap, floor)
    return np.minimum(np.where(gap < band, (1.0 / g - 1.0 / band) ** 2, 0.0), cap)


def _cap3(params: ControlParams) -> float:
    return params.repulsion_cap / params.k3 if params.k3 > 0 else np.inf


def _boundary_terms(proj: Projection, params: ControlParams, active: NDArray[np.bool_]) -> FloatArray:
    """v_t for every projected point: the nearest boundary point on each side.

    In 2-D the boundary points within range are the left one, at distance
    ``radius - lateral`` (repelling along ``-normal``), and the right one, at
    ``radius + lateral`` (repelling along ``+normal``).
    """
    off = params.wall_offset_eff_m
    d_left = proj.radius - proj.lateral - off
    d_right = proj.radius + proj.lateral - off
    cap = params.repulsion_cap / params.k2 if params.k2 > 0 else np.inf
    mag = _barrier(d_right, params.r_d, params.gap_floor_m, cap) - _barrier(d_left, params.r_d, params.gap_floor_m, cap)
    mag = np.where(active, params.k2 * mag, 0.0)
    return mag[:, None] * proj.normal


def _saturate(safety: FloatArray, task: FloatArray, params: ControlParams) -> FloatArray:
    """Combine safety and task terms within v_max (see the module docstring)."""
    vmax = params.v_max
    if params.saturation == "clip":
        total = safety + task
        norm = np.linalg.norm(total, axis=1, keepdims=True)
        return total * (vmax / np.maximum(norm, vmax))
    s_norm = np.linalg.norm(safety, axis=1)
    out = np.empty_like(safety)
    over = s_norm >= vmax
    out[over] = safety[over] * (vmax / s_norm[over])[:, None]
    s, u = safety[~over], task[~over]
    # largest alpha in [0, 1] with |s + alpha u| <= vmax: root of |u|^2 a^2 + 2 s.u a + |s|^2 - vmax^2
    uu = np.einsum("ij,ij->i", u, u)
    su = np.einsum("ij,ij->i", s, u)
    ss = np.einsum("ij,ij->i", s, s)
    disc = np.maximum(su * su - uu * (ss - vmax * vmax), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        root = np.where(uu > 0, (-su + np.sqrt(disc)) / uu, 1.0)
    alpha = np.clip(root, 0.0, 1.0)
    out[~over] = s + alpha[:, None] * u
    return out


def _finished(proj: Projection, finished: ArrayLike | None) -> NDArray[np.bool_]:
    if finished is None:
        return np.asarray(proj.past_finish, dtype=bool)
    return np.broadcast_to(np.asarray(finished, dtype=bool), proj.s.shape).copy()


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
            ``xi``.  A finished agent keeps only inter-vehicle avoidance: no migration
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
    done = _finished(proj, finished)
    migration = np.where(done[:, None], 0.0, params.k1 * params.v_max * proj.tangent)
    boundary = _boundary_terms(proj, params, ~done)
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
    return _saturate(boundary + mutual, migration + follow, params)[0]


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
) -> FloatArray:
    """Every agent's command at once [m/s; (N, 2)].

    Args:
        xi, v: filtered positions [m] and velocities [m/s], (N, 2), row k = vehicle
            ``ids[k]``.
        hierarchy: leader sets; None = no leader-follower term.
        ids: sysid of each row; default the hierarchy's vehicles in ascending order
            (or 1..N without a hierarchy).
        finished: (N,) past-the-finishing-line flags; None = decide from ``xi``.
        edges: precomputed :func:`leader_edges` (saves rebuilding it every step).
        obstacles_xi: extra stationary points every agent avoids like a neighbour
            [m; (K, 2)] (e.g. vehicles that have stopped reporting).
    """
    xi = np.asarray(xi, dtype=float).reshape(-1, 2)
    v = np.asarray(v, dtype=float).reshape(-1, 2)
    n = xi.shape[0]
    proj = tube.project(xi)
    done = _finished(proj, finished)
    migration = np.where(done[:, None], 0.0, params.k1 * params.v_max * proj.tangent)
    boundary = _boundary_terms(proj, params, ~done)

    mutual = np.zeros((n, 2))
    rng = params.neighbour_range_m
    tree = cKDTree(xi)
    pairs = tree.query_pairs(rng, output_type="ndarray")
    if len(pairs):
        a, b = pairs[:, 0], pairs[:, 1]
        rel = xi[a] - xi[b]
        dist = np.linalg.norm(rel, axis=1)
        mag = params.k3 * _barrier(dist - params.pair_offset_m, params.r_c, params.gap_floor_m, _cap3(params))
        f = (mag / np.maximum(dist, 1e-12))[:, None] * rel
        np.add.at(mutual, a, f)
        np.add.at(mutual, b, -f)
    if obstacles_xi is not None:
        obs = np.asarray(obstacles_xi, dtype=float).reshape(-1, 2)
        if len(obs):
            for k, js in enumerate(cKDTree(obs).query_ball_point(xi, rng)):
                if js:
                    rel = xi[k] - obs[js]
                    dist = np.linalg.norm(rel, axis=1)
                    mag = params.k3 * _barrier(dist - params.pair_offset_m, params.r_c, params.gap_floor_m, _cap3(params))
                    mutual[k] += ((mag / np.maximum(dist, 1e-12))[:, None] * rel).sum(axis=0)

    follow = np.zeros((n, 2))
    if edges is None and hierarchy is not None:
        if ids is None:
            ids = sorted(hierarchy.leaders) if len(hierarchy.leaders) == n else np.arange(1, n + 1)
        edges = leader_edges(hierarchy, ids)
    if edges is not None and len(edges[0]):
        fol, lead = edges
        err = params.k4 * (xi[fol] - xi[lead]) + params.k5 * (v[fol] - v[lead])
        np.add.at(follow, fol, -err)
        follow[done] = 0.0
    return _saturate(boundary + mutual, migration + follow, params)
