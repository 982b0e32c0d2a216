"""``columba sim spawn`` past one MAVLink network: one child process per network, each on
its own port block (planner/mission/ids.py), stopped together."""

from __future__ import annotations

import math
import signal
import subprocess
import sys

import pytest
from click.testing import CliRunner

from columba.gcs.harness import free_udp_blocks

pytestmark = pytest.mark.timeout(60)


def test_five_vehicles_in_networks_of_three_are_two_processes_on_two_port_blocks(make_client) -> None:
    base, gcs = free_udp_blocks([3, 2], 100), free_udp_blocks([1, 1], 100)
    ground = [make_client(port=gcs), make_client(port=gcs + 100)]  # each network's GCS port
    offboard = make_client(port=base + 100)  # network 1's sysid 1 (vehicle 4) streams here
    proc = subprocess.Popen([sys.executable, "-c", "from columba.gcs.cli import main; main()", "sim", "spawn",
                             "-n", "5", "--network-size", "3", "--network-stride", "100", "--base-port", str(base),
                             "--gcs-port", str(gcs), "--spacing", "1.0", "--rate", "HEARTBEAT=10"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert ground[0].heartbeats({1, 2, 3}, 30.0) == {1, 2, 3}
        assert ground[1].heartbeats({1, 2}, 30.0) >= {1, 2}
        assert offboard.wait("HEARTBEAT", 5.0, sysid=1) is not None
        # vehicle 1 and vehicle 4 are both sysid 1 but stand apart on the whole fleet's grid
        p0 = ground[0].wait("GLOBAL_POSITION_INT", 3.0, sysid=1)
        p1 = ground[1].wait("GLOBAL_POSITION_INT", 3.0, sysid=1)
        assert p0 is not None and p1 is not None
        assert math.hypot(p0.lat - p1.lat, p0.lon - p1.lon) > 50  # > ~0.5 m in 1e-7 degrees
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=15)
        assert proc.returncode == 0, err
        assert "network 0: vehicles 1-3, 3 vehicles ready" in out, out
        assert "network 1: vehicles 4-5, 2 vehicles ready: sysid 1-2" in out, out  # vehicles 4 and 5 only
        assert out.count("columba sim: stopped") == 2, out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_a_network_past_the_fleet_is_refused_naming_the_option() -> None:
    from columba.gcs.commands.sim import command

    result = CliRunner().invoke(command, ["spawn", "-n", "6", "--network-size", "3", "--network", "2"])
    assert result.exit_code == 2
    assert "--network" in result.output and "networks 0-1" in result.output, result.output
