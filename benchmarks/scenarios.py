"""The tubes the swarm benchmarks fly (shared by flocking_tune.py, flocking_vs_pigeon.py
and ablation.py): the section 5.1 sine tube, Table 2's PIO tube and seeded random tubes
(the randomised safety test's generator: a sinusoid or a sum of three random sinusoids
with a radius varying along it, lengthened until the start pack uses at most half of it).

A :class:`Scenario` is what :func:`columba.planner.swarm.simulation.simulate` needs besides
the controller: the tube, the vehicle count, the start formation, the hierarchy (the
mission's for its own count, else the automatic one) and, for Table 2, the mission (its
obstacles are judged).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from columba.planner.mission.loading import load_mission
from columba.planner.mission.schema import FormationSpec, Mission, SineTube
from columba.planner.swarm.formation import start_positions
from columba.planner.swarm.hierarchy import Hierarchy
from columba.planner.swarm.simulation import mission_tube
from columba.planner.tube import Tube

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Scenario:
    name: str
    tube: Tube
    n: int
    formation: FormationSpec
    mission: Mission | None = None

    def hierarchy(self) -> Hierarchy:
        ids = tuple(range(1, self.n + 1))
        if self.mission is not None and self.mission.swarm.count == self.n:
            return Hierarchy.from_spec(self.mission.swarm, ids)
        return Hierarchy.auto(ids)

    def kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``simulate`` (all but the controller and its parameters)."""
        kw: dict[str, Any] = dict(tube=self.tube, count=self.n, formation=self.formation,
                                  hierarchy=self.hierarchy(), record=False)
        if self.mission is not None:
            from columba.planner.mission.geometry import Obstacles

            kw["obstacles"] = Obstacles.from_environment(self.mission.environment)
        return kw

    def with_seed(self, seed: int) -> "Scenario":
        return replace(self, formation=self.formation.model_copy(update={"seed": int(seed)}))

    def fits(self) -> bool:
        try:
            start_positions(self.tube, self.n, self.formation)
            return True
        except ValueError:
            return False


@lru_cache(maxsize=None)
def _mission(name: str) -> Mission:
    return load_mission(ROOT / "configs" / f"{name}.toml")


@lru_cache(maxsize=None)
def _mission_tube(name: str) -> Tube:
    return mission_tube(_mission(name))


def sine(n: int = 10, *, jitter_m: float = 0.05, seed: int = 0) -> Scenario:
    """The section 5.1 tube (``configs/sine_tube.toml``), its grid start, a little jitter."""
    m = _mission("sine_tube")
    f = m.swarm.formation.model_copy(update={"jitter_m": jitter_m, "seed": seed})
    return Scenario(f"sine N={n}", _mission_tube("sine_tube"), n, f, m)


def sine_short(n: int = 10, *, length_m: float = 15.0, seed: int = 0) -> Scenario:
    """Its first ``length_m`` metres (a short tuning scenario)."""
    m = _mission("sine_tube")
    spec = m.tube.sine
    assert spec is not None
    tube = Tube.from_sine(spec.model_copy(update={"length_m": length_m}))
    f = m.swarm.formation.model_copy(update={"jitter_m": 0.05, "seed": seed})
    return Scenario(f"sine {length_m:g} m N={n}", tube, n, f, None)


def table2(n: int = 20, *, jitter_m: float | None = None, seed: int | None = None) -> Scenario:
    """Table 2's PIO tube (``configs/paper_table2.toml``) and its start pack."""
    m = _mission("paper_table2")
    upd: dict[str, Any] = {}
    if jitter_m is not None:
        upd["jitter_m"] = jitter_m
    if seed is not None:
        upd["seed"] = seed
    return Scenario(f"table2 N={n}", _mission_tube("paper_table2"), n, m.swarm.formation.model_copy(update=upd), m)


def _random_tube(rng: np.random.Generator, length_m: float, r_mean: float, r_amp: float) -> Tube:
    """The randomised safety test's tube generator (tests/planner/swarm/test_safety_montecarlo.py),
    so the benchmarks fly the tubes the suite proves safety on."""
    return _safety_cases().random_tube(rng, length_m, r_mean, r_amp)


@lru_cache(maxsize=1)
def _safety_cases() -> Any:
    import importlib.util

    path = ROOT / "tests" / "planner" / "swarm" / "test_safety_montecarlo.py"
    spec = importlib.util.spec_from_file_location("safety_cases", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def random_tube(seed: int, n: int, *, length_m: float = 12.0) -> Scenario:
    """Seeded random tube (radius 1.0-2.5 m mean, up to 30 % variation), grid start
    0.8-1.0 m apart with up to 0.1 m jitter, lengthened until the pack uses at most half."""
    rng = np.random.default_rng(seed)
    r_mean = rng.uniform(1.0, 2.5)
    r_amp = rng.uniform(0.0, 0.3) * r_mean
    formation = FormationSpec(spacing_m=rng.uniform(0.8, 1.0), jitter_m=rng.uniform(0.0, 0.1), seed=seed)
    tube_seed = int(rng.integers(2**31))
    length = length_m
    while True:
        tube = _random_tube(np.random.default_rng(tube_seed), length, r_mean, r_amp)
        try:
            p = start_positions(tube, n, formation)
            if tube.project(p).s.max() <= 0.5 * tube.length:
                return Scenario(f"random#{seed} N={n}", tube, n, formation, None)
        except ValueError:
            pass
        length *= 1.3
