"""Fixtures for the loopback end-to-end tests: real processes on free ports, always stopped.

Every test gets a ``stack`` factory building a :class:`columba.gcs.harness.LoopbackStack` (the GCS
daemon, the simulator and the agents as separate ``python -m columba.gcs.cli`` processes on
127.0.0.1, with free UDP/TCP ports) under ``tmp_path``; whatever happens in the test, each
process started is stopped at teardown (SIGTERM, then SIGKILL).  Logs are in
``tmp_path/<name>/logs`` and are printed when a test fails.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from columba.gcs.harness import LoopbackStack

REPO = Path(__file__).resolve().parents[2]
CONFIGS = REPO / "configs"


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if "tests/e2e/" in str(item.fspath).replace("\\", "/"):
            item.add_marker(pytest.mark.e2e)


@pytest.fixture
def stack(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Any]:
    """``stack(mission_name, **LoopbackStack options)`` -> a started stack."""
    made: list[LoopbackStack] = []

    def make(mission: str, **kwargs: Any) -> LoopbackStack:
        from columba.planner.mission.loading import load_mission

        path = CONFIGS / mission
        count = load_mission(path, check_geometry=False).swarm.count
        s = LoopbackStack(path, tmp_path / f"stack{len(made)}", count, **kwargs)
        made.append(s)
        s.start()
        return s

    try:
        yield make
    finally:
        for s in made:
            s.stop()
        rep = getattr(request.node, "rep_call", None)
        if rep is not None and rep.failed:
            for s in made:
                for log in sorted((s.out_dir / "logs").glob("*.log")):
                    text = log.read_text(errors="replace").splitlines()
                    print(f"===== {log} (last 40 lines)")
                    print("\n".join(text[-40:]))


@pytest.hookimpl(tryfirst=True, hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo) -> Iterator[None]:
    outcome = yield
    rep = outcome.get_result()
    setattr(item, f"rep_{rep.when}", rep)


def fly(s: LoopbackStack, *, start: bool = True) -> tuple[Any, Any]:
    """Upload ``s.mission_path``, wait for every agent, start; returns (client, plan)."""
    client = s.client()
    reply = client.upload(s.mission_path)
    assert reply.ok, reply.error
    s.wait_agents_up(client)
    if start:
        ack = client.command("start", reply.mission_id)
        assert ack.get("ok"), ack
    return client, client.plan()


def wait_for(predicate, timeout_s: float, poll_s: float = 0.2, what: str = "condition") -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(poll_s)
    raise AssertionError(f"{what} not reached within {timeout_s:g} s")


def progress_of(status: dict[str, Any]) -> float:
    """Mean progress along the tube of the vehicles (0..1), from the daemon's monitor."""
    vals = [v.get("progress") or 0.0 for v in status.get("vehicles", [])]
    return sum(vals) / len(vals) if vals else 0.0


@pytest.fixture
def e2e() -> Any:
    """The helpers above, for test modules (importlib mode: no sibling imports)."""
    from types import SimpleNamespace

    return SimpleNamespace(fly=fly, wait_for=wait_for, progress_of=progress_of, configs=CONFIGS)
