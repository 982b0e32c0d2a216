"""The daemon's SQLite store: versions, phases, the command log, durability across processes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from columba.gcs.daemon.store import Store

PLAN = {"mission_id": "m1", "version": 0, "tube": {"centerline": [[0, 0], [1, 0]]}, "vehicles": []}


def save(store: Store, mission_id: str = "m1", toml: str = "id = 'm1'", sha: str = "a", now: float = 1.0) -> int:
    return store.save_plan(mission_id=mission_id, name="n", toml=toml, sha256=sha,
                           plan={**PLAN, "mission_id": mission_id}, summary={"vehicles": 0}, now=now)


def test_plan_versions_increase_per_mission_and_the_latest_is_current(tmp_path: Path) -> None:
    store = Store(tmp_path / "gcs.sqlite3")
    assert store.current() is None
    assert save(store) == 1
    assert save(store, sha="b") == 2
    assert save(store, mission_id="other") == 1
    assert store.current_mission_id() == "other"
    assert store.plan("m1").version == 2 and store.plan("m1").plan["version"] == 2
    assert store.plan("m1", 1).plan["version"] == 1
    assert store.mission("m1").sha256 == "b" and store.mission("m1").phase == "planned"
    store.close()


def test_phase_result_and_metrics_round_trip(tmp_path: Path) -> None:
    store = Store(tmp_path / "gcs.sqlite3")
    save(store)
    store.set_phase("m1", "flying", now=2.0, started_at=2.0)
    store.save_metrics("m1", {"min_separation_m": 0.7}, now=3.0)
    store.set_phase("m1", "completed", now=4.0, result={"completed": True, "conflicts": 0})
    rec = store.mission("m1")
    assert (rec.phase, rec.started_at, rec.metrics, rec.result) == (
        "completed", 2.0, {"min_separation_m": 0.7}, {"completed": True, "conflicts": 0})
    with pytest.raises(ValueError, match="unknown phase"):
        store.set_phase("m1", "crashed", now=5.0)
    store.reset_flight("m1", now=6.0)
    rec = store.mission("m1")
    assert (rec.phase, rec.started_at, rec.metrics, rec.result, rec.version) == ("planned", None, None, None, 1)
    store.close()


def test_command_sequence_is_global_and_monotonic(tmp_path: Path) -> None:
    store = Store(tmp_path / "gcs.sqlite3")
    save(store)
    seqs = [store.append_command("m1", c, now=float(k)) for k, c in enumerate(["idle", "start", "hold"])]
    save(store, mission_id="m2")
    seqs.append(store.append_command("m2", "idle", now=9.0))
    assert seqs == sorted(seqs) and len(set(seqs)) == 4
    assert store.last_command().command == "idle" and store.last_command().mission_id == "m2"
    assert [c.command for c in store.commands("m1")] == ["idle", "start", "hold"]
    store.close()
    reopened = Store(tmp_path / "gcs.sqlite3")
    assert reopened.append_command("m2", "start", now=10.0) > seqs[-1]  # never reused after restart
    reopened.close()


_WRITER = """
import os, sys, time
from columba.gcs.daemon.store import Store
store = Store(sys.argv[1])
v = store.save_plan(mission_id="m1", name="n", toml="t", sha256="s", plan={"version": 0}, summary={}, now=1.0)
seq = store.append_command("m1", "start", now=2.0)
store.set_phase("m1", "flying", now=2.0, started_at=2.0)
print(v, seq, flush=True)
time.sleep(60)
"""


@pytest.mark.timeout(60)
def test_what_a_method_returned_survives_a_killed_process(tmp_path: Path) -> None:
    db = tmp_path / "gcs.sqlite3"
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(db)], stdout=subprocess.PIPE, text=True)
    try:
        version, seq = map(int, proc.stdout.readline().split())
        os.kill(proc.pid, signal.SIGKILL)  # no close, no clean shutdown
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
    store = Store(db)
    rec = store.mission("m1")
    assert (rec.version, rec.phase, rec.started_at) == (version, "flying", 2.0)
    assert store.last_command().seq == seq and store.current_mission_id() == "m1"
    store.close()
