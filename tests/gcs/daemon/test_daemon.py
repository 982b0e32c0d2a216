"""The GCS daemon over real Zenoh sessions on loopback and real MAVLink over UDP.

The daemon runs in-process (its own Zenoh router on a free port, multicast scouting off);
clients are separate Zenoh client sessions; "vehicles" are pymavlink MAVLink 2 senders
on real UDP sockets; an "agent" that dies is a real subprocess holding a liveliness token.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from columba.gcs.client import GcsClient
from columba.gcs.daemon.config import load_config
from columba.gcs.daemon.service import GcsDaemon
from columba.gcs.daemon.store import Store
from columba.gcs.protocol import AgentState, Keys, SwarmCommand, SwarmPlan
from columba.gcs.security import Credentials, ensure_security_files, secured_router
from columba.gcs.zenoh_session import ZenohSettings, open_session
from columba.planner.mission.frames import DEFAULT_ANCHOR

pytestmark = pytest.mark.timeout(90)

LENGTH_M = 12.0
RADIUS_M = 1.5


def mission_toml(mission_id: str = "line", count: int = 4, *, name: str = "straight", extra: str = "") -> str:
    return f"""
id = "{mission_id}"
name = "{name}"
[environment]
bounds = [-2.0, 16.0, -5.0, 5.0]
obstacles = [{{ center = [6.0, 4.0], radius = 0.5 }}]
[route]
start = [0.0, 0.0]
goal = [{LENGTH_M}, 0.0]
[tube]
given = {{ centerline = [[0.0, 0.0], [{LENGTH_M}, 0.0]], radius = [{RADIUS_M}, {RADIUS_M}] }}
[swarm]
count = {count}
altitude_m = 3.0
{extra}
"""


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(predicate, timeout_s: float = 10.0, period_s: float = 0.05) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value or time.monotonic() > deadline:
            return value
        time.sleep(period_s)


class Gcs:
    """One in-process daemon on fixed free ports (so a restart keeps its addresses)."""

    def __init__(self, data_dir: Path, **overrides: Any) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.mavlink_port = free_port(socket.SOCK_DGRAM)
        self.config = load_config(overrides={
            "data_dir": str(data_dir),
            "zenoh": {"listen": [self.endpoint]},
            "mavlink": {"port": self.mavlink_port},
            "persist_rate_hz": 10.0,
            **overrides,
        })
        self.daemon: GcsDaemon | None = None

    def start(self) -> "Gcs":
        self.daemon = GcsDaemon(self.config)
        self.daemon.start()
        return self

    def stop(self) -> None:
        if self.daemon is not None:
            self.daemon.stop()
            self.daemon = None

    @property
    def credentials_path(self) -> Path:
        return self.config.resolved_security_dir / "credentials.json"

    def client(self) -> GcsClient:
        return GcsClient.connect(self.endpoint, credentials=self.credentials_path)

    def session(self, user: str = "gcs") -> Any:
        """A raw Zenoh client (by default with the GCS's identity: the tests speak for
        several agents through it)."""
        creds = Credentials.load(self.credentials_path)
        return open_session(ZenohSettings.client_of(self.endpoint).with_auth(user, creds.password(user)))


@pytest.fixture
def gcs(tmp_path: Path):
    g = Gcs(tmp_path / "data").start()
    clients: list[Any] = []
    g.clients = clients  # type: ignore[attr-defined]
    try:
        yield g
    finally:
        for c in clients:
            c.close()
        g.stop()


@pytest.fixture
def client(gcs: Gcs):
    c = gcs.client()
    gcs.clients.append(c)  # type: ignore[attr-defined]
    return c


PROBE = b"test-probe"


class Collector:
    """A Zenoh subscriber that keeps every sample's payload (but probes)."""

    def __init__(self, session: Any, key: str) -> None:
        self._raw: list[bytes] = []
        self._sub = session.declare_subscriber(key, lambda s: self._raw.append(s.payload.to_bytes()))

    @property
    def items(self) -> list[bytes]:
        return [p for p in self._raw if p != PROBE]

    def reached(self, via: Any, probe_key: str) -> bool:
        """Publish a probe on ``probe_key`` from another session ``via`` until it arrives:
        then the router knows the subscription, and the daemon's publications reach it."""
        return bool(wait_for(lambda: via.put(probe_key, PROBE) or PROBE in self._raw))

    def close(self) -> None:
        self._sub.undeclare()


PLAN_PROBE_KEY = Keys().plan_version("probe", 1)  # matches plan/*/*; no mission has that id


class Fleet:
    """MAVLink 2 LOCAL_POSITION_NED senders, one UDP socket per vehicle (as the simulator does)."""

    def __init__(self, port: int, sysids: list[int]) -> None:
        self.addr = ("127.0.0.1", port)
        self.mavs = {i: mavlink2.MAVLink(None, srcSystem=i, srcComponent=1) for i in sysids}
        self.socks = {i: socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for i in sysids}
        self.t0 = time.monotonic()

    def send(self, positions: dict[int, tuple[float, float]], altitude_m: float = 3.0,
             vx_m_s: float = 0.0) -> None:
        """Positions (plane x, y) [m] and a common plane velocity along x [m/s]."""
        ms = int((time.monotonic() - self.t0) * 1000)
        for sysid, (x, y) in positions.items():
            mav = self.mavs[sysid]
            frame = mav.local_position_ned_encode(ms, y, x, -altitude_m, 0.0, vx_m_s, 0.0).pack(mav)
            # local NED about an EKF origin at the mission anchor: plane coordinates
            frame += mav.gps_global_origin_encode(*DEFAULT_ANCHOR.to_mavlink()).pack(mav)
            self.socks[sysid].sendto(frame, self.addr)

    def close(self) -> None:
        for s in self.socks.values():
            s.close()


def fly(fleet: Fleet, starts: dict[int, tuple[float, float]], *, to_x: float, dx: float = 0.1,
        lateral: dict[int, Any] | None = None, period_s: float = 0.02,
        crossed: list[float] | None = None) -> list[dict[int, tuple[float, float]]]:
    """Move every vehicle +x by ``dx`` per step until all are past ``to_x``; returns the sent positions.

    ``crossed`` receives the Unix time at which the last vehicle was sent past ``LENGTH_M``.
    """
    lateral = lateral or {}
    sent = []
    for k in itertools.count():
        pos = {i: (x + k * dx, y + (lateral[i](x + k * dx) if i in lateral else 0.0)) for i, (x, y) in starts.items()}
        fleet.send(pos, vx_m_s=dx / period_s)
        if crossed is not None and not crossed and min(p[0] for p in pos.values()) >= LENGTH_M:
            crossed.append(time.time())
        sent.append(pos)
        time.sleep(period_s)
        if min(p[0] for p in pos.values()) > to_x:
            break
    return sent


def min_pair_distance(frames: list[dict[int, tuple[float, float]]]) -> float:
    return min(math.dist(a, b) for pos in frames for a, b in itertools.combinations(pos.values(), 2))


def query_json(session: Any, key: str) -> Any:
    for reply in session.get(key, timeout=5.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    return None


# ============================================================================ upload
def test_upload_plans_stores_and_publishes_the_swarm_plan(gcs: Gcs, client: GcsClient) -> None:
    watcher, prober = gcs.session(), gcs.session()
    plans = Collector(watcher, Keys().plan_any)
    try:
        assert plans.reached(prober, PLAN_PROBE_KEY)
        reply = client.upload(mission_toml(count=5))
        assert reply.ok and reply.mission_id == "line" and reply.version == 1, reply
        assert reply.summary["vehicles"] == 5 and reply.summary["tube_length_m"] == pytest.approx(LENGTH_M)
        assert wait_for(lambda: len(plans.items) == 1)
        published = SwarmPlan.model_validate_json(plans.items[0])
    finally:
        plans.close()
        watcher.close()
        prober.close()
    assert (published.mission_id, published.version, published.altitude_m) == ("line", 1, 3.0)
    assert [v.sysid for v in published.vehicles] == [1, 2, 3, 4, 5]
    assert published.vehicles[0].leaders == [] and all(1 in v.leaders for v in published.vehicles[1:])
    tube = published.tube.to_tube()
    starts = np.array([v.start_xy for v in published.vehicles])
    assert tube.contains(starts).all()
    assert min(math.dist(a, b) for a, b in itertools.combinations(starts, 2)) >= 0.8 - 1e-9  # formation spacing
    assert published.controller.r_p > 0
    # the same plan is answered to a query, and is in SQLite (read through its own connection)
    assert client.plan().model_dump() == published.model_dump()
    store = Store(gcs.config.database_path)
    try:
        assert store.plan("line").plan == published.model_dump(mode="json")
        assert store.mission("line").phase == "planned"
    finally:
        store.close()


@pytest.mark.parametrize(
    ("text", "field"),
    [
        (mission_toml(count=0), "swarm.count"),
        (mission_toml().replace("altitude_m = 3.0", "altitude_m = -3.0"), "swarm.altitude_m"),
        (mission_toml().replace("[6.0, 4.0], radius = 0.5", "[6.0, 1.0], radius = 0.5"), "tube.given"),
        (mission_toml(extra="[controller]\nr_p = 'big'"), "controller.r_p"),
        (mission_toml(extra="colour = 'red'"), "swarm.colour"),
    ],
)
def test_invalid_upload_names_the_field(client: GcsClient, text: str, field: str) -> None:
    reply = client.upload(text, source="bad.toml")
    assert not reply.ok and reply.field == field, reply
    assert reply.error.startswith(f"bad.toml: {field}: ") and "\n" not in reply.error


def test_invalid_upload_never_disturbs_a_flying_mission(gcs: Gcs, client: GcsClient) -> None:
    assert client.upload(mission_toml(), start=True).ok
    before = client.status()
    assert before["phase"] == "flying"
    watcher, prober = gcs.session(), gcs.session()
    plans = Collector(watcher, Keys().plan_any)
    commands = Collector(watcher, Keys().swarm_command)
    try:
        assert plans.reached(prober, PLAN_PROBE_KEY) and commands.reached(prober, Keys().swarm_command)
        refused = [
            client.upload(mission_toml(count=0)),  # invalid
            client.upload("id = \n"),  # not TOML
            client.upload(mission_toml("other")),  # valid, but another mission is flying
            client.upload(mission_toml(count=3)),  # same id, different content, in flight
        ]
        assert [r.ok for r in refused] == [False] * 4
        assert [r.field for r in refused[2:]] == ["id", "id"]
        assert "flying" in refused[3].error
        after = client.status()
        assert client.plan().version == 1
        # A publication after the refusals: once it has arrived, anything the daemon
        # published before it (on the same link, in order) has arrived too.
        fence = client.command("hold")

        def seqs() -> set[int]:
            return {SwarmCommand.model_validate_json(b).seq for b in list(commands.items)}

        assert wait_for(lambda: fence["seq"] in seqs())
        assert plans.items == []
        # nothing new but the fence (the latest command is also said again every second)
        assert seqs() - {before["command"]["seq"]} == {fence["seq"]}
    finally:
        plans.close()
        commands.close()
        watcher.close()
        prober.close()
    for key in ("mission_id", "version", "phase", "started_at", "command"):
        assert after[key] == before[key]


def test_reupload_of_the_same_mission_is_idempotent(gcs: Gcs, client: GcsClient) -> None:
    first = client.upload(mission_toml())
    again = client.upload(mission_toml())
    assert (first.version, again.version) == (1, 1)
    assert again.summary["unchanged"] is True and first.summary["unchanged"] is False
    store = Store(gcs.config.database_path)
    try:
        assert store.plan("line").version == 1
        changed = client.upload(mission_toml(count=3))  # not flying: a new version
        assert changed.ok and changed.version == 2 and store.plan("line").version == 2
        assert len(client.plan().vehicles) == 3
    finally:
        store.close()


# ============================================================================ commands
def test_commands_are_acknowledged_logged_and_published_in_sequence(gcs: Gcs, client: GcsClient) -> None:
    assert client.upload(mission_toml()).ok
    watcher, prober = gcs.session(), gcs.session()
    got = Collector(watcher, Keys().swarm_command)
    try:
        assert got.reached(prober, Keys().swarm_command)
        acks = [client.command(name) for name in ("start", "hold", "start", "land")]
        assert [a["ok"] for a in acks] == [True] * 4
        assert [a["phase"] for a in acks] == ["flying", "holding", "flying", "landing"]
        seqs = [a["seq"] for a in acks]
        assert seqs == sorted(seqs) and len(set(seqs)) == 4
        refused = client.command("start")  # landing: not startable
        assert not refused["ok"] and "landing" in refused["error"]
        abort = client.command("abort")  # safety commands are never refused
        assert abort["ok"] and abort["phase"] == "aborted"
        # the latest command is published again every second (a router may have missed
        # it): each sequence number once, in order, is what the agents obey
        def distinct() -> list[SwarmCommand]:
            seen: dict[int, SwarmCommand] = {}
            for b in list(got.items):
                c = SwarmCommand.model_validate_json(b)
                if c.seq >= seqs[0]:  # not the upload's 'idle', said again too
                    seen.setdefault(c.seq, c)
            return list(seen.values())

        assert wait_for(lambda: len(distinct()) == 5)
        published = distinct()
    finally:
        got.close()
        watcher.close()
        prober.close()
    expected = zip([*seqs, abort["seq"]], ["start", "hold", "start", "land", "abort"], strict=True)
    assert [(c.seq, c.command) for c in published] == list(expected)
    assert all(c.mission_id == "line" for c in published)
    store = Store(gcs.config.database_path)
    try:
        assert [c.command for c in store.commands("line")] == ["idle", "start", "hold", "start", "land", "abort"]
    finally:
        store.close()
    assert client.status()["result"]["completed"] is False


def test_bad_command_requests_are_answered_not_dropped(gcs: Gcs, client: GcsClient) -> None:
    assert client.command("start")["error"] == "no mission uploaded"
    session = gcs.session()
    try:
        for payload in (b"{\"command\": \"explode\"}", b"not json"):
            ack = None
            for reply in session.get(Keys().command, payload=payload, timeout=5.0):
                ack = json.loads(reply.ok.payload.to_bytes())
            assert ack is not None and ack["ok"] is False and ack["error"].startswith("command request")
    finally:
        session.close()
    client.upload(mission_toml())
    assert not client.command("start", mission_id="someone-else")["ok"]


def test_a_late_joiner_gets_the_plan_and_the_command_at_once(gcs: Gcs, client: GcsClient) -> None:
    reply = client.upload(mission_toml(), start=True)
    start_seq = reply.summary["start"]["seq"]
    late = gcs.session()  # an agent that starts after the upload
    try:
        plan = SwarmPlan.model_validate(query_json(late, Keys().plan_current))
        cmd = SwarmCommand.model_validate(query_json(late, Keys().swarm_command))
    finally:
        late.close()
    assert (plan.mission_id, plan.version, len(plan.vehicles)) == ("line", 1, 4)
    assert (cmd.seq, cmd.command, cmd.mission_id) == (start_seq, "start", "line")


# ============================================================================ presence
_AGENT = """
import sys, time
from columba.gcs.protocol import AgentState, Keys
from columba.gcs.security import Credentials
from columba.gcs.zenoh_session import ZenohSettings, open_session
sysid = int(sys.argv[2])
creds = Credentials.load(sys.argv[3])
session = open_session(ZenohSettings.client_of(sys.argv[1]).with_auth(f"agent-{sysid}", creds.password(f"agent-{sysid}")))
token = session.liveliness().declare_token(Keys().agent_alive(sysid))
pub = session.declare_publisher(Keys().state_at(sysid, (0.5, 0.0)))
print("ready", flush=True)
while True:
    pub.put(AgentState(sysid, time.time(), (0.5, 0.0), (0.0, 0.0), (0.5, 0.0)).encode())
    time.sleep(0.05)
"""


def test_a_killed_agent_is_reported_lost_within_3_s(gcs: Gcs, client: GcsClient) -> None:
    assert client.upload(mission_toml(), start=True).ok
    proc = subprocess.Popen([sys.executable, "-c", _AGENT, gcs.endpoint, "2", str(gcs.credentials_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"

        def vehicle2() -> dict[str, Any]:
            return next(v for v in client.status()["vehicles"] if v["sysid"] == 2)

        assert wait_for(lambda: vehicle2()["up"] and vehicle2()["state_age_s"] is not None)
        assert not vehicle2()["lost"]
        os.kill(proc.pid, signal.SIGKILL)
        killed = time.monotonic()
        assert wait_for(lambda: vehicle2()["lost"], timeout_s=3.0), "not reported lost within 3 s"
        lost_after = time.monotonic() - killed
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        proc.stdout.close()
    status = client.status()
    assert status["vehicles_lost"] == [2] and not vehicle2()["up"]
    assert wait_for(lambda: any(f["kind"] == "lost_vehicle" and f["sysid"] == 2 for f in client.status()["failures"]))
    print(f"lost after {lost_after:.2f} s")


def test_a_silent_vehicle_is_lost_after_the_timeout(gcs: Gcs, client: GcsClient) -> None:
    assert client.upload(mission_toml(), start=True).ok
    session = gcs.session()
    token = session.liveliness().declare_token(Keys().agent_alive(3))  # presence stays...
    put_at: list[float] = []

    def put_state() -> None:
        put_at.append(time.monotonic())
        session.put(Keys().state_at(3, (1, 0)), AgentState(3, time.time(), (1, 0), (0, 0), (1, 0)).encode())

    def v3() -> dict[str, Any]:
        return next(v for v in client.status()["vehicles"] if v["sysid"] == 3)

    try:
        assert wait_for(lambda: put_state() or (v3()["up"] and v3()["state_age_s"] is not None))
        last = put_at[-1]
        # ...but neither state nor telemetry arrives any more (a hung agent)
        assert wait_for(lambda: v3()["lost"], timeout_s=3.5 - (time.monotonic() - last))
        # the daemon's clock is this process's monotonic clock: not before the timeout
        assert time.monotonic() - last > gcs.config.lost_timeout_s
        assert v3()["up"]
    finally:
        token.undeclare()
        session.close()


# ============================================================================ flights
def _starts(client: GcsClient) -> dict[int, tuple[float, float]]:
    return {v.sysid: tuple(v.start_xy) for v in client.plan().vehicles}


def test_a_flown_mission_completes_with_the_monitors_numbers_then_lands(gcs: Gcs, client: GcsClient) -> None:
    reply = client.upload(mission_toml(), start=True)
    starts = _starts(client)
    fleet = Fleet(gcs.mavlink_port, list(starts))
    crossed: list[float] = []
    try:
        sent = fly(fleet, starts, to_x=LENGTH_M + 0.3, crossed=crossed)
        final = client.wait("line", timeout_s=10.0)
    finally:
        fleet.close()
    result = final["result"]
    assert final["phase"] == "completed" and result["completed"] is True
    # from the start command to the last vehicle over the line (one monitor period late at most, + noise)
    assert result["pass_through_time_s"] == pytest.approx(crossed[0] - final["started_at"], abs=0.5)
    # parallel motion: the separation stays the formation's.  The monitor brings each
    # vehicle's newest sample to one instant with the velocity it reports (5 m/s here),
    # so samples sent a millisecond apart in one round differ by ~5 mm: 2 cm tolerance.
    assert result["min_separation_m"] == pytest.approx(min_pair_distance(sent), abs=0.02)
    assert result["conflicts"] == 0 and result["tube_exits"] == 0
    worst_lateral = max(abs(y) for _, y in starts.values())
    # (a vehicle is judged once more as it crosses the line: a few cm past the end of the centre line)
    assert result["min_boundary_clearance_m"] == pytest.approx(RADIUS_M - worst_lateral, abs=0.05)
    assert 0 < result["pass_through_time_s"] < 60 and result["finished"] == result["count"] == 4
    assert final["command"]["command"] == "land" and final["command"]["seq"] > reply.summary["start"]["seq"]
    assert all(v["finished"] and v["progress"] == 1.0 for v in final["vehicles"])


def test_a_tube_exit_fails_the_mission_and_the_numbers_are_reported(gcs: Gcs, client: GcsClient) -> None:
    assert client.upload(mission_toml(), start=True).ok
    starts = _starts(client)
    fleet = Fleet(gcs.mavlink_port, list(starts))
    try:
        # vehicle 2 swerves 2 m sideways between x = 5 and x = 7 (the tube radius is 1.5 m)
        fly(fleet, starts, to_x=LENGTH_M + 0.3, lateral={2: lambda x: 2.0 if 5.0 < x < 7.0 else 0.0})
        final = client.wait("line", timeout_s=10.0)
    finally:
        fleet.close()
    result = final["result"]
    assert final["phase"] == "failed" and result["completed"] is False
    assert result["tube_exits"] == 1 and result["min_boundary_clearance_m"] < 0
    assert result["pass_through_time_s"] > 0  # failed, but every vehicle passed: still reported
    assert [f["kind"] for f in result["failures"]] == ["tube_exit"]
    assert final["command"]["command"] == "land"


def test_a_restarted_daemon_recovers_the_mission_and_resumes_tracking(tmp_path: Path) -> None:
    g = Gcs(tmp_path / "data").start()
    fleet = None
    try:
        with g.client() as c:
            reply = c.upload(mission_toml(), start=True)
            starts = _starts(c)
            status_before = c.status()
            fleet = Fleet(g.mavlink_port, list(starts))
            # vehicles 1 and 2 brush past each other (0.45 m < 2 r_p) before the restart
            close = dict(starts)
            close[2] = (starts[1][0] + 0.45, starts[1][1])
            assert wait_for(lambda: fleet.send(close) or c.status()["monitor"]["conflicts"] == 1)
        g.stop()
        g.start()
        with g.client() as c:
            after = c.status()
            assert (after["mission_id"], after["version"], after["phase"], after["started_at"]) == (
                "line", 1, "flying", status_before["started_at"])
            assert after["command"]["seq"] == reply.summary["start"]["seq"]  # nothing re-issued
            assert c.plan().version == 1
            assert after["monitor"]["conflicts"] == 1
            assert after["monitor"]["min_separation_m"] == pytest.approx(0.45, abs=1e-3)
            fly(fleet, starts, to_x=LENGTH_M + 0.3)
            final = c.wait("line", timeout_s=10.0)
        assert final["phase"] == "failed"  # the conflict before the restart still counts
        assert final["result"]["conflicts"] == 1 and final["result"]["finished"] == 4
    finally:
        if fleet is not None:
            fleet.close()
        g.stop()


def test_mission_times_out_when_vehicles_never_finish(tmp_path: Path) -> None:
    g = Gcs(tmp_path / "data", mission_timeout_s=1.0).start()
    try:
        with g.client() as c:
            assert c.upload(mission_toml(), start=True).ok
            final = c.wait("line", timeout_s=10.0)
        assert final["phase"] == "failed"
        assert [f["kind"] for f in final["result"]["failures"]] == ["time_limit"]
    finally:
        g.stop()


def test_planning_runs_off_the_zenoh_callback_thread(gcs: Gcs, client: GcsClient) -> None:
    """While an upload is being planned, status queries are still answered."""
    answered: list[float] = []
    done = threading.Event()

    def poll() -> None:
        with gcs.client() as c:
            while not done.is_set():
                c.status()
                answered.append(time.monotonic())

    t = threading.Thread(target=poll)
    t.start()
    try:
        assert wait_for(lambda: answered)
        n_before = len(answered)
        text = Path(__file__).resolve().parents[3].joinpath("configs", "paper_table2.toml").read_text()
        text = text.replace("count = 20", "count = 6")  # PIO-planned: takes a while
        reply = client.upload(text)
        n_during = len(answered) - n_before
    finally:
        done.set()
        t.join()
    assert reply.ok, reply
    assert reply.summary["planner"] and reply.summary["path_length_m"] > 7.0
    assert n_during >= 2


# ============================================================================ with the simulator
def test_the_monitor_tracks_the_simulators_own_telemetry(gcs: Gcs, client: GcsClient) -> None:
    """vehicle_sim's vehicles (real MAVLink on the GCS port) show up in status and tlogs."""
    from pymavlink import mavutil

    from columba.vehicle_sim.config import SimConfig
    from columba.vehicle_sim.server import SimServer

    assert client.upload(mission_toml(count=3)).ok
    starts = _starts(client)
    base = free_port(socket.SOCK_DGRAM)
    # the plan's start positions, in NED (north = y, east = x), on the ground
    initial = tuple((y, x, 0.0) for x, y in (starts[i] for i in (1, 2, 3)))
    sim = SimServer(SimConfig(count=3, base_port=base, gcs_port=gcs.mavlink_port, initial_positions_ned=initial))
    sim.start()
    try:
        def seen() -> list[dict[str, Any]]:
            vs = client.status()["vehicles"]
            return vs if all(v["xy"] is not None and v["armed"] is not None for v in vs) else []

        vehicles = wait_for(seen, timeout_s=10.0)
        assert vehicles, "no telemetry from the simulator reached the monitor"
    finally:
        sim.stop()
        sim.close()
    for v in vehicles:
        assert v["xy"] == pytest.approx(list(starts[v["sysid"]]), abs=1e-3)
        assert v["altitude_m"] == pytest.approx(0.0, abs=0.05) and v["armed"] is False
        assert v["telemetry_age_s"] < 2.0 and not v["lost"]
    gcs.stop()  # flush and close the tlogs
    for sysid in (1, 2, 3):
        log = mavutil.mavlink_connection(str(gcs.config.resolved_tlog_dir / f"vehicle-{sysid:03d}.tlog"))
        kinds = set()
        while (msg := log.recv_match()) is not None:
            assert msg.get_srcSystem() == sysid
            kinds.add(msg.get_type())
        log.close()
        assert {"HEARTBEAT", "LOCAL_POSITION_NED"} <= kinds


def test_a_mission_whose_every_vehicle_is_lost_fails_without_waiting_for_the_time_limit(
        gcs: Gcs, client: GcsClient) -> None:
    assert client.upload(mission_toml(count=2), start=True).ok
    starts = _starts(client)
    fleet = Fleet(gcs.mavlink_port, list(starts))

    def heard() -> bool:
        return all(v["telemetry_age_s"] is not None for v in client.status()["vehicles"])

    try:
        assert wait_for(lambda: fleet.send(starts) or heard())
        # then silence: both vehicles go quiet mid-mission
        final = client.wait("line", timeout_s=8.0)
    finally:
        fleet.close()
    assert final["phase"] == "failed"
    kinds = [f["kind"] for f in final["result"]["failures"]]
    assert kinds.count("lost_vehicle") == 2 and kinds[-1] == "all_vehicles_lost"
    assert final["result"]["lost_vehicles"] == [1, 2]


# ============================================================================ deployment
def test_a_daemon_joining_an_existing_router_sees_agents_that_were_already_up(tmp_path: Path) -> None:
    """The multi-machine set-up: a separate router (standing in for zenohd), the daemon as
    its client; agents announced before the daemon started are seen at once (history)."""
    router_ep = f"tcp/127.0.0.1:{free_port()}"
    files = ensure_security_files(tmp_path / "data" / "security")  # the router's config, as zenohd's router.json5
    router = open_session(secured_router(ZenohSettings(mode="router", listen=[router_ep]), files))
    agent = open_session(ZenohSettings.client_of(router_ep).with_auth("agent-4", files.credentials.password("agent-4")))
    token = agent.liveliness().declare_token(Keys().agent_alive(4))
    daemon = GcsDaemon(load_config(overrides={
        "data_dir": str(tmp_path / "data"), "zenoh": {"connect": [router_ep]}, "mavlink": {"port": 0},
    }))
    assert daemon.config.zenoh.settings().mode == "client"
    daemon.start()
    try:
        with GcsClient.connect(router_ep, credentials=files.credentials) as c:  # the operator reaches the daemon through the router
            assert c.upload(mission_toml(count=4)).ok
            v4 = next(v for v in c.status()["vehicles"] if v["sysid"] == 4)
            assert v4["up"] and not v4["lost"]
            late = SwarmPlan.model_validate(query_json(agent, Keys().plan_current))
            assert late.mission_id == "line" and len(late.vehicles) == 4
    finally:
        daemon.stop()
        token.undeclare()
        agent.close()
        router.close()
