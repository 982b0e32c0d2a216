"""The exact planner's pruning: the same shortest path as the whole tangent graph, and
memory that does not grow with obstacles far from the route."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from columba.planner.mission.geometry import Obstacles
from columba.planner.path.exact import NoRouteError, _tangent_graph_path, shortest_path

REPO = Path(__file__).resolve().parents[3]
TABLE2_C = [(2.5, 6.5), (5.0, 3.0), (2.2, 1.5), (7.5, 6.0)]
TABLE2_R = [1.5, 0.8, 0.8, 0.5]


def _both(obstacles: Obstacles, s, g, c, bounds) -> tuple[float, float]:
    """(pruned, whole graph) lengths, or (inf, inf) when neither has a route."""
    try:
        whole = _tangent_graph_path(obstacles, np.asarray(s, float), np.asarray(g, float), c, bounds).length_m
    except NoRouteError:
        whole = np.inf
    try:
        pruned = shortest_path(obstacles, s, g, c, bounds)
        assert obstacles.path_clearance(pruned.points) >= c - 1e-7  # its polyline avoids every obstacle
        return pruned.length_m, whole
    except NoRouteError:
        return np.inf, whole


@pytest.mark.parametrize("seed", range(6))
def test_pruned_equals_the_whole_graph_on_random_scenes(seed: int) -> None:
    rng = np.random.default_rng(seed)
    far = rng.uniform([-30.0, 12.0], [40.0, 30.0], (40, 2))
    near = rng.uniform([0.0, -2.0], [10.0, 8.0], (6, 2))
    centres = np.vstack([TABLE2_C, near, far])
    radii = np.concatenate([TABLE2_R, rng.uniform(0.05, 0.3, 6), rng.uniform(0.1, 1.0, 40)])
    keep = (np.linalg.norm(centres - (1.0, 3.0), axis=1) > radii + 0.5) & (
        np.linalg.norm(centres - (8.0, 3.0), axis=1) > radii + 0.5)
    obstacles = Obstacles.discs(centres[keep], radii[keep])
    pruned, whole = _both(obstacles, (1.0, 3.0), (8.0, 3.0), 0.4, (-30.0, 40.0, -5.0, 30.0))
    assert pruned == pytest.approx(whole, abs=1e-9)


def test_a_detour_longer_than_the_first_bound_grows_it_and_stays_exact() -> None:
    """A wall (a polygon) across the route: the way round is about 4 x the straight line,
    so the first ellipse (1.5 x) leaves out obstacles the path must pass."""
    wall = np.array([[5.0, -20.0], [5.4, -20.0], [5.4, 20.0], [5.0, 20.0]])
    rng = np.random.default_rng(7)
    discs = rng.uniform([-5.0, -25.0], [15.0, 25.0], (60, 2))
    discs = discs[(np.abs(discs[:, 0] - 5.2) > 1.0) & (np.linalg.norm(discs - (0, 0), axis=1) > 1.0)
                  & (np.linalg.norm(discs - (10, 0), axis=1) > 1.0)]
    obstacles = Obstacles(discs, np.full(discs.shape[0], 0.2), (wall,))
    pruned, whole = _both(obstacles, (0.0, 0.0), (10.0, 0.0), 0.4, (-6.0, 16.0, -30.0, 30.0))
    assert np.isfinite(whole) and whole > 40.0
    assert pruned == pytest.approx(whole, abs=1e-9)


def _mission_text(n: int) -> str:
    rng = np.random.default_rng(3)
    xy = np.column_stack([rng.uniform(-40, 50, n), rng.uniform(20, 60, n)])
    extra = "".join(f"  {{ center = [{x:.3f}, {y:.3f}], radius = 0.1 }},\n" for x, y in xy)
    text = (REPO / "configs" / "paper_table2.toml").read_text()
    text = text.replace("bounds = [0.0, 10.0, 0.0, 10.0]", "bounds = [-40.0, 50.0, -10.0, 60.0]")
    return text.replace("    { center = [7.5, 6.0], radius = 0.5 },\n",
                        "    { center = [7.5, 6.0], radius = 0.5 },\n" + extra)


def test_20000_obstacles_away_from_the_route_plan_within_a_memory_cap(tmp_path: Path) -> None:
    """The limit raised (as a daemon's [upload] may): loading, validating and planning with
    the exact planner under a 2 GiB address-space cap (the unpruned planner asked for
    tens of GiB here) gives Table 2's exact path."""
    mission = tmp_path / "far.toml"
    mission.write_text(_mission_text(20_000))
    script = textwrap.dedent(f"""
        import json, resource
        cap = 2 << 30
        resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
        from columba.planner.mission.loading import load_mission
        from columba.planner.mission.schema import UploadLimits
        from columba.planner.path.planning import plan_mission
        mission = load_mission({str(mission)!r}, limits=UploadLimits(max_bytes=8 << 20, max_obstacles=50_000))
        plan = plan_mission(mission, algorithm="exact")
        print(json.dumps({{"n": len(mission.environment.obstacles), "exact": plan.exact_length_m,
                           "path": plan.path_length_m, "min_radius": plan.tube.min_radius,
                           "rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}}))
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["n"] == 20_004
    assert out["exact"] == pytest.approx(7.4248, abs=1e-4)
    assert out["path"] == pytest.approx(out["exact"], rel=1e-3)
    assert out["min_radius"] >= 0.4 - 1e-9
