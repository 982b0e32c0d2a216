"""Fixtures of the agent tests that fly real processes."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from columba.gcs.protocol import AgentState, Keys, SwarmCommand, SwarmPlan
from columba.gcs.security import ensure_security_files, secured_router
from columba.gcs.zenoh_session import ZenohSettings, open_session


class GcsSide:
    """The GCS side of the protocol, just enough: plan and command, queryable and published,
    signed, on a router that requires credentials and applies Columba's access control
    (the agents get ``agent_args``: ``--credentials FILE``)."""

    def __init__(self, endpoint: str, plan: SwarmPlan, security_dir: Path) -> None:
        self.keys = Keys()
        self.files = ensure_security_files(security_dir)
        self.signer = self.files.signer()
        self.agent_args = ["--credentials", str(self.files.credentials_path)]
        self.session = open_session(secured_router(ZenohSettings(mode="router", listen=[endpoint]), self.files))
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

    def _signed(self, key: str, payload: str) -> dict:
        return {"attachment": self.signer.sign(key, payload)}

    def _answer_plan(self, query) -> None:
        body = self.plan.model_dump_json()
        query.reply(self.keys.plan_current, body, **self._signed(self.keys.plan_current, body))

    def _answer_command(self, query) -> None:
        if self.command is not None:
            body = self.command.model_dump_json()
            query.reply(self.keys.swarm_command, body, **self._signed(self.keys.swarm_command, body))
        else:
            query.reply_err("no command yet")

    def issue(self, command: str, seq: int) -> None:
        self.command = SwarmCommand(seq=seq, mission_id=self.plan.mission_id, command=command, issued_at=time.time())
        body = self.command.model_dump_json()
        self.session.put(self.keys.swarm_command, body, **self._signed(self.keys.swarm_command, body))

    def put_state(self, st: AgentState) -> None:
        self.session.put(self.keys.state_at(st.sysid, st.p), st.encode())

    def close(self) -> None:
        for d in self._decl:
            d.undeclare()
        self.session.close()


@pytest.fixture
def gcs_side(tmp_path: Path):
    """``gcs_side(endpoint, plan)`` -> a started :class:`GcsSide`, closed at teardown."""
    made: list[GcsSide] = []

    def make(endpoint: str, plan: SwarmPlan) -> GcsSide:
        made.append(GcsSide(endpoint, plan, tmp_path / f"security{len(made)}"))
        return made[-1]

    try:
        yield make
    finally:
        for g in made:
            g.close()
