"""A mesh of Zenoh routers: the ground station's (A) and two sites' (B, C), on loopback.

What must hold across the mesh: the agents at one site hear the neighbours at the other
on their partitioned state keys (their cell subscriptions propagate router to router),
the ground station hears every state, the GCS's signed plan and swarm command reach the
agents behind the other routers, and access control holds at the site routers: an
agent's credentials still cannot speak for another vehicle.  Each router authenticates
the others with Columba's dictionary and applies Columba's access control, as
``router.json5`` does for a stock ``zenohd`` (README, "Several sites: a router mesh").
"""

from __future__ import annotations

import socket
import time
from pathlib import Path

import pytest

from columba.gcs.agent.agent import Heard
from columba.gcs.agent.interest import Interest, StatePublisher
from columba.gcs.protocol import FLAG_OFFBOARD, AgentState, Keys, SwarmCommand
from columba.gcs.security import Verifier, agent_user, ensure_security_files, secured_router
from columba.gcs.zenoh_session import ZenohSettings, open_session


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def mesh(tmp_path: Path):
    files = ensure_security_files(tmp_path / "security", agents=16)
    eps = {name: f"tcp/127.0.0.1:{_free_port()}" for name in "ABC"}
    opened = []
    # the ground station's router has a fixed Zenoh id (from a JSON5 file, as the daemon's
    # --zenoh-config gives it): the site routers connect to it and grant it by that id
    gcs_zid = "c01ba0000000000000000000000000a1"
    (tmp_path / "gcs-router.json5").write_text(f'{{ id: "{gcs_zid}" }}')

    def router(name: str, connect: list[str]):
        settings = ZenohSettings(mode="router", listen=[eps[name]], connect=connect,
                                 config_file=tmp_path / "gcs-router.json5" if not connect else None)
        s = open_session(secured_router(settings, files, upstream=[gcs_zid] if connect else ()))
        opened.append(s)
        return s

    def client(name: str, user: str):
        s = open_session(ZenohSettings.client_of(eps[name]).with_auth(user, files.credentials.password(user)))
        opened.append(s)
        return s

    gcs = router("A", [])
    router("B", [eps["A"]])
    router("C", [eps["A"]])
    try:
        yield gcs, client, files
    finally:
        for s in reversed(opened):
            s.close()


def test_states_plans_and_commands_cross_a_mesh_of_routers(mesh, wait_for) -> None:
    gcs, client, files = mesh
    keys = Keys()
    signer = files.signer()
    # the ground station (router A's own session, as the daemon hosts it) hears every state
    at_gcs: dict[int, AgentState] = {}
    decl = [gcs.declare_subscriber(keys.state_any, lambda s: at_gcs.__setitem__(
        Keys.sysid_of(str(s.key_expr)), AgentState.decode(s.payload.to_bytes())))]
    body = '{"hello": "plan"}'
    decl.append(gcs.declare_queryable(keys.plan_current, lambda q: q.reply(
        keys.plan_current, body, attachment=signer.sign(keys.plan_current, body))))
    # vehicle 5 behind router B, vehicle 6 behind router C, 3 m apart: each hears the
    # other on its cell subscription, through A
    heard = {5: Heard(), 6: Heard()}
    interests, pubs, commands = {}, {}, {5: [], 6: []}
    verifier = Verifier(files.credentials.gcs_public_key)
    pos = {5: (1.0, 1.0), 6: (4.0, 1.0)}
    for vid, site in ((5, "B"), (6, "C")):
        s = client(site, agent_user(vid))
        it = interests[vid] = Interest(s, keys, heard[vid], [vid])
        it.radius_m = 9.0
        it.moved(vid, pos[vid])
        pubs[vid] = StatePublisher(s, keys, vid)
        decl.append(s.declare_subscriber(keys.swarm_command, lambda smp, vid=vid: commands[vid].append(
            SwarmCommand.model_validate_json(smp.payload.to_bytes())) if verifier.check_sample(smp) else None))
    # agent-5's credentials try to speak for vehicle 7 at site B
    rogue = pubs[5]._session
    time.sleep(0.5)  # declarations cross the mesh
    for k in range(10):
        now = time.time()
        for vid in (5, 6):
            pubs[vid].put(AgentState(vid, now, pos[vid], (0.0, 0.0), pos[vid], 0.0, FLAG_OFFBOARD).encode())
        rogue.put(keys.state_at(7, (2.0, 1.0)), AgentState(7, now, (2.0, 1.0), (0.0, 0.0), (2.0, 1.0)).encode())
        time.sleep(0.05)
    wait_for(lambda: set(at_gcs) >= {5, 6} and all(heard[a].stamp[b] > 0 for a, b in ((5, 6), (6, 5))), 3.0)
    assert set(at_gcs) >= {5, 6}
    assert [heard[a].stamp[b] > 0 for a, b in ((5, 6), (6, 5))] == [True, True]
    assert 7 not in at_gcs and heard[6].stamp[7] == float("-inf")  # refused at router B
    # the GCS's signed command reaches both sites; the plan query is answered across the mesh
    cmd = SwarmCommand(seq=1, mission_id="mesh", command="hold", issued_at=time.time()).model_dump_json()
    gcs.put(keys.swarm_command, cmd, attachment=signer.sign(keys.swarm_command, cmd))
    assert wait_for(lambda: all(c and c[-1].command == "hold" for c in commands.values()), 3.0)
    replies = [r.ok for r in client("C", agent_user(6)).get(keys.plan_current, timeout=2.0) if r.ok is not None]
    assert [r.payload.to_bytes().decode() for r in replies if verifier.check_sample(r)] == [body]
    for d in decl:
        d.undeclare()
    for p in pubs.values():
        p.undeclare()
    for it in interests.values():
        it.undeclare()
