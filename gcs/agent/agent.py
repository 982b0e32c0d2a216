"""One vehicle's agent: its own state, its own MAVLink link, the paper's law at 20 Hz.

An :class:`Agent` flies one vehicle.  It knows

* its own vehicle's position and velocity, from that vehicle's MAVLink telemetry
  (:class:`columba.gcs.agent.link.VehicleLink`), never from anything else;
* the current :class:`~columba.gcs.protocol.SwarmPlan` (tube, its leaders, the controller
  parameters) and the latest :class:`~columba.gcs.protocol.SwarmCommand`;
* what it *heard* on Zenoh from the other vehicles' agents: their time-stamped
  :class:`~columba.gcs.protocol.AgentState` (filtered position, velocity, position), collected
  in a :class:`Heard` table, plus their liveliness.

Each control step (on every telemetry sample, at most at ``rate_hz``; a watchdog covers
gaps) it computes the law from those alone, sends one velocity setpoint (horizontal from
the law, vertical from a separate altitude loop) and publishes its own state.  The law
of all the agents of one process whose steps are due together runs in one call
(:func:`step_commands`, :func:`columba.planner.swarm.control.local_commands`), each agent from its
own state and its own view: the same command it would compute alone, without paying
the per-call overhead once per agent.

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
import dataclasses
import functools
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from columba.gcs.protocol import (
    FLAG_FINISHED,
    FLAG_HOLDING,
    FLAG_LANDED,
    FLAG_OFFBOARD,
    AgentState,
    SwarmCommand,
    SwarmPlan,
)
from columba.gcs.agent.link import Telemetry, VehicleLink
from columba.planner.swarm.dynamics import step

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
    tube: object  # columba.planner.tube.Tube
    params: object  # columba.planner.swarm.control.ControlParams
    hierarchy: object  # columba.planner.swarm.hierarchy.Hierarchy (as planned)
    others: np.ndarray  # sysids of the other plan vehicles
    ids: np.ndarray  # sysids of every plan vehicle, this one included
    starts: np.ndarray  # their plan start positions [m; (K, 2)]
    row: dict[int, int]  # sysid -> its row in ``ids``

    @classmethod
    def from_plan(cls, plan: SwarmPlan, sysid: int, parsed: "ParsedPlans | None" = None) -> "_Flight":
        tube, params, hierarchy = (parsed or ParsedPlans()).get(plan)
        ids = np.array([vp.sysid for vp in plan.vehicles], dtype=np.intp)
        return cls(
            plan=plan,
            tube=tube,
            params=params,
            hierarchy=hierarchy,
            others=ids[ids != sysid],
            ids=ids,
            starts=np.array([vp.start_xy for vp in plan.vehicles], dtype=float).reshape(-1, 2),
            row={int(j): r for r, j in enumerate(ids)},
        )

    @property
    def key(self) -> tuple[str, int]:
        return self.plan.mission_id, self.plan.version


class ParsedPlans:
    """A plan's tube, parameters and hierarchy, parsed once per process.

    They are immutable, so the agents of one process can share them like they share
    the code; what each agent derives from them (its lost set, rebuilt hierarchy,
    progress) stays its own.  Keeps the latest few plan versions.
    """

    def __init__(self, keep: int = 4) -> None:
        self._keep = keep
        self._lock = threading.Lock()
        self._parsed: dict[tuple[str, int, float], tuple] = {}
        self._rebuilt: dict[tuple, object] = {}

    def without(self, flight: "_Flight", lost: frozenset[int]) -> object:
        """The plan's hierarchy rebuilt without ``lost`` (``Hierarchy.without_all``),
        built once per process for each lost set: when a whole agent process falls
        silent, every agent here loses the same vehicles in the same step."""
        key = (flight.key, flight.plan.issued_at, lost)
        with self._lock:
            hit = self._rebuilt.get(key)
        if hit is None:
            hit = flight.hierarchy.without_all(lost)
            with self._lock:
                self._rebuilt[key] = hit
                while len(self._rebuilt) > 8 * self._keep:
                    self._rebuilt.pop(next(iter(self._rebuilt)))
        return hit

    def get(self, plan: SwarmPlan) -> tuple:
        from columba.planner.swarm.control import ControlParams
        from columba.planner.swarm.hierarchy import Hierarchy
        from columba.planner.tube import Tube

        key = (plan.mission_id, plan.version, plan.issued_at)
        with self._lock:
            hit = self._parsed.get(key)
            if hit is None:
                hit = (
                    Tube.from_dict(plan.tube),
                    ControlParams.from_dict(plan.controller),
                    Hierarchy.from_leaders({vp.sysid: tuple(vp.leaders) for vp in plan.vehicles}),
                )
                self._parsed[key] = hit
                while len(self._parsed) > self._keep:
                    self._parsed.pop(next(iter(self._parsed)))
            return hit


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
        plans: ParsedPlans | None = None,
    ) -> None:
        self.sysid = sysid
        self._plans = plans or ParsedPlans()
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
        self._hold_s = self._period  # how long a command is held: smoothed step interval [s]
        self._sent = np.zeros(2)  # the horizontal command last sent [m/s; plane]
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
        self._flight = _Flight.from_plan(plan, self.sysid, self._plans)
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
        pending = self.begin_step(sample)
        if pending is not None:
            cmd = step_commands([pending])[0] if pending.wants_law else None
            self.finish_step(pending, cmd)

    def begin_step(self, sample: Telemetry | None) -> "PendingStep | None":
        """First half of a step: the own state from ``sample``; whether the law is due.

        The law itself runs in :func:`step_commands`, for every agent of a process whose
        step is due at once; :meth:`finish_step` then sends and publishes.
        """
        now_mono = time.monotonic()
        gap = now_mono - self._last_send_mono
        if gap < 1.0:  # the hold time of each command: rises at once, decays slowly
            self._hold_s = gap if gap > self._hold_s else self._hold_s + 0.1 * (gap - self._hold_s)
        self._last_send_mono = now_mono
        due = self._due_mono + self._period
        self._due_mono = due if due > now_mono - self._period else now_mono + self._period
        flight = self._flight
        if sample is None:
            return None
        fresh = now_mono - sample.received_mono <= self.config.own_timeout_s
        p = np.asarray(sample.p_xy)
        v = np.asarray(sample.v_xy)
        gain_l = flight.params.gain_l if flight else 4.0
        xi = p + v / gain_l
        if flight is not None:
            self._track_progress(p, flight)
        wants_law = fresh and self.phase == "flying" and flight is not None
        # Under the vehicle model xi' = v_c exactly, so the own filtered position now is
        # the sample's carried forward on the command sent since (the sample's age is
        # the telemetry-to-setpoint latency, which grows when the process is loaded).
        xi_now = xi + self._sent * (now_mono - sample.received_mono)
        return PendingStep(self, sample, flight, xi_now, v, p, fresh, wants_law, max(self._hold_s, self._period))

    def finish_step(self, pending: "PendingStep", v_cmd: np.ndarray | None) -> None:
        """Second half: send the setpoint (in offboard) and publish the own state."""
        self.send_setpoint(pending, v_cmd)
        self.publish_state(pending)

    def send_setpoint(self, pending: "PendingStep", v_cmd: np.ndarray | None) -> None:
        """Hand the step's setpoint to the link (in offboard; zero unless flying)."""
        sample, flight = pending.sample, pending.flight
        sent = np.zeros(2)  # not in offboard: the autopilot holds or lands (no horizontal command)
        if self.phase in ("ready", "flying") and flight is not None:
            if v_cmd is None or self.phase != "flying":
                v_cmd = np.zeros(2)
            climb = self._climb(sample, flight) if pending.fresh else 0.0
            self.link.send_velocity((float(v_cmd[0]), float(v_cmd[1])), climb)
            sent = np.asarray(v_cmd, dtype=float)
            # telemetry sample handed over by MAVSDK -> its setpoint handed back to MAVSDK
            self.stats.add(time.monotonic() - sample.received_mono)
        self._sent = sent

    def publish_state(self, pending: "PendingStep") -> None:
        """Publish the step's own state, with the command just sent."""
        self._publish_state(pending.xi, pending.v, pending.p, self._along, self._sent)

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

    def _leaders_now(self, flight: _Flight, lost: frozenset[int]) -> list[int]:
        """This agent's leaders that are not lost (the hierarchy rebuilt without them)."""
        lost = lost - {self.sysid}
        if lost != self._lost or self._hierarchy is None:
            self._rebuild_hierarchy(flight, lost)
        return [le for le in self._hierarchy.leaders.get(self.sysid, ()) if le not in lost]

    def _rebuild_hierarchy(self, flight: _Flight, lost: frozenset[int]) -> None:
        h = self._plans.without(flight, lost)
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


# ---------------------------------------------------------------------- the law, batched
@dataclass(frozen=True, slots=True)
class PendingStep:
    """One agent's step between :meth:`Agent.begin_step` and :meth:`Agent.finish_step`."""

    agent: Agent
    sample: Telemetry
    flight: _Flight | None
    xi: np.ndarray  # own filtered position [m; plane]
    v: np.ndarray  # own velocity [m/s; plane]
    p: np.ndarray  # own position [m; plane]
    fresh: bool  # own telemetry recent enough to fly on
    wants_law: bool  # flying on fresh telemetry: the law is due
    hold_s: float = 0.05  # how long this command will be held (the measured step interval) [s]


def step_commands(steps: list[PendingStep]) -> list[np.ndarray]:
    """Every step's velocity command [m/s; plane], each agent from its own view alone.

    What an agent knows of the others is the :class:`Heard` table of its process, the
    same for all of them, so the table is turned into obstacle points once per batch
    (:func:`heard_view`) and every agent's law runs in one call
    (:func:`columba.planner.swarm.control.local_commands`): agent ``i`` skips the points that are its
    own reports and follows only its own leaders, so its command is exactly what it
    would compute alone (``tests/gcs/agent/test_agent_law.py``).  Agents on different plan
    versions (a plan update arriving mid-batch) are computed in separate calls.
    """
    from columba.planner.swarm.control import local_commands

    out: list[np.ndarray] = [np.zeros(2)] * len(steps)
    groups: dict[tuple, list[int]] = {}
    for k, st in enumerate(steps):
        a = st.agent
        groups.setdefault((id(a.heard), a.config, st.flight.key), []).append(k)
    for rows in groups.values():
        first = steps[rows[0]]
        agent, flight = first.agent, first.flight
        view = heard_view(agent.heard, flight, agent._clock(), agent.config)
        params = degraded(flight.params, max(steps[k].hold_s for k in rows), view.max_fresh_age_s)
        owner: list[int] = []
        lead_rows: list[int] = []
        for r, k in enumerate(rows):
            a = steps[k].agent
            for le in a._leaders_now(flight, view.lost):
                owner.append(r)
                lead_rows.append(flight.row[le])
        lead_ids = flight.ids[lead_rows] if lead_rows else np.zeros(0, dtype=np.intp)
        cmds = local_commands(
            np.array([steps[k].xi for k in rows]), np.array([steps[k].v for k in rows]),
            flight.tube, params,
            agent_ids=np.array([steps[k].agent.sysid for k in rows]),
            sources_xi=view.points, sources_id=view.point_ids,
            leader_owner=np.array(owner, dtype=np.intp), leaders_xi=view.xi_now[lead_rows],
            leaders_v=agent.heard.v[lead_ids],
            finished=np.array([steps[k].agent.finished for k in rows]),
        )
        for r, k in enumerate(rows):
            out[k] = cmds[r]
    return out


@dataclass(frozen=True)
class HeardView:
    """The plan vehicles as one process's agents must treat them now (see the module
    docstring's conservative rules)."""

    xi_now: np.ndarray  # row by row as the plan's ids: fresh, filtered position carried forward by the state's age [m]
    points: np.ndarray  # obstacle points [m; (P, 2)]: one per vehicle, two more if silent
    point_ids: np.ndarray  # (P,) the sysid each point stands for
    lost: frozenset[int]  # vehicles not fresh (stale, gone or never heard)
    max_fresh_age_s: float = 0.0  # age of the oldest fresh state [s]


def heard_view(heard: Heard, flight: _Flight, now: float, config: AgentConfig) -> HeardView:
    """Turn the heard table into points to avoid, for every vehicle of the plan."""
    ids = flight.ids
    stamp = heard.stamp[ids]
    ever = np.isfinite(stamp)
    fresh = ever & (now - stamp <= config.stale_after_s) & heard.alive[ids]
    # Fresh: their filtered position carried forward by the state's age on the command
    # sent with it (xi' = v_c exactly under the vehicle model; in offboard that is the
    # agent's command, otherwise the autopilot's, unknown: the velocity stands in):
    # at 3 m/s a state 50 ms old is 15 cm behind, a large part of the safety margin.
    # Stale or gone: where the vehicle goes when its agent is gone (coast_points).
    # Never heard: at the plan's start position.
    age = np.clip(now - stamp, 0.0, config.stale_after_s)
    rate = np.where(((heard.flags[ids] & FLAG_OFFBOARD) != 0)[:, None], heard.v_cmd[ids], heard.v[ids])
    xi_now = heard.xi[ids] + rate * np.where(fresh, age, 0.0)[:, None]
    points = np.where(fresh[:, None], xi_now, flight.starts)
    point_ids = ids
    silent = ever & ~fresh
    if np.any(silent):
        s_ids = ids[silent]
        now_pt, soon, far = coast_points(heard.p[s_ids], heard.v[s_ids], heard.v_cmd[s_ids], now - stamp[silent],
                                         flight.params.gain_l, config.coast_s)
        points = points.copy()
        points[silent] = now_pt
        points = np.vstack([points, soon, far])
        point_ids = np.concatenate([ids, s_ids, s_ids])
    return HeardView(
        xi_now=xi_now, points=points, point_ids=point_ids,
        lost=frozenset(int(j) for j in ids[~fresh]),
        max_fresh_age_s=float(age[fresh].max()) if np.any(fresh) else 0.0,
    )


def degraded(params, hold_s: float, state_age_s: float):
    """The law's parameters for the loop as it runs, never less cautious than planned.

    The safety filter's bounds assume each command is held for ``dt`` and that the
    neighbours' states are at most ``latency_margin_s`` old.  A loaded process steps
    late and hears late; then the measured hold time and the oldest fresh state take
    their place (rounded up to 5 ms), so the filter keeps its guarantee -- no gap
    shrinks by more than ``gamma`` per step -- at the price of speed, instead of
    keeping its speed and losing the guarantee.  The speed limit shrinks by
    ``dt / hold`` too, so that a command held that long still moves a vehicle no
    further than one planned period at full speed: a loop that is late once is likely
    late again, and the wall and neighbour terms can only correct once per step.
    """
    dt = max(params.dt, math.ceil(hold_s / 0.005) * 0.005)
    lat = max(params.latency_margin_s, math.ceil(state_age_s / 0.005) * 0.005)
    if dt == params.dt and lat == params.latency_margin_s:
        return params
    return _replaced(params, round(dt, 3), round(lat, 3))


@functools.lru_cache(maxsize=64)
def _replaced(params, dt: float, latency_margin_s: float):
    return dataclasses.replace(params, dt=dt, latency_margin_s=latency_margin_s,
                               v_max=params.v_max * min(1.0, params.dt / dt))


def coast_points(
    p: np.ndarray, v: np.ndarray, v_cmd: np.ndarray, age: np.ndarray, gain_l: float, coast: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where a silent vehicle is, ``age`` seconds after its last state, and the path
    it sweeps next: three (n, 2) arrays [m] (now, in 0.25 s, in 0.5 s or at rest).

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

    def at(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The model's position ``tau`` s after the last state; braking point, speed.

        The vehicle model's exact step (``columba.planner.swarm.dynamics.step``, one ``dt`` per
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
    return now_pt, soon, far
