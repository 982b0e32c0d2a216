"""An outsider on a lab bench's open network cannot move the swarm (``benchmarks/outsider.py``).

The hardest set-up: security off (``--insecure``: no Zenoh authentication, no access
control), so a plain Zenoh client (not Columba code) reaches every key.  What is left is
defence in depth: the agents and the daemon admit states only when they are plausible,
and the agents obey only what the GCS signed.  During one sine-tube flight the outsider
sends garbage and NaN states for vehicle 5, far-future states for vehicle 9 at (50, 50),
teleported states for vehicle 7 and a forged ``hold`` with a huge sequence number.  The
swarm must fly on as if nothing was sent (completed, no conflict, no contact), the
operator keeps command (the daemon's ``land`` after the verdict is obeyed although its
sequence number is far lower than the forged one), and every drop is counted where it
happened.  (With security on, the outsider cannot even connect:
``tests/gcs/daemon/test_security.py``.)
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from columba.gcs.harness import fly_under_fault

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from benchmarks.outsider import attack  # noqa: E402  (the outsider: plain zenoh, no Columba code)

pytestmark = pytest.mark.timeout(240)


def test_an_outsider_on_an_open_bench_changes_nothing_the_swarm_does(stack, tmp_path: Path) -> None:
    stats = tmp_path / "agents.json"
    s = stack("sine_tube.toml", secure=False, agent_args=("--stats", str(stats)))
    sent: dict[str, object] = {}

    def outsider(st, _watch) -> str:
        for kind, sysid in (("nan", 5), ("future", 9), ("teleport", 7), ("hold", None)):  # 10 vehicles
            sent[kind] = attack(kind, st.endpoint, seconds=1.5, sysid=sysid)
        return ", ".join(f"{k}: {o.sent} sent" for k, o in sent.items())

    flight = fly_under_fault(s, outsider, trigger_progress=0.1, timeout_s=150.0)
    assert flight.error is None, flight.error
    assert all(o.connected and o.sent > 0 for o in sent.values()), sent  # the bench is open to it
    r = flight.result
    assert r["completed"] and r["finished"] == r["count"], r
    assert r["conflicts"] == 0 and r.get("obstacle_contacts", 0) == 0 and r["tube_exits"] == 0, r
    # the operator kept command: the daemon's land (a low seq) was obeyed after the forged hold
    assert flight.end_state["flying"] == [] and flight.end_state["holding"] == [], flight.end_state
    # what arrived was counted (Zenoh may shed a little of a burst under load)
    dropped = flight.settled["dropped_states"]
    assert 60 <= dropped["5"].get("non_finite", 0) <= 74 and 600 <= dropped["5"].get("malformed", 0) <= 740, dropped
    assert 1 <= dropped["9"].get("future_stamp", 0) <= 5, dropped
    assert dropped["7"].get("teleport", 0) + dropped["7"].get("out_of_area", 0) > 0, dropped
    agents = json.loads(stats.read_text())
    assert agents["unsigned_dropped"] >= 1, agents  # the forged hold, seen and refused
    a5 = agents["dropped_states"]["5"]
    assert 60 <= a5.get("non_finite", 0) <= 74 and 600 <= a5.get("malformed", 0) <= 740, agents["dropped_states"]
    assert flight.store_problems == []
