"""``columba sim spawn`` as a user runs it: a real process, real ports, real signals."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.timeout(60)

MISSION = """
id = "cli-sim"
[environment]
bounds = [0, 30, -10, 10]
[route]
start = [0, 0]
goal = [30, 0]
[tube.given]
centerline = [[0, 0], [30, 0]]
radius = [3, 3]
[swarm]
count = 4
[swarm.formation]
spacing_m = 1.0
"""


def _columba() -> list[str]:
    return [sys.executable, "-c", "from columba.gcs.cli import main; main()"]


def _spawn(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([*_columba(), "sim", "spawn", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _ready_line(proc: subprocess.Popen, timeout_s: float = 20.0) -> str:
    assert proc.stdout is not None
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        line = proc.stdout.readline()
        if line:
            return line
        if proc.poll() is not None:
            break
    raise AssertionError(f"no ready line; stderr: {proc.stderr.read() if proc.stderr else ''}")


def test_spawn_from_mission_streams_to_client_and_gcs_ports(tmp_path: Path, make_client, free_ports, wait_until):
    mission = tmp_path / "m.toml"
    mission.write_text(MISSION)
    base = free_ports(6)
    gcs_port = base + 5
    clients = [make_client(port=base + i) for i in range(4)]
    gcs = make_client(port=gcs_port)
    stats = tmp_path / "stats.json"
    proc = _spawn(["--mission", str(mission), "--base-port", str(base), "--gcs-port", str(gcs_port),
                   "--offboard-loss-timeout", "0.5", "--stats-file", str(stats)])
    try:
        line = _ready_line(proc)
        assert "4 vehicles ready" in line and f"{base}-{base + 3}" in line
        for i, c in enumerate(clients):
            hb = c.wait("HEARTBEAT", 5.0)
            assert hb is not None and hb.get_srcSystem() == i + 1
        assert gcs.heartbeats({1, 2, 3, 4}, 5.0) == {1, 2, 3, 4}  # one ground station sees every vehicle
        # start positions: the mission's start formation (plane x -> east, y -> north)
        pos = clients[0].wait("LOCAL_POSITION_NED", 2.0)
        assert pos is not None and abs(pos.z) < 1e-6 and abs(pos.x) < 3.0 and 0.0 <= pos.y < 5.0
        # the answered parameter shows the CLI option reached the vehicle
        from pymavlink.dialects.v20 import common as mavlink

        addr = pos._source_addr
        clients[0].send(mavlink.MAVLink_param_request_read_message(1, 1, b"COM_OF_LOSS_T", -1), addr)
        pv = clients[0].wait("PARAM_VALUE", 2.0)
        assert pv is not None and pv.param_value == pytest.approx(0.5)
        proc.send_signal(signal.SIGUSR1)  # writes the stats file
        data = wait_until(lambda: _json_or_none(stats), 5.0)
        assert data, f"no stats in {stats} after SIGUSR1"
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, err
        assert "stopped" in out
        assert data["count"] == 4 and set(data["vehicles"]) == {"1", "2", "3", "4"}
        assert data["counters"]["handler_errors"] == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_sigint_stops_cleanly(free_ports):
    base = free_ports(3)
    proc = _spawn(["-n", "2", "--base-port", str(base), "--gcs-port", str(base + 2)])
    try:
        assert "2 vehicles ready" in _ready_line(proc)
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=10)
        assert proc.returncode == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.parametrize("args, words", [
    (["--origin", "91,0"], "origin"),
    (["-n", "0"], "count"),
    (["--rate", "BOGUS=3"], "--rate"),
    (["--signing-key", "/nonexistent/key"], "/nonexistent/key"),
    (["--mission", "/nonexistent/m.toml"], "m.toml"),
    (["--geofence-action", "4"], "--geofence-action"),
    (["--geofence-margin", "-1"], "--geofence-margin"),
])
def test_bad_input_exits_2_with_one_line(args, words):
    proc = subprocess.run([*_columba(), "sim", "spawn", *args], capture_output=True, text=True, timeout=30,
                          env={**os.environ, "COLUMBA_LOG": "plain"})
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and words in lines[0], proc.stderr


def _json_or_none(path: Path) -> dict | None:
    """The file's JSON, or None while it is missing or only partly written."""
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None
