"""``columba simulate``: the JSON contract, the figures and the exit codes."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]
FIG6 = str(ROOT / "configs" / "paper_fig6.toml")
SINE = str(ROOT / "configs" / "sine_tube.toml")

KEYS = ("controller", "n", "completed", "pass_through_time_s", "lower_bound_time_s", "min_separation_m",
        "conflicts", "min_boundary_clearance_m", "tube_exits")


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "columba.gcs.cli", "simulate", *args], capture_output=True,
                          text=True, timeout=240, cwd=ROOT)


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    return struct.unpack(">II", data[16:24])


@pytest.mark.timeout(240)
def test_json_has_the_documented_keys_and_agrees_with_itself() -> None:
    proc = run(SINE, "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    for key in KEYS:
        assert key in out, key
    assert out["controller"] == "pigeon" and out["n"] == 10 and out["completed"] is True
    assert out["conflicts"] == 0 and out["tube_exits"] == 0
    assert out["pass_through_time_s"] >= out["lower_bound_time_s"] > 0
    assert out["ratio_to_lower_bound"] == pytest.approx(out["pass_through_time_s"] / out["lower_bound_time_s"])
    assert out["params"]["barrier"] == "gap"  # Columba's defaults


@pytest.mark.timeout(240)
def test_flocking_and_seed_options(tmp_path: Path) -> None:
    proc = run(FIG6, "--controller", "flocking", "--seed", "5", "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["controller"] == "flocking" and out["n"] == 10
    assert out["flocking_params"]["v_flock"] == 3.0


@pytest.mark.timeout(240)
def test_plot_dir_writes_the_four_figures(tmp_path: Path) -> None:
    proc = run(FIG6, "--plot-dir", str(tmp_path / "figs"))
    assert proc.returncode == 0, proc.stderr
    assert "pass-through" in proc.stdout
    names = sorted(p.name for p in (tmp_path / "figs").iterdir())
    assert names == ["pigeon_boundary_distance.png", "pigeon_min_distance.png", "pigeon_snapshots.png",
                     "pigeon_trajectories.png"]
    for name in names:
        w, h = png_size(tmp_path / "figs" / name)
        assert w >= 400 and h >= 300


@pytest.mark.parametrize(
    ("args", "field"),
    [
        (["--controller", "boids"], "--controller"),
        (["--seed", "x"], "--seed"),
        (["--latency-ms", "-3"], "--latency-ms"),
    ],
)
def test_bad_options_exit_2_with_one_line(args: list[str], field: str) -> None:
    proc = run(SINE, *args)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and field in lines[0], proc.stderr


def test_bad_mission_exits_2_naming_the_field(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(Path(SINE).read_text().replace("count = 10", "count = 10\nspeed = 4"))
    proc = run(str(bad), "--json")
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.strip() == f"columba: error: {bad}: swarm.speed: unknown key"


def test_a_swarm_that_does_not_fit_exits_2(tmp_path: Path) -> None:
    bad = tmp_path / "crowd.toml"
    bad.write_text(Path(SINE).read_text().replace("count = 10", "count = 400").replace('hierarchy = "table1"', 'hierarchy = "auto"'))
    proc = run(str(bad))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "swarm.formation" in lines[0] and "do not fit" in lines[0], proc.stderr
