"""The other vehicles as one agent must treat them: what it heard, carried to now.

An agent knows the others only from their time-stamped states (filtered position
``xi``, velocity ``v``, position ``p`` [m, m/s; plane], the velocity command ``v_cmd``
they last sent, whether they are in offboard) and whether their agent is alive.  The
conservative rules that turn that into points to avoid (:func:`heard_view`):

* fresh (at most ``stale_after_s`` old, agent alive): its filtered position carried
  forward by the state's age on the command it sent with it; older than ``coast_s`` also
  where a vehicle that lost its agent would be by now, braked (its agent may have stopped
  at the state: :func:`coast_points`);
* silent (older, or its agent gone): not ignored, a stationary obstacle where it comes
  to rest -- its last state carried forward with the vehicle model on its last command
  for as long as a vehicle that lost its agent flies on (``coast_s``), then braking
  (:func:`coast_points`);
* never heard: standing at its plan start;
* landed (its own state says so, or the ground station's telemetry of a silent vehicle
  does: :meth:`HeardTable.observe`): no obstacle at flight altitude, and no leader;
* holding (its own state says so: a fail-safe or an operator's hold): an obstacle, and
  no leader (its followers re-attach instead of waiting behind it);
* silent but seen by the ground station (its own telemetry, at most ``SEEN_FRESH_S``
  old): where that telemetry has it and its velocity takes it, instead of the guess;
* standing still in the tube (a fresh state out of offboard at walking pace, or a silent
  vehicle come to rest): also in ``stationary``, which the law steps around
  (:mod:`columba.planner.swarm.detour`).

The ground station's view is used only for vehicles whose own agent is silent: it never
overrides what a live agent says about itself.

:func:`degraded` gives the law's parameters for a loop that runs late.  Pure numpy: the
times (``now``, the senders' stamps) come in as arguments, in one time base [s].
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from columba.planner.mission.ids import MAX_VID
from columba.planner.swarm.dynamics import step

if TYPE_CHECKING:
    from columba.planner.swarm.control import ControlParams

FloatArray = NDArray[np.float64]
IdArray = NDArray[np.intp]

MAX_SYSID = MAX_VID  # rows by vehicle id (planner/mission/ids.py; vid == sysid up to 254)
SEEN_FRESH_S = 1.0  # the ground station's word on a silent vehicle is used this long [s]
STANDING_M_S = 0.3  # a vehicle out of offboard slower than this stands still [m/s]
JITTER_FREE_S = 0.02  # own-link delay spread (2 sigma) flown at full speed [s]
JITTER_BUDGET_M = 0.06  # beyond it, v_max x spread is kept at this [m] (3 m/s x 20 ms)
JITTER_MIN_SPEED_M_S = 0.3  # the slowest a jittery link makes the law [m/s]
REST_AFTER_S = 1.0  # a silent vehicle is at rest this long after its coast ends [s] (4 / l at l = 4)
# How long a vehicle whose agent fell silent flies its last setpoint before its autopilot
# holds it [s]: the offboard-loss failsafe COM_OF_LOSS_T, which every agent sets to this on
# its vehicle before flying it (PX4's default, 1 s, let a frozen agent's vehicle rear-end
# the one ahead of it: benchmarks/frozen_agent.py).
COAST_S = 0.5


class HeardTable:
    """Every vehicle's latest state, rows indexed by sysid (1..``max_sysid``).

    ``stamp`` is the sender's time [s]; ``-inf`` = never heard.  Each field of a row is
    written as one numpy assignment, the stamp last, so a reader on another thread sees
    at worst a row mixing two consecutive states.
    """

    def __init__(self, max_sysid: int = MAX_SYSID) -> None:
        n = max_sysid + 1
        self.max_sysid = max_sysid
        self.xi: FloatArray = np.zeros((n, 2))  # filtered position [m; plane]
        self.v: FloatArray = np.zeros((n, 2))  # velocity [m/s; plane]
        self.p: FloatArray = np.zeros((n, 2))  # position [m; plane]
        self.v_cmd: FloatArray = np.zeros((n, 2))  # the velocity command it last sent [m/s; plane]
        self.along: FloatArray = np.zeros(n)  # arc length along the tube [m]
        self.stamp: FloatArray = np.full(n, -np.inf)
        self.offboard = np.zeros(n, dtype=bool)  # flying the agent's commands
        self.finished = np.zeros(n, dtype=bool)  # past the finishing line
        self.alive = np.zeros(n, dtype=bool)  # its agent is up
        self.landed = np.zeros(n, dtype=bool)  # its agent says it landed
        self.holding = np.zeros(n, dtype=bool)  # its agent says it holds (no longer flies the tube)
        # the ground station's telemetry of vehicles whose agents are silent
        self.seen_p: FloatArray = np.zeros((n, 2))  # position [m; plane]
        self.seen_v: FloatArray = np.zeros((n, 2))  # velocity [m/s; plane]
        self.seen_landed = np.zeros(n, dtype=bool)
        self.seen_stamp: FloatArray = np.full(n, -np.inf)  # the ground station's time [s]

    def record(
        self,
        sysid: int,
        stamp: float,
        *,
        xi: ArrayLike,
        v: ArrayLike,
        p: ArrayLike,
        v_cmd: ArrayLike,
        along: float = 0.0,
        offboard: bool = False,
        finished: bool = False,
        landed: bool = False,
        holding: bool = False,
    ) -> None:
        """Store one state, unless ``sysid`` is out of range or it is older than the
        stored one (reordered in transit)."""
        if not 1 <= sysid <= self.max_sysid or stamp < self.stamp[sysid]:
            return
        self.v_cmd[sysid] = v_cmd
        self.xi[sysid] = xi
        self.v[sysid] = v
        self.p[sysid] = p
        self.along[sysid] = along
        self.offboard[sysid] = offboard
        self.finished[sysid] = finished
        self.landed[sysid] = landed
        self.holding[sysid] = holding
        self.stamp[sysid] = stamp

    def observe(self, sysid: int, stamp: float, *, p: ArrayLike, v: ArrayLike = (0.0, 0.0), landed: bool) -> None:
        """The ground station's word on a vehicle whose agent it lost: where its
        telemetry puts it and whether it is on the ground (``stamp``: the station's
        time [s], the same time base as the states')."""
        if not 1 <= sysid <= self.max_sysid or stamp < self.seen_stamp[sysid]:
            return
        self.seen_p[sysid] = p
        self.seen_v[sysid] = v
        self.seen_landed[sysid] = landed
        self.seen_stamp[sysid] = stamp

    def set_alive(self, sysid: int, alive: bool) -> None:
        if 1 <= sysid <= self.max_sysid:
            self.alive[sysid] = alive

    def fresh(self, ids: IdArray, now: float, stale_after_s: float) -> NDArray[np.bool_]:
        """Per vehicle of ``ids``: heard within ``stale_after_s`` of ``now`` (liveliness aside)."""
        stamp = self.stamp[ids]
        return np.isfinite(stamp) & (now - stamp <= stale_after_s)


@dataclass(frozen=True)
class HeardView:
    """The vehicles of a plan as an agent must treat them at one instant."""

    xi_now: FloatArray  # row by row as the plan's ids: fresh, filtered position carried forward by the state's age [m]
    points: FloatArray  # obstacle points [m; (P, 2)]: one per vehicle, two more if silent
    point_ids: IdArray  # (P,) the sysid each point stands for
    lost: frozenset[int]  # vehicles not fresh (stale, gone or never heard) or landed
    max_fresh_age_s: float = 0.0  # age of the oldest fresh state [s]
    stationary: FloatArray = dataclasses.field(default_factory=lambda: np.zeros((0, 2)))  # [m; (S, 2)]
    #: each point's velocity as known [m/s; (P, 2)]: a fresh state's rate, a silent vehicle's
    #: measured one (the ground station's telemetry), else 0 (assumed not to move away)
    point_v: FloatArray | None = None


def heard_view(
    table: HeardTable,
    ids: IdArray,
    starts: FloatArray,
    now: float,
    *,
    stale_after_s: float,
    coast_s: float,
    gain_l: float,
    far: NDArray[np.bool_] | None = None,
) -> HeardView:
    """The plan vehicles ``ids`` (plan starts ``starts`` [m; (K, 2)]) as points to avoid
    at ``now`` [s, the stamps' time base], by the module docstring's rules.

    ``far`` (per vehicle of ``ids``): out of this listener's reach (a partitioned state
    key space, gcs/agent/interest.py): no point, not lost, not in ``max_fresh_age_s``.

    ``gain_l`` [1/s] is the vehicle model's velocity-tracking gain, ``coast_s`` [s] how
    long a vehicle whose agent fell silent flies on its last command.

    A fresh state older than ``coast_s`` is two guesses: its agent steers on (carried
    forward, as above) or stopped at the state and its autopilot has begun to hold
    (:func:`coast_points`: where it is, 0.25 s later, at rest).  Both are passed: carried
    forward alone, a vehicle braking behind the point would be nearer than the point
    says to the vehicle following it.
    """
    stamp = table.stamp[ids]
    ever = np.isfinite(stamp)
    fresh = ever & (now - stamp <= stale_after_s) & table.alive[ids]
    # Fresh: under the vehicle model xi' = v_c exactly; in offboard v_c is the agent's
    # command, otherwise the autopilot's (unknown: the velocity stands in).  At 3 m/s a
    # state 50 ms old is 15 cm behind, a large part of the safety margin.
    age = np.clip(now - stamp, 0.0, stale_after_s)
    rate = np.where(table.offboard[ids][:, None], table.v_cmd[ids], table.v[ids])
    xi_now = table.xi[ids] + rate * np.where(fresh, age, 0.0)[:, None]
    keep = np.ones(len(ids), dtype=bool) if far is None else ~np.asarray(far, dtype=bool)
    silent = ever & ~fresh & keep
    seen = silent & (now - table.seen_stamp[ids] <= SEEN_FRESH_S)
    landed = (fresh & table.landed[ids]) | (seen & table.seen_landed[ids])
    points = np.where(fresh[:, None], xi_now, starts)
    point_ids = ids
    point_v = np.where(fresh[:, None], rate, 0.0)
    slow = np.linalg.norm(table.v[ids], axis=1) < STANDING_M_S
    standing = fresh & ~table.offboard[ids] & slow & ~table.finished[ids] & ~landed & keep
    stationary = [xi_now[standing]]
    late = fresh & keep & (now - stamp > coast_s)
    if np.any(late):
        l_ids = ids[late]
        l_now, l_soon, l_rest = coast_points(table.p[l_ids], table.v[l_ids], table.v_cmd[l_ids], now - stamp[late],
                                             gain_l, coast_s)
        points = np.vstack([points, l_now, l_soon, l_rest])
        point_ids = np.concatenate([point_ids, l_ids, l_ids, l_ids])
        point_v = np.vstack([point_v, np.zeros((3 * len(l_ids), 2))])
    if np.any(silent):
        s_ids = ids[silent]
        s_age = now - stamp[silent]
        now_pt, soon, far = coast_points(table.p[s_ids], table.v[s_ids], table.v_cmd[s_ids], s_age, gain_l, coast_s)
        # Where the ground station's telemetry has it (at most SEEN_FRESH_S old), that
        # measurement replaces the model's guess: the guess spreads the vehicle over its
        # possible path, which in a narrow tube closes lanes a measured one leaves open.
        # Still a path of points: where it is, and where its velocity takes it in 0.5 s.
        s_seen = seen[silent] & ~landed[silent]
        if np.any(s_seen):
            q = s_ids[s_seen]
            p_seen = table.seen_p[q] + table.seen_v[q] * (now - table.seen_stamp[q])[:, None]
            now_pt[s_seen] = p_seen
            soon[s_seen] = p_seen + 0.25 * table.seen_v[q]
            far[s_seen] = p_seen + 0.5 * table.seen_v[q]
        points = points.copy()
        points[:len(ids)][silent] = now_pt
        extra_v = np.zeros((2 * len(s_ids), 2))
        if np.any(s_seen):
            point_v[np.flatnonzero(silent)[s_seen]] = table.seen_v[q]
            extra_v[:len(s_ids)][s_seen] = table.seen_v[q]
            extra_v[len(s_ids):][s_seen] = table.seen_v[q]
        points = np.vstack([points, soon, far])
        point_ids = np.concatenate([point_ids, s_ids, s_ids])
        point_v = np.vstack([point_v, extra_v])
        at_rest = (s_age > coast_s + REST_AFTER_S) & ~s_seen
        if np.any(s_seen):
            at_rest[s_seen] = np.linalg.norm(table.seen_v[s_ids[s_seen]], axis=1) < STANDING_M_S
        at_rest &= ~landed[silent]
        stationary.append(now_pt[at_rest])
    gone = landed | ~keep  # on the ground: nothing to avoid at flight altitude; far: nothing to avoid
    if np.any(gone):
        kept = ~np.isin(point_ids, ids[gone])
        points, point_ids, point_v = points[kept], point_ids[kept], point_v[kept]
    return HeardView(
        xi_now=xi_now, points=points, point_ids=point_ids,
        lost=frozenset(int(j) for j in ids[(~fresh | landed | (fresh & table.holding[ids])) & keep]),
        max_fresh_age_s=float(age[fresh & keep].max()) if np.any(fresh & keep) else 0.0,
        stationary=np.vstack(stationary), point_v=point_v,
    )


def coast_points(
    p: FloatArray, v: FloatArray, v_cmd: FloatArray, age: FloatArray, gain_l: float, coast: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Where a silent vehicle is, ``age`` [s] after its last state, and the path it
    sweeps next: three (n, 2) arrays [m] (now, in 0.25 s, in 0.5 s or at rest).

    A vehicle whose agent died keeps flying its last setpoint ``v_c`` until the
    offboard-loss failsafe (PX4 COM_OF_LOSS_T, ``coast``), then brakes to a hold.
    With the vehicle model ``v' = -l (v - v_c)`` that is, for ``t <= coast``,
    ``p + v_c t + (v - v_c)(1 - e^{-l t}) / l``, then braking from ``v(coast)`` to
    rest ``v(coast) / l`` further on.  ``v_c`` is the command the agent published with
    its last state: exact, where one estimated from consecutive states is not.  A
    vehicle taken as standing at its last reported position would be up to
    ``coast * speed`` behind the real one.  Once it has come to rest the points stay
    put: a stationary obstacle.
    """

    def at(tau: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The model's position ``tau`` s after the last state; braking point, speed.

        The vehicle model's exact step (one ``dt`` per vehicle): flying ``v_c`` up to
        ``coast``, then commanded to zero.
        """
        free = np.full(len(p), np.inf)  # v_c is already within the vehicle's limit
        p_t, v_t = step(p, v, v_cmd, gain_l, free, np.clip(tau, 0.0, coast)[:, None])
        brake = np.maximum(tau - coast, 0.0)[:, None]
        p_rest, _ = step(p_t, v_t, np.zeros_like(v_t), gain_l, free, brake)
        return p_rest, p_t, v_t

    # A silent vehicle cooperates in nothing: the safety filter's pair bound lets each
    # side close half a gap, so a coasting or braking vehicle closing on its neighbours
    # would take the other half.  It is therefore passed as the path the model says it
    # sweeps over the next half second (three points), and once it brakes, as the span
    # to its rest point ``v / l`` beyond the braking point (PX4 brakes with limited
    # deceleration; the model's rest point is the reference).
    now_pt, _, _ = at(age)
    soon, _, _ = at(age + 0.25)
    later, p_b, v_b = at(age + 0.5)
    rest = p_b + v_b / gain_l
    far = np.where((age > coast)[:, None], rest, later)
    return now_pt, soon, far


def degraded(params: ControlParams, hold_s: float, state_age_s: float, unseen_s: float = 0.0,
             jitter_s: float = 0.0) -> ControlParams:
    """The law's parameters for the loop as it runs, never less cautious than planned.

    The safety filter's bounds assume each command is held for ``dt`` and that the
    neighbours' states are at most ``latency_margin_s`` old.  A loaded process steps
    late and hears late; then the measured hold time ``hold_s`` and the oldest fresh
    state's age ``state_age_s`` [s] take their place (rounded up to 5 ms), so the filter
    keeps its guarantee -- no gap shrinks by more than ``gamma`` per step -- at the
    price of speed.  The speed limit shrinks by ``dt / hold`` too, so that a command
    held that long still moves a vehicle no further than one planned period at full
    speed: a loop that is late once is likely late again, and the wall and neighbour
    terms can only correct once per step.

    ``unseen_s`` [s]: how long the disturbance acts on a vehicle before the law sees it
    (the own link's round trip: the sample's way down and the command's way up).  The
    Smith predictor carries the commands over it, not the wind: a plan that declares a
    disturbance ``w`` (``disturbance_m_s``) grows each vehicle's position margin by
    ``w unseen_s`` (rounded up to 10 ms; measured: the sine tube in 2 m/s wind + 0.5 m/s
    gusts over an 80 +/- 40 ms link had 3 conflicts, min 0.339 m, without it).  Calm
    plans ignore it.  On time, ``params`` itself is returned.

    ``jitter_s`` [s]: the spread of the own link's one-way delay (2 sigma).  The Smith
    predictor carries each sample over the link's typical delay; a sample that took
    longer or shorter puts the vehicle ``|v| jitter`` off where the law believes it,
    across the safety margins (Table 2 over 80 +/- 40 ms: disc-obstacle contacts down
    to -0.015 m at full speed).  Beyond :data:`JITTER_FREE_S` the speed limit shrinks so
    that ``v_max jitter`` stays :data:`JITTER_BUDGET_M`: a jittery link flies slower.
    """
    dt = max(params.dt, math.ceil(hold_s / 0.005) * 0.005)
    lat = max(params.latency_margin_s, math.ceil(state_age_s / 0.005) * 0.005)
    unseen = math.ceil(max(unseen_s, 0.0) / 0.01) * 0.01 if params.disturbance_m_s > 0.0 else 0.0
    jit = math.ceil(jitter_s / 0.005) * 0.005 if jitter_s > JITTER_FREE_S else 0.0
    if dt == params.dt and lat == params.latency_margin_s and unseen == 0.0 and jit == 0.0:
        return params
    return _replaced(params, round(dt, 3), round(lat, 3), round(unseen, 2), round(jit, 3))


@functools.lru_cache(maxsize=64)
def _replaced(params: ControlParams, dt: float, latency_margin_s: float, unseen_s: float = 0.0,
              jitter_s: float = 0.0) -> ControlParams:
    """One parameter set per (plan, level of lateness): the kernels see few distinct ones."""
    v_max = params.v_max * min(1.0, params.dt / dt)
    if jitter_s > 0.0:
        # never below twice a declared disturbance: the speed limit caps the recovery and
        # the walls too, and a law slower than the gusts cannot hold its vehicle (the sine
        # tube, all conditions combined, capped to 0.8 m/s in 1.25 m/s of gusts: 16 conflicts)
        floor = max(JITTER_MIN_SPEED_M_S, 2.0 * params.disturbance_m_s)
        v_max = min(v_max, max(JITTER_BUDGET_M / jitter_s, floor))
    return dataclasses.replace(params, dt=dt, latency_margin_s=latency_margin_s,
                               position_margin_m=params.position_margin_m + params.disturbance_m_s * unseen_s,
                               v_max=v_max)
