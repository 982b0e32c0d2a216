"""``columba mission ...`` and ``columba gcs serve`` as a user runs them: real processes.

Exit status 0 success, 2 invalid mission (one stderr line naming the field), 1 mission
failed in flight (or refused command, or no daemon).  Vehicles are pymavlink senders on
real UDP sockets feeding the daemon's monitor.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from columba.gcs.client import GcsClient
from columba.gcs.daemon.config import load_config
from columba.gcs.daemon.service import GcsDaemon
from columba.planner.mission.frames import DEFAULT_ANCHOR

pytestmark = pytest.mark.timeout(120)

LENGTH_M = 10.0
RESULT_KEYS = ["completed", "pass_through_time_s", "min_separation_m", "conflicts",
               "min_boundary_clearance_m", "tube_exits"]


def mission_toml(count: int = 3) -> str:
    return f"""
id = "cli-line"
[environment]
bounds = [-2.0, 14.0, -5.0, 5.0]
[route]
start = [0.0, 0.0]
goal = [{LENGTH_M}, 0.0]
[tube]
given = {{ centerline = [[0.0, 0.0], [{LENGTH_M}, 0.0]], radius = [1.5, 1.5] }}
[swarm]
count = {count}
altitude_m = 3.0
"""


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def columba(*args: str) -> list[str]:
    exe = Path(sys.executable).with_name("columba")
    return [str(exe), *args] if exe.exists() else [sys.executable, "-m", "columba.gcs.cli", *args]


class Gcs:
    def __init__(self, data_dir: Path) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.daemon = GcsDaemon(load_config(overrides={
            "data_dir": str(data_dir), "zenoh": {"listen": [self.endpoint]}, "mavlink": {"port": 0},
        }))

    @property
    def credentials_path(self) -> Path:
        return self.daemon.config.resolved_security_dir / "credentials.json"

    def run(self, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
        return subprocess.run(columba("mission", "--connect", self.endpoint, "--credentials", str(self.credentials_path),
                                      *args), capture_output=True, text=True, timeout=timeout)

    def popen(self, *args: str) -> subprocess.Popen[str]:
        return subprocess.Popen(columba("mission", "--connect", self.endpoint, "--credentials",
                                        str(self.credentials_path), *args),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.fixture
def gcs(tmp_path: Path):
    g = Gcs(tmp_path / "data")
    g.daemon.start()
    try:
        yield g
    finally:
        g.daemon.stop()


@pytest.fixture
def mission_file(tmp_path: Path) -> Path:
    path = tmp_path / "line.toml"
    path.write_text(mission_toml())
    return path


@pytest.fixture
def fly_when_started(gcs: Gcs, wait_for):
    """``fly_when_started(swerve=False)`` -> a thread: once the mission flies, it moves the
    vehicles along the tube past the finish (if it never flies, nothing moves and the
    test's own wait fails); ``swerve`` takes vehicle 1 out of the tube on the way."""

    def start(*, swerve: bool = False) -> threading.Thread:
        def run() -> None:
            if not wait_for(lambda: gcs.daemon.status()["phase"] == "flying", 30.0):
                return
            with GcsClient.connect(gcs.endpoint, credentials=gcs.credentials_path) as client:
                plan = client.plan()
            port = gcs.daemon.mavlink_port
            socks = {v.sysid: socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for v in plan.vehicles}
            mavs = {i: mavlink2.MAVLink(None, srcSystem=i, srcComponent=1) for i in socks}
            try:
                for k in itertools.count():
                    done = True
                    for v in plan.vehicles:
                        x = v.start_xy[0] + 0.1 * k
                        y = v.start_xy[1] + (2.0 if swerve and v.sysid == 1 and 4 < x < 6 else 0.0)
                        done = done and x > LENGTH_M + 0.3
                        frame = mavs[v.sysid].local_position_ned_encode(k, y, x, -3.0, 0, 5.0, 0).pack(mavs[v.sysid])
                        # its EKF origin is the mission anchor: local NED is the plane's
                        frame += mavs[v.sysid].gps_global_origin_encode(*DEFAULT_ANCHOR.to_mavlink()).pack(mavs[v.sysid])
                        socks[v.sysid].sendto(frame, ("127.0.0.1", port))
                    time.sleep(0.02)
                    if done:
                        return
            finally:
                for s in socks.values():
                    s.close()

        t = threading.Thread(target=run, daemon=True)
        t.start()
        return t

    return start


# ============================================================================ upload
def test_upload_prints_a_summary_and_json(gcs: Gcs, mission_file: Path) -> None:
    proc = gcs.run("upload", str(mission_file))
    assert proc.returncode == 0, proc.stderr
    assert "mission cli-line v1 planned: 3 vehicles" in proc.stdout
    proc = gcs.run("upload", str(mission_file), "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert (out["mission_id"], out["version"], out["summary"]["unchanged"]) == ("cli-line", 1, True)


def test_an_invalid_mission_exits_2_with_one_line_naming_the_field(gcs: Gcs, tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(mission_toml().replace("count = 3", "count = -1"))
    proc = gcs.run("upload", str(bad), "--start", "--wait")
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and str(bad) in lines[0] and "swarm.count" in lines[0]
    missing = gcs.run("upload", str(tmp_path / "nope.toml"))
    assert missing.returncode == 2 and "nope.toml" in missing.stderr
    assert gcs.daemon.status()["phase"] == "idle"  # nothing stored


def test_upload_start_wait_exits_0_with_the_result(gcs: Gcs, mission_file: Path, fly_when_started) -> None:
    flight = fly_when_started()
    proc = gcs.run("upload", str(mission_file), "--start", "--wait", "--timeout", "60")
    flight.join(timeout=30)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    lines = proc.stdout.splitlines()
    assert any(line.startswith("flying | [") for line in lines)  # plain progress lines (not a tty)
    assert "mission cli-line: completed" in proc.stdout
    table = {line.split()[0]: line.split()[1] for line in lines if line.startswith("  ") and len(line.split()) >= 2}
    assert table["completed"] == "True" and table["conflicts"] == "0" and table["tube_exits"] == "0"
    assert float(table["min_separation_m"]) >= 0.8 - 1e-3  # the formation spacing, never closed
    assert float(table["pass_through_time_s"]) > 0


def test_upload_wait_json_reports_a_failed_flight_and_exits_1(gcs: Gcs, mission_file: Path, fly_when_started) -> None:
    flight = fly_when_started(swerve=True)
    proc = gcs.run("upload", str(mission_file), "--start", "--wait", "--json")
    flight.join(timeout=30)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    out = json.loads(proc.stdout)
    assert out["phase"] == "failed"
    assert all(key in out["result"] for key in RESULT_KEYS)
    assert out["result"]["completed"] is False and out["result"]["tube_exits"] == 1
    assert out["result"]["conflicts"] == 0


# ============================================================================ status and commands
def test_status_and_commands(gcs: Gcs, mission_file: Path) -> None:
    proc = gcs.run("status", "--json")
    assert proc.returncode == 0 and json.loads(proc.stdout)["phase"] == "idle"
    assert gcs.run("upload", str(mission_file)).returncode == 0
    start = gcs.run("start")
    assert start.returncode == 0 and "flying" in start.stdout
    hold = gcs.run("hold")
    assert hold.returncode == 0 and "holding" in hold.stdout
    status = json.loads(gcs.run("status", "--json").stdout)
    assert (status["mission_id"], status["phase"], len(status["vehicles"])) == ("cli-line", "holding", 3)
    human = gcs.run("status")
    assert human.returncode == 0 and "mission cli-line v1: holding" in human.stdout
    abort = gcs.run("abort")
    assert abort.returncode == 0 and "aborted" in abort.stdout
    assert gcs.daemon.status()["command"]["command"] == "abort"
    again = gcs.run("start")  # an aborted mission is not restarted by accident
    assert again.returncode == 1 and "cannot start" in again.stderr


def test_no_daemon_exits_1(tmp_path: Path, mission_file: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.run(columba("mission", "--connect", endpoint, "--insecure", "upload", str(mission_file)),
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert "security is OFF" in lines[0]  # --insecure is said, every time
    assert len(lines) == 2 and endpoint in lines[1]


# ============================================================================ the real service
def test_gcs_serve_as_a_process(tmp_path: Path, mission_file: Path, wait_for) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    data = tmp_path / "served"
    mav_port = free_port(socket.SOCK_DGRAM)
    daemon = subprocess.Popen(
        columba("gcs", "serve", "--data-dir", str(data), "--zenoh-listen", endpoint,
                "--mavlink-port", str(mav_port)),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        def upload() -> subprocess.CompletedProcess[str]:
            # the daemon's first start generates the credentials it prints
            return subprocess.run(columba("mission", "--connect", endpoint, "--credentials",
                                          str(data / "security" / "credentials.json"), "upload", str(mission_file),
                                          "--json"), capture_output=True, text=True, timeout=60)

        tries: list[subprocess.CompletedProcess[str]] = []

        def uploaded() -> bool:  # refused until the daemon is up
            tries.append(upload())
            return tries[-1].returncode == 0

        assert wait_for(uploaded, 30.0), tries[-1].stderr
        assert json.loads(tries[-1].stdout)["version"] == 1
        # the monitor listens where it was told: frames sent there show up in the tlog
        # (flushed once a second, so keep sending until they do)
        tlog = data / "tlogs" / "vehicle-001.tlog"
        mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            def recorded() -> bool:
                s.sendto(mav.heartbeat_encode(2, 12, 129, 0, 4).pack(mav), ("127.0.0.1", mav_port))
                return tlog.exists() and tlog.stat().st_size > 8

            assert wait_for(recorded, 10.0), f"nothing recorded in {tlog}"
        daemon.send_signal(signal.SIGTERM)
        assert daemon.wait(timeout=20) == 0
        assert (data / "gcs.sqlite3").exists()
        conn = mavutil.mavlink_connection(str(tlog), dialect="common")
        hb = conn.recv_match(type="HEARTBEAT")
        conn.close()
        assert hb is not None and hb.get_srcSystem() == 1
    finally:
        if daemon.poll() is None:
            daemon.kill()
            daemon.wait()
        daemon.stdout.close()
        daemon.stderr.close()


def test_gcs_serve_reports_a_taken_port_in_one_line(tmp_path: Path) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        proc = subprocess.run(
            columba("gcs", "serve", "--data-dir", str(tmp_path / "d"), "--zenoh-listen",
                    f"tcp/127.0.0.1:{free_port()}", "--mavlink-port", str(port)),
            capture_output=True, text=True, timeout=60,
        )
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and f"127.0.0.1:{port}" in lines[0], proc.stderr


def test_wait_on_a_terminal_redraws_one_progress_line(gcs: Gcs, mission_file: Path, fly_when_started) -> None:
    import os
    import pty

    master, slave = pty.openpty()
    flight = fly_when_started()
    try:
        proc = subprocess.Popen(columba("mission", "--connect", gcs.endpoint, "--credentials", str(gcs.credentials_path),
                                        "upload", str(mission_file), "--start", "--wait"),
                                stdout=slave, stderr=subprocess.PIPE)
        os.close(slave)
        chunks = []
        while True:
            try:
                chunk = os.read(master, 4096)
            except OSError:  # the child closed the terminal
                break
            if not chunk:
                break
            chunks.append(chunk)
        assert proc.wait(timeout=60) == 0
        proc.stderr.close()
    finally:
        os.close(master)
        flight.join(timeout=30)
    out = b"".join(chunks).decode()
    assert out.count("\r\x1b[2K") >= 2  # the same line redrawn in place
    assert "100.0%" in out and "mission cli-line: completed" in out


def test_the_cli_reaches_the_daemon_through_a_zenoh_json5_file(gcs: Gcs, tmp_path: Path) -> None:
    conf = tmp_path / "client.json5"
    conf.write_text('{ mode: "client", connect: { endpoints: ["%s"] }, scouting: { multicast: { enabled: false } } }'
                    % gcs.endpoint)
    env = {**os.environ, "COLUMBA_CREDENTIALS": str(gcs.credentials_path)}  # credentials from the environment
    proc = subprocess.run(columba("mission", "--zenoh-config", str(conf), "status", "--json"),
                          capture_output=True, text=True, timeout=60, env=env)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["mavlink_port"] == gcs.daemon.mavlink_port


def test_no_credentials_exits_2_naming_what_to_give(tmp_path: Path, mission_file: Path) -> None:
    """Secure by default: without credentials the CLI does not even try, and says how."""
    env = {k: v for k, v in os.environ.items() if k != "COLUMBA_CREDENTIALS"}
    proc = subprocess.run(columba("mission", "--connect", f"tcp/127.0.0.1:{free_port()}", "upload", str(mission_file)),
                          capture_output=True, text=True, timeout=60, cwd=tmp_path, env=env)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "--credentials" in proc.stderr and "--insecure" in proc.stderr
