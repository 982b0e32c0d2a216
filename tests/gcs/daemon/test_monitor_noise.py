"""With declared sensor noise the monitor judges the vehicles, not the noise."""

from __future__ import annotations

import numpy as np

from columba.gcs.daemon.monitor import NOISY_SMOOTHING_S, SafetyMonitor
from columba.planner.tube import Tube


def _fly(smoothing_s: float, seed: int = 3) -> tuple[SafetyMonitor, float]:
    """Two vehicles 0.56 m apart (2 r_p = 0.5 m) side by side at 2 m/s for 10 s, their
    telemetry at 20 Hz with RTK-like white noise (0.02 m per axis)."""
    tube = Tube.from_samples([[0.0, 0.0], [40.0, 0.0]], [2.0, 2.0])
    mon = SafetyMonitor(tube, r_p=0.25, sysids=[1, 2], smoothing_s=smoothing_s)
    mon.activate()
    rng = np.random.default_rng(seed)
    worst = np.inf
    for k in range(200):
        t = 100.0 + 0.05 * k
        x = 2.0 + 2.0 * 0.05 * k
        for sysid, y in ((1, -0.28), (2, 0.28)):
            n, e = rng.normal(0.0, 0.02, 2)
            mon.observe(sysid, t, y + n, x + e, -3.0, 0.0, 2.0)  # NED: north = y, east = x
        mon.evaluate(t)
        a, b = mon.tracks[1].xy, mon.tracks[2].xy
        worst = min(worst, float(np.hypot(a[0] - b[0], a[1] - b[1])))
    return mon, worst


def test_raw_noisy_telemetry_shows_conflicts_that_are_not_there() -> None:
    mon, _ = _fly(0.0)
    assert mon.conflicts > 0  # 0.06 m above 2 r_p is 2.1 sigma of the pair's measured distance


def test_the_declared_noise_filter_judges_the_pair_where_it_is() -> None:
    mon, worst = _fly(NOISY_SMOOTHING_S)
    assert mon.conflicts == 0 and worst > 0.52
    # no lag at constant velocity: both are where they fly
    assert abs(mon.tracks[1].xy[0] - (2.0 + 2.0 * 0.05 * 199)) < 0.05
