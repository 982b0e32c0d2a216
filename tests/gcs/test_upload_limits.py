"""Bad uploads to a running daemon: ``columba gcs serve`` and ``columba mission upload`` as
real processes over real Zenoh on loopback.

An oversized file, binary garbage, a text that is not TOML, a mission over a count limit
of the daemon's ``[upload]`` config: each is refused with exit 2 and one stderr line
naming the limit (or the encoding / TOML error), and the daemon keeps serving the mission
it had -- same id, same version, same stored text.
"""

from __future__ import annotations

import json
import random
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.timeout(120)

GOOD = """
id = "kept"
[environment]
bounds = [-2.0, 14.0, -5.0, 5.0]
obstacles = [{ center = [6.0, 4.0], radius = 0.5 }]
[route]
start = [0.0, 0.0]
goal = [10.0, 0.0]
[tube]
given = { centerline = [[0.0, 0.0], [10.0, 0.0]], radius = [1.5, 1.5] }
[swarm]
count = 3
altitude_m = 3.0
"""


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def columba(*args: str) -> list[str]:
    exe = Path(sys.executable).with_name("columba")
    return [str(exe), *args] if exe.exists() else [sys.executable, "-m", "columba.gcs.cli", *args]


def with_obstacles(n: int) -> str:
    """GOOD with ``n`` small discs far from its tube (valid but for the count)."""
    rng = random.Random(n)
    discs = ", ".join(f"{{ center = [{rng.uniform(-2, 14):.3f}, {rng.uniform(-5, -3.5):.3f}], radius = 0.05 }}"
                      for _ in range(n))
    return GOOD.replace('id = "kept"', 'id = "crowded"').replace(
        "obstacles = [{ center = [6.0, 4.0], radius = 0.5 }]", f"obstacles = [{discs}]")


@pytest.fixture
def served(tmp_path: Path, wait_for):
    """A ``columba gcs serve`` process whose [upload] limits are 64 KiB and 50 obstacles,
    holding the mission GOOD; yields (endpoint, run) where run(*args) is ``columba mission``."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = tmp_path / "gcs.toml"
    config.write_text("[upload]\nmax_bytes = 65536\nmax_obstacles = 50\n")
    daemon = subprocess.Popen(
        columba("gcs", "serve", "--config", str(config), "--data-dir", str(tmp_path / "data"),
                "--zenoh-listen", endpoint, "--mavlink-port", str(free_port(socket.SOCK_DGRAM))),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )

    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(columba("mission", "--connect", endpoint, "--credentials",
                                      str(tmp_path / "data" / "security" / "credentials.json"), *args),
                              capture_output=True, text=True, timeout=60)

    good = tmp_path / "good.toml"
    good.write_text(GOOD)
    try:
        tries: list[subprocess.CompletedProcess[str]] = []

        def uploaded() -> bool:  # refused until the daemon is up
            tries.append(run("upload", str(good), "--json"))
            return tries[-1].returncode == 0

        assert wait_for(uploaded, 30.0), tries[-1].stderr
        yield endpoint, run
        daemon.send_signal(signal.SIGTERM)
        assert daemon.wait(timeout=20) == 0
        assert "Traceback" not in daemon.stderr.read()
    finally:
        if daemon.poll() is None:
            daemon.kill()
            daemon.wait()
        daemon.stdout.close()
        daemon.stderr.close()


def _still_serving(run) -> None:
    status = run("status", "--json")
    assert status.returncode == 0, status.stderr
    st = json.loads(status.stdout)
    assert (st["mission_id"], st["version"], st["phase"]) == ("kept", 1, "planned")
    plan = run("plan")
    assert plan.returncode == 0 and json.loads(plan.stdout)["mission_id"] == "kept"


def _one_line(proc: subprocess.CompletedProcess[str]) -> str:
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    return lines[0]


def test_bad_uploads_are_refused_naming_the_limit_and_the_daemon_keeps_its_mission(served, tmp_path: Path) -> None:
    _endpoint, run = served

    big = tmp_path / "big.toml"  # a long string: over the daemon's 64 KiB
    big.write_text(GOOD.replace('id = "kept"', 'id = "kept"\nname = "' + "x" * 200_000 + '"'))
    line = _one_line(run("upload", str(big)))
    assert f"{big.stat().st_size} bytes" in line and "max_bytes = 65536" in line
    _still_serving(run)

    garbage = tmp_path / "garbage.bin"
    garbage.write_bytes(bytes(random.Random(0).randrange(256) for _ in range(4000)))
    line = _one_line(run("upload", str(garbage)))
    assert "garbage.bin" in line and "not UTF-8" in line
    _still_serving(run)

    prose = tmp_path / "prose.txt"
    prose.write_text("This is a letter, not a mission.\nRegards\n")
    line = _one_line(run("upload", str(prose)))
    assert "prose.txt" in line and "not valid TOML" in line
    _still_serving(run)

    crowded = tmp_path / "crowded.toml"
    crowded.write_text(with_obstacles(51))
    line = _one_line(run("upload", str(crowded)))
    assert "51 obstacles" in line and "max_obstacles = 50" in line and "environment.obstacles" in line
    _still_serving(run)

    # under the limit the same kind of mission is accepted: the limit is the daemon's config
    crowded.write_text(with_obstacles(50))
    ok = run("upload", str(crowded), "--json")
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["mission_id"] == "crowded"
