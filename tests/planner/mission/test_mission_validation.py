"""Every invalid mission gives one clear error naming the file and the field."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from columba.planner.mission.loading import load_mission
from columba.planner.mission.schema import MissionError

VALID = """
id = "m"
[environment]
bounds = [0.0, 10.0, 0.0, 10.0]
obstacles = [
    { center = [2.5, 6.5], radius = 1.5 },
    { center = [5.0, 3.0], radius = 0.8 },
]
[route]
start = [1.0, 3.0]
goal = [8.0, 3.0]
[tube]
min_radius_m = 0.4
max_radius_m = 1.0
"""


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "mission.toml"
    path.write_text(text, encoding="utf-8")
    return path


def edit(old: str, new: str) -> str:
    assert old in VALID
    return VALID.replace(old, new)


WALL = "obstacles = [" + ", ".join(f"{{ center = [5.0, {y}.0], radius = 0.8 }}" for y in range(11)) + "]"

CASES = {
    # name: (mission text, field, words the reason must contain)
    "start inside obstacle": (edit("start = [1.0, 3.0]", "start = [5.2, 3.1]"), "route.start", "inside obstacle 2"),
    "goal inside obstacle": (edit("goal = [8.0, 3.0]", "goal = [2.5, 6.0]"), "route.goal", "inside obstacle 1"),
    "start too close": (edit("start = [1.0, 3.0]", "start = [3.9, 3.0]"), "route.start", "closer than tube.min_radius_m"),
    "goal too close": (edit("goal = [8.0, 3.0]", "goal = [6.1, 3.0]"), "route.goal", "closer than tube.min_radius_m"),
    "start out of bounds": (edit("start = [1.0, 3.0]", "start = [-1.0, 3.0]"), "route.start", "outside environment.bounds"),
    "goal out of bounds": (edit("goal = [8.0, 3.0]", "goal = [8.0, 12.0]"), "route.goal", "outside environment.bounds"),
    "no feasible route": (
        edit(
            'obstacles = [\n    { center = [2.5, 6.5], radius = 1.5 },\n    { center = [5.0, 3.0], radius = 0.8 },\n]',
            WALL,
        ),
        "route",
        "no route",
    ),
    "gap too narrow for the clearance": (
        edit(
            'obstacles = [\n    { center = [2.5, 6.5], radius = 1.5 },\n    { center = [5.0, 3.0], radius = 0.8 },\n]',
            'obstacles = [{ center = [5.0, 1.0], radius = 1.7 }, { center = [5.0, 5.0], radius = 1.7 }]\n'
            'polygons = [{ vertices = [[4.0, 5.5], [6.0, 5.5], [6.0, 10.0], [4.0, 10.0]] }]',
        ),
        "route",
        "no route",
    ),
    "NaN coordinate": (edit("start = [1.0, 3.0]", "start = [nan, 3.0]"), "route.start[0]", "finite"),
    "NaN radius": (edit("radius = 1.5", "radius = nan"), "environment.obstacles[0].radius", "finite"),
    "negative obstacle radius": (edit("radius = 1.5", "radius = -1.5"), "environment.obstacles[0].radius", "greater than 0"),
    "negative tube radius": (edit("min_radius_m = 0.4", "min_radius_m = -0.4"), "tube.min_radius_m", "greater than 0"),
    "min radius above max": (edit("min_radius_m = 0.4", "min_radius_m = 1.4"), "tube", "exceeds max_radius_m"),
    "unknown key": (edit("[tube]", "[tube]\nradius_m = 2"), "tube.radius_m", "unknown key"),
    "unknown top-level key": (edit('id = "m"', 'id = "m"\ncolour = "red"'), "colour", "unknown key"),
    "unknown planner": (VALID + '[planner]\nalgorithm = "astar"\n', "planner.algorithm", "pio"),
    "bounds reversed": (edit("bounds = [0.0, 10.0, 0.0, 10.0]", "bounds = [10.0, 0.0, 0.0, 10.0]"), "environment.bounds", "xmin < xmax"),
    "given tube through an obstacle": (
        VALID.replace("[tube]\nmin_radius_m = 0.4\nmax_radius_m = 1.0\n", "")
        + "[tube]\ngiven = { centerline = [[1.0, 3.0], [8.0, 3.0]], radius = [0.5, 0.5] }\n",
        "tube.given",
        "intersects obstacle 2",
    ),
    "given tube too wide near an obstacle": (
        VALID.replace("[tube]\nmin_radius_m = 0.4\nmax_radius_m = 1.0\n", "")
        + "[tube]\ngiven = { centerline = [[1.0, 4.3], [8.0, 4.3]], radius = [0.8, 0.8] }\n",
        "tube.given",
        "intersects obstacle",
    ),
    "sine tube through an obstacle": (
        VALID.replace("[tube]\nmin_radius_m = 0.4\nmax_radius_m = 1.0\n", "")
        + "[tube]\nsine = { origin = [0.0, 3.0], length_m = 9.0, amplitude_m = 0.5 }\n",
        "tube.sine",
        "intersects obstacle",
    ),
    "budget smaller than the flock": (
        VALID + "[planner]\npopulation = 30\nevaluations = 20\n", "planner.evaluations", "smaller than planner.population"
    ),
    "zero-area polygon": (
        edit("[route]", "polygons = [{ vertices = [[1.0, 8.0], [2.0, 8.0], [3.0, 8.0]] }]\n[route]"),
        "environment.polygons[0]",
        "zero area",
    ),
    "negative seed": (VALID + "[planner]\nseed = -4\n", "planner.seed", "non-negative"),
    "not TOML": ("id = \n[[", "", "not valid TOML"),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_invalid_mission_names_the_file_and_the_field(tmp_path: Path, name: str) -> None:
    text, field, words = CASES[name]
    path = write(tmp_path, text)
    with pytest.raises(MissionError) as info:
        load_mission(path)
    err = info.value
    message = str(err)
    assert "\n" not in message
    assert message.startswith(f"{path}: ")
    assert err.field == field, message
    assert words in message, message


def test_valid_mission_and_given_tube_clear_of_obstacles_load(tmp_path: Path) -> None:
    assert load_mission(write(tmp_path, VALID)).route.goal == (8.0, 3.0)
    clear = (
        VALID.replace("[tube]\nmin_radius_m = 0.4\nmax_radius_m = 1.0\n", "")
        + "[tube]\ngiven = { centerline = [[1.0, 4.3], [8.0, 4.3]], radius = [0.4, 0.4] }\n"
    )
    assert load_mission(write(tmp_path, clear)).tube.given is not None


def test_missing_file_is_reported(tmp_path: Path) -> None:
    with pytest.raises(MissionError, match="cannot read"):
        load_mission(tmp_path / "absent.toml")


def test_shipped_paper_mission_is_valid() -> None:
    m = load_mission(Path(__file__).resolve().parents[3] / "configs" / "paper_table2.toml")
    assert m.swarm.count == 20 and len(m.environment.obstacles) == 4


@pytest.mark.parametrize(
    "name", ["start inside obstacle", "no feasible route", "NaN coordinate", "negative obstacle radius", "unknown key", "given tube through an obstacle"]
)
def test_cli_exits_2_with_one_line_naming_the_field(tmp_path: Path, name: str) -> None:
    text, field, words = CASES[name]
    path = write(tmp_path, text)
    proc = subprocess.run(
        [sys.executable, "-m", "columba.gcs.cli", "plan", str(path)], capture_output=True, text=True, timeout=120,
        cwd=Path(__file__).resolve().parents[3]
    )
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert str(path) in lines[0] and field in lines[0] and words in lines[0]
    assert proc.stdout == ""
