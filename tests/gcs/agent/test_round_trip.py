"""The own state carried across the vehicle link's round trip (a Smith predictor)."""

from __future__ import annotations

import numpy as np
import pytest

from columba.gcs.agent.agent import Agent, Heard
from columba.gcs.clock import ManualClock


def _agent() -> Agent:
    return Agent(1, link=None, heard=Heard(), publish=lambda b: None, clock=ManualClock())  # type: ignore[arg-type]


def test_commands_in_effect_are_integrated_piecewise() -> None:
    a = _agent()
    a._sent_log.extend([(10.0, 1.0, 0.0), (10.1, 0.0, 2.0), (10.2, -1.0, 0.0)])
    # from 10.05 to 10.25: 0.05 s at (1, 0), 0.1 s at (0, 2), 0.05 s at (-1, 0)
    assert np.allclose(a._carried(10.05, 10.25), (0.05 - 0.05, 0.2))
    assert np.allclose(a._carried(10.25, 10.25), (0.0, 0.0))
    assert np.allclose(a._carried(9.0, 10.05), (0.05, 0.0))  # nothing was sent before 10.0


def test_the_round_trip_is_the_lower_quartile_of_the_last_measurements_capped() -> None:
    a = _agent()
    # a third inflated by a retransmission (0.5 s later), the rest jittered around 0.16 s
    for rtt in (0.16, 0.15, 0.66, 0.17, 0.16, 0.65, 0.18, 0.9, 0.14):
        a.note_round_trip(rtt)
    assert a.rtt_s == pytest.approx(0.16)
    assert max(a._rtt_samples) == a.config.max_rtt_s  # 0.9 counted as the cap
    a.note_round_trip(float("nan"))
    assert a.rtt_s == pytest.approx(0.16)


def test_the_link_spread_is_measured_from_round_trips_not_retransmitted() -> None:
    """80 +/- 40 ms each way (normal): the round trip is 160 ms with sigma 57 ms, and 2
    sigma one way is 80 ms; a third of the samples retransmitted does not move it."""
    a = _agent()
    rng = np.random.default_rng(3)
    for _ in range(24):
        a.note_round_trip(float(rng.normal(0.08, 0.04, 2).clip(0.0).sum()))
        a.note_round_trip(0.5 + float(rng.uniform(0.0, 0.2)))  # acknowledged after a re-send
    assert 0.06 < a.jitter_s < 0.10
    steady = _agent()
    for _ in range(24):
        steady.note_round_trip(0.012 + float(rng.uniform(0.0, 0.002)))  # loopback
    assert steady.jitter_s < 0.005


def test_a_jittery_link_flies_slower_by_the_spread_a_steady_one_at_full_speed() -> None:
    from columba.planner.swarm.control import DEFAULTS
    from columba.planner.swarm.neighbours import JITTER_BUDGET_M, JITTER_FREE_S, degraded

    assert degraded(DEFAULTS, DEFAULTS.dt, 0.0, 0.012, JITTER_FREE_S / 2) is DEFAULTS
    slow = degraded(DEFAULTS, DEFAULTS.dt, 0.0, 0.16, 0.08)
    assert slow.v_max == pytest.approx(JITTER_BUDGET_M / 0.08)
    assert slow.v_max * 0.08 <= JITTER_BUDGET_M + 1e-9
    assert slow.r_s == DEFAULTS.r_s and slow.dt == DEFAULTS.dt
