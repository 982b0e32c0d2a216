"""``columba demo`` itself, as a user runs it (the paper's Table 2 scenario, 20 vehicles)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from pymavlink import mavutil

pytestmark = pytest.mark.timeout(300)


def test_demo_flies_table2_safely_and_writes_figures_and_tlogs(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    proc = subprocess.run(
        [sys.executable, "-m", "columba.gcs.cli", "demo", "--out", str(out)],
        capture_output=True, text=True, timeout=280, cwd=tmp_path,  # not the repo: the default mission is found
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "PASSED" in proc.stdout
    data = json.loads((out / "result.json").read_text())
    result = data["result"]
    assert result["completed"] and result["conflicts"] == 0 and result["tube_exits"] == 0
    assert result["count"] == 20 and result["finished"] == 20
    # the replay of the vehicles' own telemetry agrees with the daemon's monitor
    replay = data["tlog_replay"]
    assert replay["conflicts"] == 0 and replay["tube_exits"] == 0 and replay["completed"]
    for name in ("tube", "flown_trajectories", "flown_min_distance", "flown_snapshots", "flown_boundary_distance"):
        png = out / "figures" / f"{name}.png"
        assert png.stat().st_size > 10_000, png
    tlogs = sorted((out / "tlogs").glob("*.tlog"))
    assert len(tlogs) == 20
    conn = mavutil.mavlink_connection(str(tlogs[0]))
    assert conn.recv_match(type="LOCAL_POSITION_NED") is not None  # readable by pymavlink
