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
