"""An outsider on the Zenoh network, against the real daemon (its router, its access
control, its signatures), with plain ``zenoh`` sessions as the outsider (not Columba code).

What must hold: without credentials nobody connects; with one agent's credentials nobody
can speak for another vehicle, command the swarm, answer the GCS's queries or send the
daemon commands; what the GCS says is signed, and a forgery is told apart.
"""

from __future__ import annotations

import json
import os
import stat
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from columba.gcs.client import GcsClient
from columba.gcs.daemon.config import load_config
from columba.gcs.daemon.service import GcsDaemon
from columba.gcs.harness import free_tcp_port
from columba.gcs.protocol import AgentState, Keys, SwarmCommand
from columba.gcs.security import Credentials, Verifier


def mission_toml(count: int = 4) -> str:
    return f"""
id = "line"
name = "straight"
[environment]
bounds = [-2.0, 16.0, -5.0, 5.0]
[route]
start = [0.0, 0.0]
goal = [12.0, 0.0]
[tube]
given = {{ centerline = [[0.0, 0.0], [12.0, 0.0]], radius = [2.0, 2.0] }}
[swarm]
count = {count}
altitude_m = 3.0
"""


_STATE = struct.Struct("<HHd9f")  # the documented wire format, packed by hand as an outsider would


def plain_session(endpoint: str, user: str | None = None, password: str | None = None):
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if user is not None:
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    return zenoh.open(conf)


@pytest.fixture
def served(tmp_path: Path):
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    daemon = GcsDaemon(load_config(overrides={
        "data_dir": str(tmp_path / "data"), "zenoh": {"listen": [endpoint]}, "mavlink": {"port": 0},
    }))
    daemon.start()
    creds_path = tmp_path / "data" / "security" / "credentials.json"
    sessions: list = []
    try:
        yield endpoint, daemon, Credentials.load(creds_path), creds_path, sessions
    finally:
        for s in sessions:
            s.close()
        daemon.stop()


def test_without_credentials_or_with_a_wrong_password_nobody_connects(served) -> None:
    endpoint, _daemon, creds, _path, _ = served
    with pytest.raises(zenoh.ZError):
        plain_session(endpoint)
    with pytest.raises(zenoh.ZError):
        plain_session(endpoint, "agent-5", creds.password("agent-5") + "x")
    with pytest.raises(zenoh.ZError):
        plain_session(endpoint, "stranger", "guess")


def test_an_agents_credentials_speak_only_for_that_agent(served) -> None:
    endpoint, daemon, creds, creds_path, sessions = served
    with GcsClient.connect(endpoint, credentials=creds_path) as op:
        assert op.upload(mission_toml(count=4)).ok
        assert op.command("start", "line")["ok"]
    seq_before = daemon.status()["command"]["seq"]
    # an observer with an identity of its own: what reaches the network's subscribers
    seen: list[tuple[str, bytes]] = []
    observer = plain_session(endpoint, "agent-2", creds.password("agent-2"))
    sessions.append(observer)
    observer.declare_subscriber("columba/**", lambda s: seen.append((str(s.key_expr), s.payload.to_bytes())))
    insider = plain_session(endpoint, "agent-5", creds.password("agent-5"))
    sessions.append(insider)
    time.sleep(0.5)
    now = time.time()
    own = _STATE.pack(5, 2, now, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.5, 0.0, 0.0)
    forged = _STATE.pack(14, 2, now + 86400.0, 50.0, 50.0, 0.0, 0.0, 50.0, 50.0, 0.0, 0.0, 0.0)
    insider.put("columba/state/0_0/5", own)  # its own key (any cell): allowed
    insider.put("columba/state/6_6/14", forged)  # another vehicle's: denied by the router
    insider.put("columba/state/6_6/moved/14", forged)  # nor its handover copy
    insider.put("columba/alive/agent/14", b"")  # (a put there is no token either)
    hold = {"seq": 2**62, "mission_id": "line", "command": "hold", "issued_at": now}
    insider.put("columba/swarm/command", json.dumps(hold))
    insider.put("columba/plan/line/v9", b"{}")
    token = insider.liveliness().declare_token("columba/alive/agent/14")
    # its own command to the daemon: no answer reaches it, the daemon does nothing
    replies = list(insider.get("columba/mission/command", payload=json.dumps({"command": "abort"}), timeout=1.5))
    # it answers the operator's status queries itself: the operator does not take it
    impostor = insider.declare_queryable(
        "columba/mission/status", lambda q: q.reply(str(q.key_expr), json.dumps({"phase": "completed"})))
    time.sleep(0.5)
    keys = [k for k, _ in seen]
    assert "columba/state/0_0/5" in keys  # the positive control: the router carries what is allowed
    assert not any(k.endswith("/14") and k.startswith("columba/state/") for k in keys)
    commands = [SwarmCommand.model_validate_json(b) for k, b in seen if k == "columba/swarm/command"]
    assert all(c.seq <= seq_before for c in commands)  # only the daemon's own, republished each second
    assert not any(k.startswith("columba/plan/") for k in keys)
    assert [r for r in replies if r.ok is not None] == []
    tokens = [str(r.ok.key_expr) for r in observer.liveliness().get("columba/alive/**", timeout=1.0) if r.ok]
    assert "columba/alive/agent/14" not in tokens
    with GcsClient.connect(endpoint, credentials=creds_path) as op:
        status = op.status()
        assert status["phase"] == "flying" and status["command"]["seq"] == seq_before  # nothing obeyed
        ack = op.command("hold", "line")  # the operator keeps command
        assert ack["ok"] and ack["seq"] > seq_before
    token.undeclare()
    impostor.undeclare()


def test_the_daemon_signs_what_it_says_and_a_forgery_is_told_apart(served) -> None:
    endpoint, _daemon, creds, creds_path, sessions = served
    with GcsClient.connect(endpoint, credentials=creds_path) as op:
        assert op.upload(mission_toml(count=4)).ok
        assert op.command("start", "line")["ok"]
    verifier = Verifier(creds.gcs_public_key)
    agent = plain_session(endpoint, "agent-1", creds.password("agent-1"))
    sessions.append(agent)
    replies = [r.ok for r in agent.get("columba/swarm/command", timeout=2.0) if r.ok is not None]
    assert len(replies) == 1 and verifier.check_sample(replies[0])
    body = replies[0].payload.to_bytes()
    sig = replies[0].attachment.to_bytes()
    assert SwarmCommand.model_validate_json(body).command == "start"
    forged = body.replace(b'"start"', b'"abort"')
    assert not verifier.valid("columba/swarm/command", forged, sig)  # another payload
    assert not verifier.valid("columba/fleet/lost", body, sig)  # another key
    assert not verifier.valid("columba/swarm/command", body, None)  # unsigned


def test_credentials_are_private_and_one_vehicle_gets_only_its_own(served, tmp_path: Path) -> None:
    _endpoint, _daemon, creds, creds_path, _ = served
    for name in ("credentials.json", "users.txt", "gcs_signing.pem"):
        mode = stat.S_IMODE(os.stat(creds_path.parent / name).st_mode)
        assert mode == 0o600, (name, oct(mode))
    assert {"gcs", "operator", "agent-1", "agent-254"} <= set(creds.users)
    out = tmp_path / "agent-7.json"
    proc = subprocess.run([sys.executable, "-m", "columba.gcs.cli", "gcs", "credentials", "--data-dir",
                           str(tmp_path / "data"), "--agent", "7", "--out", str(out)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    one = Credentials.load(out)
    assert set(one.users) == {"agent-7"} and one.users["agent-7"] == creds.users["agent-7"]
    assert one.gcs_public_key == creds.gcs_public_key
    assert stat.S_IMODE(os.stat(out).st_mode) == 0o600
    bad = subprocess.run([sys.executable, "-m", "columba.gcs.cli", "gcs", "credentials", "--data-dir",
                          str(tmp_path / "data"), "--agent", "255", "--out", str(tmp_path / "x.json")],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "agent-255" in bad.stderr


def test_states_the_daemon_refuses_are_counted_per_sender_and_reason(served, wait_for) -> None:
    """Defence in depth behind the router: what an agent's own key may still carry."""
    endpoint, daemon, creds, creds_path, sessions = served
    with GcsClient.connect(endpoint, credentials=creds_path) as op:
        assert op.upload(mission_toml(count=4)).ok
    agent = plain_session(endpoint, "agent-3", creds.password("agent-3"))
    sessions.append(agent)
    now = time.time()
    nan = float("nan")
    good = AgentState(3, now, (1.0, 0.0), (0.5, 0.0), (1.0, 0.0), 1.0).encode()
    agent.put("columba/state/0_0/3", good)
    time.sleep(0.2)
    agent.put("columba/state/0_0/3", _STATE.pack(3, 0, now + 0.1, *([nan] * 9)))
    agent.put("columba/state/0_0/3", AgentState(3, now + 3600, (1.0, 0.0), (0.5, 0.0), (1.0, 0.0)).encode())
    agent.put("columba/state/0_0/3", AgentState(3, now + 0.2, (1.0, 0.0), (90.0, 0.0), (1.0, 0.0)).encode())
    agent.put("columba/state/0_0/3", AgentState(3, now + 0.3, (300.0, 0.0), (0.5, 0.0), (300.0, 0.0)).encode())
    agent.put("columba/state/0_0/3", AgentState(3, now + 0.4, (9.0, 4.0), (0.5, 0.0), (9.0, 4.0)).encode())
    agent.put("columba/state/0_0/3", AgentState(4, now + 0.5, (1.0, 0.0), (0.5, 0.0), (1.0, 0.0)).encode())
    agent.put("columba/state/0_0/3", good)  # a replay of the first
    agent.put("columba/state/0_0/3", b"\x00" * 7)

    def counts():
        return daemon.status()["dropped_states"].get("3", {})

    expected = {"non_finite": 1, "future_stamp": 1, "too_fast": 1, "out_of_area": 1, "teleport": 1,
                "key_mismatch": 1, "not_newer": 1, "malformed": 1}
    assert wait_for(lambda: counts() == expected, 5.0), counts()
