"""Several agents in one process: a packaging choice to save memory, nothing shared but I/O.

Each :class:`~columba.gcs.agent.agent.Agent` keeps its own state, its own MAVSDK link
(own UDP port, own MAVSDK connection, ``System`` and plugins), its own state publisher
and liveliness token.  What the process shares is plumbing whose cost would otherwise
grow with the number of agents:

* one Zenoh session for what the process hears: a *client* of the daemon's router by
  default (opening is retried until the router answers, so agents may start first).
  With security on (the default, :mod:`columba.gcs.security`) each agent also opens a
  session of its own, authenticated as ``agent-<sysid>``, for what only it may say (its
  state and its liveliness token); the hearing session is the first agent's.  A plan,
  swarm command or fleet report is used only if it carries the GCS's signature.  With ``listen`` endpoints it
  is a *peer* instead, which also accepts direct links from other agent processes (so
  they keep hearing each other while the daemon restarts); that mode is opt-in because
  a peer's first declarations may not reach the router; within one process agents
  hear each other through the session in either mode;
* one set of state subscriptions, decoded once into a :class:`Heard` table that every
  agent reads (the agents of one process hear exactly the same messages): the grid cells
  near its vehicles and their leaders (:mod:`columba.gcs.agent.interest`), or with
  ``state_keys = "all"`` every vehicle's state;
* one liveliness subscription, one plan subscription, one swarm-command subscription;
* one ``Mavsdk`` instance per ``links_per_hub`` links (:class:`~columba.gcs.agent.link.MavsdkHub`):
  an instance costs CPU by itself, whatever it serves;
* one thread pool for MAVSDK's blocking lifecycle calls;
* one control thread that runs every agent's step on its latest sample, the law of all
  the agents due at once in one call (:class:`ControlThread`; see
  :meth:`columba.gcs.agent.agent.Agent.request_step`);
* the parsed plan (tube, parameters, hierarchy: immutable) of each plan version;
* one clock (:class:`~columba.gcs.clock.Clock`), for the agents and their links;
* one watchdog task on the asyncio loop, which also runs every agent's fail-safe
  (:meth:`columba.gcs.agent.agent.Agent.supervise`): it does not depend on the control
  thread, so a stalled control thread still gets its vehicles zero velocity, then hold.

Fault injection (``--fault``, :class:`FaultSpec`) is a testing aid: it makes the law
raise, or the control thread block, on purpose, to show the fail-safe on real parts.

Start-up: the plan is queried (``Keys.plan_current``) and re-queried until one arrives;
the latest swarm command is queried (``Keys.swarm_command``) so a restarted agent
resumes a flight; both are then followed by subscription.

``main(settings)`` is the typed entry point used by ``columba agent run`` and the tests.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import math
import signal
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from columba.gcs.agent.agent import Agent, AgentConfig, Heard, ParsedPlans, PendingStep, step_commands
from columba.gcs.agent.interest import Interest, StatePublisher
from columba.gcs.agent.link import DEFAULT_BASE_PORT, MavsdkHub, VehicleLink, quiet_mavsdk_logs
from columba.gcs.clock import SYSTEM_CLOCK, Clock
from columba.gcs.protocol import DEFAULT_PREFIX, MAX_SYSID, FleetReport, Keys, SwarmCommand, SwarmPlan
from columba.gcs.security import INSECURE_WARNING, Credentials, SecurityError, Verifier, agent_user
from columba.gcs.zenoh_session import DEFAULT_ENDPOINT, ZenohSettings, open_session
from columba.planner.mission.ids import NETWORK_SIZE, PORT_STRIDE, split

log = logging.getLogger(__name__)


def parse_sysids(text: str) -> tuple[int, ...]:
    """``"3"``, ``"1-20"`` or ``"1-4,7,9-10"`` -> sorted unique vehicle ids (1..8128: more
    than 254 are several MAVLink networks, planner/mission/ids.py)."""
    out: set[int] = set()
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if "-" in part:
                a, b = (int(x) for x in part.split("-", 1))
                if a > b:
                    raise ValueError
                out.update(range(a, b + 1))
            else:
                out.add(int(part))
        except ValueError:
            raise ValueError(f"sysids: {part!r} is not a number or a range A-B") from None
    if not out:
        raise ValueError("sysids: no vehicle given")
    bad = [i for i in out if not 1 <= i <= MAX_SYSID]
    if bad:
        raise ValueError(f"sysids: {bad[0]} is outside 1..{MAX_SYSID}")
    return tuple(sorted(out))


FAULT_KINDS = ("law-raise", "control-stall")


@dataclass(frozen=True)
class FaultSpec:
    """A fault to inject (``--fault KIND:AFTER_S[:SYSID]``; a testing aid).

    ``after_s`` is counted from the agent entering phase ``flying``; ``sysid`` None means
    every agent of the process.  ``law-raise``: that agent's law raises from then on;
    ``control-stall``: the control thread blocks for good at that agent's next step (it
    runs every agent of the process, so all of them stall) while MAVSDK and the asyncio
    loop stay alive.
    """

    kind: str
    after_s: float
    sysid: int | None = None


def parse_fault(text: str) -> FaultSpec:
    """``"law-raise:3"`` or ``"control-stall:2.5:4"`` -> a :class:`FaultSpec`."""
    parts = str(text).split(":")
    if len(parts) not in (2, 3):
        raise ValueError(f"fault: {text!r} is not KIND:AFTER_S[:SYSID]")
    kind = parts[0].strip()
    if kind not in FAULT_KINDS:
        raise ValueError(f"fault: unknown kind {kind!r} (one of {', '.join(FAULT_KINDS)})")
    try:
        after_s = float(parts[1])
    except ValueError:
        raise ValueError(f"fault: AFTER_S {parts[1]!r} is not a number of seconds") from None
    if not (math.isfinite(after_s) and after_s >= 0):
        raise ValueError(f"fault: AFTER_S must be >= 0 s, got {parts[1]!r}")
    sysid = None
    if len(parts) == 3:
        try:
            sysid = int(parts[2])
        except ValueError:
            raise ValueError(f"fault: SYSID {parts[2]!r} is not a number") from None
        if not 1 <= sysid <= MAX_SYSID:
            raise ValueError(f"fault: SYSID {sysid} is outside 1..{MAX_SYSID}")
    return FaultSpec(kind, after_s, sysid)


class InjectedFault(RuntimeError):
    """Raised by the law of an agent under an injected ``law-raise`` fault."""


class FaultInjector:
    """Applies the :class:`FaultSpec` list in the control thread (see ``--fault``)."""

    def __init__(self, specs: tuple[FaultSpec, ...]) -> None:
        self.specs = specs
        self._announced: set[tuple[str, int]] = set()

    def _due(self, kind: str, agent: Agent) -> bool:
        since = agent.flying_since
        if since is None:
            return False
        elapsed = agent.clock.monotonic() - since
        for spec in self.specs:
            if spec.kind == kind and spec.sysid in (None, agent.sysid) and elapsed >= spec.after_s:
                if (kind, agent.sysid) not in self._announced:
                    self._announced.add((kind, agent.sysid))
                    log.warning("agent %d: injected fault %s now (%.2f s after flying)", agent.sysid, kind, elapsed)
                return True
        return False

    def check_law(self, steps: list[PendingStep]) -> None:
        for p in steps:
            if self._due("law-raise", p.agent):
                raise InjectedFault(f"injected fault law-raise (agent {p.agent.sysid})")

    def stalls(self, agents) -> bool:
        return any(self._due("control-stall", a) for a in agents)


@dataclass(frozen=True)
class RunnerSettings:
    sysids: tuple[int, ...]
    base_port: int = DEFAULT_BASE_PORT
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    listen: tuple[str, ...] = ()  # non-empty: peer mode listening here
    prefix: str = DEFAULT_PREFIX
    agent: AgentConfig = field(default_factory=AgentConfig)
    stats_path: Path | None = None  # write per-agent stats JSON here at exit (benchmarks)
    zenoh_config: Path | None = None
    # Links per MAVSDK instance.  An instance costs CPU by itself, but it delivers every
    # telemetry callback of its links on one thread, which must take the GIL for each:
    # too many links per instance and it falls behind and MAVSDK drops samples.
    links_per_hub: int = 25
    # how long a due step waits for others to join its batch [s] (see ControlThread)
    batch_window_s: float = 0.004
    # vehicles per MAVLink network and the port stride between networks (planner/mission/ids.py)
    network_size: int = NETWORK_SIZE
    network_stride: int = PORT_STRIDE
    faults: tuple[FaultSpec, ...] = ()  # injected on purpose (a testing aid; see FaultSpec)
    # Zenoh identities of these agents and the GCS's public key (columba.gcs.security);
    # None is allowed only with insecure (the lab-bench shortcut)
    credentials: Credentials | None = None
    insecure: bool = False
    # which states the process hears (gcs/agent/interest.py): "cells", those near its
    # vehicles and their leaders; "all", every vehicle's (all-to-all: benchmarks, fallback)
    state_keys: str = "cells"
    # round-trip probes (acknowledged commands) the process sends per second at most,
    # shared by its agents: each agent probes every max(its period, agents / budget)
    # seconds (125 agents at 4 probes/s each were 500 commands/s on the ground)
    probe_budget_hz: float = 100.0


class ControlThread:
    """Runs the agents' control steps, always on each agent's latest sample.

    MAVSDK's threads and the watchdog only mark an agent as due; this thread takes all
    the agents due at once, runs their law in one batch (:func:`columba.gcs.agent.agent.step_commands`)
    and sends each one's setpoint.  When it falls behind, batches grow (and cost less per
    agent) and samples that were overtaken are simply never used (no queue of stale
    samples builds up anywhere).

    ``batch_window_s``: a step waits at most this long after it became due for others
    to join its batch.  A batch's fixed cost (the heard table turned into obstacle
    points, one law call) is about ten agents' own (measured with 250 vehicles heard:
    240 us for a batch of one, 30 us per agent in a batch of 125), and the samples of
    a process's vehicles arrive spread over the control period: stepping each alone
    on an idle machine cost most of this thread's CPU.  The window adds at most that
    long to the sample-to-setpoint latency, never to the setpoint interval.
    """

    def __init__(self, faults: tuple[FaultSpec, ...] = (), *, batch_window_s: float = 0.0) -> None:
        self._due: dict[int, Agent] = {}
        self._first_due = 0.0  # when the oldest step now due became due [monotonic s]
        self._idle = False  # waiting for a first step to become due (request() wakes it)
        self._cond = threading.Condition()
        self._stop = False
        self._stopped = threading.Event()
        self._faults = FaultInjector(faults) if faults else None
        self._batch_warned = False
        self.batch_window_s = max(0.0, float(batch_window_s))
        self.batches = 0  # batches run (benchmarks: steps per batch)
        self.steps = 0
        self._thread = threading.Thread(target=self._run, name="control", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def request(self, agent: Agent) -> None:
        with self._cond:
            if not self._due:
                self._first_due = time.monotonic()
            self._due[agent.sysid] = agent
            if self._idle:  # only the first step due wakes the thread (one wake-up per batch)
                self._idle = False
                self._cond.notify()

    def stop(self) -> None:
        self._stopped.set()
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        self._thread.join(timeout=5.0)

    def _law(self, steps: list[PendingStep]) -> list:
        if self._faults is not None:
            self._faults.check_law(steps)
        return step_commands(steps)

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._due and not self._stop:
                    self._idle = True
                    self._cond.wait()
                self._idle = False
                if self._stop:
                    return
                wait_s = self._first_due + self.batch_window_s - time.monotonic()
            if wait_s > 0.0:  # let the steps that become due meanwhile join this batch
                if self._stopped.wait(wait_s):
                    return
            with self._cond:
                due, self._due = self._due, {}
            self.batches += 1
            self.steps += len(due)
            if self._faults is not None and self._faults.stalls(due.values()):
                log.warning("control: injected fault control-stall: the control thread blocks until the process stops")
                self._stopped.wait()
                return
            pending: list[PendingStep] = []
            for agent in due.values():
                try:
                    step = agent.begin_step()
                except Exception:
                    log.exception("agent %d: control step failed", agent.sysid)
                    continue
                if step is not None:
                    pending.append(step)
            # An agent whose law raised in its last step runs alone (until it steps
            # well again), so one agent's fault costs the others nothing.  A law that
            # fails gives no command: that agent's step sends zero (see send_setpoint).
            lawful = [p for p in pending if p.wants_law]
            alone = [p for p in lawful if p.agent.law_failing]
            batch = [p for p in lawful if not p.agent.law_failing]
            cmds: dict[int, object] = {}
            if batch:
                try:
                    cmds.update(zip(map(id, batch), self._law(batch)))
                except Exception:
                    # one agent's bad input must not stop the others: one at a time
                    if not self._batch_warned:
                        self._batch_warned = True
                        log.warning("control: batched law failed; stepping its agents one by one (logged once)")
                    alone = lawful
            for p in alone:
                try:
                    cmds[id(p)] = self._law([p])[0]
                except Exception as err:
                    p.agent.law_failed(err)
            # every setpoint first, then the states: publishing is off the latency path
            for p in pending:
                try:
                    p.agent.send_setpoint(p, cmds.get(id(p)))
                except Exception:
                    log.exception("agent %d: sending the setpoint failed", p.agent.sysid)
            for p in pending:
                try:
                    p.agent.publish_state(p)
                except Exception:
                    log.exception("agent %d: publishing the state failed", p.agent.sysid)


class AgentRunner:
    """Runs the agents of ``settings.sysids`` until :meth:`stop` (or a signal)."""

    def __init__(self, settings: RunnerSettings, *, clock: Clock = SYSTEM_CLOCK) -> None:
        self.settings = settings
        self.clock = clock
        self.keys = Keys(settings.prefix)
        self.heard = Heard()
        self.agents: dict[int, Agent] = {}
        self._plans: ParsedPlans | None = None
        self._stop = asyncio.Event()
        self._session = None
        self._own_sessions: dict[int, object] = {}  # sysid -> the session authenticated as that agent
        self._verifier: Verifier | None = None
        self._unsigned_warned: set[str] = set()
        self.unsigned_dropped = 0
        self._declared: list = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._control: ControlThread | None = None
        self._executor = ThreadPoolExecutor(max_workers=4, thread_name_prefix="columba")
        self.started_mono = clock.monotonic()

    def stop(self) -> None:
        self._stop.set()

    # ------------------------------------------------------------------ zenoh
    def _check_security(self) -> None:
        s = self.settings
        if s.credentials is not None:  # the GCS's signature is checked whenever its key is known
            self._verifier = Verifier(s.credentials.gcs_public_key)
        if s.insecure:
            log.warning("agents %s: %s (--insecure)%s", ",".join(map(str, s.sysids)), INSECURE_WARNING,
                        "" if self._verifier else "; plans and commands taken unsigned")
            return
        if s.credentials is None:
            raise SecurityError("agents: no credentials (give --credentials FILE, or --insecure for a lab bench)")
        if s.listen:
            raise SecurityError("agents: --listen (direct peer links) bypasses the router's access control; "
                                "it is available only with --insecure")
        for i in s.sysids:
            s.credentials.password(agent_user(i))  # SecurityError naming the missing identity

    def _signed(self, sample, what: str) -> bool:
        """Whether ``sample`` may be used: signed by the GCS (always, when insecure)."""
        if self._verifier is None or self._verifier.check_sample(sample):
            return True
        self.unsigned_dropped += 1
        key = str(sample.key_expr)
        if key not in self._unsigned_warned:
            self._unsigned_warned.add(key)
            log.warning("ignoring a %s on %s without a valid GCS signature (logged once per key; counted)", what, key)
        return False

    def _open(self, sysid: int | None = None):
        """Open a session (authenticated as ``sysid``'s agent, with credentials); a client
        retries until a router answers (or stop)."""
        s = self.settings
        zs = ZenohSettings(
            mode="peer" if s.listen else "client", listen=list(s.listen), connect=list(s.connect),
            config_file=s.zenoh_config,
        )
        if s.credentials is not None and not s.insecure:
            user = agent_user(s.sysids[0] if sysid is None else sysid)
            zs = zs.with_auth(user, s.credentials.password(user))
        warned = False
        while True:
            try:
                return open_session(zs)
            except Exception as err:  # zenoh.ZError: no router reachable yet
                if self._stop.is_set():
                    raise RuntimeError(f"no Zenoh router at {', '.join(s.connect)}: {err}") from None
                if not warned:
                    log.warning("no Zenoh router at %s yet (%s); retrying", ", ".join(s.connect), err)
                    warned = True
                time.sleep(1.0)

    def _on_plan_sample(self, sample) -> None:
        if not self._signed(sample, "plan"):
            return
        try:
            plan = SwarmPlan.model_validate_json(sample.payload.to_bytes())
        except Exception as err:
            log.warning("ignoring an invalid plan on %s: %s", sample.key_expr, err)
            return
        self._warm(plan)
        self._loop.call_soon_threadsafe(self._apply_plan, plan)

    def _warm(self, plan: SwarmPlan) -> None:
        """Zenoh's thread: parse a new plan version into the agents' shared cache and build
        its tube's projection grid here (80-100 ms for a 58 m tube on a loaded machine),
        so that the switch on the asyncio loop (the watchdog's thread) and the first step
        on the control thread find them ready: a replan in flight must not pause either."""
        plans = self._plans
        if plans is None:
            return
        try:
            tube = plans.get(plan)[0]
            tube.project(tube.centerline[:1])
        except Exception:  # an unflyable plan is reported where it is adopted
            log.debug("plan v%d not pre-parsed", plan.version, exc_info=True)

    def _on_command_sample(self, sample) -> None:
        if not self._signed(sample, "swarm command"):
            return
        try:
            cmd = SwarmCommand.model_validate_json(sample.payload.to_bytes())
        except Exception as err:
            log.warning("ignoring an invalid swarm command: %s", err)
            return
        self._loop.call_soon_threadsafe(self._apply_command, cmd)

    def _on_fleet_sample(self, sample) -> None:
        if not self._signed(sample, "fleet report"):
            return
        try:
            report = FleetReport.model_validate_json(sample.payload.to_bytes())
        except Exception as err:
            log.warning("ignoring an invalid fleet report: %s", err)
            return
        self.heard.record_fleet(report)

    def _on_liveliness(self, sample) -> None:
        import zenoh

        try:
            sysid = Keys.sysid_of(str(sample.key_expr))
        except ValueError:
            return
        self.heard.set_alive(sysid, sample.kind == zenoh.SampleKind.PUT)

    def _apply_plan(self, plan: SwarmPlan) -> None:
        self.heard.set_plan(plan)
        if self.heard.interest is not None:
            self.heard.interest.set_plan(plan, stale_after_s=self.settings.agent.stale_after_s,
                                         coast_s=self.settings.agent.coast_s)
        for agent in self.agents.values():
            agent.set_plan(plan)

    def _apply_command(self, cmd: SwarmCommand) -> None:
        for agent in self.agents.values():
            agent.submit(cmd)

    def _query(self, key: str, timeout_s: float = 2.0) -> list[bytes]:
        out = []
        for reply in self._session.get(key, timeout=timeout_s):
            if reply.ok is not None and self._signed(reply.ok, "reply"):
                out.append(reply.ok.payload.to_bytes())
        return out

    async def _fetch_initial(self) -> None:
        """Query the current plan (retrying until one exists), then the latest command."""
        loop = asyncio.get_running_loop()
        while not self._stop.is_set():
            payloads = await loop.run_in_executor(self._executor, self._query, self.keys.plan_current)
            plans = []
            for data in payloads:
                try:
                    plans.append(SwarmPlan.model_validate_json(data))
                except Exception as err:
                    log.warning("ignoring an invalid plan reply: %s", err)
            if plans:
                for plan in plans:
                    self._apply_plan(plan)
                break
            if any(a.plan is not None for a in self.agents.values()):
                break  # a publication arrived meanwhile
            await asyncio.sleep(1.0)
        payloads = await loop.run_in_executor(self._executor, self._query, self.keys.swarm_command)
        for data in payloads:
            try:
                self._apply_command(SwarmCommand.model_validate_json(data))
            except Exception as err:
                log.warning("ignoring an invalid command reply: %s", err)

    # ------------------------------------------------------------------ run
    async def run(self) -> None:
        self._loop = asyncio.get_running_loop()
        loop = self._loop
        loop.set_default_executor(self._executor)
        quiet_mavsdk_logs()
        s = self.settings
        from columba.planner.swarm.control import warm_up

        # compile or load the law now, not in the first control step of the flight
        warmed = loop.run_in_executor(self._executor, warm_up)
        self._check_security()
        self._session = await loop.run_in_executor(self._executor, self._open)
        await warmed
        session = self._session
        own = self._own_sessions
        if not s.insecure:  # each agent speaks through its own identity's session
            own[s.sysids[0]] = session
            for i in s.sysids[1:]:
                own[i] = await loop.run_in_executor(self._executor, self._open, i)
        keys = self.keys
        heard = self.heard
        sysid_of = keys.sysid_of

        def on_state(smp) -> None:
            try:
                sender = sysid_of(str(smp.key_expr))
            except ValueError:
                sender = 0
            heard.record_bytes(smp.payload.to_bytes(), sender)

        if s.state_keys == "cells":  # the cells near these vehicles, and their leaders
            interest = heard.interest = Interest(session, keys, heard, s.sysids, wall=self.clock.wall)
            self._declared.append(interest)
        else:
            interest = None
            self._declared.append(session.declare_subscriber(keys.state_any, on_state))
        self._declared.append(session.liveliness().declare_subscriber(keys.agent_alive_any, self._on_liveliness, history=True))
        self._declared.append(session.declare_subscriber(keys.plan_any, self._on_plan_sample))
        self._declared.append(session.declare_subscriber(keys.swarm_command, self._on_command_sample))
        self._declared.append(session.declare_subscriber(keys.fleet, self._on_fleet_sample))

        for spec in s.faults:
            mine = "every agent here" if spec.sysid is None else \
                f"agent {spec.sysid}" if spec.sysid in s.sysids else f"vehicle {spec.sysid}: not flown here, none"
            log.warning("fault injection (a testing aid): %s %.2f s after flying, %s", spec.kind, spec.after_s, mine)
        control = ControlThread(s.faults, batch_window_s=s.batch_window_s)
        self._control = control
        control.start()
        plans = self._plans = ParsedPlans()  # shared by the agents here (and _warm)
        # MAVSDK instances shared by up to links_per_hub links each; every link keeps its
        # own connection, System and plugins
        # (a hub tells its systems apart by MAVLink sysid: never two networks in one hub)
        per = max(1, s.links_per_hub)
        hub_of: dict[int, int] = {}
        hub, in_hub, hub_network = -1, per, -1
        for i in s.sysids:
            network = split(i, s.network_size).network
            if in_hub >= per or network != hub_network:
                hub, in_hub, hub_network = hub + 1, 0, network
            hub_of[i] = hub
            in_hub += 1
        hubs = [MavsdkHub() for _ in range(hub + 1)]
        links = {i: VehicleLink(i, base_port=s.base_port, hub=hubs[hub_of[i]], clock=self.clock,
                                network_size=s.network_size, network_stride=s.network_stride)
                 for i in s.sysids}
        agent_config = self._probe_share(s.agent, len(links))
        for i, link in links.items():
            pub = StatePublisher(own.get(i, session), keys, i, on_move=interest and interest.moved)
            self._declared.append(pub)
            self.agents[i] = Agent(i, link, heard, pub.put, agent_config, clock=self.clock, plans=plans)
            self.agents[i].stepper = control.request
        tasks: list[asyncio.Task] = []
        try:
            # Connect every link concurrently (first_autopilot waits without a thread).
            results = await asyncio.gather(
                *(link.connect(s.agent.connect_timeout_s) for link in links.values()), return_exceptions=True
            )
            for (i, link), res in zip(links.items(), results):
                if isinstance(res, BaseException):
                    log.error("agent %d: %s", i, res)
                    self.agents.pop(i)
                    link.close()
            if not self.agents:
                raise RuntimeError("no vehicle connected")
            for i, agent in self.agents.items():
                self._declared.append(own.get(i, session).liveliness().declare_token(keys.agent_alive(i)))
                tasks.append(asyncio.create_task(agent.run(watchdog=False), name=f"agent-{i}"))
            tasks.append(asyncio.create_task(self._watchdogs(), name="watchdogs"))
            log.info("agents %s up", sorted(self.agents))
            tasks.append(asyncio.create_task(self._fetch_initial()))
            await self._stop.wait()
        finally:
            self._write_stats()  # first: the rest can take a while with many vehicles
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            control.stop()
            for link in links.values():
                link.close()
            for hub in hubs:
                hub.close()
            log.info("links closed")
            for d in reversed(self._declared):
                try:
                    d.undeclare()
                except Exception:
                    pass
            for other in {id(x): x for x in [*own.values(), session]}.values():
                try:
                    other.close()
                except Exception:
                    pass
            self._executor.shutdown(wait=False, cancel_futures=True)
            log.info("agents stopped")

    def _probe_share(self, config: AgentConfig, count: int) -> AgentConfig:
        """``config`` with its round-trip probe periods stretched so that ``count`` agents
        send at most ``probe_budget_hz`` probes per second together."""
        if config.rtt_period_s <= 0 or self.settings.probe_budget_hz <= 0:
            return config
        share = count / self.settings.probe_budget_hz
        if share <= config.rtt_fast_period_s:
            return config
        log.info("%d agents: each probes its link's round trip every %.2f s (probe budget %g/s)", count, share,
                 self.settings.probe_budget_hz)
        return dataclasses.replace(config, rtt_period_s=max(config.rtt_period_s, share),
                                   rtt_fast_period_s=max(config.rtt_fast_period_s, share))

    def _zenoh_links(self) -> dict[int, str | None]:
        """Each agent's Zenoh link: why it is down (its hearing session or its own has no
        router), or None.  Only for clients of a router (a peer has no router to lose)."""
        if self.settings.listen or self._session is None:
            return {i: None for i in self.agents}

        def has_router(session) -> bool:
            try:
                return any(True for _ in session.info.routers_zid())
            except Exception:  # a closing session
                return False

        deaf = not has_router(self._session)
        out: dict[int, str | None] = {}
        for i in self.agents:
            own = self._own_sessions.get(i)
            if deaf:
                out[i] = "no Zenoh router: the others are not heard"
            elif own is not None and own is not self._session and not has_router(own):
                out[i] = "its own Zenoh session has no router: it is not heard"
            else:
                out[i] = None
        return out

    async def _watchdogs(self) -> None:
        """Every agent's watchdog from one task (a wake-up per half period, not per agent);
        every other wake-up, each agent's Zenoh link (1.6 us a session)."""
        period = 1.0 / self.settings.agent.rate_hz
        tick = 0
        while True:
            await asyncio.sleep(period / 2)
            tick += 1
            links = self._zenoh_links() if tick % 2 == 0 else None
            for agent in list(self.agents.values()):
                try:
                    if links is not None:
                        agent.set_zenoh_down(links.get(agent.sysid))
                    agent.watchdog_tick()
                except Exception:
                    log.exception("agent %d: watchdog step failed", agent.sysid)

    def _write_stats(self) -> None:
        path = self.settings.stats_path
        if path is None:
            return
        c = self._control
        data = {
            str(i): {"setpoints": a.stats.setpoints, "latency_s": a.stats.latency_s, "phase": a.phase,
                     "stall_episodes": a.stall_episodes, "fault_episodes": a.fault_episodes, "error": a.error,
                     "max_queued_s": getattr(a.link, "max_queued_s", None)}
            for i, a in self.agents.items()
        }
        Path(path).write_text(json.dumps({"elapsed_s": self.clock.monotonic() - self.started_mono, "agents": data,
                                          "dropped_states": self.heard.gate.snapshot(),
                                          "unsigned_dropped": self.unsigned_dropped,
                                          "control": {"batches": c.batches, "steps": c.steps} if c else None}))


def main(settings: RunnerSettings) -> int:
    """Run until SIGINT/SIGTERM; exit status 0 (1 if no vehicle could be connected)."""

    import faulthandler

    faulthandler.register(signal.SIGUSR1, all_threads=True)  # `kill -USR1 <pid>`: dump every thread's stack
    # A thread waiting for the GIL gets it after at most this long (default 5 ms): the
    # control thread wakes for every sample, so this bounds the sample-to-setpoint delay.
    sys.setswitchinterval(0.001)

    async def amain() -> int:
        runner = AgentRunner(settings)
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, runner.stop)
        try:
            await runner.run()
        except SecurityError as err:
            log.error("%s", err)
            return 2
        except RuntimeError as err:
            log.error("%s", err)
            return 1
        return 0

    # Not asyncio.run: its clean-up waits for every task still in a MAVSDK call that a
    # lossy link keeps retrying (land, a rate request: seconds each; measured at 20 %
    # loss: the process took 11 s to exit after "agents stopped").  Everything of ours is
    # closed by then and :func:`exit_hard` follows, so the remaining tasks are dropped.
    loop = asyncio.new_event_loop()
    try:
        return loop.run_until_complete(amain())
    finally:
        for task in asyncio.all_tasks(loop):
            task.cancel()
        loop.close()


def exit_hard(status: int) -> None:
    """Leave the process without interpreter finalisation.

    After a flight, the MAVSDK 4.1 native library aborts in its own teardown at
    interpreter exit ("free(): invalid pointer") even though every instance and plugin
    was destroyed explicitly.  Everything of ours is closed by then, so flush and go.
    """
    import logging as _logging
    import os
    import sys

    _logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)
