"""The partitioned state key space (gcs/agent/interest.py) on real Zenoh sessions.

What must hold: a process hears every vehicle its law needs -- a neighbour crossing cell
boundaries (while the listener moves too) is never missed within the subscription radius
-- and not the others; and the law gives each agent the same command whether it runs
alone in its process, in a batch with others (a process listening to the union of their
cells), or with every state delivered (all-to-all).  Real sessions through a router on a
free 127.0.0.1 port, with Columba's credentials and access control.
"""

from __future__ import annotations

import math
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from columba.gcs.agent.agent import Agent, AgentConfig, Heard, ParsedPlans, step_commands
from columba.gcs.agent.interest import Interest, StatePublisher, cells_near, subscription_radius_m
from columba.gcs.agent.link import Telemetry
from columba.gcs.clock import ManualClock
from columba.gcs.protocol import FLAG_OFFBOARD, STATE_CELL_M, AgentState, Keys, SwarmPlan, VehiclePlan
from columba.gcs.security import agent_user, ensure_security_files, secured_router
from columba.gcs.zenoh_session import ZenohSettings, open_session
from columba.planner.swarm.control import DEFAULTS
from columba.planner.swarm.hierarchy import Hierarchy
from columba.planner.tube import Tube

CONFIG = AgentConfig()
RADIUS = subscription_radius_m(DEFAULTS, stale_after_s=CONFIG.stale_after_s, coast_s=CONFIG.coast_s)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def zenoh_net(tmp_path: Path):
    """A secured router on a free port; ``client(sysid)`` opens a session as ``agent-<sysid>``."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    files = ensure_security_files(tmp_path / "security", agents=40)
    router = open_session(secured_router(ZenohSettings(mode="router", listen=[endpoint]), files))
    opened = [router]

    def client(sysid: int):
        user = agent_user(sysid)
        s = open_session(ZenohSettings.client_of(endpoint).with_auth(user, files.credentials.password(user)))
        opened.append(s)
        return s

    try:
        yield client
    finally:
        for s in reversed(opened):
            s.close()


def test_the_cells_listened_to_are_the_union_of_every_hosted_vehicles_cells_after_each_move() -> None:
    """Each move re-computes only its own vehicle's cells (a count per cell): the union
    is still exactly the cells within reach of every vehicle's anchor."""

    class Session:
        def declare_subscriber(self, *_a, **_k):
            return type("Sub", (), {"undeclare": lambda self: None})()

    rng = np.random.default_rng(4)
    it = Interest(Session(), Keys("columba"), Heard(), range(1, 31))
    it.radius_m = 7.75
    p = rng.uniform(-20.0, 20.0, (30, 2))
    for k in range(400):
        i = int(rng.integers(0, 30))
        p[i] += rng.normal(scale=3.0, size=2)
        it.moved(i + 1, tuple(p[i]))
        anchors = list(it._anchors.values())
        assert it.cells == cells_near(anchors, it.radius_m + it.hysteresis_m), k


def test_the_cells_near_a_point_are_exactly_those_the_disc_touches() -> None:
    rng = np.random.default_rng(3)
    for _ in range(200):
        c = rng.uniform(-30, 30, 2)
        r = rng.uniform(0.5, 20)
        cells = cells_near([tuple(c)], r)
        pts = c + rng.uniform(-1, 1, (400, 2)) * r
        inside = pts[np.hypot(*(pts - c).T) <= r]
        for q in inside:  # every point of the disc is in a listed cell
            assert (math.floor(q[0] / STATE_CELL_M), math.floor(q[1] / STATE_CELL_M)) in cells
        for ix, iy in cells:  # and every listed cell touches the disc
            nx = min(max(c[0], ix * STATE_CELL_M), (ix + 1) * STATE_CELL_M)
            ny = min(max(c[1], iy * STATE_CELL_M), (iy + 1) * STATE_CELL_M)
            assert math.hypot(nx - c[0], ny - c[1]) <= r + 1e-9


def test_a_neighbour_crossing_cell_boundaries_is_never_missed(zenoh_net, wait_for) -> None:
    """A listener (vehicle 1) and a mover (vehicle 2) fly past each other on crossing
    lines, each across several cell boundaries (the listener re-declaring its cells as it
    goes).  Every state the mover published within the subscription radius of the
    listener reaches the listener's table, none from beyond the cells listened to, and
    once gone the mover is out of reach (far), not a silent obstacle."""
    keys = Keys()
    heard = Heard()
    received: list[AgentState] = []
    record = heard.record_bytes

    def spy(payload: bytes, sender: int):
        received.append(AgentState.decode(payload))
        return record(payload, sender)

    heard.record_bytes = spy  # type: ignore[method-assign]
    listen_s = zenoh_net(1)
    interest = Interest(listen_s, keys, heard, [1])
    primaries: list[AgentState] = []  # what arrived on a cell key (not a copy from a cell left)
    on_cell = interest._on_cell

    def cell_spy(sample) -> None:
        if "/moved/" not in str(sample.key_expr):
            primaries.append(AgentState.decode(sample.payload.to_bytes()))
        on_cell(sample)

    interest._on_cell = cell_spy  # type: ignore[method-assign]
    interest.radius_m = RADIUS
    me = StatePublisher(zenoh_net(1), keys, 1, on_move=interest.moved)
    mover = StatePublisher(zenoh_net(2), keys, 2)
    # 3 m/s each, 20 Hz: 0.15 m a state; the listener along x, the mover along a diagonal
    n = 400
    mine, sent = [], []
    for k in range(n):
        a = (-30.0 + 0.15 * k, 1.0)
        b = (30.0 - 0.15 * k, -20.0 + 0.1 * k)
        stamp = time.time()
        me.put(AgentState(1, stamp, a, (3.0, 0.0), a, 0.0, FLAG_OFFBOARD).encode())
        st = AgentState(2, stamp, b, (-3.0, 2.0), b, 0.0, FLAG_OFFBOARD)
        mover.put(st.encode())
        mine.append(a)
        sent.append(st)
        time.sleep(0.003)  # ~300 states/s per vehicle: 15x the real pace
    near = [st for st, a in zip(sent, mine) if math.dist(st.p, a) <= RADIUS]
    assert len(near) > 40  # they did meet (49 states within the 7.75 m radius)
    wait_for(lambda: received and received[-1].stamp >= near[-1].stamp, 3.0)
    got = {(s.sysid, s.stamp) for s in received}
    missed = [st.p for st in near if (2, st.stamp) not in got]
    assert missed == []
    # nothing heard from where the listener's cells (radius + hysteresis + a cell) did not reach
    reach = RADIUS + interest.hysteresis_m + STATE_CELL_M * math.sqrt(2)
    by_stamp = {round(st.stamp, 6): a for st, a in zip(sent, mine)}
    assert sum(s.sysid == 2 for s in primaries) < 0.6 * n  # a partition indeed
    beyond = [s.p for s in primaries if s.sysid == 2 and math.dist(s.p, by_stamp[round(s.stamp, 6)]) > reach]
    assert beyond == []
    assert interest.redeclared >= 3
    # the mover is now 30 m away and its last state (fresh or not) is out of reach
    ids = np.array([1, 2])
    heard.set_alive(2, True)
    last = sent[-1].stamp
    for now in (last + 0.1, last + 5.0):
        far = heard_far(heard, interest, ids, now)
        assert far.tolist() == [False, True]
    me.undeclare()
    mover.undeclare()
    interest.undeclare()


def heard_far(heard: Heard, interest: Interest, ids: np.ndarray, now: float) -> np.ndarray:
    return interest.far(heard, ids, np.zeros((len(ids), 2)), now, stale_after_s=CONFIG.stale_after_s)


# ------------------------------------------------------------------ one agent, a batch, all-to-all
def _plan(n: int, seed: int):
    rng = np.random.default_rng(seed)
    tube = Tube.from_samples([[0.0, 0.0], [30.0, 6.0], [60.0, 0.0], [90.0, 4.0]], [2.5, 2.0, 2.5, 2.2])
    ids = list(range(1, n + 1))
    hier = Hierarchy.auto(ids)
    s = np.sort(rng.uniform(0.5, 85.0, n))
    p = tube.point_at(s) + rng.uniform(-1.2, 1.2, (n, 2))
    plan = SwarmPlan(
        mission_id="cells", version=1, issued_at=time.time(), altitude_m=3.0,
        tube=tube.to_dict(), controller=DEFAULTS.to_dict(),
        vehicles=[VehiclePlan(sysid=i, level=0, leaders=list(hier.leaders[i]), start_xy=tuple(p[i - 1] - [0.3, 0.0]))
                  for i in ids],
    )
    return plan, p, rng


def _agents(plan, heard, ids, p, v, wall):
    plans = ParsedPlans()
    clock = ManualClock(wall_s=wall)
    out = []
    for i in ids:
        a = Agent(i, None, heard, lambda _b: None, CONFIG, clock=clock, plans=plans)
        a.stepper = lambda _a: None
        a.set_plan(plan)
        a.phase = "flying"
        a.on_telemetry(Telemetry(tuple(p[i - 1]), tuple(v[i - 1]), 3.0, 0.0, clock.monotonic()))
        out.append(a)
    return out


@pytest.mark.parametrize("seed", [0])
def test_one_agent_alone_a_batch_and_all_to_all_give_the_same_commands(zenoh_net, wait_for, seed: int) -> None:
    """40 vehicles along a 90 m tube; one process runs agents 1 (the top leader), 12 and
    30 in a batch, three others one agent each, all on partitioned delivery; a last
    table hears every state.  The vehicles: fresh, silent after speaking (their agents
    alive or not), never heard without an agent (at their plan start)."""
    n = 40
    plan, p, rng = _plan(n, seed)
    v = rng.normal(scale=1.0, size=(n, 2))
    hosted = [1, 12, 30]
    keys = Keys()
    kind = {i: rng.choice(["fresh", "silent", "never"], p=[0.7, 0.2, 0.1]) for i in range(1, n + 1)}
    for i in hosted:
        kind[i] = "fresh"
    alive = {i: kind[i] == "fresh" or (kind[i] == "silent" and bool(rng.random() < 0.5)) for i in kind}
    # the hearing processes: a batch of three, each of them alone, and all-to-all
    batch = Heard()
    alone = {i: Heard() for i in hosted}
    every = Heard()
    interests = [Interest(zenoh_net(1), keys, batch, hosted)] + [Interest(zenoh_net(i), keys, alone[i], [i])
                                                              for i in hosted]
    all_s = zenoh_net(2)
    sub = all_s.declare_subscriber(keys.state_any, lambda smp: every.record_bytes(
        smp.payload.to_bytes(), Keys.sysid_of(str(smp.key_expr))))
    for it, t in zip(interests, [batch, *alone.values()]):
        t.interest = it
        it.set_plan(plan, stale_after_s=CONFIG.stale_after_s, coast_s=CONFIG.coast_s)
        for i in it.hosted:
            it.moved(i, tuple(p[i - 1]))
            it.follow(i, plan.vehicles[i - 1].leaders)
    time.sleep(1.0)  # subscriptions settled; the silent ones speak after that, then fall silent
    stamp = time.time()
    pubs = []
    for i in range(1, n + 1):
        if kind[i] == "never":
            continue
        age = 0.0 if kind[i] == "fresh" else 0.7
        xi = p[i - 1] + v[i - 1] / DEFAULTS.gain_l
        st = AgentState(i, stamp - age, tuple(xi), tuple(v[i - 1]), tuple(p[i - 1]), 0.0, FLAG_OFFBOARD,
                        tuple(rng.normal(size=2)))
        pub = StatePublisher(zenoh_net(i), keys, i)
        pub.put(st.encode())
        pubs.append(pub)
    tables = [batch, *alone.values(), every]
    for t in tables:
        for i in range(1, n + 1):
            t.set_alive(i, alive[i])
    spoke = [i for i in kind if kind[i] != "never"]
    assert wait_for(lambda: all(np.isfinite(every.stamp[i]) for i in spoke), 5.0)
    # each partitioned table: what its cells and leaders cover (and no more than that)
    for it, t in zip(interests, [batch, *alone.values()]):
        expect = {i for i in spoke if it.watched(tuple(p[i - 1])) or i in it.leaders}
        assert wait_for(lambda: all(np.isfinite(t.stamp[i]) for i in expect), 5.0)
        assert {i for i in spoke if np.isfinite(t.stamp[i])} == expect
    assert sum(np.isfinite(alone[30].stamp)) < 0.7 * len(spoke)  # a partition indeed
    wall = stamp + 0.05
    a_batch = _agents(plan, batch, hosted, p, v, wall)
    cmd_batch = step_commands([a.begin_step() for a in a_batch])
    cmd_alone = [step_commands([_agents(plan, alone[i], [i], p, v, wall)[0].begin_step()])[0] for i in hosted]
    cmd_every = [step_commands([a.begin_step()])[0] for a in _agents(plan, every, hosted, p, v, wall)]
    np.testing.assert_allclose(np.array(cmd_batch), np.array(cmd_alone), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.array(cmd_batch), np.array(cmd_every), rtol=0, atol=1e-12)
    # and the neighbours heard did shape them (against a table that heard nobody)
    cmd_deaf = [step_commands([a.begin_step()])[0] for a in _agents(plan, Heard(), hosted, p, v, wall)]
    assert np.abs(np.array(cmd_batch) - np.array(cmd_deaf)).max() > 0.05
    sub.undeclare()
    for pub in pubs:
        pub.undeclare()
    for it in interests:
        it.undeclare()


class _FakeSession:
    """Declarations only (the rules of ``Interest.far`` need no network)."""

    class _Decl:
        def undeclare(self) -> None:
            pass

    def declare_subscriber(self, key, callback):
        return self._Decl()


def test_who_is_out_of_reach() -> None:
    """The rules of ``Interest.far`` case by case, around vehicle 1 at the origin."""
    t0 = 1_700_000_000.0
    heard = Heard()
    it = Interest(_FakeSession(), Keys(), heard, [1], wall=lambda: t0)
    it.radius_m = RADIUS
    it.moved(1, (0.0, 0.0))  # listening from t0 + SETTLE_S
    now = t0 + 2.0
    near, away = (2.0, 0.0), (60.0, 0.0)

    def state(i, stamp, p):
        heard.record_state(AgentState(i, stamp, p, (0.0, 0.0), p, 0.0, FLAG_OFFBOARD))

    state(4, now - 0.05, near)  # fresh, near
    state(5, t0 - 1.0, near)  # last heard before this process listened there, now silent: it may be anywhere
    state(6, t0 + 1.0, near)  # spoke while listened to, then fell silent: a real silence
    state(7, now - 0.05, away)  # fresh, but in a cell not listened to (a copy from the cell it left)
    state(8, t0 - 1.0, near)  # silent, and the daemon's telemetry has it near
    heard.observe(8, now - 0.2, p=(1.0, 1.0), landed=False)
    state(9, t0 + 1.0, away)  # fell silent where this process does not listen
    for i in (2, 4, 5, 6, 7, 8, 9):
        heard.set_alive(i, True)  # 3 has no agent
    ids = np.arange(1, 10)
    starts = np.array([(0.0, 0.0), (1.0, 0.0), (1.0, 0.0), *[(1.0, 0.0)] * 6])
    far = dict(zip(ids.tolist(), it.far(heard, ids, starts, now, stale_after_s=0.5).tolist()))
    assert far == {1: False,  # hosted here
                   2: True,  # never heard with a live agent: not at its start, or it would be heard
                   3: False,  # never heard, no agent: an obstacle at its plan start, as ever
                   4: False, 5: True, 6: False, 7: True, 8: False, 9: True}
    strict = it.far(heard, ids, starts, now, stale_after_s=0.5, strict=True)
    assert strict[1] == False  # noqa: E712 -- the go waits for vehicle 2, whose start is listened to
