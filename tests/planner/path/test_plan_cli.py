"""``columba plan``: the JSON contract, the figure, the planners and the exit codes."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from columba.gcs.cli import cli
from columba.planner.mission.geometry import Obstacles
from columba.planner.mission.loading import load_mission

TABLE2 = str(Path(__file__).resolve().parents[3] / "configs" / "paper_table2.toml")


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "columba.gcs.cli", "plan", *args], capture_output=True, text=True, timeout=120,
        cwd=Path(__file__).resolve().parents[3]
    )


def test_json_output_has_the_documented_keys_and_consistent_values() -> None:
    proc = run(TABLE2, "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    for key in ("planner", "seed", "path_length_m", "exact_length_m", "ratio_to_exact", "clearance_m",
                "plan_time_s", "waypoints", "tube"):
        assert key in out, key
    assert out["planner"] == "pio" and out["seed"] == 0
    assert out["clearance_m"] == 0.4
    assert out["exact_length_m"] == pytest.approx(7.4248, abs=1e-4)
    assert out["ratio_to_exact"] == pytest.approx(out["path_length_m"] / out["exact_length_m"])
    assert 1.0 <= out["ratio_to_exact"] <= 1.01
    assert out["plan_time_s"] > 0.0
    w = np.array(out["waypoints"])
    np.testing.assert_allclose(w[[0, -1]], [[1.0, 3.0], [8.0, 3.0]])
    assert sum(math.dist(a, b) for a, b in zip(w[:-1], w[1:])) == pytest.approx(out["path_length_m"], rel=1e-6)
    tube = out["tube"]
    c, r = np.array(tube["centerline"]), np.array(tube["radius"])
    assert c.shape == (r.shape[0], 2) and r.shape[0] > 100
    assert tube["min_radius_m"] == pytest.approx(r.min(), abs=1e-6)
    assert tube["length_m"] == pytest.approx(np.linalg.norm(np.diff(c, axis=0), axis=1).sum(), rel=1e-4)
    # The tube as printed is obstacle-free.
    obs = Obstacles.from_environment(load_mission(TABLE2).environment)
    assert (obs.distance(c) - r).min() >= -1e-5  # JSON rounds to 1e-6


@pytest.mark.parametrize("planner", ["pso", "ga", "pppio", "exact"])
def test_every_planner_is_selectable(planner: str) -> None:
    result = CliRunner().invoke(cli, ["plan", TABLE2, "--planner", planner, "--seed", "3", "--json"])
    assert result.exit_code == 0, result.output
    out = json.loads(result.output)
    assert out["planner"] == planner
    assert out["seed"] == (None if planner == "exact" else 3)
    assert out["feasible"] is True and out["ratio_to_exact"] >= 1.0


def test_summary_and_plot(tmp_path: Path) -> None:
    png = tmp_path / "tube.png"
    result = CliRunner().invoke(cli, ["plan", TABLE2, "--plot", str(png)])
    assert result.exit_code == 0, result.output
    assert "ratio" in result.output and "exact 7.4248 m" in result.output
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    import matplotlib.image

    img = matplotlib.image.imread(str(png))
    assert img.shape[0] >= 600 and img.shape[1] >= 600
    assert img[..., :3].std() > 0.05  # not a blank canvas


def test_given_tube_mission_returns_its_tube(tmp_path: Path) -> None:
    mission = tmp_path / "given.toml"
    mission.write_text(
        'id = "given"\n[environment]\nbounds = [0.0, 20.0, -5.0, 5.0]\n[route]\nstart = [0.0, 0.0]\ngoal = [10.0, 0.0]\n'
        "[tube]\ngiven = { centerline = [[0.0, 0.0], [10.0, 0.0]], radius = [1.0, 1.5] }\n",
        encoding="utf-8",
    )
    proc = run(str(mission), "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["planner"] == "given" and out["exact_length_m"] is None and out["ratio_to_exact"] is None
    assert out["tube"]["length_m"] == pytest.approx(10.0)
    assert out["tube"]["min_radius_m"] == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--planner", "astar"], "--planner: unknown planner 'astar'"),
        (["--seed", "x1"], "--seed: must be a non-negative integer"),
        (["--seed", "-3"], "--seed: must be a non-negative integer"),
        (["--plot", "/nonexistent-dir/tube.png"], "--plot: cannot write"),
    ],
)
def test_bad_options_exit_2_with_one_line(args: list[str], words: str) -> None:
    proc = run(TABLE2, *args)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], proc.stderr


@pytest.mark.parametrize("args", [[], [TABLE2, "--frobnicate"], [TABLE2, "--seed"]])
def test_usage_errors_exit_2_with_one_line(args: list[str]) -> None:
    proc = run(*args)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("columba: error: columba plan: "), proc.stderr


def test_missing_mission_file_exits_2(tmp_path: Path) -> None:
    proc = run(str(tmp_path / "none.toml"))
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [f"columba: error: {tmp_path / 'none.toml'}: cannot read: No such file or directory"]


def test_planner_failure_on_a_valid_mission_exits_1(tmp_path: Path) -> None:
    # An S-shaped corridor between two walls: a route exists (the exact planner finds
    # it, so the mission is valid), but no path with a single waypoint can follow it.
    mission = tmp_path / "s.toml"
    mission.write_text(
        'id = "s-corridor"\n[environment]\nbounds = [0.0, 10.0, 0.0, 10.0]\n'
        "polygons = [\n"
        "  { vertices = [[2.8, 0.0], [3.2, 0.0], [3.2, 7.0], [2.8, 7.0]] },\n"
        "  { vertices = [[5.8, 3.0], [6.2, 3.0], [6.2, 10.0], [5.8, 10.0]] },\n"
        "]\n[route]\nstart = [1.0, 1.0]\ngoal = [9.0, 9.0]\n"
        "[tube]\nmin_radius_m = 0.3\nmax_radius_m = 1.0\n"
        "[planner]\nwaypoints = 1\npopulation = 4\nevaluations = 12\npolish = false\n",
        encoding="utf-8",
    )
    exact = run(str(mission), "--planner", "exact", "--json")
    assert exact.returncode == 0, exact.stderr
    proc = run(str(mission))
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "planning failed" in lines[0] and "no collision-free path" in lines[0]


def test_draw_tube_draws_boundaries_centre_line_and_obstacles() -> None:
    import matplotlib.pyplot as plt

    from columba.gcs.figures.tube import draw_tube
    from columba.planner.path.planning import plan_mission

    mission = load_mission(TABLE2)
    plan = plan_mission(mission)
    fig, ax = plt.subplots()
    try:
        draw_tube(ax, plan.tube, mission)
        left, right = plan.tube.boundaries()
        drawn = [np.column_stack(line.get_data()) for line in ax.get_lines()]
        assert any(d.shape == left.shape and np.allclose(d, left) for d in drawn)
        assert any(d.shape == right.shape and np.allclose(d, right) for d in drawn)
        assert any(d.shape == plan.tube.centerline.shape and np.allclose(d, plan.tube.centerline) for d in drawn)
        assert len(ax.patches) == 2 + len(mission.environment.obstacles)  # bounds, discs, shading
        # Without a mission: just the tube, start and goal at its ends.
        fig2, ax2 = plt.subplots()
        draw_tube(ax2, plan.tube, label=False)
        assert len(ax2.patches) == 1 and len(ax2.get_lines()) >= 3  # only the shading
        plt.close(fig2)
    finally:
        plt.close(fig)
