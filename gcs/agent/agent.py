"""One vehicle's agent: its own state, its own MAVLink link, the paper's law at 20 Hz.

An :class:`Agent` flies one vehicle.  It knows

* its own vehicle's position and velocity, from that vehicle's MAVLink telemetry
  (:class:`columba.gcs.agent.link.VehicleLink`), never from anything else;
* the current :class:`~columba.gcs.protocol.SwarmPlan` (tube, its leaders, the controller
  parameters) and the latest :class:`~columba.gcs.protocol.SwarmCommand`;
* what it *heard* on Zenoh from the other vehicles' agents: their time-stamped
  :class:`~columba.gcs.protocol.AgentState` (filtered position, velocity, position, last
  command), decoded into a :class:`Heard` table, plus their liveliness.

Each control step (on every telemetry sample, at most at ``rate_hz``; a watchdog covers
gaps) it computes the law from those alone, sends one velocity setpoint (horizontal from
the law, vertical from a separate altitude loop) and publishes its own state.  The law
of all the agents of one process whose steps are due together runs in one call
(:func:`step_commands`, :func:`columba.planner.swarm.control.local_commands`), each agent from its
own state and its own view: the same command it would compute alone, without paying
the per-call overhead once per agent.

Conservative rules:

* the others are seen as :mod:`columba.planner.swarm.neighbours` says: a fresh state
  carried forward by its age; a neighbour whose state is older than ``stale_after_s`` (or
  whose agent's liveliness token is gone) a stationary obstacle where it comes to rest,
  after flying on its last command for ``coast_s`` (the offboard-loss failsafe); a plan
  vehicle never heard at all standing at its plan start;
* a leader that is lost that way is removed with :meth:`Hierarchy.without` (the rebuilt
  network re-attaches its followers), so nobody follows a ghost;
* without fresh own telemetry (``own_timeout_s``) the agent commands zero velocity;
* a loop that runs late gets more cautious parameters (``neighbours.degraded``);
* the fail-safe (:meth:`Agent.supervise`, below).

Fail-safe.  MAVSDK's offboard plugin re-sends the last setpoint by itself, so a control
step that stops producing setpoints would leave the vehicle flying its last velocity
for ever (the autopilot's offboard-loss failsafe never fires: setpoints keep coming).
So, in offboard:

* a faulty step -- the law raised, own telemetry stale (``own_timeout_s``) or not
  finite, a non-finite command -- sends zero velocity (and zero climb) in that step;
* :meth:`Agent.supervise`, run by the watchdog on the asyncio loop, not by the control
  thread, sees a control thread that completed no step for ``stall_periods`` control
  periods and sends zero velocity itself (the link is thread-safe, and the new setpoint
  replaces what MAVSDK re-sends), again on every tick while it lasts, and publishes the
  own state in its place;
* a fault that lasts longer than ``fault_hold_after_s`` (stepping well again clears it:
  one bad step brakes, it does not ground the vehicle; a stall counts from the last
  completed step, so a loop that is late but still steps -- an overloaded machine --
  gets zero between its late steps and is not held) holds: phase ``holding``,
  ``error`` says why, logged once, published as ``FLAG_HOLDING`` (the others see a
  stationary obstacle), then the vehicle leaves offboard with ``Action.hold``.  A new
  ``start`` command resumes;
* a vehicle that left offboard by itself (its failsafe fired while the process was
  stopped, a pilot took over) is not claimed as flown: phase ``holding``, ``error``.

A process that dies or is stopped (SIGKILL, SIGSTOP) takes MAVSDK with it: nothing is
sent any more and the autopilot's own offboard-loss failsafe holds the vehicle
(COM_OF_LOSS_T: each agent sets it to ``coast_s``, 0.5 s, and reads it back before it
flies; PX4's default is 1 s); nothing in the process can be faster than that then.
Neighbour states with non-finite numbers are dropped on arrival (the neighbour goes
stale: an obstacle where it was last heard), and no setpoint with one is ever sent.

Time comes from a :class:`~columba.gcs.clock.Clock`: monotonic for ages, periods and
the watchdog; wall for the stamps it publishes and compares with the others' stamps.

Lifecycle, driven by sequence-numbered swarm commands (a restarted agent resumes the
latest one): ``start`` = wait armable, arm, take off, prime and enter offboard, climb to
the mission altitude, wait until every heard vehicle is in offboard (or
``go_timeout_s``), then fly; ``hold`` = leave offboard to hold; ``land``; ``abort`` =
hold, then land.  Steps already done (armed, in the air, in offboard) are skipped, so
``start`` after an agent restart picks the flight up where the vehicle holds.

Threads: a telemetry sample arrives on MAVSDK's thread, which only stores it and asks
for a step; the runner's control thread runs the step on the agent's latest sample (see
:meth:`Agent.request_step`).  ``Heard`` is written by Zenoh's thread.  A step reads a
consistent-enough snapshot: each row is written as one numpy assignment, and a torn row
is at worst one period old.
"""

from __future__ import annotations

import asyncio
import logging
import math
import random
import threading
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import NDArray

from columba.gcs.admission import AdmissionLimits, StateGate
from columba.gcs.agent.link import LinkError, Telemetry
from columba.gcs.clock import SYSTEM_CLOCK, Clock
from columba.gcs.protocol import (
    FLAG_FINISHED,
    FLAG_HOLDING,
    FLAG_LANDED,
    FLAG_OFFBOARD,
    AgentState,
    FleetReport,
    SwarmCommand,
    SwarmPlan,
)
from columba.planner.swarm.control import DEFAULTS
from columba.planner.swarm.neighbours import COAST_S, HeardTable, degraded, heard_view

if TYPE_CHECKING:
    from columba.planner.swarm.control import ControlParams
    from columba.planner.swarm.hierarchy import Hierarchy
    from columba.planner.tube import Tube

log = logging.getLogger(__name__)

# A round trip this long or longer was a retransmission (MAVSDK re-sends an unacknowledged
# command after 0.5 s): it says nothing of the link's spread [s]
RETRANSMIT_S = 0.45
RTT_SPREAD_SAMPLES = 24  # round trips the link's spread is estimated from


class Heard(HeardTable):
    """What one process heard on Zenoh: every vehicle's latest state and liveliness.

    Shared by the agents of one process (fed by a single subscription: one Python
    callback per message, not one per agent), read-only for them.  Stamps are the
    senders' wall time [Unix s].
    """

    def record_state(self, state: AgentState) -> None:
        if not math.isfinite(state.stamp + state.along + sum(state.xi) + sum(state.v) + sum(state.p)
                             + sum(state.v_cmd)):
            # one sender's bad numbers must not reach anybody's law: dropped, that
            # vehicle goes stale (an obstacle where it was last heard)
            self._warn_invalid(state.sysid)
            return
        self.record(
            state.sysid, state.stamp, xi=state.xi, v=state.v, p=state.p, v_cmd=state.v_cmd, along=state.along,
            offboard=bool(state.flags & FLAG_OFFBOARD), finished=state.finished,
            landed=bool(state.flags & FLAG_LANDED), holding=bool(state.flags & FLAG_HOLDING),
        )

    def record_fleet(self, report: FleetReport) -> None:
        """The ground station's telemetry of the vehicles whose agents it lost (used only
        for vehicles this process does not hear either: ``neighbours.heard_view``)."""
        for seen in report.vehicles:
            self.observe(seen.sysid, report.stamp, p=seen.xy, v=seen.v_xy, landed=seen.landed)

    def __init__(self, *args, wall: Callable[[], float] = time.time, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._invalid_warned: set[int] = set()
        self._wall = wall
        #: what is believed of what arrives on Zenoh (:mod:`columba.gcs.admission`)
        self.gate = StateGate()
        self._drop_warned: set[tuple[int, str]] = set()

    def _warn_invalid(self, sysid: int) -> None:
        if sysid not in self._invalid_warned:
            self._invalid_warned.add(sysid)
            log.warning("ignoring agent states of vehicle %d with non-finite numbers (logged once)", sysid)

    def set_plan(self, plan: SwarmPlan) -> None:
        """Judge states against this plan's area, speeds and vehicles from now on."""
        self.gate.set_limits(AdmissionLimits.for_plan(plan))

    #: what this process listens to, with a partitioned state key space
    #: (:class:`columba.gcs.agent.interest.Interest`); None: every state (all-to-all)
    interest = None

    def far(self, ids: np.ndarray, starts: np.ndarray, now: float, stale_after_s: float,
            strict: bool = False) -> np.ndarray | None:
        """Per vehicle of ``ids``: out of this process's reach (None: all-to-all, none)."""
        if self.interest is None:
            return None
        return self.interest.far(self, ids, starts, now, stale_after_s=stale_after_s, strict=strict)

    def record_bytes(self, payload: bytes, key_sysid: int) -> str | None:
        """A publication on ``state/<key_sysid>``: decoded, admitted by :attr:`gate` and
        stored; returns why it was dropped, or None."""
        try:
            state = AgentState.decode(payload)
        except ValueError:
            reason = self.gate.drop(key_sysid, "malformed")
        else:
            reason = self.gate.admit(key_sysid, state, self._wall())
            if reason is None:
                self.record_state(state)
                return None
        if (key_sysid, reason) not in self._drop_warned:
            self._drop_warned.add((key_sysid, reason))
            log.warning("dropping agent states on the key of vehicle %d: %s (logged once per reason; counted)",
                        key_sysid, reason)
        return reason


RESUMABLE_MODES = frozenset({"HOLD", "TAKEOFF"})  # a vehicle leaving offboard to these may be flown again


class Link(Protocol):
    """What an agent uses of its vehicle's link (:class:`~columba.gcs.agent.link.VehicleLink`)."""

    def on_telemetry(self, callback: Callable[[Telemetry], None] | None) -> None: ...

    def set_anchor(self, anchor: tuple[float, float, float] | None) -> None: ...

    async def request_telemetry_rate(self, rate_hz: float) -> float | None: ...

    def in_air(self) -> bool: ...

    def flight_mode(self) -> str: ...

    async def wait_armable(self) -> None: ...

    async def arm(self) -> None: ...

    async def take_off(self, altitude_m: float) -> None: ...

    async def start_offboard(self, prime: Callable[[], None], *, rate_hz: float = 20.0) -> None: ...

    async def set_offboard_loss_timeout(self, seconds: float) -> float: ...

    def send_velocity(self, v_xy: tuple[float, float], climb_m_s: float = 0.0) -> None: ...

    async def hold(self) -> None: ...

    async def land(self) -> None: ...

    async def wait_landed(self) -> bool: ...


TAKEOFF_MODES = ("offboard", "autopilot")


@dataclass(frozen=True)
class AgentConfig:
    """Agent behaviour knobs (rates in Hz, times in s, speeds in m/s)."""

    rate_hz: float = 20.0
    stale_after_s: float = 0.5  # a neighbour state older than this is an obstacle where it may be
    # how long a silent vehicle flies on: the offboard-loss failsafe COM_OF_LOSS_T, which
    # each agent sets on its vehicle to this before flying (PX4's default is 1 s)
    coast_s: float = COAST_S
    # own telemetry older than this: command zero velocity (a command computed from a
    # position 0.5 s old is 1.5 m wrong at 3 m/s; braking is the safe guess)
    own_timeout_s: float = 0.15
    # vertical loop: climb [m/s] per m of altitude error, at most PX4's take-off speed
    # (MPC_TKO_SPEED 1.5 m/s); with the vehicle's 0.25 s velocity lag the loop is damped
    # 0.7 (4 % overshoot): 2.5 m in 1.6 s to within altitude_tolerance_m (was 2.7 s at 1/s, 1 m/s)
    climb_gain: float = 2.0
    climb_max_m_s: float = 1.5
    altitude_tolerance_m: float = 0.3  # "at altitude" before going
    # how the vehicle leaves the ground: "offboard" (default) switches to offboard on the
    # ground and arms, so the law (holding station, keeping the neighbours apart) is in
    # charge from the first centimetre; "autopilot": the autopilot's own take-off
    # (MAV_CMD_NAV_TAKEOFF), offboard once in the air (see Agent._start)
    takeoff: str = "offboard"
    go_timeout_s: float = 20.0  # stop waiting for the others after this long in offboard
    lifecycle_attempts: int = 6  # each start/hold/land step is tried this often (lossy links)
    lifecycle_retry_s: float = 0.5  # pause between two attempts
    resume_limit: int = 3  # times per flight an agent flies on after a hold from the link
    resume_after_s: float = 1.0  # own telemetry fresh this long before it does
    rtt_period_s: float = 1.0  # how often the vehicle link's round trip is measured (0: never)
    rtt_fast_period_s: float = 0.25  # ... until its spread is known and the vehicle flies
    max_rtt_s: float = 0.5  # a longer measured round trip counts as this long
    connect_timeout_s: float = 60.0
    # Fail-safe (see the module docstring).  No control step completed for this many
    # control periods: the control thread is stalled, the watchdog sends zero velocity.
    stall_periods: float = 2.0
    # A fault (stall, law raised, stale or non-finite inputs or command) lasting longer
    # than this holds the vehicle.  Zero velocity is already sent at once (at 3 m/s the
    # vehicle is at rest in about 0.25 s), so this only needs to be long enough that a
    # transient glitch (a loaded machine, one bad sample) does not ground a vehicle: 10
    # control periods at 20 Hz (the zeros keep the setpoint stream, so the autopilot's
    # own offboard-loss failsafe does not take over meanwhile).
    fault_hold_after_s: float = 0.5

    def __post_init__(self) -> None:
        if self.takeoff not in TAKEOFF_MODES:
            raise ValueError(f"takeoff: must be one of {', '.join(TAKEOFF_MODES)}, got {self.takeoff!r}")
        for name in ("rate_hz", "stale_after_s", "own_timeout_s", "stall_periods", "fault_hold_after_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: must be a positive number, got {value!r}")


@dataclass(frozen=True)
class Flight:
    """Everything derived from one plan version, swapped in atomically."""

    plan: SwarmPlan
    tube: Tube
    params: ControlParams
    hierarchy: Hierarchy  # as planned
    others: NDArray[np.intp]  # sysids of the other plan vehicles
    ids: NDArray[np.intp]  # sysids of every plan vehicle, this one included
    starts: NDArray[np.float64]  # their plan start positions [m; (K, 2)]
    row: dict[int, int]  # sysid -> its row in ``ids``

    @classmethod
    def from_plan(cls, plan: SwarmPlan, sysid: int, parsed: ParsedPlans | None = None) -> Flight:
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
        self._parsed: dict[tuple[str, int, float], tuple[Tube, ControlParams, Hierarchy]] = {}
        self._rebuilt: dict[tuple[tuple[str, int], float, frozenset[int]], Hierarchy] = {}

    def without(self, flight: Flight, lost: frozenset[int]) -> Hierarchy:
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

    def get(self, plan: SwarmPlan) -> tuple[Tube, ControlParams, Hierarchy]:
        from columba.planner.swarm.hierarchy import Hierarchy

        key = (plan.mission_id, plan.version, plan.issued_at)
        with self._lock:
            hit = self._parsed.get(key)
            if hit is None:
                hit = (
                    plan.tube.to_tube(),
                    plan.controller.to_params(),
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
        link: Link,
        heard: HeardTable,
        publish: Callable[[bytes], None],
        config: AgentConfig = AgentConfig(),
        *,
        clock: Clock = SYSTEM_CLOCK,
        plans: ParsedPlans | None = None,
    ) -> None:
        self.sysid = sysid
        self._plans = plans or ParsedPlans()
        self.link = link
        self.heard = heard
        self._publish = publish
        self.config = config
        self.clock = clock
        self._period = 1.0 / config.rate_hz
        self._flight: Flight | None = None
        self._lost: frozenset[int] = frozenset()
        self._hierarchy: Hierarchy | None = None  # current (after losses)
        self.phase = "idle"  # idle, starting, ready, flying, holding, landing, landed, failed
        self.finished = False
        self.last_seq = -1
        self._last_send_mono = 0.0
        self._hold_s = self._period  # how long a command is held: smoothed step interval [s]
        self._sent = np.zeros(2)  # the horizontal command last sent [m/s; plane]
        # every command sent recently, (monotonic s, vx, vy): the own state is carried
        # forward on them across the link's round trip (see begin_step)
        self._sent_log: deque[tuple[float, float, float]] = deque(maxlen=64)
        self._rtt_samples: deque[float] = deque(maxlen=9)
        self._loss_failsafe_s: float | None = None  # the vehicle's COM_OF_LOSS_T once set and read back [s]
        self._rtt_spread: deque[float] = deque(maxlen=RTT_SPREAD_SAMPLES)  # round trips not retransmitted [s]
        self.jitter_s = 0.0  # the link's one-way delay spread, 2 sigma, from the round trips [s]
        self.command: str | None = None  # the swarm command being obeyed
        # a hold the agent may come back from by itself (see _maybe_resume)
        self._resumable = False
        self._resume_ok_since: float | None = None
        self.resumes = 0
        self.rtt_s = 0.0  # the link's measured round trip (lower quartile of the last few) [s]
        self._due_mono = 0.0  # when the next setpoint is due
        self._telemetry_period = self._period  # smoothed telemetry inter-arrival [s]
        self._last_arrival_mono = 0.0
        self._along = 0.0  # vehicle arc length along the tube [m]
        self._steps = 0
        self._last_sample: Telemetry | None = None
        self._commands: asyncio.Queue[SwarmCommand] = asyncio.Queue()
        self._task: asyncio.Task[None] | None = None
        self._ready_since: float | None = None
        self.stats = StepStats()
        self.error: str | None = None
        # set by a runner that runs every step on its control thread (see request_step)
        self.stepper: Callable[[Agent], None] | None = None
        # fail-safe (see the module docstring and supervise)
        self.flying_since: float | None = None  # monotonic, when the phase became "flying"
        self._stepped_mono = clock.monotonic()  # when a control step last completed
        self._published_mono = -math.inf  # when the own state was last published
        self._fault: Fault | None = None  # the current fault of the own steps (None: stepping well)
        # why this agent cannot hear the others or be heard (its Zenoh sessions have no
        # router), since when [monotonic s]; None: it can.  See set_zenoh_down.
        self._zenoh_down: tuple[str, float] | None = None
        self.zenoh_down_episodes = 0
        self._stalled_since: float | None = None  # the supervisor sees the control thread stalled
        self._law_error: str = ""  # the law's latest exception, for the fault's reason
        self._loop: asyncio.AbstractEventLoop | None = None
        self._logged_kinds: set[str] = set()
        self.stall_episodes = 0  # times the supervisor saw the control thread stalled (in offboard)
        self.fault_episodes = 0  # faulty-step episodes (law raised, stale or invalid inputs or command)
        self._mode_checked = -math.inf  # when the vehicle's flight mode was last looked at
        self._supervised_mono = clock.monotonic()  # the supervisor's latest tick
        self._resumed_mono = -math.inf  # when the process last ran again after being stopped
        self._left_offboard_since: float | None = None  # the vehicle seen out of offboard since
        # a replan left this vehicle's disc outside the new tube: "hold" (braking), then
        # "rejoin" (stepping back in); None: flying the law (see _check_rejoin)
        self._rejoin: str | None = None
        self._rejoin_xy: np.ndarray | None = None  # where it steps back in (the plan's rejoin_xy)
        self.rejoins = 0  # times a replan found this vehicle outside its new tube
        self._hold_xy: np.ndarray | None = None  # ready: the station held until the go [m; plane]
        self._avg_xy: tuple[float, float] | None = None  # the own position, averaged (_average_position)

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
            self.resumes = 0
            if self.phase in ("landed", "failed"):
                self.phase = "idle"
        replanned = current is not None and current.plan.mission_id == plan.mission_id
        self._flight = Flight.from_plan(plan, self.sysid, self._plans)
        if replanned:
            self._check_rejoin(self._flight)
        if self.link is not None:  # (None: the law alone, in tests)
            self.link.set_anchor(plan.anchor)  # telemetry reaches the plane through it (link.py)
        self._lost = frozenset()
        self._hierarchy = self._flight.hierarchy
        log.info("agent %d: plan %s v%d", self.sysid, plan.mission_id, plan.version)

    # ------------------------------------------------------------------ replan in flight
    REJOIN_MARGIN_M = 0.05  # back inside when the disc is this far inside the new tube [m]
    REJOIN_STOPPED_M_S = 0.2  # "held": slower than this [m/s]
    REJOIN_SPEED_M_S = 0.5  # stepping back in, towards the nearest centre-line point [m/s]
    REJOIN_YIELD_M = 1.0  # ... but not towards a vehicle nearer than this [m]

    def _check_rejoin(self, flight: Flight) -> None:
        """A new plan version of the flying mission (a replan).  The blend is in the tube
        (:mod:`columba.gcs.daemon.replan`: where the swarm is, the new tube is the old one),
        so an agent whose disc is inside the new tube flies on with the law, not stopping.
        One whose disc is not (a new obstacle's clearance reaches over it, or the new
        route leaves the old tube before it) holds first: zero velocity until it is
        slower than ``REJOIN_STOPPED_M_S``, then it steps straight towards its plan's
        ``rejoin_xy`` at ``REJOIN_SPEED_M_S`` (the daemon's nearest centre-line point whose
        straight way keeps clear of every obstacle; it waits while a vehicle it hears is
        within ``REJOIN_YIELD_M`` in that direction, and its neighbours see its state and
        command and keep off) and flies the law once its disc is ``REJOIN_MARGIN_M``
        inside.  Without a ``rejoin_xy`` it holds where it is."""
        sample = self._last_sample
        if sample is None or self.finished or self.phase not in ("ready", "flying"):
            self._rejoin = None
            return
        p = np.asarray(sample.p_xy, dtype=float)
        if not np.all(np.isfinite(p)):
            return
        gap = float(flight.tube.project(p).boundary_distance[0]) - flight.params.r_p
        if gap >= 0.0:
            self._rejoin = None
            return
        self._rejoin = "hold"
        mine = next((vp for vp in flight.plan.vehicles if vp.sysid == self.sysid), None)
        way = None if mine is None else mine.rejoin_xy
        self._rejoin_xy = None if way is None else np.asarray(way, dtype=float)
        self.rejoins += 1
        log.warning("agent %d: plan v%d: the vehicle's disc is %.2f m outside the new tube: holding first, then "
                    "stepping back in", self.sysid, flight.plan.version, -gap)

    def _rejoin_command(self, pending: PendingStep, law: np.ndarray) -> np.ndarray:
        """The command while a replan's new tube does not hold this vehicle's disc."""
        flight = pending.flight
        assert flight is not None
        proj = flight.tube.project(pending.p)
        if float(proj.boundary_distance[0]) >= flight.params.r_p + self.REJOIN_MARGIN_M:
            self._rejoin = None
            log.info("agent %d: inside the new tube of plan v%d: flying it", self.sysid, flight.plan.version)
            return law
        if self._rejoin == "hold":
            if float(np.hypot(*pending.v)) > self.REJOIN_STOPPED_M_S:
                return np.zeros(2)
            self._rejoin = "rejoin"
        if self._rejoin_xy is None:  # no straight way back clear of the obstacles: stay held
            return np.zeros(2)
        to = self._rejoin_xy - pending.p
        d = float(np.hypot(*to))
        if d < 0.05:  # on the new centre line: the law from here
            self._rejoin = None
            return law
        # it yields: no step towards a vehicle heard (fresh) within REJOIN_YIELD_M
        others = flight.others
        near = self.heard.xi[others] - pending.xi
        dist = np.hypot(near[:, 0], near[:, 1])
        ahead = (dist < self.REJOIN_YIELD_M) & (near @ to > 0.0) & \
            self.heard.fresh(others, self.clock.wall(), self.config.stale_after_s)
        if np.any(ahead):
            return np.zeros(2)
        return to / d * min(self.REJOIN_SPEED_M_S, flight.params.v_max, d / max(self._period, 1e-3))

    @property
    def plan(self) -> SwarmPlan | None:
        return self._flight.plan if self._flight else None

    @property
    def flight(self) -> Flight | None:
        """The plan being flown, parsed (None before the first plan)."""
        return self._flight

    @property
    def latest_sample(self) -> Telemetry | None:
        """The own vehicle's latest telemetry sample (None before the first)."""
        return self._last_sample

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
        self._average_position(sample, gap)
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
        that oscillates.  The control thread always takes each agent's *latest* sample.
        """
        stepper = self.stepper
        if stepper is None:
            self.step()
        else:
            stepper(self)

    def step(self) -> None:
        """One control step from the latest sample (none or old: hold still)."""
        pending = self.begin_step()
        if pending is not None:
            cmd = None
            if pending.wants_law:
                try:
                    cmd = step_commands([pending])[0]
                except Exception as err:
                    self.law_failed(err)
            self.finish_step(pending, cmd)

    HOLD_DECAY_S = 1.0  # a late step's hold time decays over this long [s] (begin_step)

    def begin_step(self) -> PendingStep | None:
        """First half of a step: the own state from the latest sample; whether the law is due.

        The law itself runs in :func:`step_commands`, for every agent of a process whose
        step is due at once; :meth:`finish_step` then sends and publishes.
        """
        sample = self._last_sample
        now_mono = self.clock.monotonic()
        gap = now_mono - self._last_send_mono
        if gap < 1.0:
            # The hold time of each command (the law's dt and speed limit follow it:
            # neighbours.degraded): rises at once, decays over HOLD_DECAY_S.  A loop that
            # ran late once on a starved machine is likely late again, and its next
            # late step is not known in advance: the vehicle stays slower for a while.
            # Within a millisecond of the interval it is the interval (the law rounds
            # the hold up to 5 ms: a trace above the period would cost 10 % of speed).
            self._hold_s = gap if gap > self._hold_s or self._hold_s - gap < 0.001 else \
                self._hold_s + (1.0 - math.exp(-gap / self.HOLD_DECAY_S)) * (gap - self._hold_s)
        self._last_send_mono = now_mono
        due = self._due_mono + self._period
        self._due_mono = due if due > now_mono - self._period else now_mono + self._period
        flight = self._flight
        if sample is None:
            self._stepped_mono = now_mono  # a step, with nothing to send
            return None
        valid = math.isfinite(sum(sample.p_xy) + sum(sample.v_xy) + sample.altitude_m + sample.climb_m_s)
        # its age counts from when it likely reached the host, not from when MAVSDK's
        # backlog handed it over (Telemetry.queued_s; 0 unless the process is starved)
        arrived = sample.received_mono - sample.queued_s
        fresh = valid and now_mono - arrived <= self.config.own_timeout_s
        p = np.asarray(sample.p_xy)
        v = np.asarray(sample.v_xy)
        gain_l = (flight.params if flight else DEFAULTS).gain_l  # no plan yet: the defaults' vehicle model
        xi = p + v / gain_l
        if flight is not None and valid:
            self._track_progress(p, flight)
        # ready (climbing in offboard before the go): the law holds station at the lift-off
        # point (no migration, no leader; neighbours, walls and margins as in flight)
        wants_law = fresh and self.phase in ("ready", "flying") and flight is not None
        # Under the vehicle model xi' = v_c exactly.  The sample left the vehicle half a
        # round trip before it arrived, and the command computed now acts half a round
        # trip from now: the law's xi is the vehicle's when this command takes effect,
        # the sample's carried forward on every command in effect in between -- those
        # sent from one round trip before the sample arrived until now (a Smith
        # predictor; with a local link it is the sample carried over its age in this
        # process, which grows when the process is loaded).  Published: xi now, i.e.
        # without the last half round trip.
        rtt = self.rtt_s
        xi_now = xi + self._carried(arrived - rtt, now_mono)
        xi_pub = xi + self._carried(arrived - rtt, now_mono - 0.5 * rtt) if rtt > 0 else xi_now
        hold_xy = None
        if self.phase == "ready":  # no sample at offboard entry: hold where it is now
            hold_xy = self._hold_xy if self._hold_xy is not None else p
        return PendingStep(self, sample, flight, xi_now, v, p, fresh, wants_law, max(self._hold_s, self._period),
                           xi_pub=xi_pub, hold_xy=hold_xy)

    def _carried(self, since: float, until: float) -> np.ndarray:
        """How far the commands in effect between ``since`` and ``until`` [monotonic s]
        move ``xi`` [m; plane]: each sent command holds until the next."""
        out = np.zeros(2)
        if until <= since:
            return out
        log_ = self._sent_log
        end = until
        for t, vx, vy in reversed(log_):
            start = max(t, since)
            if end > start:
                out[0] += vx * (end - start)
                out[1] += vy * (end - start)
            end = min(end, t)
            if t <= since:
                break
        return out

    def note_round_trip(self, rtt_s: float) -> None:
        """One measured round trip of the vehicle link [s] (an acknowledged command)."""
        if math.isfinite(rtt_s) and rtt_s >= 0.0:
            self._rtt_samples.append(min(rtt_s, self.config.max_rtt_s))
            # the lower quartile: a command whose packet was lost is acknowledged only
            # after MAVSDK's retransmission (half a second later); at 20 % loss each way
            # over a third of the samples are such, a median would often be one of them
            self.rtt_s = float(np.quantile(self._rtt_samples, 0.25, method="lower"))
            if rtt_s < RETRANSMIT_S:
                self._rtt_spread.append(rtt_s)
                if len(self._rtt_spread) >= 8:
                    # the interquartile range of the round trips is 1.35 sigma of a normal
                    # spread; each way carries half the variance: 2 sigma one way is
                    # sqrt(2) sigma of the round trip
                    q1, q3 = np.quantile(self._rtt_spread, (0.25, 0.75))
                    self.jitter_s = float(math.sqrt(2.0) * (q3 - q1) / 1.349)

    async def _measure_round_trip(self) -> None:
        """Every ``rtt_period_s``: time an acknowledged command (the telemetry rate
        request, which changes nothing), as PX4 acknowledges it.  The median of the last
        few ignores those inflated by a lost packet's retransmission."""
        cfg = self.config
        # a phase of its own: the probes of a process's agents, started together, would
        # otherwise reach the vehicles in bursts
        await asyncio.sleep(random.uniform(0.0, cfg.rtt_fast_period_s))
        while True:
            # faster on the ground and climbing: the link's spread is known by the go
            fast = self.phase != "flying" and len(self._rtt_spread) < RTT_SPREAD_SAMPLES
            await asyncio.sleep(min(cfg.rtt_period_s, cfg.rtt_fast_period_s) if fast else cfg.rtt_period_s)
            rtt = await self.link.request_telemetry_rate(self.config.rate_hz)
            if rtt is not None:
                self.note_round_trip(rtt)

    def finish_step(self, pending: PendingStep, v_cmd: np.ndarray | None) -> None:
        """Second half: send the setpoint (in offboard) and publish the own state."""
        self.send_setpoint(pending, v_cmd)
        self.publish_state(pending)

    def send_setpoint(self, pending: PendingStep, v_cmd: np.ndarray | None) -> None:
        """Hand the step's setpoint to the link (in offboard; zero unless flying).

        A faulty step (see :meth:`_step_fault`) sends zero velocity and zero climb.
        After a replan that left this vehicle's disc outside the new tube, the law's
        command gives way to :meth:`_rejoin_command` until it is back inside.
        """
        if self._rejoin is not None and v_cmd is not None and self.phase == "flying" and pending.flight is not None:
            v_cmd = self._rejoin_command(pending, v_cmd)
        sample, flight = pending.sample, pending.flight
        sent = np.zeros(2)  # not in offboard: the autopilot holds or lands (no horizontal command)
        now = self.clock.monotonic()
        if self.phase in ("ready", "flying") and flight is not None:
            fault = self._step_fault(pending, v_cmd)
            climb = 0.0
            if fault is None:
                if v_cmd is None:
                    v_cmd = np.zeros(2)
                climb = self._climb(sample, flight)
                if not math.isfinite(climb):
                    fault = "non-finite climb command"
            if fault is not None:
                v_cmd, climb = np.zeros(2), 0.0
            elif self._zenoh_down is not None and self.phase == "flying":
                v_cmd = np.zeros(2)  # deaf or mute: brake and hover (not a fault: no hold) until heard again
            self._note_fault(fault, now)
            self.link.send_velocity((float(v_cmd[0]), float(v_cmd[1])), climb)
            sent = np.asarray(v_cmd, dtype=float)
            # telemetry sample handed over by MAVSDK -> its setpoint handed back to MAVSDK
            self.stats.add(self.clock.monotonic() - sample.received_mono)
        elif self._fault is not None:
            self._fault = None  # out of offboard: nothing to fail safe
        self._sent = sent
        if self._sent_log and self._sent_log[-1][1:] == (float(sent[0]), float(sent[1])):
            pass  # the same command again: the entry in effect goes on
        else:
            self._sent_log.append((now, float(sent[0]), float(sent[1])))
        self._stepped_mono = now

    def _step_fault(self, pending: PendingStep, v_cmd: np.ndarray | None) -> str | None:
        """Why this step must not fly (None: it may)."""
        if not pending.fresh:
            s = pending.sample
            if not math.isfinite(sum(s.p_xy) + sum(s.v_xy) + s.altitude_m + s.climb_m_s):
                return "own telemetry not finite"
            return f"own telemetry older than own_timeout_s ({self.config.own_timeout_s:g} s)"
        if v_cmd is None:
            return f"control law raised: {self._law_error}" if pending.wants_law and self.phase == "flying" else None
        if not (math.isfinite(float(v_cmd[0])) and math.isfinite(float(v_cmd[1]))):
            return "control law returned a non-finite command"
        flight = pending.flight
        if flight is not None and math.hypot(float(v_cmd[0]), float(v_cmd[1])) > flight.params.v_max * (1 + 1e-6) + 1e-9:
            # the law saturates at v_max: anything faster is a bug or bad input, never flown
            return f"control law returned a command above v_max ({flight.params.v_max:g} m/s)"
        return None

    def law_failed(self, err: BaseException) -> None:
        """Control thread: the law raised for this agent (this step then sends zero).

        The traceback is logged at the first failure of a run of failures only.
        """
        self._law_error = f"{type(err).__name__}: {err}"
        if self._fault is None:
            log.error("agent %d: control law raised", self.sysid, exc_info=err)
        else:
            log.debug("agent %d: control law raised again: %s", self.sysid, self._law_error)

    @property
    def law_failing(self) -> bool:
        """The law raised for this agent in its latest step (the runner runs it alone)."""
        fault = self._fault
        return fault is not None and fault.reason.startswith("control law raised")

    def _note_fault(self, reason: str | None, now: float) -> None:
        fault = self._fault
        if reason is None:
            if fault is not None:
                self._log_episode("fault-end", logging.INFO, "agent %d: stepping well again after %.2f s (%s)",
                                  self.sysid, now - fault.since, fault.reason)
                self._fault = None
        elif fault is None:
            self._fault = Fault(reason, now)
            self.fault_episodes += 1
            self._log_episode(reason.split(":")[0].split("(")[0], logging.WARNING,
                              "agent %d: %s: zero velocity; hold if it lasts %g s",
                              self.sysid, reason, self.config.fault_hold_after_s)

    def _log_episode(self, kind: str, level: int, msg: str, *args: object) -> None:
        """Log the first episode of each kind at ``level``, later ones at debug (an
        overloaded machine has many short ones; counted in ``stall_episodes`` and
        ``fault_episodes``)."""
        if kind in self._logged_kinds:
            level = logging.DEBUG
        else:
            self._logged_kinds.add(kind)
            if level > logging.INFO:
                msg += " (later episodes of this kind: debug only)"
        log.log(level, msg, *args)

    def publish_state(self, pending: PendingStep) -> None:
        """Publish the step's own state, with the command just sent."""
        if pending.valid:
            xi = pending.xi if pending.xi_pub is None else pending.xi_pub
            self._publish_state(xi, pending.v, pending.p, self._along, self._sent)

    def _track_progress(self, p: np.ndarray, flight: Flight) -> None:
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

    def _climb(self, sample: Telemetry, flight: Flight) -> float:
        err = flight.plan.altitude_m - sample.altitude_m
        c = self.config
        return max(-c.climb_max_m_s, min(c.climb_max_m_s, c.climb_gain * err))

    def leaders_now(self, flight: Flight, lost: frozenset[int]) -> list[int]:
        """This agent's leaders when ``lost`` are lost (the hierarchy rebuilt without them)."""
        lost = lost - {self.sysid}
        if lost != self._lost or self._hierarchy is None:
            self._rebuild_hierarchy(flight, lost)
        assert self._hierarchy is not None
        return [le for le in self._hierarchy.leaders.get(self.sysid, ()) if le not in lost]

    def _rebuild_hierarchy(self, flight: Flight, lost: frozenset[int]) -> None:
        h = self._plans.without(flight, lost)
        newly = sorted(lost - self._lost)
        if newly and self.phase in ("ready", "flying"):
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
        flight = self._flight
        return AgentState.flags_with_plan(f, flight.plan.version if flight is not None else None)

    def _publish_state(
        self, xi: np.ndarray, v: np.ndarray, p: np.ndarray, along: float, v_cmd: np.ndarray
    ) -> None:
        self._published_mono = self.clock.monotonic()
        state = AgentState(
            self.sysid, self.clock.wall(),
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
        self._loop = asyncio.get_running_loop()
        self.link.on_telemetry(self.on_telemetry)
        rtt = await self.link.request_telemetry_rate(self.config.rate_hz)
        if rtt is not None:
            self.note_round_trip(rtt)
        watchdog_task = asyncio.create_task(self._watchdog()) if watchdog else None
        rtt_task = asyncio.create_task(self._measure_round_trip()) if self.config.rtt_period_s > 0 else None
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
                self.command = cmd.command
                self._task = asyncio.create_task(self._do(cmd.command))
        finally:
            if watchdog_task is not None:
                watchdog_task.cancel()
            if rtt_task is not None:
                rtt_task.cancel()
            if self._task is not None:
                self._task.cancel()

    async def _do(self, command: str) -> None:
        try:
            if command == "start":
                await self._retrying("start", self._start)
            elif command == "hold":
                await self._retrying("hold", self._hold)
            elif command == "land":
                await self._retrying("land", self._land)
            elif command == "abort":
                await self._retrying("hold", self._hold)
                await asyncio.sleep(1.0)
                await self._retrying("land", self._land)
        except asyncio.CancelledError:
            raise
        except Exception as err:  # LinkError, MAVSDK errors: reported, the agent stays up
            self.error = f"{command}: {err}"
            log.error("agent %d: %s failed: %s", self.sysid, command, err)
            if command == "start" and self.phase == "starting":
                self.phase = "failed"

    async def _retrying(self, what: str, step: Callable[[], Awaitable[None]]) -> None:
        """Run a lifecycle step until it succeeds, ``lifecycle_attempts`` times at most.

        On a lossy link MAVSDK's own retransmissions of a COMMAND_LONG can all be lost
        (at 20 % loss each way, about one action in twenty times out): a vehicle that
        never took off stalls the swarm, one whose land timed out stays in the air.
        Every step skips what is already done (armed, in the air, in offboard), so
        running it again is safe; a newer command cancels the retries.
        """
        attempts = self.config.lifecycle_attempts
        for attempt in range(1, attempts + 1):
            try:
                await step()
                return
            except asyncio.CancelledError:
                raise
            except Exception as err:
                if attempt == attempts:
                    raise
                log.warning("agent %d: %s failed (%s); trying again (%d of %d)", self.sysid, what, err,
                            attempt + 1, attempts)
                await asyncio.sleep(self.config.lifecycle_retry_s)

    async def _start(self) -> None:
        while self._flight is None:
            await asyncio.sleep(0.1)
        flight = self._flight
        link = self.link
        self.phase = "starting"

        def prime() -> None:
            sample = self._last_sample
            climb = self._climb(sample, flight) if sample else 0.0
            link.send_velocity((0.0, 0.0), climb)

        # "ready": in offboard, climbing and holding station where it entered offboard
        # (the law with the hold as its task: a zero velocity setpoint would drift with
        # every gust, and the pack stands at the start spacing) until everyone heard is in
        # offboard too.  With the default take-off the vehicle enters offboard on the
        # ground, disarmed, and the arming lifts it (PX4 takes off on a climb setpoint in
        # offboard, as in its ROS 2 offboard example): the autopilot's take-off holds
        # position without knowing the neighbours (measured on the sine tube's 0.8 m grid
        # in 2 m/s wind + 0.5 m/s gusts over an 80 +/- 40 ms link: 2 conflicts, 0.493 m,
        # in that hold; zero velocity in ready instead of the station: 0.056 m).
        await self._ensure_loss_failsafe()
        if not link.in_air():
            await link.wait_armable()  # the frame known: samples are in the plane
            self._hold_xy = self._station(standing=True)
            if self.config.takeoff == "autopilot":
                await link.arm()
                await link.take_off(flight.plan.altitude_m)
        else:
            self._hold_xy = self._station(standing=False)  # a resumed flight: where it is
        await link.start_offboard(prime, rate_hz=self.config.rate_hz)
        self._fault = None
        self._stalled_since = None
        self._left_offboard_since = None
        self._stepped_mono = self.clock.monotonic()
        self.phase = "ready"
        self._ready_since = self.clock.monotonic()
        log.info("agent %d: offboard", self.sysid)
        await link.arm()  # armed already: nothing; in offboard on the ground: the climb setpoint lifts it
        while not self.may_go():
            await asyncio.sleep(self._period)
        self.flying_since = self.clock.monotonic()
        self.phase = "flying"
        log.info("agent %d: flying (own link: round trip %.0f ms, one-way spread %.0f ms)", self.sysid,
                 1e3 * self.rtt_s, 1e3 * self.jitter_s)

    async def _ensure_loss_failsafe(self) -> None:
        """The vehicle's offboard-loss failsafe COM_OF_LOSS_T set to ``coast_s`` and read
        back, once, before it flies: every agent takes a vehicle whose agent fell silent
        to fly its last setpoint that long and then hold (``neighbours.coast_points``).

        PX4's default is 1 s.  A vehicle whose agent froze flies blind for that long, at
        up to v_max: offline (``planner/swarm/frozen.py``, 40 seeded freezes in the sine
        tube, seed 7) a pair came closer than 2 r_p in 4 runs with the defaults (down to
        0.29 m); at 0.5 s in none (0.71 m).  Shorter is not better on a starved machine:
        a stream that pauses that long holds the vehicle (at 0.3 s, 100 vehicles on the
        2-core loopback had 90 fault episodes against 0-10).
        A vehicle that keeps a longer value is not flown (the start fails, saying so).
        """
        if self._loss_failsafe_s is not None:
            return
        want = self.config.coast_s
        got = await self.link.set_offboard_loss_timeout(want)
        if not (math.isfinite(got) and got <= want + 1e-3):
            raise LinkError(f"vehicle {self.sysid}: not flown: its offboard-loss failsafe COM_OF_LOSS_T reads "
                            f"{got:g} s after setting {want:g} s, and every agent takes a silent vehicle to fly "
                            f"on for at most {want:g} s")
        self._loss_failsafe_s = got
        log.info("agent %d: vehicle's offboard-loss failsafe COM_OF_LOSS_T = %g s", self.sysid, got)

    STATION_TAU_S = 0.5  # the position average a station is taken from [s]
    STATION_RESET_M = 0.3  # a sample this far from the average restarts it (the vehicle moved) [m]

    def _average_position(self, sample: Telemetry, gap: float) -> None:
        """The own position averaged over the last ``STATION_TAU_S`` (MAVSDK thread)."""
        p = sample.p_xy
        avg = self._avg_xy
        if avg is None or not 0.0 < gap < 1.0 or math.hypot(p[0] - avg[0], p[1] - avg[1]) > self.STATION_RESET_M:
            self._avg_xy = (float(p[0]), float(p[1]))
            return
        a = 1.0 - math.exp(-gap / self.STATION_TAU_S)
        self._avg_xy = (avg[0] + a * (p[0] - avg[0]), avg[1] + a * (p[1] - avg[1]))

    def _station(self, *, standing: bool) -> np.ndarray | None:
        """The station to hold until the go [m; plane] (None before the first sample):
        standing on the ground, the position averaged over ``STATION_TAU_S`` (one noisy
        sample would put the station up to 2 sigma off: under RTK noise a pair of
        Table 2's 0.55 m pack held stations 0.05 m closer, a conflict at 0.499 m); in the
        air (a resumed flight), where it is now."""
        sample = self._last_sample
        if sample is None:
            return None
        if standing and self._avg_xy is not None:
            return np.array(self._avg_xy, dtype=float)
        return np.array(sample.p_xy, dtype=float)

    def may_go(self) -> bool:
        """In ``ready``: at the mission altitude and every live agent's vehicle heard in
        offboard (or finished), or ``go_timeout_s`` after entering offboard."""
        flight = self._flight
        sample = self._last_sample
        if flight is None or sample is None:
            return False
        if abs(flight.plan.altitude_m - sample.altitude_m) > self.config.altitude_tolerance_m:
            return False
        if self.clock.monotonic() - (self._ready_since or 0.0) > self.config.go_timeout_s:
            return True
        # Wait for every vehicle whose agent is alive: it must be heard (fresh) in
        # offboard or already beyond (finished: a resumed flight).  A vehicle without an
        # agent does not hold the swarm back; it is an obstacle where last seen.
        ids = flight.others
        heard = self.heard
        alive = heard.alive[ids]
        fresh = heard.fresh(ids, self.clock.wall(), self.config.stale_after_s)
        ready = fresh & (heard.offboard[ids] | heard.finished[ids])
        far = heard.far(ids, flight.starts[flight.ids != self.sysid], self.clock.wall(), self.config.stale_after_s,
                        strict=True) if isinstance(heard, Heard) else None
        if far is not None:  # a partitioned key space: those within reach (gcs/agent/interest.py)
            alive = alive & ~far
        return bool(np.all(ready[alive]))

    async def _hold(self) -> None:
        self._resumable = False
        self.phase = "holding"
        self.flying_since = None
        await self.link.hold()

    async def _land(self) -> None:
        self._resumable = False
        self.phase = "landing"
        self.flying_since = None
        await self.link.land()
        if await self.link.wait_landed():
            self.phase = "landed"
        else:
            raise LinkError(f"vehicle {self.sysid} still in the air 30 s after land")

    async def _watchdog(self) -> None:
        while True:
            await asyncio.sleep(self._period / 2)
            self.watchdog_tick()

    def set_zenoh_down(self, reason: str | None) -> None:
        """The runner's word on this agent's Zenoh link: ``reason`` (e.g. "no router") while
        it cannot hear the others or they cannot hear it, None once it can again.

        Meanwhile a flying agent commands zero velocity: the others now know it only by
        the model of a vehicle whose agent fell silent (it flies on its last command,
        then brakes) and it knows them only by that model too, but they are all alive and
        steering -- a router restart makes every agent deaf at once, and braking is the
        one move that keeps every such guess conservative.  It is not a fault: it does
        not escalate to a hold, and flying resumes as soon as the link is back.
        """
        now = self.clock.monotonic()
        if reason is not None and self._zenoh_down is None:
            self._zenoh_down = (reason, now)
            self.zenoh_down_episodes += 1
            self._log_episode("zenoh-down", logging.WARNING, "agent %d: %s: braking until the others are heard again",
                              self.sysid, reason)
        elif reason is None and self._zenoh_down is not None:
            self._log_episode("zenoh-up", logging.INFO, "agent %d: Zenoh back after %.1f s (%s): flying on",
                              self.sysid, now - self._zenoh_down[1], self._zenoh_down[0])
            self._zenoh_down = None

    def watchdog_tick(self) -> None:
        """Call every half period: the fail-safe (:meth:`supervise`); keeps the stream
        steady when telemetry is late (and zero without fresh telemetry); publishes
        presence when there is no flight."""
        self.supervise()
        since = self.clock.monotonic() - self._last_send_mono
        if self.phase not in ("ready", "flying"):
            if since >= self._period and self._last_sample is not None:
                self.request_step()
        elif since >= 1.5 * self._period:
            self.request_step()


    # ------------------------------------------------------------------ fail-safe
    def supervise(self) -> None:
        """The fail-safe, run by the watchdog (not by the control thread).

        In offboard: a control thread that completed no step for ``stall_periods``
        control periods gets zero velocity sent in its place, on every tick while it
        lasts (MAVSDK would otherwise re-send the last law command for ever), and the
        own state published in its place; a fault -- that stall, or a faulty step the
        control thread reported (the law raised, stale or non-finite inputs or command)
        -- lasting longer than ``fault_hold_after_s`` holds the vehicle
        (:meth:`_fail_safe_hold`).  Out of offboard a stalled control thread still gets
        the own state published (holding, landed: the others must know).
        """
        now = self.clock.monotonic()
        period = self._period
        stalled = now - self._stepped_mono > self.config.stall_periods * period
        offboard = self.phase in ("ready", "flying")
        frozen_s = now - self._supervised_mono
        self._supervised_mono = now
        if frozen_s > self.config.fault_hold_after_s:
            # the supervisor itself did not run: the whole process was stopped (SIGSTOP,
            # a paused machine), not just its control thread.  Look at the vehicle
            # first (its own failsafe has likely taken it) and give the control thread
            # a fair chance to step again before calling it stalled.
            self._resumed_mono = now
            self._mode_checked = -math.inf
            if offboard and self._last_sample is not None:
                self._log_episode("frozen", logging.WARNING, "agent %d: this process did not run for %.2f s "
                                  "(stopped?)", self.sysid, frozen_s)
        if not stalled:
            if self._stalled_since is not None:
                if offboard:
                    self._log_episode("stall-end", logging.INFO, "agent %d: the control thread steps again after "
                                      "%.2f s", self.sysid, now - self._stalled_since)
                self._stalled_since = None
        else:
            if self._stalled_since is None:
                self._stalled_since = now
                if offboard:
                    self.stall_episodes += 1
                    self._log_episode("stall", logging.WARNING, "agent %d: no control step for %.2f s (control "
                                      "thread stalled): zero velocity; hold if no step comes for %g s more",
                                      self.sysid, now - self._stepped_mono, self.config.fault_hold_after_s)
            if offboard:
                self._send_zero()
            if now - self._published_mono >= period:
                self._publish_latest()
        if not offboard:
            if self.phase == "holding" and self._resumable:
                self._maybe_resume(now)
            return
        if now - self._mode_checked >= self.MODE_CHECK_S:
            self._mode_checked = now
            self._check_vehicle_mode(now)
            if self.phase not in ("ready", "flying"):
                return
        fault = self._fault
        if stalled:
            # from the last completed step: a loop that is late but still steps (an
            # overloaded machine) gets zero between its steps, and is not held
            reason = f"control thread stalled (no step for {now - self._stepped_mono:.2f} s)"
            since = max(self._stepped_mono + self.config.stall_periods * period, self._resumed_mono)
        elif fault is not None:
            reason, since = fault.reason, fault.since
        else:
            return
        if now - since > self.config.fault_hold_after_s:
            self._fail_safe_hold(reason, now - since)

    MODE_CHECK_S = 0.5  # how often the supervisor looks at the vehicle's flight mode [s]

    def _check_vehicle_mode(self, now: float) -> None:
        """The vehicle out of offboard for over a second while the agent flies it (its
        own failsafe fired while this process was stopped, or a pilot took over): the
        agent says so (phase ``holding``, ``error``) rather than claim to fly it."""
        try:
            mode = self.link.flight_mode()
        except Exception:  # no telemetry plugin (closing): nothing to compare
            return
        if mode == "OFFBOARD":
            self._left_offboard_since = None
            return
        if self._left_offboard_since is None:
            self._left_offboard_since = now
            return
        if now - self._left_offboard_since < 2 * self.MODE_CHECK_S:
            return
        self.phase = "holding"
        self.flying_since = None
        self._resumable = mode in RESUMABLE_MODES
        self._resume_ok_since = None
        self.error = f"the vehicle left offboard by itself (mode {mode})"
        log.error("agent %d: the vehicle left offboard by itself (mode %s): not flying it any more", self.sysid, mode)
        self._publish_latest()
        self._cancel_lifecycle()

    def _maybe_resume(self, now: float) -> None:
        """Fly on after a hold that came from the link, not from a bug or a person.

        Resumable: the agent's fail-safe hold for stale own telemetry (a link blackout)
        or for a stalled control thread that steps again (the whole process paused on a
        loaded machine), or the vehicle itself leaving offboard to ``HOLD`` (its offboard-loss failsafe)
        or ``TAKEOFF`` (a take-off command duplicated by a lossy link).  Not resumable:
        the law raising, a control thread that stays stalled, the operator's hold or land, and a
        vehicle switched to a pilot's mode.  Once the swarm command is still ``start``
        and the own telemetry has been fresh for ``resume_after_s``, the agent starts
        again (arm, take-off and offboard are skipped where done), at most
        ``resume_limit`` times per flight; the others meanwhile treat it as an obstacle
        standing still, and it rejoins as any vehicle that comes into offboard.
        """
        sample = self._last_sample
        fresh = sample is not None and now - (sample.received_mono - sample.queued_s) <= self.config.own_timeout_s
        stepping = now - self._stepped_mono <= self.config.stall_periods * self._period  # the control thread is back
        if (self.command != "start" or self.resumes >= self.config.resume_limit or self.finished or not fresh
                or not stepping):
            self._resume_ok_since = None
            return
        if self._resume_ok_since is None:
            self._resume_ok_since = now
            return
        if now - self._resume_ok_since < self.config.resume_after_s or self._loop is None:
            return
        self.resumes += 1
        self._resumable = False
        log.warning("agent %d: resuming the flight after a hold from the link (%s); %d of %d", self.sysid,
                    self.error, self.resumes, self.config.resume_limit)
        self._cancel_lifecycle()
        self._task = self._loop.create_task(self._do("start"))

    def _cancel_lifecycle(self) -> None:
        """Cancel the running command (e.g. a start waiting to go: it must not set
        "flying" again after the fail-safe took the vehicle)."""
        task = self._task
        if task is not None and not task.done():  # the watchdog runs this, never the task itself
            task.cancel()

    def _send_zero(self) -> None:
        try:
            self.link.send_velocity((0.0, 0.0), 0.0)
        except Exception:  # a closed link at shutdown; the vehicle's own failsafe then
            log.debug("agent %d: zero setpoint not sent", self.sysid, exc_info=True)

    def _publish_latest(self) -> None:
        """The own state from the latest sample, commanding zero (the control thread is stalled)."""
        sample = self._last_sample
        if sample is None:
            return
        p, v = np.asarray(sample.p_xy), np.asarray(sample.v_xy)
        flight = self._flight
        xi = p + v / (flight.params if flight else DEFAULTS).gain_l
        if np.all(np.isfinite(xi)):
            self._publish_state(xi, v, p, self._along, np.zeros(2))

    def _fail_safe_hold(self, reason: str, lasted_s: float) -> None:
        """Hold the vehicle: phase ``holding`` now (the control thread sends nothing
        more), zero velocity and the state published at once, then ``Action.hold``
        (leave offboard) on the loop, as the agent's lifecycle task (a new swarm command
        replaces it)."""
        self.phase = "holding"
        self.flying_since = None
        # a link that dropped out, or the whole process paused (a loaded machine): not a bug
        self._resumable = reason.startswith(("own telemetry", "control thread stalled"))
        self._resume_ok_since = None
        self.error = f"fail-safe hold: {reason}"
        log.error("agent %d: FAIL-SAFE HOLD: %s for %.2f s (> fault_hold_after_s %g s); zero velocity sent, "
                  "leaving offboard to hold", self.sysid, reason, lasted_s, self.config.fault_hold_after_s)
        self._send_zero()
        self._publish_latest()
        loop = self._loop
        if loop is None:  # not running (a bare test): nobody to command the hold
            return
        self._cancel_lifecycle()
        self._task = loop.create_task(self._fail_safe_hold_command())

    async def _fail_safe_hold_command(self) -> None:
        try:
            await self.link.hold()
            log.info("agent %d: holding (fail-safe)", self.sysid)
        except asyncio.CancelledError:
            raise
        except Exception as err:  # the vehicle keeps receiving the zero setpoint re-sent by MAVSDK
            self.error = f"{self.error}; hold command failed: {err}"
            log.error("agent %d: fail-safe hold command failed: %s (zero velocity stays set)", self.sysid, err)


# ---------------------------------------------------------------------- the law, batched
@dataclass(frozen=True, slots=True)
class PendingStep:
    """One agent's step between :meth:`Agent.begin_step` and :meth:`Agent.finish_step`."""

    agent: Agent
    sample: Telemetry
    flight: Flight | None
    xi: np.ndarray  # own filtered position [m; plane]
    v: np.ndarray  # own velocity [m/s; plane]
    p: np.ndarray  # own position [m; plane]
    fresh: bool  # own telemetry recent enough (and finite) to fly on
    wants_law: bool  # flying on fresh telemetry: the law is due
    hold_s: float = 0.05  # how long this command will be held (the measured step interval) [s]
    xi_pub: np.ndarray | None = None  # own filtered position now, for the published state [m; plane]
    hold_xy: np.ndarray | None = None  # ready: the station held until the go [m; plane]; None: flying

    @property
    def valid(self) -> bool:
        """The own state is finite (publishable)."""
        return math.isfinite(float(self.xi[0]) + float(self.xi[1]) + float(self.v[0]) + float(self.v[1]))


@dataclass(frozen=True, slots=True)
class Fault:
    """Why the agent's own steps must not fly, and since when (monotonic [s])."""

    reason: str
    since: float


def _hold_rows(steps: list[PendingStep]) -> np.ndarray | None:
    """The stations held by the ready agents of a batch, NaN rows for those flying; None
    when all fly."""
    if all(st.hold_xy is None for st in steps):
        return None
    out = np.full((len(steps), 2), np.nan)
    for r, st in enumerate(steps):
        if st.hold_xy is not None:
            out[r] = st.hold_xy
    return out


def step_commands(steps: list[PendingStep]) -> list[np.ndarray]:
    """Every step's velocity command [m/s; plane], each agent from its own view alone.

    What an agent knows of the others is the :class:`Heard` table of its process, the
    same for all of them, so the table is turned into obstacle points once per batch
    (:func:`columba.planner.swarm.neighbours.heard_view`) and every agent's law runs in one call
    (:func:`columba.planner.swarm.control.local_commands`): agent ``i`` skips the points that are its
    own reports and follows only its own leaders, so its command is exactly what it
    would compute alone (``tests/gcs/agent/test_agent_law.py``).  Agents on different plan
    versions (a plan update arriving mid-batch) are computed in separate calls.
    """
    from columba.planner.swarm.control import local_commands

    out: list[np.ndarray] = [np.zeros(2)] * len(steps)
    groups: dict[tuple[int, int, AgentConfig, tuple[str, int]], list[int]] = {}
    for k, st in enumerate(steps):
        a = st.agent
        if st.flight is None:
            raise ValueError(f"agent {a.sysid}: no plan to run the law on")
        groups.setdefault((id(a.heard), id(a.clock), a.config, st.flight.key), []).append(k)
    for rows in groups.values():
        first = steps[rows[0]]
        agent, flight = first.agent, first.flight
        assert flight is not None
        cfg = agent.config
        heard = agent.heard
        now = agent.clock.wall()
        far = heard.far(flight.ids, flight.starts, now, cfg.stale_after_s) if isinstance(heard, Heard) else None
        view = heard_view(heard, flight.ids, flight.starts, now,
                          stale_after_s=cfg.stale_after_s, coast_s=cfg.coast_s, gain_l=flight.params.gain_l, far=far)
        params = degraded(flight.params, max(steps[k].hold_s for k in rows), view.max_fresh_age_s,
                          max(steps[k].agent.rtt_s for k in rows), max(steps[k].agent.jitter_s for k in rows))
        owner: list[int] = []
        lead_rows: list[int] = []
        for r, k in enumerate(rows):
            a = steps[k].agent
            leaders = a.leaders_now(flight, view.lost)
            if far is not None:  # a leader not heard yet (just promoted) is not followed until it is
                heard.interest.follow(a.sysid, leaders)
                leaders = [le for le in leaders if not far[flight.row[le]]]
            for le in leaders:
                owner.append(r)
                lead_rows.append(flight.row[le])
        lead_ids = flight.ids[lead_rows] if lead_rows else np.zeros(0, dtype=np.intp)
        cmds = local_commands(
            np.array([steps[k].xi for k in rows]), np.array([steps[k].v for k in rows]),
            flight.tube, params,
            agent_ids=np.array([steps[k].agent.sysid for k in rows]),
            sources_xi=view.points, sources_id=view.point_ids, sources_v=view.point_v,
            leader_owner=np.array(owner, dtype=np.intp), leaders_xi=view.xi_now[lead_rows],
            leaders_v=agent.heard.v[lead_ids],
            finished=np.array([steps[k].agent.finished for k in rows]),
            stationary_xi=view.stationary,
            hold_xy=_hold_rows([steps[k] for k in rows]),
        )
        for r, k in enumerate(rows):
            out[k] = cmds[r]
    return out
