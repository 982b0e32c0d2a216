"""The vehicles' discs stay inside the tube with 100 ms of telemetry delay (seeded).

The cases of ``test_safety_montecarlo.py`` (random tubes, 2 to 50 vehicles, jitter),
flown with :data:`columba.planner.swarm.control.DEFAULTS` while every agent sees the
others' states 100 ms old (extrapolated, as the agents do) and, in half of the cases, its
own state 100 ms old too (used as it is).  Every run must complete with no pair closer
than 2 r_p and every vehicle's whole disc (radius r_p), not only its centre, inside the
tube until it passes the finishing line.

Why it holds: the law keeps each filtered position ``xi = p + v / l`` at least
``wall_offset_m`` (0.3 m > r_p) from the wall, and for a straight wall
``d/dt h + l h = l (gap of xi - r_p)`` with ``h`` the disc's clearance: while ``xi``
keeps ``r_p`` from the wall the disc cannot leave.  What this leaves out, and the
Table 2 mission shows (its start pack is closer than the law's safety distances, in a
section that narrows): a vehicle carried forward into a narrowing while a neighbour
blocks its way inwards; see the README's controller section.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from columba.planner.swarm.control import DEFAULTS
from columba.planner.swarm.simulation import simulate

_spec = importlib.util.spec_from_file_location("mc_cases", Path(__file__).with_name("test_safety_montecarlo.py"))
assert _spec is not None and _spec.loader is not None
_cases = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_cases)

CASES = 16


@pytest.mark.parametrize("seed", range(CASES))
def test_discs_stay_inside_the_tube_at_100_ms_of_latency(seed: int) -> None:
    tube, n, formation = _cases.random_case(seed)
    own = 0.1 if seed % 2 else 0.0
    r = simulate(tube=tube, count=n, formation=formation, params=DEFAULTS, latency_s=0.1, own_latency_s=own,
                 record=False)
    m = r.metrics
    summary = f"seed {seed}: n={n}, tube r {tube.min_radius:.2f}..{tube.radius.max():.2f} m, own {own}: {m}"
    assert m["completed"], summary
    assert m["conflicts"] == 0 and m["min_separation_m"] >= 2 * DEFAULTS.r_p, summary
    assert m["disc_exits"] == 0 and m["min_disc_boundary_clearance_m"] > 0.0, summary
    assert m["tube_exits"] == 0, summary
