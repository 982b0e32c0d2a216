"""Fixtures of the agent tests that fly real processes."""

from __future__ import annotations

import time

import pytest

from columba.gcs.protocol import AgentState, Keys, SwarmCommand, SwarmPlan
from columba.gcs.zenoh_session import ZenohSettings, open_session


class GcsSide:
    """The GCS side of the protocol, just enough: plan and command, queryable and published."""

    def __init__(self, endpoint: str, plan: SwarmPlan) -> None:
        self.keys = Keys()
        self.session = open_session(ZenohSettings(mode="router", listen=[endpoint]))
        self.plan = plan
        self.command: SwarmCommand | None = None
        self._decl = [
            self.session.declare_queryable(self.keys.plan_current, self._answer_plan),
            self.session.declare_queryable(self.keys.swarm_command, self._answer_command),
        ]
        self.states: dict[int, AgentState] = {}
        self._decl.append(self.session.declare_subscriber(
            self.keys.state_any, lambda s: self._on_state(AgentState.decode(s.payload.to_bytes()))))

    def _on_state(self, st: AgentState) -> None:
        self.states[st.sysid] = st

    def _answer_plan(self, query) -> None:
        query.reply(self.keys.plan_current, self.plan.model_dump_json())

    def _answer_command(self, query) -> None:
        if self.command is not None:
            query.reply(self.keys.swarm_command, self.command.model_dump_json())
        else:
            query.reply_err("no command yet")

    def issue(self, command: str, seq: int) -> None:
        self.command = SwarmCommand(seq=seq, mission_id=self.plan.mission_id, command=command, issued_at=time.time())
        self.session.put(self.keys.swarm_command, self.command.model_dump_json())

    def put_state(self, st: AgentState) -> None:
        self.session.put(self.keys.state(st.sysid), st.encode())

    def close(self) -> None:
        for d in self._decl:
            d.undeclare()
        self.session.close()


@pytest.fixture
def gcs_side():
    """``gcs_side(endpoint, plan)`` -> a started :class:`GcsSide`, closed at teardown."""
    made: list[GcsSide] = []

    def make(endpoint: str, plan: SwarmPlan) -> GcsSide:
        made.append(GcsSide(endpoint, plan))
        return made[-1]

    try:
        yield make
    finally:
        for g in made:
            g.close()
