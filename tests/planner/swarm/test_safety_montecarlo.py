"""Randomised safety of Columba's default controller (seeded Monte Carlo).

Every case draws a random tube (a sinusoid or a random smooth curve, with a radius that
varies along it), a swarm of 2 to 50 vehicles, a start spacing and a start jitter, and
flies it with :data:`columba.planner.swarm.control.DEFAULTS` at 20 Hz control -- a quarter of the
cases with neighbour and leader states 50 ms old.  Every run must complete with no pair
of vehicles ever closer than 2 r_p and no vehicle ever outside the tube.  A larger
sweep is in ``benchmarks/control.py``.
"""

from __future__ import annotations

import numpy as np
import pytest

from columba.planner.mission.schema import FormationSpec, SineTube
from columba.planner.swarm.control import DEFAULTS
from columba.planner.swarm.formation import start_positions
from columba.planner.swarm.simulation import simulate
from columba.planner.tube import Tube

CASES = 40


def random_tube(rng: np.random.Generator, length_m: float, r_mean: float, r_amp: float) -> Tube:
    """A sinusoid or a sum of three random sinusoids, kept gentle enough that the radius
    of curvature exceeds 1.5 times the largest tube radius (the tube does not fold)."""
    r_max = r_mean + r_amp
    if rng.random() < 0.5:
        wavelength = rng.uniform(10.0, 30.0)
        a_max = (wavelength / (2 * np.pi)) ** 2 / (1.5 * r_max)
        return Tube.from_sine(SineTube(
            length_m=length_m, amplitude_m=rng.uniform(0.0, min(3.0, a_max)), wavelength_m=wavelength,
            radius_mean_m=r_mean, radius_amplitude_m=r_amp, radius_wavelength_m=rng.uniform(8.0, 20.0),
        ))
    x = np.linspace(0.0, length_m, int(length_m / 0.02) + 1)
    k = rng.uniform(2 * np.pi / 30.0, 2 * np.pi / 8.0, 3)
    a = rng.uniform(0.0, 1.0, 3) / (k**2 * 1.5 * r_max) / 3.0  # each term's curvature <= a third
    phase = rng.uniform(0.0, 2 * np.pi, 3)
    y = (a[:, None] * np.sin(k[:, None] * x[None, :] + phase[:, None])).sum(axis=0)
    y -= y[0]
    r = r_mean + r_amp * np.sin(2 * np.pi * x / rng.uniform(8.0, 20.0) + rng.uniform(0, 2 * np.pi))
    return Tube.from_samples(np.column_stack([x, y]), r)


def case_size(seed: int) -> int:
    """The swarm size of case ``seed``: :func:`random_case`'s first draw."""
    return int(np.random.default_rng(seed).integers(2, 51))


def random_case(seed: int) -> tuple[Tube, int, FormationSpec]:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 51))
    assert n == case_size(seed)
    r_mean = rng.uniform(0.7, 2.5)
    r_amp = rng.uniform(0.0, 0.3) * r_mean
    spacing = rng.uniform(0.75, 1.0)
    jitter = rng.uniform(0.0, 0.15)
    formation = FormationSpec(spacing_m=spacing, jitter_m=jitter, seed=seed)
    tube_seed = int(rng.integers(2**31))
    length = 12.0
    while True:  # a tube long enough that the formation uses at most half of it
        tube = random_tube(np.random.default_rng(tube_seed), length, r_mean, r_amp)
        try:
            p = start_positions(tube, n, formation)
            if tube.project(p).s.max() <= 0.5 * tube.length:
                return tube, n, formation
        except ValueError:
            pass
        length *= 1.3


@pytest.mark.parametrize("seed", range(CASES))
def test_defaults_are_safe_on_random_tubes(seed: int) -> None:
    tube, n, formation = random_case(seed)
    latency = 0.05 if seed % 4 == 3 else 0.0
    r = simulate(tube=tube, count=n, formation=formation, params=DEFAULTS, latency_s=latency, record=False)
    m = r.metrics
    summary = (f"seed {seed}: n={n}, tube {tube.length:.1f} m, r {tube.min_radius:.2f}..{tube.radius.max():.2f} m, "
               f"latency {latency * 1000:.0f} ms: {m}")
    assert m["completed"], summary
    assert m["conflicts"] == 0 and m["min_separation_m"] >= 2 * DEFAULTS.r_p, summary
    assert m["tube_exits"] == 0 and m["min_boundary_clearance_m"] > 0.0, summary
    assert m["pass_through_time_s"] >= m["lower_bound_time_s"], summary


def test_the_cases_cover_the_range() -> None:
    sizes = [case_size(seed) for seed in range(CASES)]
    assert min(sizes) <= 5 and max(sizes) >= 45
