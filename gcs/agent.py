"""One vehicle's agent: its own state, its own MAVLink link, the paper's law at 20 Hz.

An :class:`Agent` flies one vehicle.  It knows

* its own vehicle's position and velocity, from that vehicle's MAVLink telemetry
  (:class:`gcs.vehicle_link.VehicleLink`), never from anything else;
* the current :class:`~gcs.protocol.SwarmPlan` (tube, its leaders, the controller
  parameters) and the latest :class:`~gcs.protocol.SwarmCommand`;
* what it *heard* on Zenoh from the other vehicles' agents: their time-stamped
  :class:`~gcs.protocol.AgentState` (filtered position, velocity, position), collected
  in a :class:`Heard` table, plus their liveliness.

Each control step (on every telemetry sample, at most at ``rate_hz``; a watchdog covers
gaps) it computes ``planner.control.pigeon_command`` from those alone, sends one
velocity setpoint (horizontal from the law, vertical from a separate altitude loop) and
publishes its own state.

Conservative rules:

* a neighbour whose state is older than ``stale_after_s`` (or whose agent's liveliness
  token is gone) is a stationary obstacle, not ignored: standing (``xi = p``, ``v = 0``)
  where it comes to rest -- its last known state carried forward with the vehicle model
  on its last command for as long as a vehicle that lost its agent flies on before the
  offboard-loss failsafe stops it (``coast_s``), then braking; a plan vehicle never heard
  at all stands at its plan start;
* a leader that is lost that way is removed with :meth:`Hierarchy.without` (the rebuilt
  network re-attaches its followers), so nobody follows a ghost;
* without fresh own telemetry (``own_timeout_s``) the agent commands zero velocity.

Lifecycle, driven by sequence-numbered swarm commands (a restarted agent resumes the
latest one): ``start`` = wait armable, arm, take off, prime and enter offboard, climb to
the mission altitude, wait until every heard vehicle is in offboard (or
``go_timeout_s``), then fly; ``hold`` = leave offboard to hold; ``land``; ``abort`` =
hold, then land.  Steps already done (armed, in the air, in offboard) are skipped, so
``start`` after an agent restart picks the flight up where the vehicle holds.

Threads: a telemetry sample arrives on MAVSDK's thread, which only stores it and asks
for a step; the runner's control thread runs the step on the agent's latest sample (see
:meth:`Agent.request_step`).  ``Heard`` is written by Zenoh's thread.  A step reads a consistent-enough snapshot:
each row is written as one numpy assignment, and a torn row is at worst one period old.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from gcs.protocol import (
    FLAG_FINISHED,
    FLAG_HOLDING,
    FLAG_LANDED,
    FLAG_OFFBOARD,
    AgentState,
    SwarmCommand,
    SwarmPlan,
)
from gcs.vehicle_link import Telemetry, VehicleLink
from planner.dynamics import step

log = logging.getLogger(__name__)

MAX_SYSID = 255


class Heard:
    """What one process heard on Zenoh: every vehicle's latest state and liveliness.

    Rows are indexed by sysid.  Shared by the agents of one process (fed by a single
    subscription: one Python callback per message, not one per agent), read-only for
    them.  ``stamp`` is the sender's Unix time [s]; ``-inf`` = never heard.
    """

    def __init__(self) -> None:
        n = MAX_SYSID + 1
        self.xi = np.zeros((n, 2))
        self.v = np.zeros((n, 2))
        self.p = np.zeros((n, 2))
        self.along = np.zeros(n)
        self.stamp = np.full(n, -np.inf)
        self.flags = np.zeros(n, dtype=np.int64)
        # the velocity command each agent last sent (carried in its state)
        self.v_cmd = np.zeros((n, 2))
        self.alive = np.zeros(n, dtype=bool)

    def record(self, state: AgentState) -> None:
        i = state.sysid
        if not 1 <= i <= MAX_SYSID or state.stamp < self.stamp[i]:
            return  # out of range, or older than what we have (reordered)
        self.v_cmd[i] = state.v_cmd
        self.xi[i] = state.xi
        self.v[i] = state.v
        self.p[i] = state.p
        self.along[i] = state.along
        self.flags[i] = state.flags
        self.stamp[i] = state.stamp

    def record_bytes(self, payload: bytes) -> None:
        try:
            self.record(AgentState.decode(payload))
        except ValueError:
            log.warning("ignoring a malformed agent state (%d bytes)", len(payload))

    def set_alive(self, sysid: int, alive: bool) -> None:
        if 1 <= sysid <= MAX_SYSID:
            self.alive[sysid] = alive


@dataclass(frozen=True)
class AgentConfig:
    """Agent behaviour knobs (rates in Hz, times in s, speeds in m/s)."""

    rate_hz: float = 20.0
    stale_after_s: float = 0.5  # a neighbour state older than this is an obstacle where it may be
    coast_s: float = 1.0  # how long a silent vehicle flies on: PX4's offboard-loss timeout COM_OF_LOSS_T
    # own telemetry older than this: command zero velocity (a command computed from a
    # position 0.5 s old is 1.5 m wrong at 3 m/s; braking is the safe guess)
    own_timeout_s: float = 0.15
    climb_gain: float = 1.0  # vertical loop: climb [m/s] per m of altitude error
    climb_max_m_s: float = 1.0
    altitude_tolerance_m: float = 0.3  # "at altitude" before going
    go_timeout_s: float = 20.0  # stop waiting for the others after this long in offboard
    connect_timeout_s: float = 60.0


@dataclass(frozen=True)
class _Flight:
    """Everything derived from one plan version, swapped in atomically."""

    plan: SwarmPlan
    tube: object  # planner.tube.Tube
    params: object  # planner.control.ControlParams
    hierarchy: object  # planner.hierarchy.Hierarchy (as planned)
    others: np.ndarray  # sysids of the other plan vehicles
    others_start: np.ndarray  # their plan start positions [m; (K, 2)]

    @classmethod
    def from_plan(cls, plan: SwarmPlan, sysid: int) -> "_Flight":
        from planner.control import ControlParams
        from planner.hierarchy import Hierarchy
        from planner.tube import Tube

        leaders = {vp.sysid: tuple(vp.leaders) for vp in plan.vehicles}
        others = [vp for vp in plan.vehicles if vp.sysid != sysid]
        return cls(
            plan=plan,
            tube=Tube.from_dict(plan.tube),
            params=ControlParams.from_dict(plan.controller),
            hierarchy=Hierarchy.from_leaders(leaders),
            others=np.array([vp.sysid for vp in others], dtype=np.intp),
            others_start=np.array([vp.start_xy for vp in others], dtype=float).reshape(-1, 2),
        )


@dataclass
class StepStats:
    """Counters of the hot path, for benchmarks and logs (read by the runner)."""

    setpoints: int = 0
    latency_s: list[float] = field(default_factory=list)  # telemetry arrival -> setpoint sent
    keep_latency: int = 20_000

    def add(self, latency: float) -> None:
        self.setpoints += 1
        if len(self.latency_s) < self.keep_latency:
            self.latency_s.append(latency)


class Agent:
    """Flies one vehicle (see the module docstring)."""

    def __init__(
        self,
        sysid: int,
        link: VehicleLink,
        heard: Heard,
        publish: Callable[[bytes], None],
        config: AgentConfig = AgentConfig(),
        *,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.sysid = sysid
        self.link = link
        self.heard = heard
        self._publish = publish
        self.config = config
        self._clock = clock
        self._period = 1.0 / config.rate_hz
        self._flight: _Flight | None = None
        self._lost: frozenset[int] = frozenset()
        self._hierarchy = None  # current (after losses)
        self.phase = "idle"  # idle, starting, ready, flying, holding, landing, landed, failed
        self.finished = False
        self.last_seq = -1
        self._last_send_mono = 0.0
        self._due_mono = 0.0  # when the next setpoint is due
        self._telemetry_period = self._period  # smoothed telemetry inter-arrival [s]
        self._last_arrival_mono = 0.0
        self._along = 0.0  # vehicle arc length along the tube [m]
        self._steps = 0
        self._last_sample: Telemetry | None = None
        self._commands: asyncio.Queue[SwarmCommand] = asyncio.Queue()
        self._task: asyncio.Task | None = None
        self._ready_since: float | None = None
        self.stats = StepStats()
        self.error: str | None = None
        # set by a runner that runs every step on its control thread (see request_step)
        self.stepper: Callable[["Agent"], None] | None = None

    # ------------------------------------------------------------------ inputs
    def set_plan(self, plan: SwarmPlan) -> None:
        """Adopt a plan (a new version of the same mission keeps the flight going)."""
        if not any(vp.sysid == self.sysid for vp in plan.vehicles):
            log.warning("agent %d: plan %s v%d has no vehicle %d", self.sysid, plan.mission_id, plan.version, self.sysid)
            return
        current = self._flight
        if current is not None and (current.plan.mission_id, current.plan.version) >= (plan.mission_id, plan.version) \
                and current.plan.mission_id == plan.mission_id:
            return
        if current is not None and current.plan.mission_id != plan.mission_id:
            self.finished = False
            if self.phase in ("landed", "failed"):
                self.phase = "idle"
        self._flight = _Flight.from_plan(plan, self.sysid)
        self._lost = frozenset()
        self._hierarchy = self._flight.hierarchy
        log.info("agent %d: plan %s v%d", self.sysid, plan.mission_id, plan.version)

    @property
    def plan(self) -> SwarmPlan | None:
        return self._flight.plan if self._flight else None

    def submit(self, command: SwarmCommand) -> None:
        """Queue a swarm command (ignored unless its ``seq`` is new)."""
        if command.seq > self.last_seq:
            self._commands.put_nowait(command)

    # ------------------------------------------------------------------ hot path
    def on_telemetry(self, sample: Telemetry) -> None:
        """MAVSDK thread: one telemetry sample in; at most ``rate_hz`` setpoints out."""
        self._last_sample = sample
        t = sample.received_mono
        gap = t - self._last_arrival_mono
        self._last_arrival_mono = t
        if 0.0 < gap < 1.0:
            self._telemetry_period += 0.1 * (gap - self._telemetry_period)
        # Send on the sample nearest to the due time: with telemetry at the control rate
        # every sample is used at once; with faster telemetry, the rate stays the control
        # rate and each setpoint is computed from a sample received just now.
        if t >= self._due_mono - 0.5 * self._telemetry_period:
            self.request_step()

    def request_step(self) -> None:
        """Step now, or hand the step to the runner's control thread (``stepper``).

        Not computing on MAVSDK's callback thread matters: when the law falls behind,
        MAVSDK queues the samples, and a sample stamped on arrival at the end of a long
        queue looks fresh while it is hundreds of ms old -- a delayed feedback loop
        that oscillates (seen: altitude swinging to 9 m, vehicles thrown out of the
        tube).  The control thread always takes each agent's *latest* sample.
        """
        stepper = self.stepper
        if stepper is None:
            self.step(self._last_sample)
        else:
            stepper(self)

    def step(self, sample: Telemetry | None) -> None:
        """One control step from ``sample`` (None or old: hold still)."""
        now_mono = time.monotonic()
        self._last_send_mono = now_mono
        due = self._due_mono + self._period
        self._due_mono = due if due > now_mono - self._period else now_mono + self._period
        flight = self._flight
        if sample is None:
            return
        fresh = now_mono - sample.received_mono <= self.config.own_timeout_s
        p = np.asarray(sample.p_xy)
        v = np.asarray(sample.v_xy)
        gain_l = flight.params.gain_l if flight else 4.0
        xi = p + v / gain_l
        if flight is not None:
            self._track_progress(p, flight)
        sent = np.zeros(2)  # not in offboard: the autopilot holds or lands (no horizontal command)
        if self.phase in ("ready", "flying") and flight is not None:
            if fresh and self.phase == "flying":
                v_cmd = self._command(xi, v, flight)
            else:
                v_cmd = np.zeros(2)
            climb = self._climb(sample, flight) if fresh else 0.0
            self.link.send_velocity((float(v_cmd[0]), float(v_cmd[1])), climb)
            sent = v_cmd
            # telemetry sample handed over by MAVSDK -> its setpoint handed back to MAVSDK
            self.stats.add(time.monotonic() - sample.received_mono)
        self._publish_state(xi, v, p, self._along, sent)

    def _track_progress(self, p: np.ndarray, flight: _Flight) -> None:
        """Arc length of the *vehicle* along the tube, and the finished latch.

        Past the finishing line is decided on the vehicle position (as the controller
        and the daemon's monitor do).  Projecting costs as much as a third of the law,
        so far from the line it is refreshed at a quarter of the control rate.
        """
        self._steps += 1
        near_end = self._along > flight.tube.length - 3.0
        if near_end or self._steps % 4 == 0 or self._steps < 2:
            proj = flight.tube.project(p)
            self._along = float(proj.along[0])
            if bool(proj.past_finish[0]) and self.phase == "flying":
                self.finished = True

    def _climb(self, sample: Telemetry, flight: _Flight) -> float:
        err = flight.plan.altitude_m - sample.altitude_m
        c = self.config
        return max(-c.climb_max_m_s, min(c.climb_max_m_s, c.climb_gain * err))

    def _command(self, xi: np.ndarray, v: np.ndarray, flight: _Flight) -> np.ndarray:
        from planner.control import pigeon_command

        heard = self.heard
        ids = flight.others
        now = self._clock()
        stamp = heard.stamp[ids]
        ever = np.isfinite(stamp)
        fresh = ever & (now - stamp <= self.config.stale_after_s) & heard.alive[ids]
        # Fresh: their filtered position carried forward by the state's age (xi' = v_c ~ v;
        # the command estimated from consecutive states is too noisy for this):
        # at 3 m/s a state 50 ms old is 15 cm behind, a large part of the safety margin.
        # Stale or gone: a stationary obstacle where the vehicle comes to rest when its
        # agent is gone (see _coast_point).  Never heard: at the plan's start position.
        age = np.clip(now - stamp, 0.0, self.config.stale_after_s)
        xi_now = heard.xi[ids] + heard.v[ids] * np.where(fresh, age, 0.0)[:, None]
        coasted = self._coast_point(heard.p[ids], heard.v[ids], heard.v_cmd[ids], now - stamp, flight.params.gain_l)
        n_ids = len(ids)
        nb = np.where(fresh[:, None], xi_now, np.where(ever[:, None], coasted[:n_ids], flight.others_start))
        silent = ever & ~fresh
        if np.any(silent):
            nb = np.vstack([nb, coasted[n_ids:2 * n_ids][silent], coasted[2 * n_ids:][silent]])
        lost = frozenset(int(j) for j in ids[~fresh])
        if lost != self._lost:
            self._rebuild_hierarchy(flight, lost)
        leaders = [le for le in self._hierarchy.leaders.get(self.sysid, ()) if le not in lost]
        if leaders:
            rows = [int(np.flatnonzero(ids == le)[0]) for le in leaders]
            lx, lv = xi_now[rows], heard.v[leaders]
        else:
            lx = lv = np.zeros((0, 2))
        # Only neighbours within the law's range can affect the command (both the
        # barrier and the safety filter ignore the rest); the law's cost grows with the
        # list, so the far ones are dropped here -- the same command, at half the cost.
        near = np.einsum("ij,ij->i", nb - xi, nb - xi) <= (flight.params.neighbour_range_m + 1e-6) ** 2
        return pigeon_command(
            xi, v, flight.tube, flight.params,
            neighbours_xi=nb[near], leaders_xi=lx, leaders_v=lv, finished=self.finished,
        )

    def _coast_point(
        self, p: np.ndarray, v: np.ndarray, v_cmd: np.ndarray, age: np.ndarray, gain_l: float
    ) -> np.ndarray:
        """Where a silent vehicle is, ``age`` seconds after its last state.  [m; (3n, 2)]

        A vehicle whose agent died keeps flying its last setpoint ``v_c`` until the
        offboard-loss failsafe (PX4 COM_OF_LOSS_T, ``coast_s``), then brakes to a hold.
        With the vehicle model ``v' = -l (v - v_c)`` that is, for ``t <= coast_s``,
        ``p + v_c t + (v - v_c)(1 - e^{-l t}) / l``, then braking from ``v(coast_s)``
        to rest ``v(coast_s) / l`` further on.  ``v_c`` is the command the agent last
        published with its state: exact (estimating it from consecutive states was off
        by up to a third, states at 20 Hz being built on telemetry at 30 Hz, which over a
        1 s coast put the obstacle a metre away from the vehicle).  Treating the vehicle as standing at its last reported
        position instead puts the obstacle up to 3 m behind the real vehicle, and the
        vehicles behind fly around the phantom into the real one (seen in the killed-agent
        test); a point along the current velocity was 0.7 m off when the vehicle was
        turning.  Once it has come to rest the point stays put: a stationary obstacle.
        """
        coast = self.config.coast_s

        def at(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            """The model's position ``tau`` s after the last state; braking point, speed.

            The vehicle model's exact step (``planner.dynamics.step``, one ``dt`` per
            vehicle): flying ``v_c`` up to ``coast``, then commanded to zero.
            """
            free = np.full(len(p), np.inf)  # v_c is already within the vehicle's limit
            p_t, v_t = step(p, v, v_cmd, gain_l, free, np.clip(tau, 0.0, coast)[:, None])
            brake = np.maximum(tau - coast, 0.0)[:, None]
            p_rest, _ = step(p_t, v_t, np.zeros_like(v_t), gain_l, free, brake)
            return p_rest, p_t, v_t

        # A silent vehicle cooperates in nothing: the safety filter's pair bound lets
        # each side close half a gap, so a coasting or braking vehicle closing on its
        # neighbours would take the other half.  It is therefore passed as the path the
        # model says it sweeps over the next half second (three points), and once it
        # brakes, as the span to its rest point ``v / l`` beyond the braking point
        # (PX4 brakes with limited deceleration; the model's rest point is the
        # reference).  Once it has come to rest the points stay put.
        now_pt, _, _ = at(age)
        soon, _, _ = at(age + 0.25)
        later, p_b, v_b = at(age + 0.5)
        rest = p_b + v_b / gain_l
        far = np.where((age > coast)[:, None], rest, later)
        return np.concatenate([now_pt, soon, far])

    def _rebuild_hierarchy(self, flight: _Flight, lost: frozenset[int]) -> None:
        h = flight.hierarchy
        for j in sorted(lost):
            if j in h.leaders and j != self.sysid:
                h = h.without(j)
        newly = sorted(lost - self._lost)
        if newly and self.phase == "flying":
            mine = flight.hierarchy.leaders.get(self.sysid, ())
            gone = [j for j in newly if j in mine]
            if gone:
                log.warning("agent %d: leader(s) %s lost; now following %s", self.sysid, gone, h.leaders.get(self.sysid, ()))
        self._lost = lost
        self._hierarchy = h

    def _flags(self) -> int:
        f = 0
        if self.finished:
            f |= FLAG_FINISHED
        if self.phase in ("ready", "flying"):
            f |= FLAG_OFFBOARD
        if self.phase == "holding":
            f |= FLAG_HOLDING
        if self.phase == "landed":
            f |= FLAG_LANDED
        return f

    def _publish_state(
        self, xi: np.ndarray, v: np.ndarray, p: np.ndarray, along: float, v_cmd: np.ndarray
    ) -> None:
        state = AgentState(
            self.sysid, self._clock(),
            (float(xi[0]), float(xi[1])), (float(v[0]), float(v[1])), (float(p[0]), float(p[1])),
            along, self._flags(), (float(v_cmd[0]), float(v_cmd[1])),
        )
        try:
            self._publish(state.encode())
        except Exception:  # Zenoh down: publications are dropped, flying goes on
            log.debug("agent %d: state publication failed", self.sysid, exc_info=True)

    # ------------------------------------------------------------------ lifecycle
    async def run(self, *, watchdog: bool = True) -> None:
        """Obey commands and keep the setpoint stream steady until cancelled.

        ``watchdog=False`` when the caller calls :meth:`watchdog_tick` itself (the runner
        does, for all its agents from one task: one wake-up instead of one per agent).
        """
        self.link.on_telemetry(self.on_telemetry)
        await self.link.request_telemetry_rate(self.config.rate_hz)
        watchdog_task = asyncio.create_task(self._watchdog()) if watchdog else None
        try:
            while True:
                cmd = await self._commands.get()
                if cmd.seq <= self.last_seq:
                    continue
                flight = self._flight
                if flight is not None and cmd.mission_id != flight.plan.mission_id:
                    log.info("agent %d: ignoring %s for mission %s", self.sysid, cmd.command, cmd.mission_id)
                    self.last_seq = cmd.seq
                    continue
                self.last_seq = cmd.seq
                if self._task is not None and not self._task.done():
                    self._task.cancel()
                    try:
                        await self._task
                    except (asyncio.CancelledError, Exception):
                        pass
                self._task = asyncio.create_task(self._do(cmd.command))
        finally:
            if watchdog_task is not None:
                watchdog_task.cancel()
            if self._task is not None:
                self._task.cancel()

    async def _do(self, command: str) -> None:
        try:
            if command == "start":
                await self._start()
            elif command == "hold":
                await self._hold()
            elif command == "land":
                await self._land()
            elif command == "abort":
                await self._hold()
                await asyncio.sleep(1.0)
                await self._land()
        except asyncio.CancelledError:
            raise
        except Exception as err:  # LinkError, MAVSDK errors: reported, the agent stays up
            self.error = f"{command}: {err}"
            log.error("agent %d: %s failed: %s", self.sysid, command, err)
            if command == "start" and self.phase == "starting":
                self.phase = "failed"

    async def _start(self) -> None:
        while self._flight is None:
            await asyncio.sleep(0.1)
        flight = self._flight
        link = self.link
        self.phase = "starting"
        if not link.in_air():
            await link.wait_armable()
            await link.arm()
            await link.take_off(flight.plan.altitude_m)

        def prime() -> None:
            sample = self._last_sample
            climb = self._climb(sample, flight) if sample else 0.0
            link.send_velocity((0.0, 0.0), climb)

        await link.start_offboard(prime, rate_hz=self.config.rate_hz)
        # "ready": in offboard, holding position while climbing (the step sends zero
        # horizontal velocity) until everyone heard is in offboard too.
        self.phase = "ready"
        self._ready_since = time.monotonic()
        log.info("agent %d: offboard", self.sysid)
        while not self._may_go():
            await asyncio.sleep(self._period)
        self.phase = "flying"
        log.info("agent %d: flying", self.sysid)

    def _may_go(self) -> bool:
        flight = self._flight
        sample = self._last_sample
        if flight is None or sample is None:
            return False
        if abs(flight.plan.altitude_m - sample.altitude_m) > self.config.altitude_tolerance_m:
            return False
        if time.monotonic() - (self._ready_since or 0.0) > self.config.go_timeout_s:
            return True
        # Wait for every vehicle whose agent is alive: it must be heard (fresh) in
        # offboard or already beyond (finished: a resumed flight).  A vehicle without an
        # agent does not hold the swarm back; it is an obstacle where last seen.
        ids = flight.others
        heard = self.heard
        alive = heard.alive[ids]
        now = self._clock()
        fresh = np.isfinite(heard.stamp[ids]) & (now - heard.stamp[ids] <= self.config.stale_after_s)
        ready = fresh & ((heard.flags[ids] & (FLAG_OFFBOARD | FLAG_FINISHED)) != 0)
        return bool(np.all(ready[alive]))

    async def _hold(self) -> None:
        self.phase = "holding"
        await self.link.hold()

    async def _land(self) -> None:
        self.phase = "landing"
        await self.link.land()
        if await self.link.wait_landed():
            self.phase = "landed"

    async def _watchdog(self) -> None:
        while True:
            await asyncio.sleep(self._period / 2)
            self.watchdog_tick()

    def watchdog_tick(self) -> None:
        """Call every half period: keeps the stream steady when telemetry is late (and
        zero without fresh telemetry); publishes presence when there is no flight."""
        since = time.monotonic() - self._last_send_mono
        if self.phase not in ("ready", "flying"):
            if since >= self._period and self._last_sample is not None:
                self.request_step()
        elif since >= 1.5 * self._period:
            self.request_step()
