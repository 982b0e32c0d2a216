"""The daemon's durable memory: missions, their plan versions and the command log (SQLite).

Every write commits (WAL journal, ``synchronous = FULL``) before the method returns, so
the daemon replies to an upload or a command only once it would survive a crash.  A
restarted daemon reads back the current mission, its latest plan, its phase, the last
swarm command and the monitor's metrics so far.

Tables:

* ``missions``: one row per mission id: name, the TOML text and its SHA-256, the phase
  (idle/planned/flying/holding/landing/completed/failed/aborted), the time of the first
  start command, the monitor metrics snapshot and the final result (JSON).
* ``plans``: ``(mission_id, version)`` -> the :class:`~columba.gcs.protocol.SwarmPlan` JSON.
* ``replans``: every change of a mission in flight (:mod:`columba.gcs.daemon.replan`):
  its kind (obstacle, goal, mission), the plan version it replaced and the one it made
  (NULL when it left no route: then ``ok`` is 0 and ``reason`` says why), the request
  and the mission text it asked for.  The plans themselves stay in ``plans``, every
  version, so the history of a flight is ``plans`` v1, v2, ... and this log.
* ``commands``: the sequence-numbered swarm command log (``seq`` is global and
  monotonic, so agents can compare it across missions).
* ``meta``: small key/value facts, e.g. the current mission id.
"""

from __future__ import annotations

import json
import sqlite3
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from columba.gcs.daemon.phases import PHASES

_SCHEMA = """
CREATE TABLE IF NOT EXISTS missions (
    id TEXT PRIMARY KEY,
    name TEXT NOT NULL,
    toml TEXT NOT NULL,
    sha256 TEXT NOT NULL,
    version INTEGER NOT NULL,
    phase TEXT NOT NULL,
    created_at REAL NOT NULL,
    updated_at REAL NOT NULL,
    started_at REAL,
    metrics TEXT,
    result TEXT
);
CREATE TABLE IF NOT EXISTS plans (
    mission_id TEXT NOT NULL REFERENCES missions(id),
    version INTEGER NOT NULL,
    plan TEXT NOT NULL,
    summary TEXT NOT NULL,
    created_at REAL NOT NULL,
    PRIMARY KEY (mission_id, version)
);
CREATE TABLE IF NOT EXISTS commands (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    mission_id TEXT NOT NULL,
    command TEXT NOT NULL,
    issued_at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS replans (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    mission_id TEXT NOT NULL,
    kind TEXT NOT NULL,
    from_version INTEGER NOT NULL,
    version INTEGER,
    ok INTEGER NOT NULL,
    reason TEXT,
    detail TEXT NOT NULL,
    toml TEXT NOT NULL,
    created_at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS meta (
    key TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
"""


@dataclass(frozen=True)
class MissionRecord:
    id: str
    name: str
    toml: str
    sha256: str
    version: int
    phase: str
    created_at: float
    updated_at: float
    started_at: float | None
    metrics: dict[str, Any] | None
    result: dict[str, Any] | None


@dataclass(frozen=True)
class CommandRecord:
    seq: int
    mission_id: str
    command: str
    issued_at: float


@dataclass(frozen=True)
class PlanRecord:
    mission_id: str
    version: int
    plan: dict[str, Any]
    summary: dict[str, Any]
    created_at: float


class Store:
    """SQLite store in ``data_dir``; thread-safe (one connection behind a lock)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(str(self.path), check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode = WAL")
        self._db.execute("PRAGMA synchronous = FULL")
        self._db.execute("PRAGMA foreign_keys = ON")
        self._db.executescript(_SCHEMA)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    # ----------------------------------------------------------------- reading
    def mission(self, mission_id: str) -> MissionRecord | None:
        with self._lock:
            row = self._db.execute(
                "SELECT id, name, toml, sha256, version, phase, created_at, updated_at, started_at,"
                " metrics, result FROM missions WHERE id = ?",
                (mission_id,),
            ).fetchone()
        if row is None:
            return None
        return MissionRecord(
            *row[:9],
            metrics=json.loads(row[9]) if row[9] else None,
            result=json.loads(row[10]) if row[10] else None,
        )

    def current_mission_id(self) -> str | None:
        with self._lock:
            row = self._db.execute("SELECT value FROM meta WHERE key = 'current_mission'").fetchone()
        return row[0] if row else None

    def current(self) -> MissionRecord | None:
        mission_id = self.current_mission_id()
        return self.mission(mission_id) if mission_id is not None else None

    def plan(self, mission_id: str, version: int | None = None) -> PlanRecord | None:
        query = "SELECT mission_id, version, plan, summary, created_at FROM plans WHERE mission_id = ?"
        args: tuple[Any, ...] = (mission_id,)
        if version is None:
            query += " ORDER BY version DESC LIMIT 1"
        else:
            query += " AND version = ?"
            args = (mission_id, version)
        with self._lock:
            row = self._db.execute(query, args).fetchone()
        if row is None:
            return None
        return PlanRecord(row[0], row[1], json.loads(row[2]), json.loads(row[3]), row[4])

    def plan_versions(self, mission_id: str) -> list[int]:
        """Every stored plan version of ``mission_id``, oldest first."""
        with self._lock:
            rows = self._db.execute("SELECT version FROM plans WHERE mission_id = ? ORDER BY version",
                                    (mission_id,)).fetchall()
        return [int(r[0]) for r in rows]

    def replans(self, mission_id: str) -> list[dict[str, Any]]:
        """The replan log of ``mission_id``, oldest first (without the mission texts)."""
        with self._lock:
            rows = self._db.execute(
                "SELECT kind, from_version, version, ok, reason, detail, created_at FROM replans"
                " WHERE mission_id = ? ORDER BY id", (mission_id,)).fetchall()
        return [{"kind": r[0], "from_version": r[1], "version": r[2], "ok": bool(r[3]), "reason": r[4],
                 "detail": json.loads(r[5]), "at": r[6]} for r in rows]

    def last_command(self) -> CommandRecord | None:
        with self._lock:
            row = self._db.execute(
                "SELECT seq, mission_id, command, issued_at FROM commands ORDER BY seq DESC LIMIT 1"
            ).fetchone()
        return CommandRecord(*row) if row else None

    def commands(self, mission_id: str | None = None) -> list[CommandRecord]:
        with self._lock:
            if mission_id is None:
                rows = self._db.execute("SELECT seq, mission_id, command, issued_at FROM commands ORDER BY seq")
            else:
                rows = self._db.execute(
                    "SELECT seq, mission_id, command, issued_at FROM commands WHERE mission_id = ? ORDER BY seq",
                    (mission_id,),
                )
            return [CommandRecord(*row) for row in rows.fetchall()]

    # ----------------------------------------------------------------- writing
    def save_plan(
        self,
        *,
        mission_id: str,
        name: str,
        toml: str,
        sha256: str,
        plan: dict[str, Any],
        summary: dict[str, Any],
        now: float,
    ) -> int:
        """Store a new plan version of ``mission_id`` (phase ``planned``), make it current.

        ``plan["version"]`` is overwritten with the version assigned here; returns it.
        """
        with self._lock, self._transaction():
            row = self._db.execute("SELECT MAX(version) FROM plans WHERE mission_id = ?", (mission_id,)).fetchone()
            version = (row[0] or 0) + 1
            plan = {**plan, "version": version}
            self._db.execute(
                "INSERT INTO missions (id, name, toml, sha256, version, phase, created_at, updated_at)"
                " VALUES (?, ?, ?, ?, ?, 'planned', ?, ?)"
                " ON CONFLICT(id) DO UPDATE SET name = excluded.name, toml = excluded.toml,"
                " sha256 = excluded.sha256, version = excluded.version, phase = 'planned',"
                " updated_at = excluded.updated_at, started_at = NULL, metrics = NULL, result = NULL",
                (mission_id, name, toml, sha256, version, now, now),
            )
            self._db.execute(
                "INSERT INTO plans (mission_id, version, plan, summary, created_at) VALUES (?, ?, ?, ?, ?)",
                (mission_id, version, json.dumps(plan), json.dumps(summary), now),
            )
            self._set_meta("current_mission", mission_id)
        return version

    def save_replan(
        self,
        *,
        mission_id: str,
        kind: str,
        name: str,
        toml: str,
        sha256: str,
        plan: dict[str, Any],
        summary: dict[str, Any],
        from_version: int,
        now: float,
    ) -> int:
        """Store plan version v+1 of a mission in flight, its new text and the log entry,
        in one transaction; the phase, start time and metrics go on.  Returns the version."""
        with self._lock, self._transaction():
            row = self._db.execute("SELECT MAX(version) FROM plans WHERE mission_id = ?", (mission_id,)).fetchone()
            version = (row[0] or 0) + 1
            plan = {**plan, "version": version}
            self._db.execute(
                "UPDATE missions SET name = ?, toml = ?, sha256 = ?, version = ?, updated_at = ? WHERE id = ?",
                (name, toml, sha256, version, now, mission_id),
            )
            self._db.execute(
                "INSERT INTO plans (mission_id, version, plan, summary, created_at) VALUES (?, ?, ?, ?, ?)",
                (mission_id, version, json.dumps(plan), json.dumps(summary), now),
            )
            self._db.execute(
                "INSERT INTO replans (mission_id, kind, from_version, version, ok, reason, detail, toml, created_at)"
                " VALUES (?, ?, ?, ?, 1, NULL, ?, ?, ?)",
                (mission_id, kind, from_version, version, json.dumps(summary), toml, now),
            )
        return version

    def note_replan_failure(self, *, mission_id: str, kind: str, from_version: int, reason: str,
                            detail: dict[str, Any], toml: str, now: float) -> None:
        """Log an update that left no route (no plan stored: the previous one stays current)."""
        with self._lock, self._transaction():
            self._db.execute(
                "INSERT INTO replans (mission_id, kind, from_version, version, ok, reason, detail, toml, created_at)"
                " VALUES (?, ?, ?, NULL, 0, ?, ?, ?, ?)",
                (mission_id, kind, from_version, reason, json.dumps(detail), toml, now),
            )

    def reset_flight(self, mission_id: str, *, now: float) -> None:
        """Make a stored mission current and ``planned`` again, clearing its last flight."""
        with self._lock, self._transaction():
            self._db.execute(
                "UPDATE missions SET phase = 'planned', updated_at = ?, started_at = NULL, metrics = NULL,"
                " result = NULL WHERE id = ?",
                (now, mission_id),
            )
            self._set_meta("current_mission", mission_id)

    def make_current(self, mission_id: str) -> None:
        with self._lock, self._transaction():
            self._set_meta("current_mission", mission_id)

    def set_phase(
        self,
        mission_id: str,
        phase: str,
        *,
        now: float,
        started_at: float | None = None,
        result: dict[str, Any] | None = None,
        metrics: dict[str, Any] | None = None,
    ) -> None:
        if phase not in PHASES:
            raise ValueError(f"unknown phase {phase!r}")
        sets = ["phase = ?", "updated_at = ?"]
        args: list[Any] = [phase, now]
        if started_at is not None:
            sets.append("started_at = ?")
            args.append(started_at)
        if result is not None:
            sets.append("result = ?")
            args.append(json.dumps(result))
        if metrics is not None:
            sets.append("metrics = ?")
            args.append(json.dumps(metrics))
        with self._lock, self._transaction():
            self._db.execute(f"UPDATE missions SET {', '.join(sets)} WHERE id = ?", (*args, mission_id))

    def save_metrics(self, mission_id: str, metrics: dict[str, Any], *, now: float) -> None:
        with self._lock, self._transaction():
            self._db.execute(
                "UPDATE missions SET metrics = ?, updated_at = ? WHERE id = ?",
                (json.dumps(metrics), now, mission_id),
            )

    def append_command(self, mission_id: str, command: str, *, now: float) -> int:
        """Log a swarm command; returns its sequence number (global, increasing)."""
        with self._lock, self._transaction():
            cur = self._db.execute(
                "INSERT INTO commands (mission_id, command, issued_at) VALUES (?, ?, ?)",
                (mission_id, command, now),
            )
            return int(cur.lastrowid or 0)

    # ----------------------------------------------------------------- helpers
    def _set_meta(self, key: str, value: str) -> None:
        self._db.execute(
            "INSERT INTO meta (key, value) VALUES (?, ?) ON CONFLICT(key) DO UPDATE SET value = excluded.value",
            (key, value),
        )

    def _transaction(self) -> "_Transaction":
        return _Transaction(self._db)


class _Transaction:
    """BEGIN IMMEDIATE ... COMMIT (or ROLLBACK on error); the commit is the durability point."""

    def __init__(self, db: sqlite3.Connection) -> None:
        self._db = db

    def __enter__(self) -> None:
        self._db.execute("BEGIN IMMEDIATE")

    def __exit__(self, exc_type: Any, *_: Any) -> None:
        self._db.execute("ROLLBACK" if exc_type else "COMMIT")
