"""The web view's server in a real daemon (in-process, real sockets): viewing needs no
token, the controls need the operator's and without it nothing happens to the swarm; an
invalid mission's error names the field; the WebSocket feed shows a vehicle where the
daemon's MAVLink monitor has it (real UDP MAVLink in)."""

from __future__ import annotations

import asyncio
import json
import socket
import stat
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import pytest

from columba.gcs.daemon.config import load_config
from columba.gcs.daemon.service import GcsDaemon
from columba.gcs.harness import free_tcp_port
from columba.gcs.web.auth import MISSING, WRONG, OperatorAuth

MISSION = """
id = "web-test"
[environment]
bounds = [-5.0, 25.0, -6.0, 6.0]
[route]
start = [0.0, 0.0]
goal = [20.0, 0.0]
[tube]
given = { centerline = [[0.0, 0.0], [20.0, 0.0]], radius = [3.0, 3.0] }
[swarm]
count = 2
formation = { spacing_m = 0.8 }
"""


def test_operator_auth_refuses_missing_and_wrong_secrets() -> None:
    auth = OperatorAuth("tok-123", password="op-pass")
    assert auth.check({}).status == 401 and auth.check({}).message == MISSING
    assert auth.check({"Authorization": "Bearer nope"}).status == 403
    assert auth.check({"Authorization": "Bearer nope"}).message == WRONG
    assert auth.check({"Authorization": "Bearer "}).status == 401
    assert auth.check({"Authorization": "Bearer tok-123"}) is None
    assert auth.check({"Authorization": "bearer op-pass"}) is None  # the operator's password too
    assert auth.check({"X-Columba-Token": "tok-123"}) is None
    assert OperatorAuth("tok-123").check({"Authorization": "Bearer "}).status == 401
    assert OperatorAuth("tok-123").check({"Authorization": "Basic tok-123"}).status == 401


def _call(url: str, body: Any = None, token: str | None = None, raw: bytes | None = None) -> tuple[int, Any, Any]:
    data = raw if raw is not None else (json.dumps(body).encode() if body is not None else None)
    req = urllib.request.Request(url, data=data, method="POST" if data is not None else "GET")
    if token is not None:
        req.add_header("Authorization", f"Bearer {token}")
    try:
        with urllib.request.urlopen(req, timeout=30) as res:
            payload = res.read()
            return res.status, json.loads(payload) if "json" in res.headers.get("Content-Type", "") else payload, res.headers
    except urllib.error.HTTPError as err:
        return err.code, json.loads(err.read()), err.headers


@pytest.fixture
def daemon(tmp_path: Path) -> Any:
    d = GcsDaemon(load_config(overrides={
        "data_dir": str(tmp_path / "data"), "zenoh": {"listen": [f"tcp/127.0.0.1:{free_tcp_port()}"]},
        "mavlink": {"port": 0}, "web": {"port": 0},
    }))
    d.start()
    web = d.start_web()
    assert web is not None
    try:
        yield d, web
    finally:
        web.stop()
        d.stop()


def test_controls_need_the_operator_token_viewing_does_not(daemon: Any) -> None:
    d, web = daemon
    url = web.url
    info = json.loads((d.config.data_dir / "web.json").read_text())
    assert info == {"url": url, "token": web.auth.token}
    assert stat.S_IMODE((d.config.data_dir / "web.json").stat().st_mode) == 0o600

    code, page, headers = _call(url)
    assert code == 200 and b"/static/app.js" in page and "default-src 'self'" in headers["Content-Security-Policy"]
    assert _call(url + "static/app.js")[0] == 200
    assert _call(url + "api/status")[1]["phase"] == "idle"

    # no token, a wrong one: refused, nothing uploaded
    code, body, _ = _call(f"{url}api/upload?name=m.toml", raw=MISSION.encode())
    assert (code, body["ok"], body["error"]) == (401, False, MISSING)
    code, body, _ = _call(f"{url}api/upload?name=m.toml", raw=MISSION.encode(), token="guess")
    assert (code, body["error"]) == (403, WRONG)
    assert d.status()["phase"] == "idle"

    # an invalid mission: the daemon's error, naming the file and the field
    bad = MISSION.replace("count = 2", "count = 2\ncolour = 'red'")
    code, body, _ = _call(f"{url}api/upload?name=bad.toml", raw=bad.encode(), token=web.auth.token)
    assert code == 422 and body["field"] == "swarm.colour" and "bad.toml" in body["error"], body
    code, body, _ = _call(f"{url}api/upload?name=bin.toml", raw=b"\xff\xfe\x00garbage", token=web.auth.token)
    assert code == 422 and "bin.toml" in body["error"] and "UTF-8" in body["error"], body

    code, body, _ = _call(f"{url}api/upload?name=m.toml", raw=MISSION.encode(), token=web.auth.token)
    assert code == 200 and body["ok"] and body["mission_id"] == "web-test", body
    assert d.status()["phase"] == "planned"
    commands_before = len(d.store.commands())

    for token in (None, "guess"):
        code, body, _ = _call(url + "api/command", {"command": "start"}, token=token)
        assert code in (401, 403) and not body["ok"]
    assert d.status()["phase"] == "planned" and len(d.store.commands()) == commands_before  # nothing happened

    code, body, _ = _call(url + "api/command", {"command": "start"}, token=web.auth.token)
    assert code == 200 and body["phase"] == "flying", body
    password = d.security.credentials.password("operator")
    code, body, _ = _call(url + "api/command", {"command": "hold"}, token=password)  # the operator's password too
    assert code == 200 and body["phase"] == "holding", body
    assert d.status()["command"]["command"] == "hold"
    code, body, _ = _call(url + "api/command", {"command": "abort"}, token=web.auth.token)
    assert code == 200 and body["phase"] == "aborted", body
    code, body, _ = _call(url + "api/command", {"command": "start"}, token=web.auth.token)
    assert code == 409 and "aborted" in body["error"], body  # refused by the phase table, said why
    code, body, _ = _call(url + "api/command", {"command": "explode"}, token=web.auth.token)
    assert code == 400 and "start, hold, land, abort" in body["error"]


def _mavlink_frames(sysid: int, east_m: float, north_m: float) -> list[bytes]:
    from pymavlink.dialects.v20 import common as mavlink2

    from columba.planner.mission.frames import DEFAULT_ANCHOR

    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
    lat, lon, alt = DEFAULT_ANCHOR.to_mavlink()  # the vehicle's EKF origin at the plan's anchor
    return [mav.heartbeat_encode(2, 12, 129, 6 << 16, 4).pack(mav),
            mav.gps_global_origin_encode(lat, lon, alt).pack(mav),
            mav.local_position_ned_encode(1, north_m, east_m, -5.0, 0.0, 0.0, 0.0).pack(mav)]


def test_the_feed_shows_a_vehicle_where_the_monitor_has_it(daemon: Any) -> None:
    import aiohttp

    d, web = daemon
    assert d.upload(MISSION).ok
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as vehicle:
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:  # until the monitor has mapped it (origin heard)
            for frame in _mavlink_frames(2, east_m=3.21, north_m=-0.87):
                vehicle.sendto(frame, ("127.0.0.1", d.mavlink_port))
            xy = next(v["xy"] for v in d.status()["vehicles"] if v["sysid"] == 2)
            if xy is not None:
                break
            time.sleep(0.1)
        assert xy == pytest.approx([3.21, -0.87], abs=0.01)

        async def watch() -> tuple[dict[str, Any], dict[str, Any]]:
            async with aiohttp.ClientSession() as http, http.ws_connect(web.url + "ws") as ws:
                scene = json.loads((await ws.receive()).data)
                while True:
                    msg = json.loads((await asyncio.wait_for(ws.receive(), 5.0)).data)
                    if msg["type"] == "scene":
                        scene = msg
                    elif msg["type"] == "frame" and msg.get("x") and msg["x"][1] is not None:
                        return scene, msg

        scene, frame = asyncio.run(watch())
    assert scene["mission_id"] == "web-test" and [v["sysid"] for v in scene["vehicles"]] == [1, 2]
    assert scene["tubes"][0]["active"] and scene["bounds"] == [-5.0, 25.0, -6.0, 6.0]
    assert frame["x"][0] is None  # vehicle 1 never spoke
    assert (frame["x"][1] / 100, frame["y"][1] / 100) == pytest.approx(tuple(xy), abs=0.01)
    assert frame["lq"][1] == 100 or frame["lq"][1] == -1
    status = d.status()
    assert frame["safety"]["count"] == status["monitor"]["count"] == 2


def test_a_new_plan_version_is_on_the_page_within_one_update(daemon: Any) -> None:
    import aiohttp

    d, web = daemon
    planned = (Path(__file__).resolve().parents[3] / "configs" / "paper_table2.toml").read_text()
    assert d.upload(planned).ok  # a planned tube (a given one is not replanned)

    async def watch() -> tuple[dict[str, Any], list[str], Any]:
        async with aiohttp.ClientSession() as http, http.ws_connect(web.url + "ws") as ws:
            first = json.loads((await ws.receive()).data)
            assert first["version"] == 1
            loop = asyncio.get_running_loop()
            reply = await loop.run_in_executor(None, lambda: d.replan("obstacle", obstacle=(4.0, 8.6, 0.3)))
            seen: list[str] = []
            for _ in range(20):  # what the page gets after the daemon answered the update
                msg = json.loads((await asyncio.wait_for(ws.receive(), 5.0)).data)
                seen.append(msg["type"])
                if msg["type"] == "scene" and msg["version"] == 2:
                    return msg, seen, reply
            raise AssertionError(f"no scene of v2 after {seen} ({reply})")

    scene, seen, reply = asyncio.run(watch())
    assert reply.ok and reply.version == 2, reply
    assert seen.count("frame") <= 1, seen  # at most the update already on its way
    assert [(t["version"], t["active"]) for t in scene["tubes"]] == [(2, True), (1, False)]  # v1 faded
    assert [4.0, 8.6, 0.3] in scene["obstacles"]["discs"]


def test_a_taken_web_port_leaves_the_daemon_serving_without_the_view(tmp_path: Path,
                                                                    caplog: pytest.LogCaptureFixture) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        d = GcsDaemon(load_config(overrides={
            "data_dir": str(tmp_path / "data"), "zenoh": {"listen": [f"tcp/127.0.0.1:{free_tcp_port()}"]},
            "mavlink": {"port": 0}, "web": {"port": port},
        }))
        d.start()
        try:
            assert d.start_web() is None
            assert f"cannot listen on http://127.0.0.1:{port}" in caplog.text
            assert d.upload(MISSION).ok  # the daemon itself serves on
        finally:
            d.stop()
