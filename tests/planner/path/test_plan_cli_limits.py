"""``columba plan`` on missions too large to plan, as a real process: exit 2 naming the
limit, exit 1 in one line when the planner runs out of memory, never a traceback."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[3]
TABLE2 = REPO / "configs" / "paper_table2.toml"


def run(*args: str, script: str | None = None) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-c", script, *args] if script else [sys.executable, "-m", "columba.gcs.cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=REPO)


def crowded(path: Path, n: int) -> Path:
    """Table 2 with ``n`` small discs away from the route (the issue's mission)."""
    rng = np.random.default_rng(1)
    xy = np.column_stack([rng.uniform(-40, 50, n), rng.uniform(20, 60, n)])
    extra = "".join(f"  {{ center = [{x:.3f}, {y:.3f}], radius = 0.1 }},\n" for x, y in xy)
    text = TABLE2.read_text().replace("bounds = [0.0, 10.0, 0.0, 10.0]", "bounds = [-40.0, 50.0, -10.0, 60.0]")
    path.write_text(text.replace("    { center = [7.5, 6.0], radius = 0.5 },\n",
                                 "    { center = [7.5, 6.0], radius = 0.5 },\n" + extra))
    return path


def one_line(proc: subprocess.CompletedProcess[str], status: int) -> str:
    assert proc.returncode == status, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    return lines[0]


def test_100000_obstacles_are_refused_by_the_size_limit(tmp_path: Path) -> None:
    path = crowded(tmp_path / "issue.toml", 100_000)
    line = one_line(run("plan", str(path), "--planner", "exact"), 2)
    assert f"{path}: {path.stat().st_size} bytes, over the limit max_bytes = 1048576" in line


def test_an_obstacle_count_over_the_limit_is_refused_naming_it(tmp_path: Path) -> None:
    path = crowded(tmp_path / "crowded.toml", 5000)  # under 1 MiB
    assert path.stat().st_size < 1 << 20
    line = one_line(run("plan", str(path)), 2)
    assert "environment.obstacles: 5004 obstacles" in line and "max_obstacles = 2000" in line


def test_under_the_limit_a_crowded_mission_plans_exactly(tmp_path: Path) -> None:
    path = crowded(tmp_path / "crowded.toml", 1996)
    proc = run("plan", str(path), "--planner", "exact", "--json")
    assert proc.returncode == 0, proc.stderr
    assert '"exact_length_m": 7.4247' in proc.stdout


def test_running_out_of_memory_is_one_line_and_exit_1() -> None:
    """The planner raising MemoryError (as the unpruned one did at 100,000 obstacles)."""
    script = textwrap.dedent("""
        import sys
        import columba.planner.path.planning as planning
        def out_of_memory(*args, **kwargs):
            raise MemoryError("Unable to allocate 37.3 GiB")
        planning.plan_mission = out_of_memory
        from columba.gcs.cli import main
        sys.argv = ["columba", *sys.argv[1:]]
        main()
    """)
    line = one_line(run("plan", str(TABLE2), script=script), 1)
    assert line == f"columba: error: {TABLE2}: out of memory (the mission is too large for this machine)"
    script = script.replace('raise MemoryError("Unable to allocate 37.3 GiB")', 'raise KeyError("bug")')
    line = one_line(run("plan", str(TABLE2), script=script), 1)
    assert line == f"columba: error: {TABLE2}: internal error: KeyError: 'bug'"
