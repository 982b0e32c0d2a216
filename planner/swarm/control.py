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

``filter_gamma`` -- a discrete-time safety filter applied last (Columba's addition).
    A command is held for a whole control period ``dt``;
    the barriers alone, however steep, cannot stop a vehicle that is one period away
    from contact at ``v_max``.  The filter bounds each agent's approach speed towards
    every neighbour, each tube wall and the start terminal so that no gap can shrink by
    more than the fraction ``gamma`` per period -- exact in ``xi``, because
    ``xi_{k+1} = xi_k + dt v_c`` under a held command: since
    ``|x + d| >= |x| + x.d/|x|``, a pair's gap ``g = |xi_ij| - 2 r_s`` cannot shrink
    below ``(1 - gamma) g`` in one period if each agent's approach speed towards the
    other is at most ``gamma g / (2 dt)``; likewise the wall gap ``d - wall_offset_m``
    with ``gamma d / dt`` towards the wall (first order in the wall's curvature), and the
    start terminal's cross-section.  The wall gap shrinks by moving out and, where the
    tube narrows, by moving on: its constraint is on ``(side n - dr/ds t) . u``, so a
    vehicle carried into a narrowing moves inwards as it advances (or waits) instead of
    being squeezed against the wall.  Why ``xi`` is what must keep off the wall: for a
    straight wall and the disc's clearance ``h`` of the centre ``p = xi - v / l``,
    ``dh/dt + l h = l (xi's clearance - r_p)``, so while ``xi`` keeps ``r_p`` from the wall
    the disc cannot leave the tube (``wall_offset_m`` > ``r_p`` covers curvature).
    Neighbour gaps are reduced by ``v_max * latency_margin_s`` (the neighbour may have
    moved that far since its state was sent).  Towards a neighbour clearly behind it
    along the tube (``(xi_i - xi_j) . t > 0.1 |xi_ij|``) an agent measures the gap from
    ``2 r_p`` instead of ``2 r_s``: the one behind still keeps ``2 r_s`` (and their
    shares add up to at most ``gamma g``), so a start pack denser than ``2 r_s``
    (Table 2's) lets its front merge into a narrowing instead of jamming.  Each agent projects its command onto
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
    The constraints are swept in a canonical order (pairs by bound, then the walls, ties
    by direction), so the result does not depend on the order neighbours are listed in.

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

The per-agent :func:`pigeon_command` is what a distributed agent calls at its control
rate; :func:`local_commands` is the same for several agents at once, each from its own
state and its own view of the others (what an agent process running many vehicles
calls); :func:`pigeon_commands` is the vectorised form for simulation.  All three run
one compiled kernel, agent by agent (:func:`columba.planner.swarm.kernels.agent_commands`: cell-list
neighbour search, terms, saturation, filter), and agree to rounding
(``tests/planner/swarm/test_control.py``).  Around it everything is numpy and pure.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from columba.planner.swarm.dynamics import limit_norm
from columba.planner.tube import Projection, Tube

if TYPE_CHECKING:  # pragma: no cover
    from columba.planner.mission.schema import ConditionsSpec, ControllerSpec, Mission
    from columba.planner.swarm.hierarchy import Hierarchy
    from columba.planner.swarm.kernels import LawParams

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
    position_margin_m: float = 0.0  # position uncertainty per vehicle the law keeps clear of [m]
    disturbance_m_s: float = 0.0  # disturbance speed per vehicle the filter absorbs [m/s]
    ahead_share: float = 0.5  # the filter's share of a pair's gap taken by the one behind [0.5, 1)
    side_share: float = 0.5  # each one's share of it when neither is clearly ahead (0, 0.5]
    bend_margin: float = 0.0  # xi keeps this fraction of the bend cut (|v|^2 / (2 l^2 R)) more from an inner wall
    failsafe_horizon_s: float = 0.0  # towards any neighbour, close its gap beyond 2 r_p at most over this [s]

    def __post_init__(self) -> None:
        for name in ("r_p", "r_s", "r_c", "r_d", "v_max", "gain_l", "dt", "time_limit_s", "gap_floor_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"controller.{name} must be a positive number, got {value!r}")
        for name in ("k1", "k2", "k3", "k4", "k5", "wall_offset_m", "exit_distance_m", "position_margin_m",
                     "disturbance_m_s", "bend_margin", "failsafe_horizon_s"):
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
        if not (np.isfinite(self.ahead_share) and 0.5 <= self.ahead_share < 1.0):
            raise ValueError(f"controller.ahead_share must be in [0.5, 1), got {self.ahead_share!r}")
        if not (np.isfinite(self.side_share) and 0.0 < self.side_share <= 0.5):
            raise ValueError(f"controller.side_share must be in (0, 0.5], got {self.side_share!r}")
        if self.failsafe_horizon_s > 0 and self.filter_gamma is None:
            raise ValueError("controller.failsafe_horizon_s acts through the safety filter: it needs filter_gamma")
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
        reach = self.pair_offset_m + 2.0 * self.position_margin_m + self.r_c
        if self.filter_gamma is not None:
            # the filter's pair constraint can bind while gap < dt v_max / (share gamma)
            share = min(self.ahead_share, 1.0 - self.ahead_share, self.side_share)
            reach = max(reach, 2.0 * self.r_s + self.v_max * self.latency_margin_s + 2.0 * self.position_margin_m
                        + self.dt * (self.v_max + self.disturbance_m_s) / (share * self.filter_gamma))
            if self.failsafe_horizon_s > 0.0:  # binds while gap - 2 r_p < horizon v_max (a neighbour standing)
                reach = max(reach, 2.0 * self.r_p + 2.0 * self.position_margin_m + self.failsafe_horizon_s * self.v_max)
        return reach

    @functools.cached_property
    def kernel_params(self) -> "LawParams":
        """These parameters as the compiled law reads them (:class:`columba.planner.swarm.kernels.LawParams`)."""
        from columba.planner.swarm.kernels import LawParams

        cap3 = np.inf if self.pair_cap is None or self.k3 == 0 else self.pair_cap / self.k3
        return LawParams(
            k1=self.k1, k2=self.k2, k3=self.k3, v_max=self.v_max, r_s=self.r_s, r_c=self.r_c, r_d=self.r_d,
            pair_offset=self.pair_offset_m, wall_offset_eff=self.wall_offset_eff_m, gap_floor=self.gap_floor_m,
            cap3=cap3, wall_step=self.wall_step if self.wall_step is not None else -1.0, dt=self.dt,
            gamma=self.filter_gamma if self.filter_gamma is not None else -1.0,
            iterations=int(self.filter_iterations), latency=self.latency_margin_s, wall_offset=self.wall_offset_m,
            exit_distance=self.exit_distance_m, range=self.neighbour_range_m,
            gap_barrier=self.barrier == "gap", priority=self.saturation == "priority", r_p=self.r_p,
            pos_margin=self.position_margin_m, disturbance=self.disturbance_m_s, ahead_share=self.ahead_share,
            side_share=self.side_share, failsafe_horizon=self.failsafe_horizon_s,
        )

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

    @classmethod
    def for_mission(cls, mission: "Mission") -> "ControlParams":
        """The mission's ``[controller]`` (:meth:`from_spec`) with the margins its declared
        ``[conditions]`` need (:func:`margins_for`; calm: both 0, the law unchanged)."""
        params = cls.from_spec(mission.controller)
        conditions = getattr(mission, "conditions", None)
        if conditions is None or conditions.calm:
            return params
        margin, disturbance = margins_for(conditions, params.gain_l)
        return dataclasses.replace(params, position_margin_m=margin, disturbance_m_s=disturbance)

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


POSITION_SIGMAS = 2.0  # the position margin in standard deviations of the measured xi
GUST_SIGMAS = 2.5  # the disturbance bound in gust standard deviations
HOLD_GAIN = 0.95  # station keeping before the go [1/s]: PX4's MPC_XY_P


def margins_for(conditions: "ConditionsSpec", gain_l: float) -> tuple[float, float]:
    """``(position_margin_m, disturbance_m_s)`` for declared field conditions.

    The measured ``xi = p + v / l`` errs by ``sqrt(pos_noise^2 + pos_bias^2 + (vel_noise /
    l)^2)`` per axis: the margin is :data:`POSITION_SIGMAS` of it per vehicle.  The gusts
    act on ``xi`` directly (``xi' = v_c + w``); the autopilot rejects only their slow part,
    and a vehicle that hovered in them starts with the full gust acting, so the bound is
    :data:`GUST_SIGMAS` times the gust's standard deviation, plus the steady wind where it
    is not rejected.  Measured (benchmarks/field_mc.py, 250 runs a row): 0 conflicts and 0
    contacts at these values for the sine tube at 0.02 m noise and in 0.5 m/s gusts, and
    for Table 2 at 0.02 m noise."""
    sigma = math.sqrt(conditions.pos_noise_m ** 2 + conditions.pos_bias_m ** 2
                      + (conditions.vel_noise_m_s / gain_l) ** 2)
    disturbance = GUST_SIGMAS * conditions.gust_m_s + (0.0 if conditions.wind_rejected else conditions.wind_m_s)
    return POSITION_SIGMAS * sigma, disturbance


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
# priority saturation (wall > neighbours > task); the discrete safety filter at
# gamma = 0.5 per 50 ms period, each of a pair taking half the gap, with neighbour gaps
# shortened by 50 ms at v_max for stale states; leader pull capped at half of v_max; a
# 3 m run-out past the line.  Chosen so the randomised safety tests
# (tests/planner/swarm/test_safety_montecarlo.py, test_safety_discs_latency.py) see no
# pair closer than 2 r_p, no exit and every run completing.
# FAST is the set tuned for issue 14 (benchmarks/ablation.py): Table 2 in 7.3 s instead of
# 11.1 s, clean in the randomised offline suites, but its single file follows closer than
# a vehicle's stopping distance: a vehicle whose agent froze hits the one ahead of it
# (flown, tests/e2e/test_lost_vehicles.py: min separation 0.082 m in 2 of 2 runs;
# offline, benchmarks/frozen_agent.py: 10 of 40 sine-tube freezes closer than 2 r_p with
# the vehicles' failsafe at 0.5 s, DEFAULTS 0 of 40).  Not the default until that is safe.
DEFAULTS = ControlParams(
    k1=1.0, k2=1.0, k3=1.0, k4=0.5, k5=0.5,
    r_p=0.25, r_s=0.35, r_c=0.8, r_d=0.6, v_max=3.0,
    gain_l=4.0, dt=0.05, time_limit_s=120.0,
    barrier="gap", saturation="priority", wall_offset_m=0.3, pair_cap=6.0,
    exit_distance_m=3.0, follow_cap=1.5, wall_step=0.5, filter_gamma=0.5, latency_margin_s=0.05,
)
FAST = ControlParams(
    k1=1.0, k2=1.0, k3=1.0, k4=0.5, k5=0.5,
    r_p=0.25, r_s=0.3, r_c=0.5, r_d=0.3, v_max=3.0,
    gain_l=4.0, dt=0.05, time_limit_s=120.0,
    barrier="gap", saturation="priority", wall_offset_m=0.31, pair_cap=6.0,
    exit_distance_m=3.0, follow_cap=None, wall_step=0.5, filter_gamma=1.0, latency_margin_s=0.05,
    ahead_share=0.8, side_share=0.25, bend_margin=1.0,
)


# ---------------------------------------------------------------- the kernel's inputs
@functools.lru_cache(maxsize=16)
def _radius_slope(tube: Tube) -> FloatArray:
    """dr/ds at every centre-line sample (the safety filter's narrowing term)."""
    return np.gradient(tube.radius, tube.s)


@functools.lru_cache(maxsize=16)
def _curvature(tube: Tube) -> FloatArray:
    """Signed curvature of the centre line at every sample [1/m] (> 0: turning left,
    towards the normal)."""
    dtx = np.gradient(tube.tangent[:, 0], tube.s)
    dty = np.gradient(tube.tangent[:, 1], tube.s)
    return tube.tangent[:, 0] * dty - tube.tangent[:, 1] * dtx


def bend_cut(speed: ArrayLike, path_radius: ArrayLike, gain_l: float) -> FloatArray:
    """How far inside a bend of radius ``path_radius`` [m] the vehicle flies when its
    filtered position goes round it at ``speed`` [m/s] [m].

    In the vehicle model the velocity lags the command, so on a circle of radius ``R``
    taken at angular rate ``w = speed / R`` the vehicle ``p = xi - v / l`` runs on the
    circle of radius ``R / sqrt(1 + (w / l)^2)`` (the steady state; about
    ``speed^2 / (2 l^2 R)`` inside).  Through Table 2's bend over obstacle 2 (its inner
    wall 0.8 m from the obstacle's centre) at 2.8 m/s that is 0.17 m in the steady state
    and 0.05 m measured in the short bend: more than the 0.05 m the wall offset keeps
    beyond ``r_p``."""
    kappa = 1.0 / np.maximum(np.asarray(path_radius, dtype=float), 1e-6)  # 0 on a straight (r = inf)
    lag = np.asarray(speed, dtype=float) / gain_l
    root = np.sqrt(1.0 + (lag * kappa) ** 2)
    # R (1 - 1 / sqrt(1 + w^2)) with w = lag / R, without the cancellation
    return lag * lag * kappa / (root * (1.0 + root))


def _inner_wall_margin(proj: Projection, tube: Tube, speed: FloatArray | None,
                       params: ControlParams) -> tuple[FloatArray, FloatArray]:
    """``(radius, lateral)`` as the kernel reads them, with the inner wall of a bend moved
    in by ``bend_margin`` times :func:`bend_cut` (the outer wall stays where it is): the
    kernel's left gap is ``radius - lateral``, its right gap ``radius + lateral``."""
    if params.bend_margin <= 0.0 or speed is None:
        return proj.radius, proj.lateral
    kappa = np.interp(proj.s, tube.s, _curvature(tube))
    with np.errstate(divide="ignore"):
        centre = 1.0 / np.abs(kappa)  # inf on a straight
    # the inner wall's radius of curvature plus the offset xi keeps from it
    path = np.maximum(centre - proj.radius + params.wall_offset_eff_m, 0.05)
    cut = params.bend_margin * bend_cut(speed, path, params.gain_l)
    cut = np.where(np.isfinite(centre), np.minimum(cut, 0.5 * proj.radius), 0.0)
    side = np.where(kappa > 0.0, 1.0, -1.0)  # +1: the left wall is inside the bend
    return proj.radius - 0.5 * cut, proj.lateral + side * 0.5 * cut


def _law(
    xi: FloatArray, agent_id: NDArray[np.int64], proj: Projection, done: NDArray[np.bool_],
    follow: FloatArray, src: FloatArray, src_id: NDArray[np.int64], tube: Tube, params: ControlParams,
    stationary: FloatArray | None = None, hold: NDArray[np.bool_] | None = None,
    speed: FloatArray | None = None, src_v: FloatArray | None = None,
) -> FloatArray:
    from columba.planner.swarm.detour import detour_terms
    from columba.planner.swarm.kernels import agent_commands

    if stationary is not None and len(stationary):
        side = detour_terms(xi, proj, done, stationary, tube, params)
    else:
        side = np.zeros_like(xi)
    slope = np.interp(proj.s, tube.s, _radius_slope(tube))
    radius, lateral = _inner_wall_margin(proj, tube, speed, params)
    return agent_commands(
        np.ascontiguousarray(xi), agent_id, proj.along, proj.tangent, proj.normal, np.ascontiguousarray(lateral),
        np.ascontiguousarray(radius),
        np.ascontiguousarray(done), np.ascontiguousarray(follow),
        np.zeros(len(xi), dtype=np.bool_) if hold is None else np.ascontiguousarray(hold, dtype=np.bool_),
        np.ascontiguousarray(slope), side, np.ascontiguousarray(src, dtype=float),
        np.ascontiguousarray(src_id, dtype=np.int64),
        np.zeros((len(src), 2)) if src_v is None else np.ascontiguousarray(src_v, dtype=float).reshape(-1, 2),
        np.ascontiguousarray(tube.tangent[0]), tube.length,
        params.kernel_params,
    )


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
    owner = np.zeros(len(lx), dtype=np.intp)
    return local_commands(
        xi, v, tube, params, agent_ids=np.zeros(1, dtype=np.int64), sources_xi=nb,
        sources_id=np.full(len(nb), -1, dtype=np.int64), leader_owner=owner, leaders_xi=lx, leaders_v=lv,
        finished=None if finished is None else [bool(finished)],
    )[0]


def local_commands(
    xi: ArrayLike,
    v: ArrayLike,
    tube: Tube,
    params: ControlParams,
    *,
    agent_ids: ArrayLike,
    sources_xi: ArrayLike,
    sources_id: ArrayLike,
    leader_owner: ArrayLike,
    leaders_xi: ArrayLike,
    leaders_v: ArrayLike,
    finished: ArrayLike | None = None,
    stationary_xi: ArrayLike | None = None,
    hold_xy: ArrayLike | None = None,
    hold_gain: float = HOLD_GAIN,
    sources_v: ArrayLike | None = None,
) -> FloatArray:
    """Several agents' commands, each exactly :func:`pigeon_command` of its own inputs.
    [m/s; (N, 2)]

    Agent ``k`` (own state ``xi[k]``, ``v[k]``) avoids every point of ``sources_xi``
    except those whose ``sources_id`` equals ``agent_ids[k]`` (its own reports; use -1
    for points that belong to no agent), and follows the leader rows ``r`` with
    ``leader_owner[r] == k``.  This is the distributed law for a process that runs
    many agents: their views of the others are one shared table, and one call does
    what one call per agent would, without the per-call overhead.

    ``sources_v`` [m/s; (P, 2)]: each source point's velocity as known (None: 0); only
    ``failsafe_horizon_s`` reads it (the approach it allows towards a neighbour shrinks
    by what that neighbour closes itself).

    ``stationary_xi`` [m; (S, 2)]: vehicles standing still in the tube (holding, or
    silent and come to rest), also among the sources; every agent steps around them
    (:func:`columba.planner.swarm.detour.detour_terms`; an agent's own point is skipped).

    ``hold_xy`` [m; (N, 2)], NaN rows for the agents that fly: an agent with a finite row
    holds station there (an agent climbing to the mission altitude before the go): no
    migration and no leader, its task is ``hold_gain (hold - p)`` (``p = xi - v / l``,
    capped at ``v_max / 2``; PX4's position hold, MPC_XY_P 0.95), and the walls, the
    margins' recovery and the safety filter act as in flight, so a pack climbing in
    gusts is kept apart by the law rather than drifting on zero velocity.  In still air
    (no declared disturbance) the comfort repulsion between neighbours (``k3``) does not
    act: the pack stands at its formation spacing, denser than ``2 r_s``, and keeps it to
    the go; under a declared disturbance it does, spreading the pack while it climbs (the
    sine tube in gusts over an 80 +/- 40 ms link: 0 conflicts with it, 4 without).
    """
    xi = np.asarray(xi, dtype=float).reshape(-1, 2)
    v = np.asarray(v, dtype=float).reshape(-1, 2)
    proj = tube.project(xi)
    done = _finished(proj, tube, xi, v, params, finished)
    lo = np.asarray(leader_owner, dtype=np.intp).ravel()
    lx = np.asarray(leaders_xi, dtype=float).reshape(-1, 2)
    lv = np.asarray(leaders_v, dtype=float).reshape(-1, 2)
    follow = _follow(xi, v, lo, np.arange(len(lo)), lx, lv, done, params)
    hold = None
    if hold_xy is not None:
        target = np.asarray(hold_xy, dtype=float).reshape(-1, 2)
        hold = np.isfinite(target).all(axis=1)
        if hold.any():
            pull = hold_gain * (target[hold] - (xi[hold] - v[hold] / params.gain_l))
            follow[hold] = limit_norm(pull, 0.5 * params.v_max)
    stationary = None if stationary_xi is None else np.asarray(stationary_xi, dtype=float).reshape(-1, 2)
    return _law(xi, np.asarray(agent_ids, dtype=np.int64).ravel(), proj, done, follow,
                np.asarray(sources_xi, dtype=float).reshape(-1, 2),
                np.asarray(sources_id, dtype=np.int64).ravel(), tube, params, stationary=stationary, hold=hold,
                speed=np.linalg.norm(v, axis=1), src_v=None if sources_v is None else np.asarray(sources_v, dtype=float))


def _follow(
    xi: FloatArray, v: FloatArray, owner: ArrayLike, lead: ArrayLike, lx: FloatArray, lv: FloatArray,
    done: NDArray[np.bool_], params: ControlParams,
) -> FloatArray:
    """v_f of every agent: ``-sum`` over its edges ``r`` (``owner[r]`` follows the leader
    state ``lx[lead[r]]``, ``lv[lead[r]]``) of ``k4 (xi - xi_le) + k5 (v - v_le)``, capped."""
    from columba.planner.swarm.kernels import follow_terms

    cap = np.inf if params.follow_cap is None else params.follow_cap
    return follow_terms(np.ascontiguousarray(xi), np.ascontiguousarray(v), np.asarray(owner, dtype=np.int64),
                        np.asarray(lead, dtype=np.int64), np.ascontiguousarray(lx), np.ascontiguousarray(lv),
                        np.ascontiguousarray(done), params.k4, params.k5, cap)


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
            [m; (K, 2)] (e.g. vehicles that have stopped reporting), and steps around
            (:func:`columba.planner.swarm.detour.detour_terms`).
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
    kx = xi if known_xi is None else np.asarray(known_xi, dtype=float).reshape(-1, 2)
    kv = v if known_v is None else np.asarray(known_v, dtype=float).reshape(-1, 2)
    rows = np.arange(n, dtype=np.int64)
    src, src_id, src_v = kx, rows, kv
    if obstacles_xi is not None:
        obs = np.asarray(obstacles_xi, dtype=float).reshape(-1, 2)
        if len(obs):
            src = np.vstack([kx, obs])
            src_id = np.concatenate([rows, np.full(len(obs), -1, dtype=np.int64)])
            src_v = np.vstack([kv, np.zeros_like(obs)])
    if edges is None and hierarchy is not None:
        if ids is None:
            ids = sorted(hierarchy.leaders) if len(hierarchy.leaders) == n else np.arange(1, n + 1)
        edges = leader_edges(hierarchy, ids)
    if edges is not None and len(edges[0]):
        fol, lead = edges
        follow = _follow(xi, v, fol, lead, kx, kv, done, params)
    else:
        follow = np.zeros((n, 2))
    return _law(xi, rows, proj, done, follow, src, src_id, tube, params, stationary=src[n:],
                speed=np.linalg.norm(v, axis=1), src_v=src_v)


def warm_up() -> None:
    """Compile the kernels now (or load them from numba's cache: about 0.4 s), so that
    the first control step of a flight does not stall for it (about 5 s cold)."""
    from columba.planner.tube import Tube

    tube = Tube.from_samples([[0.0, 0.0], [4.0, 0.0]], [1.0, 1.0])
    xi = np.array([[1.0, 0.0], [1.5, 0.1]])
    pigeon_commands(xi, np.zeros((2, 2)), tube, DEFAULTS, edges=(np.array([1]), np.array([0])))
    pigeon_command(xi[0], np.zeros(2), tube, DEFAULTS, neighbours_xi=xi[1:], leaders_xi=xi[1:],
                   leaders_v=np.zeros((1, 2)))
