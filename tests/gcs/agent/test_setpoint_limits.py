"""Whatever the law (or bad input through it) computes, an agent sends only a finite
setpoint within v_max: anything else brakes (zero velocity) and says why."""

from __future__ import annotations

import time

import numpy as np
import pytest

from columba.gcs.agent.agent import Agent, Flight, Heard, ParsedPlans, PendingStep
from columba.gcs.agent.link import Telemetry
from columba.gcs.clock import ManualClock
from columba.gcs.protocol import SwarmPlan, VehiclePlan
from columba.planner.swarm.control import DEFAULTS
from columba.planner.tube import Tube


class RecordingLink:
    def __init__(self) -> None:
        self.sent: list[tuple[tuple[float, float], float]] = []

    def send_velocity(self, v_xy, climb_m_s=0.0) -> None:
        self.sent.append((tuple(v_xy), climb_m_s))

    def set_anchor(self, anchor) -> None:  # the link maps telemetry through it (not needed here)
        pass


def _flying_agent() -> tuple[Agent, RecordingLink, PendingStep]:
    tube = Tube.from_samples([[0.0, 0.0], [20.0, 0.0]], [2.0, 2.0])
    plan = SwarmPlan(mission_id="limits", version=1, issued_at=time.time(), altitude_m=3.0, tube=tube.to_dict(),
                     controller=DEFAULTS.to_dict(), vehicles=[VehiclePlan(sysid=1, level=0, start_xy=(1.0, 0.0))])
    link = RecordingLink()
    clock = ManualClock()
    agent = Agent(1, link=link, heard=Heard(), publish=lambda b: None, clock=clock)  # type: ignore[arg-type]
    agent.set_plan(plan)
    agent.phase = "flying"
    sample = Telemetry((1.0, 0.0), (0.0, 0.0), 3.0, 0.0, clock.monotonic())
    flight = Flight.from_plan(plan, 1, ParsedPlans())
    step = PendingStep(agent=agent, sample=sample, flight=flight, xi=np.array([1.0, 0.0]), v=np.zeros(2),
                       p=np.array([1.0, 0.0]), fresh=True, wants_law=True)
    return agent, link, step


@pytest.mark.parametrize("command", [(2 * DEFAULTS.v_max, 0.0), (DEFAULTS.v_max, DEFAULTS.v_max),
                                     (float("nan"), 0.0), (0.0, float("inf"))])
def test_a_command_above_v_max_or_not_finite_is_never_sent(command) -> None:
    agent, link, step = _flying_agent()
    agent.send_setpoint(step, np.array(command))
    assert link.sent[-1] == ((0.0, 0.0), 0.0)  # braked, no climb
    assert agent._fault is not None
    assert "v_max" in agent._fault.reason or "non-finite" in agent._fault.reason


def test_a_command_within_v_max_is_sent_as_computed() -> None:
    agent, link, step = _flying_agent()
    v = DEFAULTS.v_max / np.sqrt(2.0)
    agent.send_setpoint(step, np.array([v, v]))  # exactly at v_max
    (vx, vy), _climb = link.sent[-1]
    assert (vx, vy) == pytest.approx((v, v)) and agent._fault is None
