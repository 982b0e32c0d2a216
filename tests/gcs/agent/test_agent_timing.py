"""The agent's timing rules on an injected clock: no sleeps, no network, no vehicle.

An :class:`Agent` gets a fake link that records its setpoints, telemetry samples and
heard states from the test, and a :class:`ManualClock` that the test advances.  Each
setpoint is compared with the law (``pigeon_command``) of the view the rules prescribe:
own telemetry older than ``own_timeout_s`` gives a zero command; a neighbour that falls
silent (stale state or agent gone) is avoided at its coast points and dropped as a
leader; a loop that steps late gets the degraded (more cautious) parameters; ``ready``
waits for the live agents' vehicles to be in offboard, or ``go_timeout_s``.  The
fail-safe: a faulty step (the law raised, stale or non-finite inputs or command) sends
zero at once; a control thread that stops stepping gets zero from the watchdog after
``stall_periods``; a fault lasting longer than ``fault_hold_after_s`` holds.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable

import numpy as np
import pytest

from columba.gcs.agent.agent import Agent, AgentConfig, Heard
from columba.gcs.agent.link import Telemetry
from columba.gcs.clock import ManualClock
from columba.gcs.protocol import FLAG_FINISHED, FLAG_HOLDING, FLAG_OFFBOARD, AgentState, SwarmCommand, SwarmPlan, VehiclePlan
from columba.planner.swarm.control import DEFAULTS, ControlParams, pigeon_command
from columba.planner.swarm.neighbours import coast_points, degraded
from columba.planner.tube import Tube

CONFIG = AgentConfig()
PERIOD = 1.0 / CONFIG.rate_hz
ALTITUDE = 3.0
NONE = np.zeros((0, 2))


class FakeLink:
    """The agent's link, recording every setpoint ``(v_xy, climb)`` [m/s; plane, up]."""

    def __init__(self) -> None:
        self.setpoints: list[tuple[tuple[float, float], float]] = []
        self.holds = 0
        self.mode = "OFFBOARD"

    def on_telemetry(self, callback: Callable[[Telemetry], None] | None) -> None:
        self.callback = callback

    def set_anchor(self, anchor: tuple[float, float, float] | None) -> None: ...

    async def set_offboard_loss_timeout(self, seconds: float) -> float:
        return seconds

    async def request_telemetry_rate(self, rate_hz: float) -> float | None:
        return 0.002  # the round trip [s]

    def in_air(self) -> bool:
        return True

    def flight_mode(self) -> str:
        return self.mode

    async def wait_armable(self) -> None: ...

    async def arm(self) -> None: ...

    async def take_off(self, altitude_m: float) -> None: ...

    async def start_offboard(self, prime: Callable[[], None], *, rate_hz: float = 20.0) -> None:
        prime()

    def send_velocity(self, v_xy: tuple[float, float], climb_m_s: float = 0.0) -> None:
        self.setpoints.append((v_xy, climb_m_s))

    async def hold(self) -> None:
        self.holds += 1

    async def land(self) -> None: ...

    async def wait_landed(self) -> bool:
        return True


class Rig:
    """One agent (sysid 1) flying ``vehicles``, its link, its heard table and its clock."""

    def __init__(self, vehicles: list[VehiclePlan], *, flying: bool = True) -> None:
        self.clock = ManualClock()
        self.heard = Heard()
        self.link = FakeLink()
        self.published: list[AgentState] = []
        tube = Tube.from_samples([[0.0, 0.0], [30.0, 0.0]], [2.5, 2.5])
        self.plan = SwarmPlan(mission_id="timing", version=1, issued_at=self.clock.wall(), altitude_m=ALTITUDE,
                              tube=tube.to_dict(), controller=DEFAULTS.to_dict(), vehicles=vehicles)
        self.agent = Agent(1, self.link, self.heard, lambda b: self.published.append(AgentState.decode(b)),
                           CONFIG, clock=self.clock)
        self.agent.set_plan(self.plan)
        if flying:
            self.agent.phase = "flying"

    def telemetry(self, p, v=(1.0, 0.0), altitude_m: float = ALTITUDE) -> None:
        """A sample of the own vehicle, received now (the agent steps on it when due)."""
        self.agent.on_telemetry(Telemetry(tuple(p), tuple(v), altitude_m, 0.0, self.clock.monotonic()))

    def hear(self, sysid: int, xi, v, v_cmd, *, age_s: float = 0.0, flags: int = FLAG_OFFBOARD) -> None:
        """A state of vehicle ``sysid``, sent ``age_s`` ago; its agent alive."""
        p = np.asarray(xi) - np.asarray(v) / DEFAULTS.gain_l
        self.heard.record_state(AgentState(sysid, self.clock.wall() - age_s, tuple(xi), tuple(v), tuple(p), 0.0,
                                           flags, tuple(v_cmd)))
        self.heard.set_alive(sysid, True)

    def law(self, xi, v, *, neighbours=NONE, leaders=NONE, leaders_v=NONE, params: ControlParams | None = None):
        """The command the law gives for the own state ``(xi, v)`` and this view."""
        flight = self.agent.flight
        return pigeon_command(np.asarray(xi, dtype=float), np.asarray(v, dtype=float), flight.tube,
                              params or flight.params, neighbours_xi=np.asarray(neighbours).reshape(-1, 2),
                              leaders_xi=np.asarray(leaders).reshape(-1, 2),
                              leaders_v=np.asarray(leaders_v).reshape(-1, 2), finished=False)

    @property
    def last(self) -> np.ndarray:
        return np.array(self.link.setpoints[-1][0])


def _xi(p, v) -> np.ndarray:
    return np.asarray(p, dtype=float) + np.asarray(v, dtype=float) / DEFAULTS.gain_l


def test_without_fresh_own_telemetry_the_command_is_zero() -> None:
    """Flying on a sample up to own_timeout_s old (carried forward on the command sent
    since); past it, zero velocity and zero climb, published as such."""
    rig = Rig([VehiclePlan(sysid=1, level=0, leaders=[], start_xy=(2.0, 0.0))])
    p, v = (2.0, 0.3), (1.0, 0.0)
    rig.telemetry(p, v, altitude_m=ALTITUDE - 0.5)
    sent_at = rig.clock.monotonic()
    first = rig.last
    np.testing.assert_allclose(first, rig.law(_xi(p, v), v), atol=1e-9)
    assert np.linalg.norm(first) > 0.5 and rig.link.setpoints[-1][1] == pytest.approx(AgentConfig().climb_gain * 0.5)

    rig.clock.advance(0.08)  # no new sample: the watchdog steps on the old one, 80 ms old
    rig.agent.watchdog_tick()
    assert len(rig.link.setpoints) == 2
    held = rig.clock.monotonic() - sent_at  # 80 ms between two commands: a late loop
    carried = _xi(p, v) + first * held
    np.testing.assert_allclose(rig.last, rig.law(carried, v, params=degraded(DEFAULTS, held, 0.0)), atol=1e-9)
    assert np.linalg.norm(rig.last) > 0.5

    rig.clock.advance(0.08)  # 160 ms old: older than own_timeout_s
    rig.agent.watchdog_tick()
    assert len(rig.link.setpoints) == 3
    assert rig.link.setpoints[-1] == ((0.0, 0.0), 0.0)
    assert rig.published[-1].v_cmd == (0.0, 0.0)  # the others are told it is braking

    rig.telemetry(p, v)  # fresh again: flying again
    assert np.linalg.norm(rig.last) > 0.5


def test_a_neighbour_that_falls_silent_is_avoided_at_its_coast_points(caplog: pytest.LogCaptureFixture) -> None:
    """Vehicle 2, the agent's leader ahead of it, reports for 0.2 s and then falls
    silent.  While its last state is at most stale_after_s old it stands where that
    state, carried forward on its command, puts it (and it is followed), and once older
    than coast_s also where it would be had its agent stopped; after that it is a
    silent obstacle along its coast path, and no longer a leader."""
    rig = Rig([VehiclePlan(sysid=1, level=1, leaders=[2], start_xy=(2.0, 0.0)),
               VehiclePlan(sysid=2, level=0, leaders=[], start_xy=(3.9, 0.2))])
    v, v2 = np.array([1.0, 0.0]), np.array([0.6, 0.0])  # closing in: it comes within range
    xi2 = np.array([3.9, 0.2])
    last_heard = rig.clock.wall()
    regimes = set()
    caplog.set_level(logging.WARNING)
    for k in range(25):  # 1.2 s at the control rate
        t = k * PERIOD
        if t <= 0.2 + 1e-9:
            rig.hear(2, xi2 + v2 * t, v2, v2)
            last_heard = rig.clock.wall()
        p = np.array([2.0 + t, 0.0])
        rig.telemetry(p, v)
        assert len(rig.link.setpoints) == k + 1
        age = rig.clock.wall() - last_heard
        x2 = xi2 + v2 * min(t, 0.2)  # its last state
        p2 = x2 - v2 / DEFAULTS.gain_l
        if age <= CONFIG.stale_after_s:
            seen = x2 + v2 * age
            nb = [seen]
            if age > CONFIG.coast_s + 1e-9:  # late: also where it would be had its agent stopped
                regimes.add("late")
                pts = coast_points(p2[None], v2[None], v2[None], np.array([age]), DEFAULTS.gain_l, CONFIG.coast_s)
                nb += [q[0] for q in pts]
            else:
                regimes.add("fresh")
            want = rig.law(_xi(p, v), v, neighbours=nb, leaders=[seen], leaders_v=[v2],
                           params=degraded(DEFAULTS, PERIOD, age))
        else:
            regimes.add("silent")
            pts = coast_points(p2[None], v2[None], v2[None], np.array([age]), DEFAULTS.gain_l, CONFIG.coast_s)
            want = rig.law(_xi(p, v), v, neighbours=[q[0] for q in pts])  # and no leader
        np.testing.assert_allclose(rig.last, want, atol=1e-9, err_msg=f"step {k}, state {age:.2f} s old")
        rig.clock.advance(PERIOD)
    # late only where the failsafe fires before a state goes stale (not with the defaults)
    assert regimes == {"fresh", "silent"} | ({"late"} if CONFIG.coast_s < CONFIG.stale_after_s else set())
    assert "leader(s) [2] lost" in caplog.text


def test_a_neighbour_whose_agent_is_gone_is_silent_at_once() -> None:
    """A fresh state of a vehicle whose liveliness token is gone counts as silent: its
    agent no longer commands it, so it coasts."""
    rig = Rig([VehiclePlan(sysid=1, level=1, leaders=[2], start_xy=(2.0, 0.0)),
               VehiclePlan(sysid=2, level=0, leaders=[], start_xy=(6.0, 0.4))])
    xi2, v2 = np.array([3.3, 0.3]), np.array([-0.5, 0.0])  # coming towards the agent
    rig.hear(2, xi2, v2, v2, age_s=0.02)
    rig.heard.set_alive(2, False)
    p, v = (2.0, 0.0), (1.0, 0.0)
    rig.telemetry(p, v)
    pts = coast_points((xi2 - v2 / DEFAULTS.gain_l)[None], v2[None], v2[None], np.array([0.02]),
                       DEFAULTS.gain_l, CONFIG.coast_s)
    # to 1e-6 m/s: with this pair bound by the filter (the shared gaps since e2b7775), its
    # sweeps end when every constraint holds to 1e-9, and the agent's batch and the
    # reference reach that from sources in another order (3.6e-8 apart)
    np.testing.assert_allclose(rig.last, rig.law(_xi(p, v), v, neighbours=[q[0] for q in pts]), atol=1e-6)


def test_a_late_loop_flies_with_more_cautious_parameters() -> None:
    """On time, the plan's parameters; a step 83 ms after the last one, the filter is
    given dt = 85 ms and the speed limit shrinks by dt/hold; the measured hold decays
    slowly (over Agent.HOLD_DECAY_S), so the next on-time step is still cautious; a neighbour's state 0.207 s old
    sets the latency margin to 0.21 s."""
    far = (20.0, 0.0)  # vehicle 3: never heard (at its plan start) until the last step
    rig = Rig([VehiclePlan(sysid=1, level=0, leaders=[], start_xy=(2.0, 0.0)),
               VehiclePlan(sysid=2, level=0, leaders=[], start_xy=(4.0, 0.6)),
               VehiclePlan(sysid=3, level=0, leaders=[], start_xy=far)])
    v = np.array([1.5, 0.0])
    xi2, still = np.array([4.0, 0.6]), np.array([0.0, 0.0])
    on_time = rig.agent.flight.params
    t, sent_at = 0.0, rig.clock.monotonic()

    def step_after(gap: float) -> tuple[np.ndarray, np.ndarray, float]:
        """One step ``gap`` s after the last: its command, own xi, and the time between the two."""
        nonlocal t, sent_at
        rig.clock.advance(gap)
        t += gap
        rig.hear(2, xi2, still, still)
        p = np.array([2.0 + 0.5 * t, 0.0])
        n = len(rig.link.setpoints)
        rig.telemetry(p, v)
        assert len(rig.link.setpoints) == n + 1
        now = rig.clock.monotonic()
        held, sent_at = now - sent_at, now
        return rig.last, _xi(p, v), held

    for _ in range(4):
        cmd, xi, _ = step_after(PERIOD)
        np.testing.assert_allclose(cmd, rig.law(xi, v, neighbours=[xi2, far], params=on_time), atol=1e-9)

    cmd, xi, hold = step_after(0.083)  # the measured hold rises at once
    late = degraded(on_time, hold, 0.0)
    assert late.dt == pytest.approx(0.085) and late.v_max == pytest.approx(on_time.v_max * on_time.dt / 0.085)
    np.testing.assert_allclose(cmd, rig.law(xi, v, neighbours=[xi2, far], params=late), atol=1e-9)
    assert np.linalg.norm(cmd) <= late.v_max + 1e-9

    cmd, xi, held = step_after(PERIOD)  # ... and decays slowly (over HOLD_DECAY_S)
    hold += (1.0 - math.exp(-held / Agent.HOLD_DECAY_S)) * (held - hold)
    slower = degraded(on_time, hold, 0.0)
    assert slower.dt == pytest.approx(0.085)  # 81 ms held: still rounded up to 85 ms
    np.testing.assert_allclose(cmd, rig.law(xi, v, neighbours=[xi2, far], params=slower), atol=1e-9)

    rig.hear(3, far, still, still, age_s=0.207 - PERIOD)  # 0.207 s old at the next step
    cmd, xi, held = step_after(PERIOD)
    hold += (1.0 - math.exp(-held / Agent.HOLD_DECAY_S)) * (held - hold)
    old = degraded(on_time, hold, rig.clock.wall() - rig.heard.stamp[3])
    assert old.latency_margin_s == pytest.approx(0.21)
    np.testing.assert_allclose(cmd, rig.law(xi, v, neighbours=[xi2, far], params=old), atol=1e-9)


def test_a_sample_that_waited_in_a_backlog_is_as_old_as_it_waited() -> None:
    """A starved process: MAVSDK hands over a sample that waited 90 ms in its backlog
    (Telemetry.queued_s).  The agent flies it as 90 ms old -- carried forward on the
    command in effect since it left the vehicle, and published so -- and one that
    waited longer than own_timeout_s gets zero velocity, as any stale sample."""
    rig = Rig([VehiclePlan(sysid=1, level=0, leaders=[], start_xy=(2.0, 0.0))])
    p, v = (2.0, 0.3), (1.0, 0.0)
    sent = []
    for _ in range(2):
        rig.telemetry(p, v)
        sent.append(rig.last)
        rig.clock.advance(PERIOD)
    assert np.linalg.norm(sent[0]) > 0.5
    queued = 0.09  # it left the vehicle 90 ms ago: 40 ms of the first command, 50 of the second
    rig.agent.on_telemetry(Telemetry(p, v, ALTITUDE, 0.0, rig.clock.monotonic(), queued))
    carried = _xi(p, v) + sent[0] * (queued - PERIOD) + sent[1] * PERIOD
    assert rig.published[-1].xi == pytest.approx(tuple(carried), abs=1e-5)  # (sent as float32)
    np.testing.assert_allclose(rig.last, rig.law(carried, v), atol=1e-9)
    rig.clock.advance(PERIOD)
    rig.agent.on_telemetry(Telemetry(p, v, ALTITUDE, 0.0, rig.clock.monotonic(), CONFIG.own_timeout_s + 0.01))
    assert rig.link.setpoints[-1] == ((0.0, 0.0), 0.0)
    assert rig.published[-1].v_cmd == (0.0, 0.0)


def test_after_an_overrun_the_vehicle_stays_slower_for_a_while() -> None:
    """The own loop overruns once (a step 300 ms after the last: the process was
    starved).  Its next late step is not known in advance, so the speed limit follows
    the hold time, which rises at once and decays over HOLD_DECAY_S: half a second of
    on-time steps later the command is still under half the speed limit, and after
    six seconds the vehicle flies at the planned speed again."""
    rig = Rig([VehiclePlan(sysid=1, level=0, leaders=[], start_xy=(2.0, 0.0))])
    v = (1.0, 0.0)
    on_time = rig.agent.flight.params
    t = 0.0

    def step_after(gap: float) -> float:
        nonlocal t
        rig.clock.advance(gap)
        t += gap
        rig.telemetry((2.0 + 0.2 * t, 0.0), v)
        return float(np.linalg.norm(rig.last))

    full = max(step_after(PERIOD) for _ in range(5))
    assert full == pytest.approx(on_time.v_max, rel=1e-3)  # an empty tube ahead: full speed
    assert step_after(0.3) <= on_time.v_max * on_time.dt / 0.3 + 1e-9
    speeds = [step_after(PERIOD) for _ in range(10)]  # half a second on time
    assert max(speeds) < 0.5 * on_time.v_max
    assert speeds == sorted(speeds)  # recovering
    again = [step_after(PERIOD) for _ in range(int(6.0 / PERIOD))]
    assert again[-1] == pytest.approx(on_time.v_max, rel=1e-3)


async def _until(predicate: Callable[[], bool], timeout_s: float = 5.0) -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not predicate():
        assert loop.time() < deadline, "condition not reached"
        await asyncio.sleep(0.01)


def test_ready_waits_for_the_live_agents_in_offboard_or_go_timeout() -> None:
    """After entering offboard, the agent goes when every vehicle whose agent is alive is
    heard fresh in offboard (or finished); a vehicle without an agent does not hold it
    back; after go_timeout_s on its clock it goes anyway."""

    async def scenario() -> None:
        rig = Rig([VehiclePlan(sysid=1, level=0, leaders=[], start_xy=(2.0, 0.0)),
                   VehiclePlan(sysid=2, level=0, leaders=[], start_xy=(4.0, 0.6))], flying=False)
        agent = rig.agent
        xi2 = (4.0, 0.6)
        rig.hear(2, xi2, (0.0, 0.0), (0.0, 0.0), flags=0)
        rig.telemetry((2.0, 0.0), (0.0, 0.0))
        run = asyncio.create_task(agent.run(watchdog=False))
        try:
            agent.submit(SwarmCommand(seq=1, mission_id=rig.plan.mission_id, command="start",
                                      issued_at=rig.clock.wall()))
            await _until(lambda: agent.phase == "ready")
            # no await between the checks below: the start task cannot act on them
            assert not agent.may_go()  # 2 is alive, heard, not in offboard
            rig.hear(2, xi2, (0.0, 0.0), (0.0, 0.0), flags=FLAG_OFFBOARD)
            assert agent.may_go()
            rig.telemetry((2.0, 0.0), (0.0, 0.0), altitude_m=ALTITUDE - 1.0)
            assert not agent.may_go()  # not at the mission altitude yet
            rig.telemetry((2.0, 0.0), (0.0, 0.0))
            rig.hear(2, xi2, (0.0, 0.0), (0.0, 0.0), flags=FLAG_FINISHED)
            assert agent.may_go()
            rig.clock.advance(CONFIG.stale_after_s + 0.1)
            rig.telemetry((2.0, 0.0), (0.0, 0.0))
            assert not agent.may_go()  # alive but not heard lately: waited for
            rig.heard.set_alive(2, False)
            assert agent.may_go()  # no agent: an obstacle, not a reason to wait
            rig.heard.set_alive(2, True)
            rig.hear(2, xi2, (0.0, 0.0), (0.0, 0.0), flags=0)
            assert not agent.may_go()
            rig.clock.advance(CONFIG.go_timeout_s)
            rig.hear(2, xi2, (0.0, 0.0), (0.0, 0.0), flags=0)
            rig.telemetry((2.0, 0.0), (0.0, 0.0))
            assert agent.may_go()  # go_timeout_s in offboard
            await _until(lambda: agent.phase == "flying")
        finally:
            run.cancel()
            await asyncio.gather(run, return_exceptions=True)

    asyncio.run(scenario())


# ---------------------------------------------------------------------- the fail-safe
ZERO = ((0.0, 0.0), 0.0)
HOLD_AFTER = CONFIG.fault_hold_after_s


async def _running(rig: Rig) -> asyncio.Task:
    """The agent's lifecycle running (the fail-safe's hold command is a task on its loop)."""
    run = asyncio.create_task(rig.agent.run(watchdog=False))
    await asyncio.sleep(0)  # run() takes the loop and the link
    return run


async def _stop(run: asyncio.Task) -> None:
    run.cancel()
    await asyncio.gather(run, return_exceptions=True)


def test_a_law_that_raises_sends_zero_at_once_and_holds_only_if_it_lasts(monkeypatch) -> None:
    """One step whose law raises sends zero velocity and zero climb in that very step
    (published as such), and the next good step flies on: no hold.  A law that keeps
    raising holds after fault_hold_after_s: phase holding, error says why, the state
    published as FLAG_HOLDING, Action.hold sent once, nothing else sent."""
    import columba.gcs.agent.agent as agent_mod

    real = agent_mod.step_commands
    broken = {"on": False}

    def law(steps):
        if broken["on"]:
            raise RuntimeError("boom")
        return real(steps)

    monkeypatch.setattr(agent_mod, "step_commands", law)

    async def scenario() -> None:
        rig = Rig([VehiclePlan(sysid=1, level=0, leaders=[], start_xy=(2.0, 0.0))])
        run = await _running(rig)
        try:
            p, v = (2.0, 0.0), (1.0, 0.0)

            def step() -> None:
                rig.clock.advance(PERIOD)
                rig.telemetry(p, v, altitude_m=ALTITUDE - 0.5)
                rig.agent.watchdog_tick()

            step()
            assert np.linalg.norm(rig.last) > 0.5
            broken["on"] = True
            step()
            assert rig.link.setpoints[-1] == ZERO and rig.published[-1].v_cmd == (0.0, 0.0)
            broken["on"] = False
            step()  # a glitch of one step: flying on
            assert np.linalg.norm(rig.last) > 0.5 and rig.agent.phase == "flying"

            broken["on"] = True
            t0 = rig.clock.monotonic() + PERIOD
            while rig.agent.phase == "flying":
                step()
                assert rig.link.setpoints[-1] == ZERO, "a faulty step flew"
                assert rig.clock.monotonic() - t0 <= HOLD_AFTER + 1.5 * PERIOD, "no hold"
            assert rig.clock.monotonic() - t0 > HOLD_AFTER
            assert rig.agent.phase == "holding" and "control law raised: RuntimeError: boom" in rig.agent.error
            assert rig.published[-1].flags & FLAG_HOLDING and not rig.published[-1].flags & FLAG_OFFBOARD
            await _until(lambda: rig.link.holds == 1)
            n = len(rig.link.setpoints)
            step()
            assert len(rig.link.setpoints) == n  # out of offboard: nothing more sent
        finally:
            await _stop(run)

    asyncio.run(scenario())


def test_a_stalled_control_thread_gets_zero_from_the_watchdog_then_hold() -> None:
    """The control thread stops stepping (its steps are requested, never run): the
    watchdog sends zero velocity once more than stall_periods control periods have
    passed since the last step, on every tick while it lasts, publishes the own state
    with a zero command in its place, and holds after fault_hold_after_s more.  A stall
    that ends sooner does not hold."""

    async def scenario() -> None:
        rig = Rig([VehiclePlan(sysid=1, level=0, leaders=[], start_xy=(2.0, 0.0))])
        agent = rig.agent
        run = await _running(rig)
        try:
            rig.telemetry((2.0, 0.0), (1.0, 0.0))
            assert np.linalg.norm(rig.last) > 0.5
            last_step = rig.clock.monotonic()

            def stall_for(seconds: float) -> None:
                agent.stepper = lambda _a: None  # requested, never run
                end = rig.clock.monotonic() + seconds
                while rig.clock.monotonic() < end - 1e-9:
                    rig.clock.advance(PERIOD / 2)
                    n = len(rig.link.setpoints)
                    rig.telemetry((2.0, 0.0), (1.0, 0.0))
                    agent.watchdog_tick()
                    since = rig.clock.monotonic() - last_step
                    if since <= CONFIG.stall_periods * PERIOD + 1e-9:
                        assert len(rig.link.setpoints) == n, f"zero sent {since:.3f} s after the last step"
                    elif agent.phase == "flying":
                        assert rig.link.setpoints[n:] == [ZERO], f"{since:.3f} s after the last step"
                        assert rig.published[-1].v_cmd == (0.0, 0.0)
                agent.stepper = None

            stall_for(3 * PERIOD)  # shorter than the hold: the next step flies again
            assert rig.link.setpoints[-1] == ZERO
            rig.clock.advance(PERIOD)
            rig.telemetry((2.0, 0.0), (1.0, 0.0))
            agent.watchdog_tick()
            assert agent.phase == "flying" and np.linalg.norm(rig.last) > 0.5
            last_step = rig.clock.monotonic()

            stall_for(CONFIG.stall_periods * PERIOD + HOLD_AFTER + PERIOD)
            assert agent.phase == "holding" and "control thread stalled" in agent.error
            assert rig.published[-1].flags & FLAG_HOLDING  # published by the watchdog
            await _until(lambda: rig.link.holds == 1)
        finally:
            await _stop(run)

    asyncio.run(scenario())


def test_stale_or_non_finite_inputs_send_zero_and_nothing_non_finite_is_sent_or_heard(monkeypatch) -> None:
    """A NaN in the own telemetry or in the law's command: zero velocity, and no state
    with a NaN published; a neighbour's state with a NaN is not heard at all; the link
    refuses a non-finite setpoint.  Own telemetry that stays stale holds."""
    import columba.gcs.agent.agent as agent_mod
    from columba.gcs.agent.link import VehicleLink

    rig = Rig([VehiclePlan(sysid=1, level=0, leaders=[], start_xy=(2.0, 0.0)),
               VehiclePlan(sysid=2, level=0, leaders=[], start_xy=(6.0, 0.0))])
    rig.telemetry((2.0, np.nan), (1.0, 0.0))
    assert rig.link.setpoints[-1] == ZERO and not rig.published
    rig.clock.advance(PERIOD)
    real = agent_mod.step_commands
    monkeypatch.setattr(agent_mod, "step_commands", lambda steps: [np.array([np.nan, 1.0])] * len(steps))
    rig.telemetry((2.0, 0.0), (1.0, 0.0))
    assert rig.link.setpoints[-1] == ZERO and rig.published[-1].v_cmd == (0.0, 0.0)
    monkeypatch.setattr(agent_mod, "step_commands", real)
    rig.clock.advance(PERIOD)
    rig.telemetry((2.0, 0.0), (1.0, 0.0))
    assert np.linalg.norm(rig.last) > 0.5  # one bad command: no hold

    rig.hear(2, (6.0, 0.0), (0.0, 0.0), (0.0, 0.0))
    stamp = rig.heard.stamp[2]
    rig.clock.advance(0.01)
    rig.hear(2, (np.inf, 0.0), (0.0, 0.0), (0.0, 0.0))
    assert rig.heard.stamp[2] == stamp and np.all(np.isfinite(rig.heard.xi[2]))

    with pytest.raises(ValueError, match="non-finite"):
        VehicleLink(1).send_velocity((np.nan, 0.0), 0.0)

    # own telemetry stops: zero from own_timeout_s on, hold once that lasted fault_hold_after_s
    last_sample = rig.clock.monotonic()
    while rig.agent.phase == "flying":
        rig.clock.advance(PERIOD / 2)
        rig.agent.watchdog_tick()
        age = rig.clock.monotonic() - last_sample
        assert age <= CONFIG.own_timeout_s + HOLD_AFTER + 2 * PERIOD, "no hold"
    assert age > CONFIG.own_timeout_s + HOLD_AFTER - 1e-9
    assert rig.link.setpoints[-1] == ZERO and "own telemetry older than own_timeout_s" in rig.agent.error


def test_fault_options_parse_and_bad_ones_name_the_field() -> None:
    from columba.gcs.agent.runner import FaultSpec, parse_fault

    assert parse_fault("law-raise:3") == FaultSpec("law-raise", 3.0, None)
    assert parse_fault("control-stall:2.5:4") == FaultSpec("control-stall", 2.5, 4)
    for bad in ("law-raise", "melt:1", "law-raise:x", "law-raise:-1", "law-raise:1:0", "law-raise:1:a", "a:1:2:3"):
        with pytest.raises(ValueError, match="fault"):
            parse_fault(bad)
    with pytest.raises(ValueError, match="fault_hold_after_s"):
        AgentConfig(fault_hold_after_s=0.0)


def test_a_vehicle_that_left_offboard_by_itself_is_not_claimed_as_flown() -> None:
    """Its failsafe fired while the agent's process was stopped: once the vehicle has
    reported another mode for a second, the agent is holding and says why."""
    rig = Rig([VehiclePlan(sysid=1, level=0, leaders=[], start_xy=(2.0, 0.0))])
    rig.link.mode = "HOLD"
    for _ in range(int(0.9 / PERIOD)):
        rig.clock.advance(PERIOD)
        rig.telemetry((2.0, 0.0), (1.0, 0.0))
        rig.agent.watchdog_tick()
    assert rig.agent.phase == "flying"  # a mode change in transit is not a verdict
    for _ in range(int(0.7 / PERIOD)):
        rig.clock.advance(PERIOD)
        rig.telemetry((2.0, 0.0), (1.0, 0.0))
        rig.agent.watchdog_tick()
    assert rig.agent.phase == "holding" and "left offboard by itself (mode HOLD)" in rig.agent.error
    assert rig.published[-1].flags & FLAG_HOLDING and rig.link.holds == 0


def test_a_late_but_stepping_loop_gets_zero_between_its_steps_and_is_not_held() -> None:
    """An overloaded machine: the control thread completes a step only every 150 ms
    (3 periods) for 1.5 s, and the watchdog looks only just before each step.  Between its steps the watchdog sends zero (the last command
    is older than stall_periods), but the loop is not stalled, so the vehicle is never
    held: each late step flies again."""
    rig = Rig([VehiclePlan(sysid=1, level=0, leaders=[], start_xy=(2.0, 0.0))])
    agent = rig.agent
    stepping = agent.stepper
    agent.stepper = lambda _a: None  # requested, run only by the test below
    zeros = flown = 0
    for _ in range(10):
        # the watchdog, starved too, runs only just before each step: every time it
        # looks, the last step is 125 ms old
        rig.clock.advance(3 * PERIOD)
        n = len(rig.link.setpoints)
        agent.watchdog_tick()
        zeros += rig.link.setpoints[n:] == [ZERO]
        agent.stepper = stepping
        rig.telemetry((2.0, 0.0), (1.0, 0.0))
        agent.stepper = lambda _a: None
        flown += np.linalg.norm(rig.last) > 0.5
    assert agent.phase == "flying" and agent.error is None
    assert flown == 10 and zeros == 10
